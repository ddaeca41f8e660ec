//! The prediction service end to end: a real server in-process on an ephemeral loopback port, a
//! generated tonic client, recorded scenes (`tests/data/recorded/`) and a small randomly initialised
//! LANet. Every wait is bounded; nothing leaves 127.0.0.1.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::Device;
use lanet::graph::{SceneFeatures, SceneInputs, Targets};
use lanet::model::weights;
use lanet::scene::{av2, synth, Scene};
use lanet::serve::lanet_backend::{LanetBackend, LanetInput};
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::pb::{self, scene_request::MapSource};
use lanet::serve::{convert, Backend, BatchOutput, ServeConfig, Server, Work};
use prost::Message;
use tonic::transport::Channel;
use tonic::Code;

mod common;
use common::recorded::{crop, inline_map, recorded};
use common::serving::{
    bounded, client, get_metrics, loopback, start_with, tiny, tiny_loaded as loaded,
    tiny_model_dir as model_dir, Gate, LIMIT,
};

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

// ---------------------------------------------------------------- recorded scenes

/// The AV2 fixtures, named as `lanet record` names them.
fn av2_sources() -> Vec<(String, Scene)> {
    let dir = data().join("av2/scenarios");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    dirs.iter()
        .map(|d| {
            let scene = av2::read_scenario_dir(d).unwrap();
            (format!("av2-{}", scene.scenario_id), scene)
        })
        .collect()
}

/// Synthetic seeds recorded beside the AV2 fixtures.
const SYNTH_SEEDS: std::ops::Range<u64> = 0..3;

/// The request `lanet record` writes for a scene.
fn record(name: &str, scene: &Scene) -> pb::SceneRequest {
    lanet::client::encode::record_scene(scene, name, &lanet::scene::Limits::default()).unwrap()
}

/// The AV2 recordings are what the fixtures convert to today, and the synthetic ones are valid
/// requests. `LANET_UPDATE_RECORDINGS=1` rewrites them all, as
/// `lanet record --out tests/data/recorded --av2 tests/data/av2/scenarios --synthetic 3` does. (The
/// synthetic world may change; its recordings stay fixed inputs until rewritten on purpose.)
#[test]
fn recorded_scenes_are_up_to_date() {
    let dir = data().join("recorded");
    if std::env::var_os("LANET_UPDATE_RECORDINGS").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        let synthetic = SYNTH_SEEDS.map(|seed| {
            (
                format!("synth-{seed}"),
                synth::generate(seed, &synth::SynthConfig::default()),
            )
        });
        for (name, scene) in av2_sources().into_iter().chain(synthetic) {
            std::fs::write(
                dir.join(format!("{name}.pb")),
                record(&name, &scene).encode_to_vec(),
            )
            .unwrap();
        }
    }
    let recorded: HashMap<String, pb::SceneRequest> = recorded().into_iter().collect();
    let sources = av2_sources();
    assert_eq!(
        recorded.len(),
        sources.len() + SYNTH_SEEDS.count(),
        "one recording per scene"
    );
    for (name, scene) in sources {
        let fresh = record(&name, &scene);
        assert!(
            recorded.get(&name) == Some(&fresh),
            "{name}: recording is stale or missing"
        );
    }
    for seed in SYNTH_SEEDS {
        let name = format!("synth-{seed}");
        let req = &recorded[&name];
        let Some(MapSource::Map(map)) = &req.map_source else {
            panic!("{name}: no inline map")
        };
        let map = convert::map_from_proto(map, "map").unwrap();
        convert::scene_from_request(
            req,
            map,
            convert::MapSource::Inline,
            &lanet::scene::Limits::default(),
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

// ---------------------------------------------------------------- servers and clients

fn config() -> ServeConfig {
    loopback()
}

async fn start(config: &ServeConfig) -> Server {
    start_with(config, loaded(), |b| b).await
}

async fn predict_one(
    c: &mut PredictorClient<Channel>,
    req: pb::SceneRequest,
) -> Result<pb::SceneResponse, tonic::Status> {
    bounded(c.predict_one(req)).await.map(|r| r.into_inner())
}

/// Sends `requests` on one `Predict` stream and collects every response.
async fn stream(
    c: &mut PredictorClient<Channel>,
    requests: Vec<pb::SceneRequest>,
) -> Vec<pb::SceneResponse> {
    let mut responses = bounded(c.predict(tokio_stream::iter(requests)))
        .await
        .unwrap()
        .into_inner();
    let mut out = Vec::new();
    while let Some(r) = bounded(responses.message()).await.unwrap() {
        out.push(r);
    }
    out
}

/// `(series, value)` of a Prometheus text exposition; panics on a malformed line.
fn parse_metrics(text: &str) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    for line in text
        .lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let (series, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("malformed line {line:?}"));
        let name = series.split('{').next().unwrap();
        assert!(
            !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
                && !name.starts_with(|c: char| c.is_ascii_digit()),
            "bad metric name in {line:?}"
        );
        if series.contains('{') {
            assert!(series.ends_with('}'), "unterminated labels in {line:?}");
        }
        let value = match value {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v
                .parse()
                .unwrap_or_else(|_| panic!("bad value in {line:?}")),
        };
        out.push((series.to_string(), value));
    }
    out
}

