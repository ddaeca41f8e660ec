//! Overload, drain and the engine's workers against real servers on loopback: in-process ones with a small randomly
//! initialised LANet (held at a gate where a test needs the model busy, or replaced by a stand-in of
//! known speed where a test measures throughput), and the `lanet` binary itself stopped with SIGTERM. Every wait is bounded; nothing leaves 127.0.0.1.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use lanet::forecast::{Forecast, Mode};
use lanet::serve::lanet_backend::{LanetBackend, LanetInput};
use lanet::serve::pb;
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::{Backend, BatchOutput, SceneOutput, ServeConfig, Server, Work};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

mod common;
use common::recorded::{crop, recording};
use common::serving::{
    bounded, channel, client, get_metrics, loopback, tiny_loaded, tiny_model_dir as model_dir,
    Gate, LIMIT,
};

fn config() -> ServeConfig {
    loopback()
}

async fn start_with<B>(config: &ServeConfig, wrap: impl FnOnce(LanetBackend) -> B) -> Server
where
    B: Backend<Input = LanetInput>,
{
    common::serving::start_with(config, tiny_loaded(), wrap).await
}

/// The sum of every series whose text contains all `fragments`.
fn metric_sum(text: &str, fragments: &[&str]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.rsplit_once(' '))
        .filter(|(series, _)| fragments.iter().all(|f| series.contains(f)))
        .map(|(_, v)| v.parse::<f64>().unwrap())
        .sum()
}

/// A recorded AV2 scene cut down to a few agents and the map near them (quick to prepare and run).
fn small_scene() -> pb::SceneRequest {
    crop(&recording("av2-000f20cc-2507-4d6e-9490-73cf07e66eb3"), 4)
}

// ---------------------------------------------------------------- backends the tests can slow or hold

/// A stand-in for the model that takes a fixed time per batch and no CPU: a server whose capacity is
/// known (`max_batch_scenes` scenes per `delay`) however busy the machine is. Each target gets one
/// motionless trajectory.
struct Sleeper {
    delay: Duration,
}

impl Backend for Sleeper {
    type Input = LanetInput;
    type MapEncoding = ();
    fn forecast(&mut self, batch: &[Work<LanetInput, ()>]) -> anyhow::Result<BatchOutput<()>> {
        std::thread::sleep(self.delay);
        Ok(motionless(batch))
    }
}

/// One motionless trajectory per target.
fn motionless(batch: &[Work<LanetInput, ()>]) -> BatchOutput<()> {
    let scenes = batch
        .iter()
        .map(|w| SceneOutput {
            agents: w
                .input
                .targets
                .iter()
                .map(|&(_, feature)| Forecast {
                    agent_id: w.input.inputs.features.agent_ids[feature as usize].clone(),
                    modes: vec![Mode {
                        probability: 1.0,
                        positions: vec![[0.0; 2]; 60],
                        headings: Some(vec![0.0; 60]),
                        scales: None,
                    }],
                })
                .collect(),
            map_encoding: None,
        })
        .collect();
    BatchOutput {
        scenes,
        caip_kept: 0,
        caip_pruned: 0,
    }
}

/// A [`Sleeper`] with replicas, one per engine worker, that notes how many of them are inside a
/// forward at once and the size of the thread pool each forward runs in.
#[derive(Clone)]
struct Replicated {
    delay: Duration,
    inside: Arc<AtomicUsize>,
    most_inside: Arc<AtomicUsize>,
    pool_sizes: Arc<Mutex<Vec<usize>>>,
}

impl Replicated {
    fn new(delay: Duration) -> Self {
        Replicated {
            delay,
            inside: Arc::default(),
            most_inside: Arc::default(),
            pool_sizes: Arc::default(),
        }
    }
}

impl Backend for Replicated {
    type Input = LanetInput;
    type MapEncoding = ();
    fn forecast(&mut self, batch: &[Work<LanetInput, ()>]) -> anyhow::Result<BatchOutput<()>> {
        let now = self.inside.fetch_add(1, Ordering::SeqCst) + 1;
        self.most_inside.fetch_max(now, Ordering::SeqCst);
        let pool = rayon::current_thread_index().map(|_| rayon::current_num_threads());
        self.pool_sizes.lock().unwrap().push(pool.unwrap_or(0));
        std::thread::sleep(self.delay);
        self.inside.fetch_sub(1, Ordering::SeqCst);
        Ok(motionless(batch))
    }

