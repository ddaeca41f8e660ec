//! `lanet render`: a picture (PNG or SVG) of one scene with its forecasts, read from a
//! `lanet predict --json` file or made here by a model. Also what `lanet predict --render` and
//! `lanet eval --render` share: the picture options, reading scenes, and turning responses into
//! forecasts.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lanet::eval::evaluate::{load_model, model_forecasts};
use lanet::forecast::{Forecast, Mode};
use lanet::render::{self, Options, SceneForecasts, Window};
use lanet::scene::{av2, Limits, Scene};
use lanet::serve::convert::{map_from_proto, scene_from_request, MapSource};
use lanet::serve::pb;
use prost::Message;
use serde_json::Value;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The scene: an AV2 scenario folder, a `scenario_<id>.parquet` (its map beside it) or a request
    /// file (`*.pb`, from `lanet record`).
    scene: PathBuf,
    /// Forecasts to draw: what `lanet predict --json` printed (the line whose request_id is the
    /// scene's: the scenario id, or the request file's own id).
    #[arg(long, conflicts_with = "model")]
    forecast: Option<PathBuf>,
    /// Forecast the scene's focal and scored agents here with this model folder
    /// (config.json + model.safetensors).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The picture to write: `*.png` or `*.svg`.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    picture: PictureArgs,
    #[command(flatten)]
    threads: super::args::Threads,
}

/// How pictures are framed (`lanet render`, and `--render` of `lanet predict` / `lanet eval`).
#[derive(Clone, Debug, clap::Args)]
pub struct PictureArgs {
    /// Side of the square window around the centred agent, in metres.
    #[arg(long, default_value_t = 120.0)]
    window: f64,
    /// Show the whole scene instead of a window around one agent.
    #[arg(long, conflicts_with = "center")]
    whole: bool,
    /// Centre the window on this agent id (default: the focal agent).
    #[arg(long)]
    center: Option<String>,
    /// Picture width in pixels.
    #[arg(long, default_value_t = 1024)]
    width: u32,
}

impl PictureArgs {
    pub fn options(&self, notes: Vec<String>) -> Options {
        let window = if self.whole {
            Window::Whole
        } else {
            Window::Around {
                agent: self.center.clone(),
                size_m: self.window,
            }
        };
        Options {
            width: self.width,
            window,
            notes,
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // Refuse a bad output name before any work.
    render::Format::of_path(&args.out)?;
    let scene = read_scene(&args.scene)?;
    let forecasts = match (&args.forecast, &args.model) {
        (Some(path), _) => read_forecast_file(path, &scene.scenario_id)?,
        (None, Some(dir)) => {
            args.threads.set()?;
            let model = load_model(dir, None)?;
            model_forecasts(&model, &scene)?.0
        }
        (None, None) => SceneForecasts::new(),
    };
    write_picture(
        &scene,
        &forecasts,
        &args.picture.options(Vec::new()),
        &args.out,
    )
    .with_context(|| format!("{}", args.scene.display()))?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// Lays out and writes one picture; errors name the scene and the file.
pub fn write_picture(
    scene: &Scene,
    forecasts: &SceneForecasts,
    options: &Options,
    out: &Path,
) -> anyhow::Result<()> {
    let picture = render::compose(scene, forecasts, options)
        .with_context(|| format!("scene {}: cannot draw it", scene.scenario_id))?;
    picture.write(out)?;
    Ok(())
}

/// `name` made safe as a file name: characters other than letters, digits, `-`, `_` and `.` become `_`.
pub fn file_stem(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// A scene from an AV2 scenario folder, a scenario parquet file or a request file, validated.
pub fn read_scene(path: &Path) -> anyhow::Result<Scene> {
    if !path.exists() {
        anyhow::bail!("{}: no such file or directory", path.display());
    }
    let mut scene = if path.is_dir() {
        av2::read_scenario_dir(path)?
    } else {
        match path.extension().and_then(|e| e.to_str()) {
            Some("parquet") => {
                let dir = path.parent().unwrap_or(Path::new("."));
                let (_, map) = av2::scenario_files(dir)?;
                av2::read_scenario(path, &map)?
            }
            Some("pb") => {
                let bytes = std::fs::read(path)
                    .with_context(|| format!("{}: cannot read", path.display()))?;
                let request = pb::SceneRequest::decode(bytes.as_slice()).with_context(|| {
                    format!("{}: not a lanet.v1.SceneRequest file", path.display())
                })?;
                scene_of_request(&request).with_context(|| format!("{}", path.display()))?
            }
            _ => anyhow::bail!(
                "{}: expected an AV2 scenario folder, a scenario_<id>.parquet or a request file (.pb)",
                path.display()
            ),
        }
    };
    scene
        .validate(&Limits::default())
        .with_context(|| format!("{}: invalid scene", path.display()))?;
    Ok(scene)
}

/// The scene a request describes (its id is the request id). Needs the map inline.
pub fn scene_of_request(request: &pb::SceneRequest) -> anyhow::Result<Scene> {
    let Some(pb::scene_request::MapSource::Map(map)) = &request.map_source else {
        anyhow::bail!("the request names its map by id (map_id): a picture needs the map inline");
    };
    let map = map_from_proto(map, "map")?;
    let decoded = scene_from_request(request, map, MapSource::Inline, &Limits::default())?;
    Ok(decoded.scene)
}

/// The forecasts of a response, by agent id.
pub fn forecasts_of_response(response: &pb::SceneResponse) -> SceneForecasts {
    response
        .agents
        .iter()
        .map(|a| {
            let forecast = Forecast {
                agent_id: a.agent_id.clone(),
                modes: a
                    .trajectories
                    .iter()
                    .map(|t| {
                        let positions = t.x.iter().zip(&t.y).map(|(x, y)| [*x, *y]).collect();
                        Mode::new(t.probability, positions)
                    })
                    .collect(),
            };
            (a.agent_id.clone(), forecast)
        })
        .collect()
}

/// The forecasts for request `request_id` in a file of `lanet predict --json` output: one JSON
/// response per line (or one pretty-printed response).
pub fn read_forecast_file(path: &Path, request_id: &str) -> anyhow::Result<SceneForecasts> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let responses: Vec<(usize, Value)> = match serde_json::from_str::<Value>(&text) {
        Ok(v) => vec![(1, v)],
        Err(_) => text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                serde_json::from_str(l)
                    .map(|v| (i + 1, v))
                    .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))
            })
            .collect::<anyhow::Result<_>>()?,
    };
    let ids: Vec<&str> = responses
        .iter()
        .map(|(_, r)| r.get("request_id").and_then(Value::as_str).unwrap_or(""))
        .collect();
    let Some(i) = ids.iter().position(|id| *id == request_id) else {
        anyhow::bail!(
            "{}: no response for request {request_id:?} (it holds {})",
            path.display(),
            if ids.is_empty() {
                "nothing".to_string()
            } else {
                format!("{ids:?}")
            }
        );
    };
    let (line, response) = &responses[i];
    forecasts_of_json(response).with_context(|| {
        format!(
            "{} line {line}: not a lanet predict --json response",
            path.display()
        )
    })
}