/// The value of the one series whose text contains every fragment.
fn metric(text: &str, fragments: &[&str]) -> f64 {
    let hits: Vec<f64> = parse_metrics(text)
        .into_iter()
        .filter(|(s, _)| fragments.iter().all(|f| s.contains(f)))
        .map(|(_, v)| v)
        .collect();
    assert_eq!(hits.len(), 1, "{fragments:?} matched {} series", hits.len());
    hits[0]
}

fn max_difference(a: &pb::SceneResponse, b: &pb::SceneResponse) -> f64 {
    assert_eq!(a.agents.len(), b.agents.len());
    let mut worst = 0.0f64;
    for (x, y) in a.agents.iter().zip(&b.agents) {
        assert_eq!(x.agent_id, y.agent_id);
        assert_eq!(x.trajectories.len(), y.trajectories.len());
        for (s, t) in x.trajectories.iter().zip(&y.trajectories) {
            worst = worst.max((s.probability - t.probability).abs());
            for (u, v) in [(&s.x, &t.x), (&s.y, &t.y)] {
                assert_eq!(u.len(), v.len());
                for (p, q) in u.iter().zip(v) {
                    worst = worst.max((p - q).abs());
                }
            }
            // Headings as directions: a heading within rounding of ±π may come back on either
            // side (a batch's sums round differently), which is the same direction.
            assert_eq!(s.heading.len(), t.heading.len());
            for (p, q) in s.heading.iter().zip(&t.heading) {
                let d = (p - q).abs() % std::f64::consts::TAU;
                worst = worst.max(d.min(std::f64::consts::TAU - d));
            }
        }
    }
    worst
}

// ---------------------------------------------------------------- a backend the tests can hold

async fn start_gated(config: &ServeConfig, gate: &Gate) -> Server {
    start_with(config, loaded(), |b| gate.guard(b)).await
}

/// A small recorded scene (the quickest to run).
fn small_scene() -> pb::SceneRequest {
    recorded()
        .into_iter()
        .min_by_key(|(_, r)| r.encoded_len())
        .map(|(_, r)| r)
        .unwrap()
}

