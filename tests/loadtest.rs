//! `lanet loadtest` against a real in-process server (the shipped `models/lanet-small` on an
//! ephemeral loopback port): short bounded runs, unary and streaming, whose reports must add up.
//! Scenes are synthetic ones cut down to a few agents so that each run takes a few seconds.

use std::collections::HashSet;
use std::path::Path;
use std::time::{Duration, Instant};

use lanet::loadtest::{self, workload, Mode, Options, Report, Source, Stop};
use lanet::model::Config;
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::Scene;
use lanet::serve::lanet_backend::LoadedModel;
use lanet::serve::pb;
use lanet::serve::Server;

/// Every run and every wait in these tests is bounded by this.
const LIMIT: Duration = Duration::from_secs(120);

mod common;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

async fn start() -> Server {
    let dir = root().join("models/lanet-small");
    let cfg = Config::load(&dir.join("config.json")).unwrap();
    let (prepare, backend, info) = LoadedModel::load(&dir, "lanet-small", cfg.preset_name())
        .unwrap()
        .into_parts();
    Server::start(&common::serving::loopback(), prepare, backend, info)
        .await
        .unwrap()
}

/// A synthetic scene cut to its focal agent's neighbourhood: at most `agents` agents that are
/// observed now within 25 m, the map elements with a point within 35 m.
fn small_scene(seed: u64, agents: usize) -> Scene {
    let mut scene = synth::generate(seed, &SynthConfig::default());
    let focal = scene.focal().and_then(|a| a.current()).copied().unwrap();
    let near = |x: f64, y: f64, r: f64| (x - focal.x).hypot(y - focal.y) < r;
    let mut kept: Vec<_> = scene
        .agents
        .iter()
        .filter(|a| a.current().is_some_and(|s| near(s.x, s.y, 25.0)))
        .cloned()
        .collect();
    kept.truncate(agents);
    scene.agents = kept;
    scene
        .map
        .elements
        .retain(|e| e.points.iter().any(|p| near(p.x, p.y, 35.0)));
    let ids: HashSet<u64> = scene.map.elements.iter().map(|e| e.id).collect();
    scene
        .map
        .relations
        .retain(|r| ids.contains(&r.from) && ids.contains(&r.to));
    scene
}

fn sources() -> Vec<Source> {
    (1..3)
        .map(|seed| Source::from_scene(&format!("small-{seed}"), &small_scene(seed, 6)).unwrap())
        .collect()
}

fn options(server: &Server, mode: Mode, stop: Stop) -> Options {
    Options {
        addr: server.addr().to_string(),
        metrics_url: Some(format!("http://{}/metrics", server.metrics_addr())),
        concurrency: 4,
        rate: None,
        mode,
        stop,
        warmup: Duration::ZERO,
        timeout: Duration::from_secs(60),
        connect_timeout: Duration::from_secs(5),
        backoff: lanet::loadtest::Backoff::default(),
        progress: false,
        security: Default::default(),
    }
}

async fn bounded<F: std::future::Future>(f: F) -> F::Output {
    tokio::time::timeout(LIMIT, f)
        .await
        .expect("the load test did not finish in time")
}