    fn replica(&self) -> Option<Self> {
        Some(self.clone())
    }
}

// ---------------------------------------------------------------- overload

/// What one run saw: calls by code, latencies by code, and how long it ran.
#[derive(Default)]
struct Run {
    codes: BTreeMap<String, u64>,
    refusal_ms: Vec<f64>,
    ok_ms: Vec<f64>,
    seconds: f64,
}

impl Run {
    fn add(&mut self, calls: impl IntoIterator<Item = Call>) {
        for (code, ms) in calls {
            *self.codes.entry(format!("{code:?}")).or_default() += 1;
            match code {
                Code::Ok => self.ok_ms.push(ms),
                Code::ResourceExhausted => self.refusal_ms.push(ms),
                _ => {}
            }
        }
    }
    fn count(&self, code: Code) -> u64 {
        self.codes
            .get(&format!("{code:?}"))
            .copied()
            .unwrap_or_default()
    }
    fn calls(&self) -> u64 {
        self.codes.values().sum()
    }
    fn ok_per_second(&self) -> f64 {
        self.count(Code::Ok) as f64 / self.seconds
    }
}

/// One finished call: its code and how long it took.
type Call = (Code, f64);

async fn call(
    c: &mut PredictorClient<Channel>,
    scene: pb::SceneRequest,
    deadline: Option<Duration>,
) -> Call {
    let mut request = tonic::Request::new(scene);
    if let Some(d) = deadline {
        request.set_timeout(d);
    }
    let sent = Instant::now();
    let result = bounded(c.predict_one(request)).await;
    let code = result.err().map_or(Code::Ok, |s| s.code());
    (code, sent.elapsed().as_secs_f64() * 1e3)
}

/// `clients` closed-loop clients (one connection each, no deadline) send `PredictOne` for `length`.
async fn closed_loop(addr: SocketAddr, clients: usize, length: Duration) -> Run {
    let scene = small_scene();
    let mut connected = Vec::new();
    for _ in 0..clients {
        connected.push(client(addr).await);
    }
    let started = Instant::now();
    let end = started + length;
    let tasks: Vec<_> = connected
        .into_iter()
        .map(|mut c| {
            let scene = scene.clone();
            tokio::spawn(async move {
                let mut seen = Vec::new();
                while Instant::now() < end {
                    seen.push(call(&mut c, scene.clone(), None).await);
                }
                seen
            })
        })
        .collect();
    let mut run = Run::default();
    for t in tasks {
        run.add(bounded(t).await.unwrap());
    }
    run.seconds = started.elapsed().as_secs_f64();
    run
}

/// Open loop: `rate` calls a second on a fixed schedule for `length`, each with `deadline` as its
/// grpc-timeout, whether or not earlier ones were answered (over 8 connections).
async fn open_loop(addr: SocketAddr, rate: f64, deadline: Duration, length: Duration) -> Run {
    let scene = small_scene();
    let mut connected = Vec::new();
    for _ in 0..8 {
        connected.push(client(addr).await);
    }
    let started = Instant::now();
    let total = (rate * length.as_secs_f64()).round() as usize;
    let mut tasks = Vec::with_capacity(total);
    for i in 0..total {
        let due = started + Duration::from_secs_f64(i as f64 / rate);
        tokio::time::sleep_until(due.into()).await;
        let mut c = connected[i % connected.len()].clone();
        let scene = scene.clone();
        tasks.push(tokio::spawn(async move {
            call(&mut c, scene, Some(deadline)).await
        }));
    }
    let mut run = Run::default();
    for t in tasks {
        run.add([bounded(t).await.unwrap()]);
    }
    run.seconds = length.as_secs_f64();
    run
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    assert!(!values.is_empty());
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * p).round() as usize]
}