// ---------------------------------------------------------------- the tests

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_recorded_scene_matches_the_offline_model() {
    let server = start(&config()).await;
    let mut c = client(server.addr()).await;
    let offline = weights::load(
        &tiny(),
        &model_dir().join("model.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let sources: HashMap<String, Scene> = av2_sources().into_iter().collect();
    for (name, req) in recorded() {
        let started = Instant::now();
        let response = predict_one(&mut c, req.clone()).await.unwrap();
        let served = started.elapsed();
        assert_eq!(response.request_id, name);
        assert!(
            response.model_id.starts_with("lanet-tiny@"),
            "{}",
            response.model_id
        );
        assert_eq!(response.map_id, convert::map_id(inline_map(&req)));

        // Offline: the source scene straight through graph building and the model.
        // Offline scene: the AV2 fixture through the AV2 reader (independent of the request
        // conversion), or the recorded synthetic request decoded.
        let scene = match sources.get(&name) {
            Some(source) => {
                let mut scene = source.clone();
                scene.validate(&lanet::scene::Limits::default()).unwrap();
                for a in &mut scene.agents {
                    a.future = None;
                }
                scene
            }
            None => {
                let map = convert::map_from_proto(inline_map(&req), "map").unwrap();
                let limits = lanet::scene::Limits::default();
                convert::scene_from_request(&req, map, convert::MapSource::Inline, &limits)
                    .unwrap()
                    .scene
            }
        };
        let inputs = SceneInputs::build(
            SceneFeatures::from_scene(&scene, tiny().map_style),
            &tiny().graph_config(Targets::CurrentObserved),
        );
        let output = offline.forward(&inputs, None).unwrap();
        let forecasts = output.forecasts(&inputs).unwrap();
        assert_eq!(
            response.agents.len(),
            forecasts.len(),
            "{name}: one forecast per current agent"
        );
        let mut worst = 0.0f64;
        for f in &forecasts {
            let got = response
                .agents
                .iter()
                .find(|a| a.agent_id == f.agent_id)
                .unwrap();
            assert_eq!(got.trajectories.len(), tiny().num_modes);
            // The service orders modes by probability; match each to the offline mode of that rank.
            let mut order: Vec<usize> = (0..f.modes.len()).collect();
            order.sort_by(|&a, &b| f.modes[b].probability.total_cmp(&f.modes[a].probability));
            let total: f64 = got.trajectories.iter().map(|t| t.probability).sum();
            assert!(
                (total - 1.0).abs() < 1e-5,
                "{name}: probabilities sum to {total}"
            );
            for (t, &k) in got.trajectories.iter().zip(&order) {
                worst = worst.max((t.probability - f.modes[k].probability).abs());
                assert_eq!(t.x.len(), 60);
                assert!(t.scale_forward.is_empty(), "scales only when asked for");
                let mode = &f.modes[k];
                let headings = mode.headings.as_ref().expect("the model predicts headings");
                assert_eq!((mode.positions.len(), headings.len()), (60, 60));
                for (step, (p, h)) in mode.positions.iter().zip(headings).enumerate() {
                    worst = worst.max((t.x[step] - p[0]).abs());
                    worst = worst.max((t.y[step] - p[1]).abs());
                    worst = worst.max((t.heading[step] - h).abs());
                }
            }
        }
        eprintln!("{name}: served in {served:?}, max |served − offline| = {worst:.2e}");
        assert!(
            worst < 1e-3,
            "{name}: served forecasts differ from the offline model by {worst}"
        );
    }
    let mut with_scales = small_scene();
    with_scales.include_scales = true;
    let r = predict_one(&mut c, with_scales).await.unwrap();
    let t = &r.agents[0].trajectories[0];
    assert_eq!((t.scale_forward.len(), t.scale_left.len()), (60, 60));
    assert!(t.scale_forward.iter().all(|s| *s > 0.0));
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_streams_get_what_they_get_alone_and_batch_together() {
    let server = start(&ServeConfig {
        max_wait: Duration::from_millis(5),
        ..config()
    })
    .await;
    // Distinct small scenes, so that the test measures batching rather than the model's speed.
    let scenes: Vec<pb::SceneRequest> =
        recorded().iter().take(6).map(|(_, r)| crop(r, 6)).collect();
    // Alone: one scene at a time.
    let mut c = client(server.addr()).await;
    let mut alone = Vec::new();
    for s in &scenes {
        alone.push(predict_one(&mut c, s.clone()).await.unwrap());
    }
    let before = get_metrics(server.metrics_addr()).await;
    let batches_before = metric(&before, &["lanet_batches_total"]);

    const CLIENTS: usize = 32;
    const TICKS: usize = 3;
    let started = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..CLIENTS {
        let addr = server.addr();
        let scenes = scenes.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = client(addr).await;
            let requests: Vec<pb::SceneRequest> = (0..TICKS)
                .map(|t| {
                    let mut r = scenes[(i + t) % scenes.len()].clone();
                    r.request_id = format!("{i}/{t}");
                    r
                })
                .collect();
            stream(&mut c, requests).await
        }));
    }
    let mut worst = 0.0f64;
    let mut largest = 0;
    for (i, task) in tasks.into_iter().enumerate() {
        let responses = bounded(task).await.unwrap();
        assert_eq!(responses.len(), TICKS, "one response per scene");
        for (t, r) in responses.iter().enumerate() {
            assert_eq!(
                r.request_id,
                format!("{i}/{t}"),
                "responses come back in order"
            );
            assert!(r.error.is_none(), "{:?}", r.error);
            worst = worst.max(max_difference(r, &alone[(i + t) % scenes.len()]));
            largest = largest.max(r.timings.unwrap().batch_scenes);
        }
    }
    let elapsed = started.elapsed();
    let after = get_metrics(server.metrics_addr()).await;
    let batches = metric(&after, &["lanet_batches_total"]) - batches_before;
    let scenes_run = metric(&after, &["lanet_batch_scenes_count"])
        - metric(&before, &["lanet_batch_scenes_count"]);
    let singles = metric(&after, &["lanet_batch_scenes_bucket", "le=\"1\""])
        - metric(&before, &["lanet_batch_scenes_bucket", "le=\"1\""]);
    let scene_sum =
        metric(&after, &["lanet_batch_scenes_sum"]) - metric(&before, &["lanet_batch_scenes_sum"]);
    eprintln!(
        "{} scenes from {CLIENTS} streams in {elapsed:?}: {batches} batches (mean {:.1} scenes, largest {largest}), \
         max |batched − alone| = {worst:.2e}",
        CLIENTS * TICKS,
        scene_sum / batches
    );
    assert_eq!(scene_sum as usize, CLIENTS * TICKS);
    assert_eq!(scenes_run, batches);
    assert!(singles < batches, "every batch held a single scene");
    assert!(largest > 1);
    assert!(
        worst < 1e-4,
        "a scene's forecast changed inside a batch by {worst}"
    );
    assert_eq!(
        metric(
            &after,
            &["lanet_requests_total", "rpc=\"Predict\"", "code=\"OK\""]
        ),
        CLIENTS as f64
    );
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_and_cancellation_drop_work_before_compute() {
    let gate = Gate::closed();
    let server = start_gated(&config(), &gate).await;
    let scene = small_scene();
    let addr = server.addr();

    // A occupies the model (held at the gate).
    let mut a = client(addr).await;
    let first = {
        let scene = scene.clone();
        tokio::spawn(async move { predict_one(&mut a, scene).await })
    };
    gate.wait_arrivals(1).await;

    // B: a stream scene whose own timeout passes while it is queued.
    let mut b = client(addr).await;
    let late = {
        let mut scene = scene.clone();
        scene.request_id = "late".into();
        scene.timeout_ms = 50;
        tokio::spawn(async move { stream(&mut b, vec![scene]).await })
    };
    // C: a unary call whose grpc-timeout passes while it is queued.
    let mut c = client(addr).await;
    let timed_out = {
        let mut request = tonic::Request::new(scene.clone());
        request.set_timeout(Duration::from_millis(1500));
        tokio::spawn(async move { bounded(c.predict_one(request)).await })
    };
    // D: a client that gives up (drops its call) while queued.
    let mut d = client(addr).await;
    let abandoned = {
        let scene = scene.clone();
        tokio::spawn(async move { predict_one(&mut d, scene).await })
    };
    // Wait until A–D are prepared (each is queued right after), then let D go.
    let deadline = Instant::now() + LIMIT;
    while metric(
        &get_metrics(server.metrics_addr()).await,
        &["lanet_prepare_duration_seconds_count"],
    ) < 4.0
    {
        assert!(Instant::now() < deadline, "the scenes were never prepared");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    abandoned.abort();
    let status = bounded(timed_out).await.unwrap().unwrap_err();
    assert!(
        matches!(status.code(), Code::Cancelled | Code::DeadlineExceeded),
        "a passed grpc-timeout answers {status:?}"
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    gate.open();

    assert!(bounded(first).await.unwrap().is_ok());
    let late = bounded(late).await.unwrap();
    let error = late[0].error.as_ref().expect("the late scene must fail");
    assert_eq!(error.code, Code::DeadlineExceeded as i32, "{error:?}");
    assert_eq!(late[0].request_id, "late");
    // Only A ever reached the model.
    let text = get_metrics(server.metrics_addr()).await;
    assert_eq!(gate.scenes_run(), 1);
    let dropped = metric(&text, &["lanet_scenes_dropped_total", "deadline"])
        + metric(&text, &["lanet_scenes_dropped_total", "cancelled"]);
    assert_eq!(dropped, 3.0, "B, C and D dropped before compute:\n{text}");
    assert!(metric(&text, &["lanet_scenes_dropped_total", "cancelled"]) >= 1.0);

    // The server goes on serving.
    let mut e = client(addr).await;
    assert!(predict_one(&mut e, scene).await.is_ok());
    assert_eq!(gate.scenes_run(), 2);
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_resource_exhausted_at_once() {
    let gate = Gate::closed();
    let server = start_gated(
        &ServeConfig {
            // The scene at the model and two queued: the capacity counts every scene held.
            queue_capacity: 3,
            max_batch_scenes: 1,
            ..config()
        },
        &gate,
    )
    .await;
    let scene = small_scene();
    let addr = server.addr();
    let spawn = |id: &str| {
        let mut s = scene.clone();
        s.request_id = id.into();
        tokio::spawn(async move {
            let mut c = client(addr).await;
            predict_one(&mut c, s).await
        })
    };
    let running = spawn("running");
    gate.wait_arrivals(1).await;
    let queued = [spawn("q1"), spawn("q2")];
    // Wait until both are queued.
    let deadline = Instant::now() + LIMIT;
    while metric(
        &get_metrics(server.metrics_addr()).await,
        &["lanet_queue_depth"],
    ) < 2.0
    {
        assert!(Instant::now() < deadline, "the queue never filled");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let mut c = client(addr).await;
    let started = Instant::now();
    let status = predict_one(&mut c, scene.clone()).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "refused only after {:?}",
        started.elapsed()
    );
    // In a stream the refusal is in-band and the stream goes on.
    let refused = stream(&mut c, vec![scene.clone()]).await;
    assert_eq!(
        refused[0].error.as_ref().unwrap().code,
        Code::ResourceExhausted as i32
    );

    gate.open();
    assert!(bounded(running).await.unwrap().is_ok());
    for q in queued {
        assert!(
            bounded(q).await.unwrap().is_ok(),
            "queued work still completes"
        );
    }
    let text = get_metrics(server.metrics_addr()).await;
    assert_eq!(
        metric(
            &text,
            &["lanet_scenes_total", "PredictOne", "RESOURCE_EXHAUSTED"]
        ),
        1.0
    );
    assert_eq!(
        metric(
            &text,
            &[
                "lanet_scenes_total",
                "rpc=\"Predict\"",
                "RESOURCE_EXHAUSTED"
            ]
        ),
        1.0
    );
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_scenes_are_refused_naming_the_field_and_the_server_keeps_serving() {
    let server = start(&config()).await;
    let mut c = client(server.addr()).await;
    let good = small_scene();

    // An observed state (a missing one's fields are ignored): the current step of the second
    // agent observed now.
    let (i, t) = good
        .agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.history.last().is_some_and(|s| !s.missing))
        .map(|(i, a)| (i, a.history.len() - 1))
        .nth(1)
        .unwrap();
    let field = format!("agents[{i}].history[{t}].x");
    let mut bad = good.clone();
    bad.agents[i].history[t].x = f64::NAN;
    let status = predict_one(&mut c, bad.clone()).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().starts_with(&format!("{field}: ")),
        "{}",
        status.message()
    );

    let mut no_map = good.clone();
    no_map.map_source = None;
    let status = predict_one(&mut c, no_map).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().starts_with("map_source"),
        "{}",
        status.message()
    );

    let mut bad_target = good.clone();
    bad_target.target_agent_ids = vec!["nobody".into()];
    let status = predict_one(&mut c, bad_target).await.unwrap_err();
    assert!(
        status.message().starts_with("target_agent_ids[0]"),
        "{}",
        status.message()
    );

    // In a stream: in-band, the stream goes on, and order holds.
    let mut named = good.clone();
    named.request_id = "fine".into();
    let responses = stream(&mut c, vec![bad, named]).await;
    let error = responses[0].error.as_ref().unwrap();
    assert_eq!(error.code, Code::InvalidArgument as i32);
    assert_eq!(error.field, field);
    assert!(responses[0].agents.is_empty());
    assert_eq!(responses[1].request_id, "fine");
    assert!(responses[1].error.is_none() && !responses[1].agents.is_empty());

    assert!(predict_one(&mut c, good).await.is_ok());
    let text = get_metrics(server.metrics_addr()).await;
    assert_eq!(
        metric(
            &text,
            &["lanet_scenes_total", "PredictOne", "INVALID_ARGUMENT"]
        ),
        3.0
    );
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_by_reference_and_the_map_cache() {
    let server = start(&config()).await;
    let mut c = client(server.addr()).await;
    let scene = small_scene();

    let mut unknown = scene.clone();
    unknown.map_source = Some(MapSource::MapId("0".repeat(64)));
    let status = predict_one(&mut c, unknown).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);
    assert!(
        status.message().starts_with("map_id"),
        "{}",
        status.message()
    );

    let map = inline_map(&scene).clone();
    let id = bounded(c.put_map(pb::PutMapRequest {
        map: Some(map.clone()),
    }))
    .await
    .unwrap()
    .into_inner()
    .map_id;
    assert_eq!(id, convert::map_id(&map));
    let mut bad_map = map.clone();
    bad_map.elements[0].points.truncate(1);
    let status = bounded(c.put_map(pb::PutMapRequest { map: Some(bad_map) }))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().starts_with("map.elements[0].points"),
        "{}",
        status.message()
    );

    let first = predict_one(&mut c, scene.clone()).await.unwrap();
    assert!(
        !first.timings.unwrap().map_cache_hit,
        "the first use runs the map encoder"
    );
    let again = predict_one(&mut c, scene.clone()).await.unwrap();
    assert!(
        again.timings.unwrap().map_cache_hit,
        "the same inline map hits the cache"
    );
    let mut by_id = scene.clone();
    by_id.map_source = Some(MapSource::MapId(id.clone()));
    let referenced = predict_one(&mut c, by_id).await.unwrap();
    assert!(referenced.timings.unwrap().map_cache_hit);
    assert_eq!(referenced.map_id, id);
    // A cached encoding gives the same forecasts as a fresh one.
    assert!(max_difference(&first, &again) < 1e-5);
    assert!(max_difference(&first, &referenced) < 1e-5);

    let text = get_metrics(server.metrics_addr()).await;
    assert_eq!(metric(&text, &["lanet_map_cache_hits_total"]), 2.0);
    assert_eq!(metric(&text, &["lanet_map_cache_misses_total"]), 1.0);
    assert_eq!(
        metric(&text, &["lanet_scenes_total", "PredictOne", "NOT_FOUND"]),
        1.0
    );
    assert!(
        metric(&text, &["lanet_caip_edges_kept_total"]) > 0.0,
        "CAIP ran in the small preset"
    );
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reflection_model_info_and_metrics_before_the_first_request() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;

    let gate = Gate::closed();
    let server = start_gated(&config(), &gate).await;
    // /metrics names everything before any request.
    let text = get_metrics(server.metrics_addr()).await;
    for name in [
        "lanet_requests_total",
        "lanet_scenes_total",
        "lanet_agents_forecast_total",
        "lanet_scenes_dropped_total",
        "lanet_batches_total",
        "lanet_request_duration_seconds_bucket",
        "lanet_prepare_duration_seconds_bucket",
        "lanet_queue_duration_seconds_bucket",
        "lanet_model_duration_seconds_bucket",
        "lanet_batch_scenes_bucket",
        "lanet_batch_agents_bucket",
        "lanet_queue_depth",
        "lanet_map_cache_hits_total",
        "lanet_map_cache_misses_total",
        "lanet_caip_edges_kept_total",
        "lanet_caip_edges_pruned_total",
        "lanet_model_info",
    ] {
        assert!(
            parse_metrics(&text)
                .iter()
                .any(|(s, _)| s.starts_with(name)),
            "{name} missing:\n{text}"
        );
        let base = name.trim_end_matches("_bucket");
        assert!(
            text.contains(&format!("# HELP {base} ")),
            "{base} has no description"
        );
    }
    assert_eq!(
        metric(
            &text,
            &["lanet_model_info", "preset=\"tiny\"", "caip_theta=\"0.7\""]
        ),
        1.0
    );
    // Bounded buckets: a fixed, small number of series per histogram.
    let buckets = parse_metrics(&text)
        .iter()
        .filter(|(s, _)| s.starts_with("lanet_model_duration_seconds_bucket"))
        .count();
    assert!((5..=20).contains(&buckets), "{buckets} buckets");

    let channel = Channel::from_shared(format!("http://{}", server.addr()))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "lanet.v1.Predictor"] {
        let status = bounded(health.check(HealthCheckRequest {
            service: service.into(),
        }))
        .await
        .unwrap()
        .into_inner();
        assert_eq!(status.status(), ServingStatus::Serving, "{service:?}");
    }

    let mut c = PredictorClient::new(channel.clone());
    let info = bounded(c.get_model_info(pb::GetModelInfoRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (info.num_modes, info.horizon_steps, info.preset.as_str()),
        (6, 60, "tiny")
    );
    assert!((info.caip_theta.unwrap() - 0.7).abs() < 1e-6);
    // Untrained weights hold the configured threshold in both pruned edge sets.
    let mut sets: Vec<_> = info.caip_thresholds.iter().collect();
    sets.sort_by(|a, b| a.0.cmp(b.0));
    assert_eq!(
        sets.iter().map(|(s, _)| s.as_str()).collect::<Vec<_>>(),
        ["pl2a", "pl2m"]
    );
    assert!(
        sets.iter().all(|(_, t)| (**t - 0.7).abs() < 1e-6),
        "{sets:?}"
    );
    assert!(info.parameter_count > 10_000 && info.has_scales);

    // Reflection lists the services, in both versions (grpcurl speaks v1; Python's grpcio-reflection
    // only v1alpha).
    macro_rules! list_services {
        ($version:ident) => {{
            use tonic_reflection::pb::$version::server_reflection_client::ServerReflectionClient;
            use tonic_reflection::pb::$version::server_reflection_request::MessageRequest;
            use tonic_reflection::pb::$version::server_reflection_response::MessageResponse;
            use tonic_reflection::pb::$version::ServerReflectionRequest;
            let mut r = ServerReflectionClient::new(channel.clone());
            let request = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut responses =
                bounded(r.server_reflection_info(tokio_stream::iter(vec![request])))
                    .await
                    .unwrap()
                    .into_inner();
            let response = bounded(responses.message()).await.unwrap().unwrap();
            let Some(MessageResponse::ListServicesResponse(list)) = response.message_response
            else {
                panic!("{response:?}")
            };
            list.service
                .into_iter()
                .map(|s| s.name)
                .collect::<Vec<String>>()
        }};
    }
    for (version, names) in [
        ("v1", list_services!(v1)),
        ("v1alpha", list_services!(v1alpha)),
    ] {
        for service in ["lanet.v1.Predictor", "grpc.health.v1.Health"] {
            assert!(
                names.iter().any(|n| n == service),
                "reflection {version}: {service} missing from {names:?}"
            );
        }
    }

    // Graceful shutdown: NOT_SERVING while a queued call drains, and that call still completes.
    let in_flight = {
        let mut c = c.clone();
        let scene = small_scene();
        tokio::spawn(async move { predict_one(&mut c, scene).await })
    };
    gate.wait_arrivals(1).await;
    let stopping = tokio::spawn(server.shutdown());
    let deadline = Instant::now() + LIMIT;
    loop {
        let status = bounded(health.check(HealthCheckRequest {
            service: String::new(),
        }))
        .await;
        match status {
            Ok(s) if s.get_ref().status() == ServingStatus::NotServing => break,
            Ok(_) => {}
            // The listener may already be closed for new streams; the drain itself is checked below.
            Err(_) => break,
        }
        assert!(
            Instant::now() < deadline,
            "health never reported NOT_SERVING"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    gate.open();
    assert!(
        bounded(in_flight).await.unwrap().is_ok(),
        "queued work finishes during shutdown"
    );
    bounded(stopping).await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_over_the_concurrency_limit_are_shed_on_every_connection() {
    let gate = Gate::closed();
    let server = start_gated(
        &ServeConfig {
            max_concurrent_requests: 1,
            ..config()
        },
        &gate,
    )
    .await;
    let addr = server.addr();
    let holder = tokio::spawn(async move {
        let mut c = client(addr).await;
        predict_one(&mut c, small_scene()).await
    });
    gate.wait_arrivals(1).await;
    // Another connection: the limit is global, and the refusal immediate.
    let mut other = client(addr).await;
    let started = Instant::now();
    let status = predict_one(&mut other, small_scene()).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(2));
    gate.open();
    assert!(bounded(holder).await.unwrap().is_ok());
    assert!(
        predict_one(&mut other, small_scene()).await.is_ok(),
        "served again once below the limit"
    );
    bounded(server.shutdown()).await.unwrap();
}

/// Fails its first batch, then behaves.
struct FailsOnce {
    inner: LanetBackend,
    failed: bool,
}

impl Backend for FailsOnce {
    type Input = LanetInput;
    type MapEncoding = lanet::model::MapEncoding;
    fn forecast(
        &mut self,
        batch: &[Work<LanetInput, Self::MapEncoding>],
    ) -> anyhow::Result<BatchOutput<Self::MapEncoding>> {
        if !self.failed {
            self.failed = true;
            anyhow::bail!("injected failure");
        }
        self.inner.forecast(batch)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_batch_answers_internal_and_the_engine_goes_on() {
    let (prepare, backend, info) = loaded().into_parts();
    let backend = FailsOnce {
        inner: backend,
        failed: false,
    };
    let server = Server::start(&config(), prepare, backend, info)
        .await
        .unwrap();
    let mut c = client(server.addr()).await;
    let status = predict_one(&mut c, small_scene()).await.unwrap_err();
    assert_eq!(status.code(), Code::Internal);
    assert!(
        status.message().contains("injected failure"),
        "{}",
        status.message()
    );
    assert!(predict_one(&mut c, small_scene()).await.is_ok());
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cached_map_encoding_serves_later_ticks_like_a_fresh_one() {
    // Tick 2 of a simulation: the same map, every agent 3 m further along x (so the scene's
    // origin moves too).
    let tick1 = small_scene();
    let mut tick2 = tick1.clone();
    for a in &mut tick2.agents {
        for s in &mut a.history {
            if !s.missing {
                s.x += 3.0;
            }
        }
    }
    let warm = start(&config()).await;
    let mut c = client(warm.addr()).await;
    predict_one(&mut c, tick1).await.unwrap();
    let cached = predict_one(&mut c, tick2.clone()).await.unwrap();
    assert!(cached.timings.unwrap().map_cache_hit);
    bounded(warm.shutdown()).await.unwrap();

    let cold = start(&config()).await;
    let mut c = client(cold.addr()).await;
    let fresh = predict_one(&mut c, tick2).await.unwrap();
    assert!(!fresh.timings.unwrap().map_cache_hit);
    let worst = max_difference(&cached, &fresh);
    eprintln!("max |cached − fresh| = {worst:.2e}");
    assert!(
        worst < 1e-3,
        "a cached map encoding changed a forecast by {worst}"
    );
    bounded(cold.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_forgotten_to_make_room_are_not_found() {
    let server = start(&ServeConfig {
        map_store_capacity: 1,
        ..config()
    })
    .await;
    let mut c = client(server.addr()).await;
    let scene = small_scene();
    let a = inline_map(&scene).clone();
    let mut b = a.clone();
    b.elements.pop();
    let put = |m: pb::Map| pb::PutMapRequest { map: Some(m) };
    let id_a = bounded(c.put_map(put(a)))
        .await
        .unwrap()
        .into_inner()
        .map_id;
    let id_b = bounded(c.put_map(put(b)))
        .await
        .unwrap()
        .into_inner()
        .map_id;
    assert_ne!(id_a, id_b);
    let mut by_id = scene.clone();
    by_id.map_source = Some(MapSource::MapId(id_a));
    let status = predict_one(&mut c, by_id.clone()).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    by_id.map_source = Some(MapSource::MapId(id_b));
    assert!(predict_one(&mut c, by_id).await.is_ok());
    bounded(server.shutdown()).await.unwrap();
}

/// Several model workers share one model and one map-encoding cache: scenes from many streams,
/// spread over the workers and batched there, get what they get alone, and a map encoded by one
/// worker serves another worker's scene like a fresh one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn several_workers_answer_as_one_alone_and_share_the_map_cache() {
    const WORKERS: usize = 3;
    let server = start(&ServeConfig {
        workers: WORKERS as u32,
        max_wait: Duration::from_millis(5),
        ..config()
    })
    .await;
    let scenes: Vec<pb::SceneRequest> =
        recorded().iter().take(6).map(|(_, r)| crop(r, 6)).collect();
    let mut c = client(server.addr()).await;
    let mut alone = Vec::new();
    for s in &scenes {
        alone.push(predict_one(&mut c, s.clone()).await.unwrap());
    }
    let mut tasks = Vec::new();
    for i in 0..12 {
        let addr = server.addr();
        let scenes = scenes.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = client(addr).await;
            let requests = (0..4).map(|t| scenes[(i + t) % scenes.len()].clone());
            stream(&mut c, requests.collect()).await
        }));
    }
    let mut worst = 0.0f64;
    let mut hits = 0;
    for (i, task) in tasks.into_iter().enumerate() {
        let responses = bounded(task).await.unwrap();
        assert_eq!(responses.len(), 4);
        for (t, r) in responses.iter().enumerate() {
            assert!(r.error.is_none(), "{:?}", r.error);
            worst = worst.max(max_difference(r, &alone[(i + t) % scenes.len()]));
            hits += usize::from(r.timings.unwrap().map_cache_hit);
        }
    }
    eprintln!("max |several workers − alone| = {worst:.2e}, {hits} of 48 from the map cache");
    assert!(
        worst < 1e-3,
        "a forecast changed on another worker by {worst}"
    );
    // Every map was encoded while the scenes ran alone: all later scenes hit the shared cache.
    assert_eq!(hits, 48);
    let text = get_metrics(server.metrics_addr()).await;
    assert_eq!(
        metric(&text, &["lanet_engine_workers", "threads_per_worker=\"1\""]),
        WORKERS as f64
    );
    for w in 0..WORKERS {
        let busy = metric(
            &text,
            &[
                "lanet_engine_worker_busy_seconds",
                &format!("worker=\"{w}\""),
            ],
        );
        assert!(busy > 0.0, "worker {w} ran no batch:\n{text}");
    }
    // The batcher learnt the cost of some batch size, and says it.
    let costs: Vec<f64> = text
        .lines()
        .filter(|l| l.starts_with("lanet_batcher_seconds_per_agent{scenes=\""))
        .filter_map(|l| l.rsplit(' ').next()?.parse().ok())
        .collect();
    assert!(
        !costs.is_empty() && costs.iter().all(|&c| c > 0.0 && c < 1.0),
        "{costs:?}\n{text}"
    );
    bounded(server.shutdown()).await.unwrap();
}