/// What every clean report must satisfy.
fn assert_sane(r: &Report, sent: u64) {
    assert_eq!(r.sent, sent, "{r}");
    assert_eq!(r.ok + r.error_count(), r.sent, "{r}");
    assert!(r.errors.is_empty(), "{r}");
    let l = &r.latency_ms;
    assert_eq!(l.count, r.ok);
    assert!(
        0.0 < l.p50 && l.p50 <= l.p90 && l.p90 <= l.p99 && l.p99 <= l.p999 && l.p999 <= l.max,
        "{l:?}"
    );
    assert!(
        r.elapsed_s > 0.0 && r.scenes_per_s > 0.0 && r.agents_per_s > 0.0,
        "{r}"
    );
    // Every forecast checked: as many agents forecast as the requests asked for.
    assert!(r.agents_per_s >= r.scenes_per_s, "{r}");
    assert_eq!((r.model.num_modes, r.model.horizon_steps), (6, 60));
    let s = r
        .server
        .as_ref()
        .unwrap_or_else(|| panic!("no server view: {r}"));
    assert!(s.scenes >= 1.0 && s.batches >= 1.0, "{s:?}");
    assert!(s.mean_batch_scenes.is_some_and(|b| b >= 1.0), "{s:?}");
    assert!(s.mean_queue_wait_ms.is_some_and(|q| q >= 0.0), "{s:?}");
    // The shipped model prunes with CAIP (MODEL_CARD.md: about half of the decoder's agent–map
    // edges and more of the encoder's): some edges kept, some pruned.
    assert!(
        s.caip_pruned_fraction.is_some_and(|f| 0.0 < f && f < 1.0),
        "{s:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_unary_closed_loop_run_adds_up() {
    let server = start().await;
    let o = options(&server, Mode::Unary, Stop::Requests(12));
    let report = bounded(loadtest::run(&o, sources())).await.unwrap();
    eprintln!("{report}");
    assert_sane(&report, 12);
    assert_eq!(report.mode, "unary");
    // Two scenes sent with their maps inline, six times each: the server encodes each map once.
    let s = report.server.as_ref().unwrap();
    assert!(s.map_cache_hit_rate.is_some_and(|h| h > 0.0), "{s:?}");
    // The JSON form carries the same report.
    let json = serde_json::to_string(&report).unwrap();
    assert_eq!(serde_json::from_str::<Report>(&json).unwrap(), report);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_run_at_a_tick_rate_hits_the_map_cache() {
    let server = start().await;
    let mut o = options(
        &server,
        Mode::Stream,
        Stop::Duration(Duration::from_secs(2)),
    );
    // 4 simulators at 2 Hz each, the first second of ticks as warm-up.
    o.rate = Some(8.0);
    o.warmup = Duration::from_secs(1);
    let t = Instant::now();
    let report = bounded(loadtest::run(&o, sources())).await.unwrap();
    eprintln!("{report}");
    // The run stops by itself: warm-up + duration, plus at most the answers still in flight.
    assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
    let sent = report.sent + report.behind_schedule;
    assert_eq!(sent, 16, "2 s at 8 scenes/s are due: {report}");
    assert_sane(&report, report.sent);
    assert!(report.warmup_sent > 0, "{report}");
    // After its first tick, every tick of a client refers to the map that client sent once.
    let s = report.server.as_ref().unwrap();
    assert!(s.map_cache_hit_rate.is_some_and(|h| h > 0.5), "{s:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_scenes_are_counted_by_code_in_both_modes() {
    let server = start().await;
    let mut request =
        lanet::client::encode::request_from_scene(&small_scene(1, 3), "bad".to_string());
    request.agents[0].r#type = pb::AgentType::Unspecified as i32;
    let bad = vec![Source::from_request("bad", request).unwrap()];
    for mode in [Mode::Unary, Mode::Stream] {
        let o = options(&server, mode, Stop::Requests(8));
        let r = bounded(loadtest::run(&o, bad.clone())).await.unwrap();
        assert_eq!((r.sent, r.ok), (8, 0), "{r}");
        assert_eq!(r.errors.get("INVALID_ARGUMENT"), Some(&8), "{r}");
        assert!(
            r.error_examples["INVALID_ARGUMENT"].contains("agents[0].type"),
            "{r}"
        );
        assert_eq!(r.latency_ms.count, 0);
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_address_nobody_answers_on_is_an_error_not_a_hang() {
    // A port that refuses connections: its listener is gone.
    let refused = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let refused_addr = refused.local_addr().unwrap();
    drop(refused);
    // A port that accepts connections and never speaks HTTP/2.
    let silent = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let silent_addr = silent.local_addr().unwrap();
    for addr in [refused_addr, silent_addr] {
        let o = Options {
            addr: addr.to_string(),
            metrics_url: None,
            concurrency: 2,
            rate: None,
            mode: Mode::Unary,
            stop: Stop::Requests(1),
            warmup: Duration::ZERO,
            timeout: Duration::from_secs(1),
            connect_timeout: Duration::from_secs(1),
            backoff: lanet::loadtest::Backoff::default(),
            progress: false,
            security: Default::default(),
        };
        let t = Instant::now();
        let e = bounded(loadtest::run(&o, sources())).await.unwrap_err();
        let text = format!("{e:#}");
        assert!(text.contains(&format!("http://{addr}")), "{text}");
        assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
    }
    drop(silent);
}

#[test]
fn recorded_requests_and_av2_scenarios_load_as_sources() {
    let data = root().join("tests/data");
    let recorded = workload::load(&data.join("recorded")).unwrap();
    assert_eq!(recorded.len(), 10);
    // A recorded request has no future: it is one tick, resent as it is.
    assert!(recorded.iter().all(|s| s.ticks.len() == 1));
    let scenarios = workload::load(&data.join("av2/scenarios")).unwrap();
    assert_eq!(scenarios.len(), 7);
    // A scenario with its future slides its 50-step window over all 110 steps.
    assert!(
        scenarios.iter().any(|s| s.ticks.len() == 61),
        "{:?}",
        scenarios.iter().map(|s| s.ticks.len()).collect::<Vec<_>>()
    );
    let e = workload::load(&data.join("no-such-folder")).unwrap_err();
    assert!(format!("{e:#}").contains("no-such-folder"));
}

#[test]
fn synthetic_ticks_advance_the_agents_ten_times_a_second() {
    let source = &workload::synthetic(1, 3).unwrap()[0];
    assert_eq!(source.ticks.len(), 61);
    let ego = |t: usize| {
        let a = source.ticks[t]
            .agents
            .iter()
            .find(|a| a.id == "AV")
            .unwrap();
        let now = a.history.last().unwrap();
        assert!(!now.missing);
        (now.x, now.y, a.history.len())
    };
    let (_, _, n0) = ego(0);
    let (x1, y1, _) = ego(1);
    let (x60, y60, n60) = ego(60);
    assert_eq!((n0, n60), (50, 50));
    // Tick 1's current state is tick 0's one step (0.1 s) later; tick 60 is the last future state.
    let scene = synth::generate(3, &SynthConfig::default());
    let av = scene.agents.iter().find(|a| a.id == "AV").unwrap();
    let future = av.future.as_ref().unwrap();
    assert_eq!((x1, y1), (future[0].x, future[0].y));
    assert_eq!((x60, y60), (future[59].x, future[59].y));
    // Every tick asks for the agents observed at its current step.
    for t in &source.ticks {
        let observed: Vec<&str> = t
            .agents
            .iter()
            .filter(|a| !a.history.last().unwrap().missing)
            .map(|a| a.id.as_str())
            .collect();
        assert_eq!(
            observed,
            t.expected.iter().map(String::as_str).collect::<Vec<_>>()
        );
    }
}

#[test]
fn with_no_scenes_given_synthetic_ones_are_sent() {
    let sources = workload::select(&[], 0, 5).unwrap();
    let names: Vec<&str> = sources.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        (5..5 + workload::DEFAULT_SYNTHETIC)
            .map(|s| format!("synth-{s}"))
            .collect::<Vec<_>>()
    );
    // Scenes given: only those (and any synthetic ones asked for).
    let recorded = root().join("tests/data/recorded/synth-0.pb");
    assert_eq!(
        workload::select(std::slice::from_ref(&recorded), 0, 5)
            .unwrap()
            .len(),
        1
    );
    assert_eq!(workload::select(&[recorded], 2, 5).unwrap().len(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lanet_loadtest_alone_sends_synthetic_scenes() {
    let server = start().await;
    let addr = server.addr().to_string();
    let run = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_lanet"))
            .args([
                "loadtest",
                "--addr",
                &addr,
                "--requests",
                "2",
                "--warmup",
                "0s",
            ])
            .arg("--no-metrics")
            .output()
            .unwrap()
    });
    let out = bounded(run).await.unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("sending 8 synthetic scenes"), "{stderr}");
    assert!(stdout.contains("8 scenes"), "{stdout}");
    assert!(stdout.contains("2 sent, 2 ok, 0 errors"), "{stdout}");
    server.shutdown().await.unwrap();
}