/// Waits until the server has counted `calls` PredictOne calls (the last ones are counted as their
/// trailers leave, which can be a moment after the client has its answer).
async fn counted_calls(metrics: SocketAddr, calls: u64) -> String {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let text = get_metrics(metrics).await;
        let counted = metric_sum(&text, &["lanet_requests_total", "rpc=\"PredictOne\""]);
        if counted >= calls as f64 || Instant::now() > deadline {
            return text;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Three times more calls than the model can serve, each with a deadline a few batches long: the
/// server refuses at once what it cannot answer in time, answers what it admits in time, keeps the
/// model as busy as without the overload, and counts every call with the code its client got.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_refuses_at_once_keeps_throughput_and_counts_every_call() {
    // 4 scenes per 40 ms batch: about 100 scenes a second at most.
    let server = start_with(
        &ServeConfig {
            max_batch_scenes: 4,
            queue_capacity: 64,
            prepare_workers: 1,
            ..config()
        },
        |_| Sleeper {
            delay: Duration::from_millis(40),
        },
    )
    .await;
    let addr = server.addr();
    // The unloaded peak: just enough clients to fill every batch, no deadline.
    let peak = closed_loop(addr, 8, Duration::from_millis(1500)).await;
    assert_eq!(peak.count(Code::Ok), peak.calls(), "{:?}", peak.codes);

    // 3 × overload: three times the peak rate offered, 150 ms deadlines (a batch is 40 ms).
    let deadline = Duration::from_millis(150);
    let rate = 3.0 * peak.ok_per_second();
    let mut over = open_loop(addr, rate, deadline, Duration::from_millis(2500)).await;
    println!(
        "peak {:.1} scenes/s; offered {rate:.1}/s: {:.1} OK/s, {:?}",
        peak.ok_per_second(),
        over.ok_per_second(),
        over.codes
    );
    let ok = over.count(Code::Ok);
    let refused = over.count(Code::ResourceExhausted);
    let late = over.count(Code::DeadlineExceeded) + over.count(Code::Cancelled);
    assert_eq!(
        ok + refused + late,
        over.calls(),
        "only OK, RESOURCE_EXHAUSTED and DEADLINE_EXCEEDED: {:?}",
        over.codes
    );
    assert!(refused > 0, "an overload must refuse: {:?}", over.codes);
    // Admitted scenes meet their deadlines (a few may miss on a busy machine).
    assert!(
        late * 20 <= ok,
        "{late} admitted calls missed their deadline, {ok} made it: {:?}",
        over.codes
    );
    let refusal_p50 = percentile(&mut over.refusal_ms, 0.5);
    assert!(
        refusal_p50 < 10.0,
        "refusals took {refusal_p50:.1} ms (median)"
    );
    // The server answers OK only within the deadline as it counts it, from the call's arrival; the
    // client's clock also holds encoding, transport and its own scheduling on the same two cores
    // (a clean-clone CI run measured 150.x ms at a 150 ms deadline), hence the 20 % margin.
    let ok_p99 = percentile(&mut over.ok_ms, 0.99);
    assert!(
        ok_p99 <= deadline.as_secs_f64() * 1e3 * 1.2,
        "answers p99 {ok_p99:.0} ms"
    );
    assert!(
        over.ok_per_second() >= 0.8 * peak.ok_per_second(),
        "overloaded {:.1} scenes/s against {:.1} unloaded: {:?}",
        over.ok_per_second(),
        peak.ok_per_second(),
        over.codes
    );

    // Every call is counted, by the code its client got.
    let calls = peak.calls() + over.calls();
    let text = counted_calls(server.metrics_addr(), calls).await;
    let count = |code: &str| {
        metric_sum(
            &text,
            &[
                "lanet_requests_total",
                "rpc=\"PredictOne\"",
                &format!("code=\"{code}\""),
            ],
        )
    };
    assert_eq!(
        metric_sum(&text, &["lanet_requests_total", "rpc=\"PredictOne\""]),
        calls as f64,
        "{text}"
    );
    // A call whose answer crossed its client's deadline is OK on the server and DEADLINE_EXCEEDED at
    // the client: the server cannot know. So the late ones may be counted either way, no others.
    let ok_total = (peak.count(Code::Ok) + ok) as f64;
    let server_ok = count("OK");
    assert!(
        server_ok >= ok_total && server_ok <= ok_total + late as f64,
        "server OK {server_ok}, clients OK {ok_total}, late {late}"
    );
    assert_eq!(
        server_ok + count("DEADLINE_EXCEEDED") + count("CANCELLED"),
        ok_total + late as f64,
        "{text}"
    );
    assert_eq!(count("RESOURCE_EXHAUSTED"), refused as f64);
    assert_eq!(
        metric_sum(&text, &["lanet_admission_refused_total", "deadline"]),
        refused as f64
    );
    // Nothing stays held once the clients are answered.
    assert_eq!(metric_sum(&text, &["lanet_held_scenes"]), 0.0);
    bounded(server.shutdown()).await.unwrap();
}

/// A lone batch (every other worker idle, nothing queued) runs on the pool of lone batches, with
/// `--lone-threads` threads; under load the workers run side by side on their own pools again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lone_batch_uses_the_idle_cores_and_batches_side_by_side_do_not() {
    let backend = Replicated::new(Duration::from_millis(20));
    let server = start_with(
        &ServeConfig {
            workers: 2,
            threads_per_worker: 1,
            lone_threads: 3,
            max_batch_scenes: 1,
            ..config()
        },
        |_| backend.clone(),
    )
    .await;
    let alone = closed_loop(server.addr(), 1, Duration::from_millis(400)).await;
    assert_eq!(alone.count(Code::Ok), alone.calls(), "{:?}", alone.codes);
    let sizes = std::mem::take(&mut *backend.pool_sizes.lock().unwrap());
    assert!(
        sizes.len() >= 3 && sizes.iter().all(|&n| n == 3),
        "one client: pool sizes {sizes:?}"
    );
    let loaded = closed_loop(server.addr(), 8, Duration::from_millis(600)).await;
    assert_eq!(loaded.count(Code::Ok), loaded.calls(), "{:?}", loaded.codes);
    let sizes = backend.pool_sizes.lock().unwrap().clone();
    assert_eq!(backend.most_inside.load(Ordering::SeqCst), 2);
    let own = sizes.iter().filter(|&&n| n == 1).count();
    assert!(
        own * 2 >= sizes.len() && sizes.iter().all(|&n| n == 1 || n == 3),
        "eight clients: pool sizes {sizes:?}"
    );
    let text = get_metrics(server.metrics_addr()).await;
    let lone = metric_sum(&text, &["lanet_lone_batches_total"]);
    assert!(lone >= 3.0, "{text}");
    bounded(server.shutdown()).await.unwrap();
}