fn forecasts_of_json(response: &Value) -> anyhow::Result<SceneForecasts> {
    if let Some(e) = response.get("error").filter(|e| !e.is_null()) {
        let message = e.get("message").and_then(Value::as_str).unwrap_or("");
        anyhow::bail!("the server failed this scene: {message}");
    }
    let agents = response
        .get("agents")
        .and_then(Value::as_array)
        .context("agents: missing or not an array")?;
    let mut forecasts = SceneForecasts::new();
    for (i, a) in agents.iter().enumerate() {
        let id = a
            .get("agent_id")
            .and_then(Value::as_str)
            .with_context(|| format!("agents[{i}].agent_id: missing or not a string"))?;
        let modes = a
            .get("trajectories")
            .and_then(Value::as_array)
            .with_context(|| format!("agents[{i}].trajectories: missing or not an array"))?;
        let mut forecast = Forecast {
            agent_id: id.to_string(),
            modes: Vec::with_capacity(modes.len()),
        };
        for (m, mode) in modes.iter().enumerate() {
            let at = format!("agents[{i}].trajectories[{m}]");
            let p = mode
                .get("probability")
                .and_then(Value::as_f64)
                .with_context(|| format!("{at}.probability: missing or not a number"))?;
            let numbers = |name: &str| -> anyhow::Result<Vec<f64>> {
                mode.get(name)
                    .and_then(Value::as_array)
                    .and_then(|v| v.iter().map(Value::as_f64).collect::<Option<Vec<f64>>>())
                    .with_context(|| format!("{at}.{name}: missing or not an array of numbers"))
            };
            let (x, y) = (numbers("x")?, numbers("y")?);
            if x.len() != y.len() || x.is_empty() {
                anyhow::bail!("{at}: x has {} numbers and y {}", x.len(), y.len());
            }
            let positions = x.into_iter().zip(y).map(|(x, y)| [x, y]).collect();
            forecast.modes.push(Mode::new(p, positions));
        }
        if forecasts.insert(id.to_string(), forecast).is_some() {
            anyhow::bail!("agents[{i}].agent_id: {id:?} appears twice");
        }
    }
    Ok(forecasts)
}
