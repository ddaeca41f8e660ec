//! `lanet predict`: a client of `lanet serve`. Sends scenes (request files from `lanet record`, or
//! AV2 scenario folders) on one `Predict` stream and prints the forecasts.

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lanet::client::connect::Connect;
use lanet::client::encode::record_scene;
use lanet::scene::{av2, Limits};
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::pb::{self, SceneResponse};
use prost::Message;

use super::render;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Request files (`*.pb`, from `lanet record`) or AV2 scenario folders, sent in this order.
    #[arg(required = true)]
    scenes: Vec<PathBuf>,
    /// Forecast only these agent ids (default: every agent observed at the current step).
    #[arg(long, value_delimiter = ',')]
    targets: Vec<String>,
    /// Deadline of each scene, e.g. `500ms` (default: none but the server's own).
    #[arg(long, value_name = "DURATION", value_parser = lanet::duration::parse)]
    timeout: Option<Duration>,
    /// Print each response as one JSON object per line (every trajectory) instead of a summary.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    connect: Connect,
    /// Also draw each forecast over its scene into this folder (`<request_id>.png`; AV2 folders show
    /// their ground truth too).
    #[arg(long, value_name = "DIR")]
    render: Option<PathBuf>,
    #[command(flatten)]
    picture: super::render::PictureArgs,
}

fn load(path: &PathBuf) -> anyhow::Result<pb::SceneRequest> {
    if path.is_dir() {
        let scene = av2::read_scenario_dir(path)?;
        let id = scene.scenario_id.clone();
        return record_scene(&scene, &id, &Limits::default())
            .with_context(|| format!("{}: invalid scene", path.display()));
    }
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    pb::SceneRequest::decode(bytes.as_slice())
        .with_context(|| format!("{}: not a lanet.v1.SceneRequest file", path.display()))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // The request carries whole milliseconds, 0 for none: a shorter deadline would read as none.
    let timeout_ms = match args.timeout {
        None => 0,
        Some(t) => match u32::try_from(t.as_millis()) {
            Ok(ms) if ms > 0 => ms,
            _ => anyhow::bail!("--timeout: {t:?} is not from 1ms to {} ms", u32::MAX),
        },
    };
    let mut requests = Vec::with_capacity(args.scenes.len());
    // The scenes to draw the responses over, by request id.
    let mut scenes = HashMap::new();
    if let Some(dir) = &args.render {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
    }
    for path in &args.scenes {
        let mut request = load(path)?;
        request.target_agent_ids = args.targets.clone();
        request.timeout_ms = timeout_ms;
        if args.render.is_some() {
            let scene = if path.is_dir() {
                render::read_scene(path)?
            } else {
                render::scene_of_request(&request).with_context(|| format!("{}", path.display()))?
            };
            scenes.insert(request.request_id.clone(), scene);
        }
        requests.push(request);
    }
    let endpoint = args.connect.security.endpoint(&args.connect.addr)?;
    let bearer = args.connect.security.bearer()?;
    let options = args.picture.options(Vec::new());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let channel = endpoint
            .connect_timeout(Duration::from_secs(10))
            .connect()
            .await
            .with_context(|| format!("cannot connect to {}", args.connect.addr))?;
        let mut client =
            PredictorClient::with_interceptor(channel, bearer).max_decoding_message_size(64 << 20);
        let mut responses = client
            .predict(tokio_stream::iter(requests))
            .await?
            .into_inner();
        let mut out = std::io::stdout().lock();
        let mut drawn = 0;
        while let Some(response) = responses.message().await? {
            if let (Some(dir), Some(scene)) = (&args.render, scenes.get(&response.request_id)) {
                if response.error.is_none() {
                    let path = dir.join(format!("{}.png", render::file_stem(&response.request_id)));
                    let forecasts = render::forecasts_of_response(&response);
                    render::write_picture(scene, &forecasts, &options, &path)?;
                    drawn += 1;
                }
            }
            let text = if args.json {
                to_json(&response).to_string()
            } else {
                summary(&response)
            };
            match writeln!(out, "{text}") {
                Ok(()) => {}
                // The reader went away (`lanet predict … | head`): stop quietly.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
                Err(e) => return Err(e.into()),
            }
        }
        if let Some(dir) = &args.render {
            eprintln!("drew {drawn} pictures into {}", dir.display());
        }
        Ok(())
    })
}

fn summary(r: &SceneResponse) -> String {
    if let Some(e) = &r.error {
        let code = pb::StatusCode::try_from(e.code).map_or("UNKNOWN", |c| c.as_str_name());
        return format!("{}  failed: {code}: {}", r.request_id, e.message);
    }
    let t = r.timings.unwrap_or_default();
    let mut text = format!(
        "{}  model {}  {} agents  {:.3} s (prepare {:.3}, queue {:.3}, model {:.3}; batch of {} scenes, {} agents; map cache {})",
        r.request_id,
        r.model_id,
        r.agents.len(),
        t.total_seconds,
        t.prepare_seconds,
        t.queue_seconds,
        t.model_seconds,
        t.batch_scenes,
        t.batch_agents,
        if t.map_cache_hit { "hit" } else { "miss" }
    );
    for a in &r.agents {
        let best = a.trajectories.first();
        let end = best.and_then(|m| Some((m.x.last()?, m.y.last()?)));
        text.push('\n');
        text.push_str(&match (best, end) {
            (Some(m), Some((x, y))) => format!(
                "  {:<12} {} modes; most probable p={:.2}, at 6 s ({x:.1}, {y:.1})",
                a.agent_id,
                a.trajectories.len(),
                m.probability
            ),
            _ => format!("  {:<12} no trajectory", a.agent_id),
        });
    }
    text
}

fn to_json(r: &SceneResponse) -> serde_json::Value {
    let agents: Vec<serde_json::Value> = r
        .agents
        .iter()
        .map(|a| {
            let modes: Vec<serde_json::Value> = a
                .trajectories
                .iter()
                .map(|m| {
                    serde_json::json!({
                        "probability": m.probability, "x": m.x, "y": m.y, "heading": m.heading,
                        "scale_forward": m.scale_forward, "scale_left": m.scale_left,
                    })
                })
                .collect();
            serde_json::json!({ "agent_id": a.agent_id, "trajectories": modes })
        })
        .collect();
    let t = r.timings.unwrap_or_default();
    serde_json::json!({
        "request_id": r.request_id,
        "model_id": r.model_id,
        "map_id": r.map_id,
        "agents": agents,
        "timings": {
            "total_seconds": t.total_seconds, "prepare_seconds": t.prepare_seconds,
            "queue_seconds": t.queue_seconds, "model_seconds": t.model_seconds,
            "batch_scenes": t.batch_scenes, "batch_agents": t.batch_agents,
            "map_cache_hit": t.map_cache_hit,
        },
        "error": r.error.as_ref().map(|e| serde_json::json!({"code": e.code, "message": e.message, "field": e.field})),
    })
}