/// Four workers run four batches side by side: with a stand-in of fixed time per batch (so that the
/// figure does not depend on free cores), four workers answer far more than one, and every forward
/// runs inside its worker's own pool of `--threads` threads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_run_batches_side_by_side_each_in_its_own_pool() {
    let mut throughput = Vec::new();
    for workers in [1, 4] {
        let backend = Replicated::new(Duration::from_millis(30));
        let server = start_with(
            &ServeConfig {
                workers,
                threads_per_worker: 2,
                // No lone batches: every forward on its worker's pool.
                lone_threads: 1,
                max_batch_scenes: 1,
                ..config()
            },
            |_| backend.clone(),
        )
        .await;
        let run = closed_loop(server.addr(), 8, Duration::from_millis(1500)).await;
        assert_eq!(run.count(Code::Ok), run.calls(), "{:?}", run.codes);
        let most = backend.most_inside.load(Ordering::SeqCst);
        assert_eq!(
            most, workers as usize,
            "forwards at once with {workers} workers"
        );
        let sizes = backend.pool_sizes.lock().unwrap().clone();
        assert!(sizes.iter().all(|&n| n == 2), "pool sizes {sizes:?}");
        let text = get_metrics(server.metrics_addr()).await;
        assert_eq!(
            metric_sum(&text, &["lanet_engine_workers{"]),
            workers as f64,
            "{text}"
        );
        for w in 0..workers {
            let busy = metric_sum(
                &text,
                &[
                    "lanet_engine_worker_busy_seconds",
                    &format!("worker=\"{w}\""),
                ],
            );
            assert!(busy > 0.0, "worker {w} never busy:\n{text}");
        }
        println!("{workers} workers: {:.1} scenes/s", run.ok_per_second());
        throughput.push(run.ok_per_second());
        bounded(server.shutdown()).await.unwrap();
    }
    assert!(
        throughput[1] >= 1.6 * throughput[0],
        "4 workers {:.1} scenes/s against 1 worker {:.1}",
        throughput[1],
        throughput[0]
    );
}

/// Calls shed before any handler (over the concurrency limit) are counted too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_shed_before_the_handler_are_counted() {
    let gate = Gate::closed();
    let server = start_with(
        &ServeConfig {
            max_concurrent_requests: 1,
            ..config()
        },
        |inner| gate.guard(inner),
    )
    .await;
    let addr = server.addr();
    let holder = tokio::spawn(async move { client(addr).await.predict_one(small_scene()).await });
    gate.wait_arrivals(1).await;
    let mut other = client(addr).await;
    for _ in 0..3 {
        let status = bounded(other.predict_one(small_scene())).await.unwrap_err();
        assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    }
    let info = bounded(other.get_model_info(pb::GetModelInfoRequest {}))
        .await
        .unwrap_err();
    assert_eq!(info.code(), Code::ResourceExhausted);
    gate.open();
    assert!(bounded(holder).await.unwrap().is_ok());
    let text = counted_calls(server.metrics_addr(), 4).await;
    let count = |rpc: &str, code: &str| {
        metric_sum(
            &text,
            &[
                "lanet_requests_total",
                &format!("rpc=\"{rpc}\""),
                &format!("code=\"{code}\""),
            ],
        )
    };
    assert_eq!(count("PredictOne", "RESOURCE_EXHAUSTED"), 3.0, "{text}");
    assert_eq!(count("PredictOne", "OK"), 1.0, "{text}");
    assert_eq!(count("GetModelInfo", "RESOURCE_EXHAUSTED"), 1.0, "{text}");
    bounded(server.shutdown()).await.unwrap();
}

/// The bytes the server holds are bounded: with the model held, scenes are queued until the byte
/// budget is used, then refused at once naming the limit; all held ones are answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn held_scenes_are_bounded_in_bytes() {
    let gate = Gate::closed();
    let server = start_with(
        &ServeConfig {
            queue_max_mib: 1,
            max_batch_scenes: 1,
            ..config()
        },
        |inner| gate.guard(inner),
    )
    .await;
    let addr = server.addr();
    let call = |c: PredictorClient<Channel>| {
        let mut c = c;
        tokio::spawn(async move { c.predict_one(small_scene()).await })
    };
    // The first scene is at the model; the next ones queue until the bytes run out.
    let mut held = vec![call(client(addr).await)];
    gate.wait_arrivals(1).await;
    let mut refusal = None;
    for queued in 1..200 {
        let next = call(client(addr).await);
        let deadline = Instant::now() + LIMIT;
        while !next.is_finished()
            && metric_sum(
                &get_metrics(server.metrics_addr()).await,
                &["lanet_queue_depth"],
            ) < queued as f64
        {
            assert!(
                Instant::now() < deadline,
                "the call was neither queued nor refused"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        if next.is_finished() {
            refusal = Some(bounded(next).await.unwrap().unwrap_err());
            break;
        }
        held.push(next);
    }
    let refusal = refusal.expect("1 MiB must not hold 200 scenes");
    assert_eq!(refusal.code(), Code::ResourceExhausted, "{refusal:?}");
    assert!(
        refusal.message().contains("--queue-max-mib"),
        "{}",
        refusal.message()
    );
    assert!(held.len() > 2, "{} scenes held", held.len());
    let text = get_metrics(server.metrics_addr()).await;
    let bytes = metric_sum(&text, &["lanet_held_bytes"]);
    assert!(
        bytes > 0.0 && bytes <= (1 << 20) as f64,
        "{bytes} bytes held"
    );
    assert_eq!(metric_sum(&text, &["lanet_held_scenes"]), held.len() as f64);
    assert_eq!(
        metric_sum(&text, &["lanet_admission_refused_total", "bytes"]),
        1.0
    );
    gate.open();
    for call in held {
        assert!(bounded(call).await.unwrap().is_ok());
    }
    bounded(server.shutdown()).await.unwrap();
}

// ---------------------------------------------------------------- drain

fn health_request() -> HealthCheckRequest {
    HealthCheckRequest {
        service: String::new(),
    }
}

/// A `Predict` stream whose requests the test sends one by one.
async fn open_stream(
    c: &mut PredictorClient<Channel>,
) -> (
    mpsc::Sender<pb::SceneRequest>,
    tonic::Streaming<pb::SceneResponse>,
) {
    let (tx, rx) = mpsc::channel(16);
    let responses = bounded(c.predict(ReceiverStream::new(rx)))
        .await
        .unwrap()
        .into_inner();
    (tx, responses)
}

fn scene_with_id(id: &str) -> pb::SceneRequest {
    pb::SceneRequest {
        request_id: id.into(),
        ..small_scene()
    }
}

/// During the grace health says NOT_SERVING (to watchers at once) while calls are still served; then
/// the drain answers every scene a stream has read, ends the stream UNAVAILABLE with a retry hint,
/// ends health watches, and the server stops as soon as that is done, not after the drain timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drain_answers_in_flight_scenes_then_ends_streams_and_stops_early() {
    const GRACE: Duration = Duration::from_secs(2);
    let gate = Gate::closed();
    let server = start_with(
        &ServeConfig {
            // Long enough that the three calls made during the grace finish inside it on a loaded
            // 2-core machine (at 500 ms one run in many missed it).
            drain_grace: GRACE,
            drain_timeout: Duration::from_secs(30),
            max_batch_scenes: 1,
            ..config()
        },
        |inner| gate.guard(inner),
    )
    .await;
    let addr = server.addr();
    let metrics = server.metrics_addr();
    let mut c = client(addr).await;
    let (requests, mut responses) = open_stream(&mut c).await;
    for id in ["a", "b", "c"] {
        requests.send(scene_with_id(id)).await.unwrap();
    }
    // "a" is at the model, "b" and "c" queued behind it.
    gate.wait_arrivals(1).await;
    let deadline = Instant::now() + LIMIT;
    while metric_sum(&get_metrics(metrics).await, &["lanet_held_scenes"]) < 3.0 {
        assert!(Instant::now() < deadline, "the scenes were never held");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let mut health = HealthClient::new(channel(addr).await);
    let mut watch = bounded(health.watch(health_request()))
        .await
        .unwrap()
        .into_inner();
    let first = bounded(watch.message()).await.unwrap().unwrap();
    assert_eq!(first.status(), ServingStatus::Serving);

    let started = Instant::now();
    let stopping = tokio::spawn(server.shutdown());
    // Watchers learn at once.
    let update = bounded(watch.message()).await.unwrap().unwrap();
    assert_eq!(update.status(), ServingStatus::NotServing);
    assert!(started.elapsed() < GRACE / 2, "{:?}", started.elapsed());
    // The listener still answers during the grace: a new connection is served and sees NOT_SERVING.
    let mut late = HealthClient::new(channel(addr).await);
    let status = bounded(late.check(health_request()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.status(), ServingStatus::NotServing);
    let info = bounded(
        client(addr)
            .await
            .get_model_info(pb::GetModelInfoRequest {}),
    )
    .await;
    assert!(info.is_ok(), "calls are served during the grace: {info:?}");

    // After the grace the watch ends, and the stream reads no more.
    let end = bounded(async {
        loop {
            match watch.message().await {
                Ok(Some(m)) => assert_eq!(m.status(), ServingStatus::NotServing),
                other => return other,
            }
        }
    })
    .await;
    assert!(started.elapsed() >= GRACE - Duration::from_millis(50));
    let ended = end.expect_err("the watch ends with a status");
    assert_eq!(ended.code(), Code::Unavailable, "{ended:?}");
    // Sent after the drain began: never read, so never answered.
    let _ = requests.send(scene_with_id("unread")).await;

    gate.open();
    let mut answered = Vec::new();
    let end = loop {
        match bounded(responses.message()).await {
            Ok(Some(r)) => {
                assert!(r.error.is_none() && !r.agents.is_empty(), "{r:?}");
                answered.push(r.request_id);
            }
            Ok(None) => panic!("the stream must end with UNAVAILABLE, not OK"),
            Err(status) => break status,
        }
    };
    assert_eq!(answered, ["a", "b", "c"], "every scene read is answered");
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");
    assert!(end.message().contains("shutting down"), "{}", end.message());
    assert_eq!(
        end.metadata()
            .get("grpc-retry-pushback-ms")
            .map(|v| v.to_str().unwrap()),
        Some("0")
    );
    // Done well before the 30 s drain timeout.
    bounded(stopping).await.unwrap().unwrap();
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "stopped after {:?}",
        started.elapsed()
    );
    drop(requests);
}

/// The `lanet serve` process itself: SIGTERM turns health NOT_SERVING while it still answers, ends
/// an open stream and a health watch after the grace, and the process exits 0 at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_the_lanet_process_and_it_exits_as_soon_as_done() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_lanet"))
        .args(["serve", "--model"])
        .arg(model_dir())
        .args([
            "--addr",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
            "--drain-grace",
            "1s",
            "--drain-timeout",
            "30s",
            "--log-format",
            "json",
        ])
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The log line "serving" names the bound address; the rest of the log is kept for failures.
    let stderr = child.stderr.take().unwrap();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let log = Arc::new(Mutex::new(Vec::<String>::new()));
    let reader = {
        let log = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                    if v["fields"]["message"] == "serving" {
                        let addr = v["fields"]["addr"].as_str().unwrap_or_default().to_string();
                        let _ = addr_tx.send(addr);
                    }
                }
                log.lock().unwrap().push(line);
            }
        })
    };
    let addr: SocketAddr = tokio::task::spawn_blocking(move || addr_rx.recv_timeout(LIMIT))
        .await
        .unwrap()
        .expect("the server never logged its address")
        .parse()
        .unwrap();

    let mut c = client(addr).await;
    let (requests, mut responses) = open_stream(&mut c).await;
    requests.send(scene_with_id("before")).await.unwrap();
    let r = bounded(responses.message()).await.unwrap().unwrap();
    assert_eq!(r.request_id, "before");
    let mut health = HealthClient::new(channel(addr).await);
    let mut watch = bounded(health.watch(health_request()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        bounded(watch.message()).await.unwrap().unwrap().status(),
        ServingStatus::Serving
    );

    let started = Instant::now();
    let killed = Command::new("sh")
        .args(["-c", &format!("kill -TERM {}", child.id())])
        .status()
        .unwrap();
    assert!(killed.success());
    assert_eq!(
        bounded(watch.message()).await.unwrap().unwrap().status(),
        ServingStatus::NotServing
    );
    // Still answering during the grace, on a new connection too.
    let status = bounded(HealthClient::new(channel(addr).await).check(health_request()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.status(), ServingStatus::NotServing);
    requests.send(scene_with_id("during")).await.unwrap();
    let r = bounded(responses.message()).await.unwrap().unwrap();
    assert_eq!(r.request_id, "during");
    assert!(r.error.is_none(), "{r:?}");

    // After the grace: the stream and the watch end UNAVAILABLE; the process exits 0 at once.
    let end = bounded(responses.message()).await.unwrap_err();
    assert_eq!(end.code(), Code::Unavailable, "{end:?}");
    let watch_end = bounded(async {
        loop {
            match watch.message().await {
                Ok(Some(_)) => continue,
                other => return other,
            }
        }
    })
    .await;
    assert_eq!(watch_end.unwrap_err().code(), Code::Unavailable);
    let exit = bounded(tokio::task::spawn_blocking(move || child.wait()))
        .await
        .unwrap()
        .unwrap();
    let waited = started.elapsed();
    reader.join().unwrap();
    let log = log.lock().unwrap().join("\n");
    assert!(exit.success(), "{exit:?}\n{log}");
    assert!(
        waited >= Duration::from_millis(900) && waited < Duration::from_secs(8),
        "exited {waited:?} after SIGTERM\n{log}"
    );
    drop(requests);
}
