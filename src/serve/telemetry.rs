//! Telemetry of the service: Prometheus metrics (one recorder per server, served as text on
//! `/metrics`), and the tracing subscriber of the `lanet` binary.
//!
//! Each server owns its recorder instead of installing a process-global one, so that servers started
//! side by side (the integration tests) count only their own traffic. Every metric is registered and
//! described when the server starts, so `/metrics` lists every name before the first request.

use std::sync::Arc;
use std::time::Duration;

use metrics::{
    Counter, Gauge, Histogram, Key, KeyName, Label, Metadata, Recorder, SharedString, Unit,
};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tonic::Code;

use super::admission::Refusal;
use super::backend::ModelInfo;
use super::error::code_label;

static META: Metadata<'static> =
    Metadata::new(module_path!(), metrics::Level::INFO, Some(module_path!()));

/// Latency buckets in seconds: 0.5 ms … 10 s (bounded, so the series count stays fixed).
const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
const BATCH_SCENE_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];
const BATCH_AGENT_BUCKETS: &[f64] = &[
    1.0, 4.0, 16.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0, 4096.0,
];

/// The RPCs counted in `lanet_requests_total` and `lanet_scenes_total`.
pub const RPCS: [&str; 4] = ["Predict", "PredictOne", "PutMap", "GetModelInfo"];

/// Metric names (the `/metrics` contract; README and dashboards use these).
pub mod names {
    pub const REQUESTS: &str = "lanet_requests_total";
    pub const SCENES: &str = "lanet_scenes_total";
    pub const AGENTS: &str = "lanet_agents_forecast_total";
    pub const DROPPED: &str = "lanet_scenes_dropped_total";
    pub const BATCHES: &str = "lanet_batches_total";
    pub const LONE_BATCHES: &str = "lanet_lone_batches_total";
    pub const REQUEST_SECONDS: &str = "lanet_request_duration_seconds";
    pub const PREPARE_SECONDS: &str = "lanet_prepare_duration_seconds";
    pub const QUEUE_SECONDS: &str = "lanet_queue_duration_seconds";
    pub const MODEL_SECONDS: &str = "lanet_model_duration_seconds";
    pub const BATCH_SCENES: &str = "lanet_batch_scenes";
    pub const BATCH_AGENTS: &str = "lanet_batch_agents";
    pub const QUEUE_DEPTH: &str = "lanet_queue_depth";
    pub const REFUSED: &str = "lanet_admission_refused_total";
    pub const HELD_SCENES: &str = "lanet_held_scenes";
    pub const HELD_BYTES: &str = "lanet_held_bytes";
    pub const MAP_CACHE_HITS: &str = "lanet_map_cache_hits_total";
    pub const MAP_CACHE_MISSES: &str = "lanet_map_cache_misses_total";
    pub const CAIP_KEPT: &str = "lanet_caip_edges_kept_total";
    pub const CAIP_PRUNED: &str = "lanet_caip_edges_pruned_total";
    pub const MODEL_INFO: &str = "lanet_model_info";
    pub const MAP_STORE_BYTES: &str = "lanet_map_store_bytes";
    pub const MAP_STORE_MAPS: &str = "lanet_map_store_maps";
    pub const CONNECTIONS_OPEN: &str = "lanet_connections_open";
    pub const CONNECTIONS_REFUSED: &str = "lanet_connections_refused_total";
    pub const CONNECTIONS_IDLE_CLOSED: &str = "lanet_connections_idle_closed_total";
    pub const ACCEPT_ERRORS: &str = "lanet_accept_errors_total";
    pub const UNAUTHENTICATED: &str = "lanet_unauthenticated_total";
    pub const WORKERS: &str = "lanet_engine_workers";
    pub const WORKERS_BUSY: &str = "lanet_engine_workers_busy";
    pub const WORKER_BUSY_SECONDS: &str = "lanet_engine_worker_busy_seconds";
    pub const BATCHER_SECONDS_PER_AGENT: &str = "lanet_batcher_seconds_per_agent";
    pub const BATCHER_COST_VS_SINGLE: &str = "lanet_batcher_cost_vs_single";
}

/// The metrics of one server.
pub struct Telemetry {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    pub agents: Counter,
    pub batches: Counter,
    /// Batches run on the lone pool (every other worker idle).
    pub lone_batches: Counter,
    pub dropped_deadline: Counter,
    pub dropped_cancelled: Counter,
    pub prepare_seconds: Histogram,
    pub queue_seconds: Histogram,
    pub model_seconds: Histogram,
    pub batch_scenes: Histogram,
    pub batch_agents: Histogram,
    pub queue_depth: Gauge,
    pub held_scenes: Gauge,
    pub held_bytes: Gauge,
    pub map_cache_hits: Counter,
    pub map_cache_misses: Counter,
    pub caip_kept: Counter,
    pub caip_pruned: Counter,
    pub map_store_bytes: Gauge,
    pub map_store_maps: Gauge,
    pub connections_open: Gauge,
    pub connections_refused: Counter,
    pub connections_idle_closed: Counter,
    pub accept_errors: Counter,
    pub unauthenticated: Counter,
    pub workers_busy: Gauge,
}

impl Telemetry {
    pub fn new(info: &ModelInfo) -> anyhow::Result<Arc<Self>> {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), LATENCY_BUCKETS)?
            .set_buckets_for_metric(
                Matcher::Full(names::BATCH_SCENES.into()),
                BATCH_SCENE_BUCKETS,
            )?
            .set_buckets_for_metric(
                Matcher::Full(names::BATCH_AGENTS.into()),
                BATCH_AGENT_BUCKETS,
            )?
            .build_recorder();
        let handle = recorder.handle();
        describe(&recorder);
        let counter =
            |name: &'static str| recorder.register_counter(&Key::from_static_name(name), &META);
        let histogram =
            |name: &'static str| recorder.register_histogram(&Key::from_static_name(name), &META);
        let dropped = |reason: &'static str| {
            let key = Key::from_parts(names::DROPPED, vec![Label::new("reason", reason)]);
            recorder.register_counter(&key, &META)
        };
        let telemetry = Telemetry {
            agents: counter(names::AGENTS),
            batches: counter(names::BATCHES),
            lone_batches: counter(names::LONE_BATCHES),
            dropped_deadline: dropped("deadline"),
            dropped_cancelled: dropped("cancelled"),
            prepare_seconds: histogram(names::PREPARE_SECONDS),
            queue_seconds: histogram(names::QUEUE_SECONDS),
            model_seconds: histogram(names::MODEL_SECONDS),
            batch_scenes: histogram(names::BATCH_SCENES),
            batch_agents: histogram(names::BATCH_AGENTS),
            queue_depth: recorder.register_gauge(&Key::from_static_name(names::QUEUE_DEPTH), &META),
            held_scenes: recorder.register_gauge(&Key::from_static_name(names::HELD_SCENES), &META),
            held_bytes: recorder.register_gauge(&Key::from_static_name(names::HELD_BYTES), &META),
            map_cache_hits: counter(names::MAP_CACHE_HITS),
            map_cache_misses: counter(names::MAP_CACHE_MISSES),
            caip_kept: counter(names::CAIP_KEPT),
            caip_pruned: counter(names::CAIP_PRUNED),
            map_store_bytes: recorder
                .register_gauge(&Key::from_static_name(names::MAP_STORE_BYTES), &META),
            map_store_maps: recorder
                .register_gauge(&Key::from_static_name(names::MAP_STORE_MAPS), &META),
            connections_open: recorder
                .register_gauge(&Key::from_static_name(names::CONNECTIONS_OPEN), &META),
            connections_refused: counter(names::CONNECTIONS_REFUSED),
            connections_idle_closed: counter(names::CONNECTIONS_IDLE_CLOSED),
            accept_errors: counter(names::ACCEPT_ERRORS),
            unauthenticated: counter(names::UNAUTHENTICATED),
            workers_busy: recorder
                .register_gauge(&Key::from_static_name(names::WORKERS_BUSY), &META),
            recorder,
            handle,
        };
        // Present before the first request: a zero series per RPC, and the end-to-end histograms.
        // Registering a series is what makes it appear; the handles themselves are not needed.
        for rpc in RPCS {
            let _ = telemetry.requests(rpc, Code::Ok);
            let _ = telemetry.request_seconds(rpc);
        }
        for rpc in ["Predict", "PredictOne"] {
            let _ = telemetry.scenes(rpc, Code::Ok);
        }
        for why in Refusal::ALL {
            let _ = telemetry.refused(why);
        }
        let theta = info
            .caip_theta
            .map_or_else(|| "none".to_string(), |t| t.to_string());
        // e.g. "pl2a=0.6509257,pl2m=0.63123757": the learned values (`caip_theta` is the configured one).
        let thresholds = info
            .caip_thresholds
            .iter()
            .map(|(set, t)| format!("{set}={t}"))
            .collect::<Vec<_>>()
            .join(",");
        let labels = vec![
            Label::new("model_id", info.model_id.clone()),
            Label::new("name", info.name.clone()),
            Label::new("preset", info.preset.clone()),
            Label::new("parameters", info.parameter_count.to_string()),
            Label::new("modes", info.num_modes.to_string()),
            Label::new("horizon_steps", info.horizon_steps.to_string()),
            Label::new("caip_theta", theta),
            Label::new("caip_thresholds", thresholds),
        ];
        telemetry
            .recorder
            .register_gauge(&Key::from_parts(names::MODEL_INFO, labels), &META)
            .set(1.0);
        Ok(Arc::new(telemetry))
    }

    fn labelled(&self, name: &'static str, rpc: &'static str, code: Code) -> Counter {
        let labels = vec![Label::new("rpc", rpc), Label::new("code", code_label(code))];
        self.recorder
            .register_counter(&Key::from_parts(name, labels), &META)
    }

    /// `lanet_requests_total{rpc, code}`: one per RPC call (a whole stream counts once).
    pub fn requests(&self, rpc: &'static str, code: Code) -> Counter {
        self.labelled(names::REQUESTS, rpc, code)
    }

    /// `lanet_scenes_total{rpc, code}`: one per scene answered.
    pub fn scenes(&self, rpc: &'static str, code: Code) -> Counter {
        self.labelled(names::SCENES, rpc, code)
    }

    /// `lanet_admission_refused_total{reason}`: scenes refused on arrival (`scenes` or `bytes`: the
    /// server held its limit; `deadline`: the answer would have come too late).
    pub fn refused(&self, why: Refusal) -> Counter {
        let key = Key::from_parts(names::REFUSED, vec![Label::new("reason", why.label())]);
        self.recorder.register_counter(&key, &META)
    }

    /// `lanet_request_duration_seconds{rpc}`: arrival to answer of one scene (or one unary call).
    pub fn request_seconds(&self, rpc: &'static str) -> Histogram {
        let key = Key::from_parts(names::REQUEST_SECONDS, vec![Label::new("rpc", rpc)]);
        self.recorder.register_histogram(&key, &META)
    }

    /// Sets `lanet_engine_workers{threads_per_worker}` to the engine's model workers.
    pub fn engine(&self, workers: usize, threads_per_worker: usize) {
        let labels = vec![Label::new(
            "threads_per_worker",
            threads_per_worker.to_string(),
        )];
        self.recorder
            .register_gauge(&Key::from_parts(names::WORKERS, labels), &META)
            .set(workers as f64);
    }

    /// `lanet_engine_worker_busy_seconds{worker}`: seconds model worker `worker` has spent on
    /// batches (only grows: its rate is the worker's utilisation).
    pub fn worker_busy_seconds(&self, worker: usize) -> Gauge {
        let key = Key::from_parts(
            names::WORKER_BUSY_SECONDS,
            vec![Label::new("worker", worker.to_string())],
        );
        self.recorder.register_gauge(&key, &META)
    }

    /// `lanet_batcher_seconds_per_agent{scenes}`: the batcher's moving average of the forward time
    /// per agent of the batches formed under a limit of `scenes` scenes (shown; batch sizes follow
    /// [`Telemetry::batcher_cost_vs_single`]).
    pub fn batcher_seconds_per_agent(&self, scenes: usize) -> Gauge {
        self.per_limit_gauge(names::BATCHER_SECONDS_PER_AGENT, scenes)
    }

    /// `lanet_batcher_cost_vs_single{scenes}`: what the batches formed under a limit of `scenes`
    /// scenes cost against their scenes run one by one (what the batcher judges by: below 0.9 the
    /// limit pays).
    pub fn batcher_cost_vs_single(&self, scenes: usize) -> Gauge {
        self.per_limit_gauge(names::BATCHER_COST_VS_SINGLE, scenes)
    }

    /// The gauge `name{scenes}` of one batch limit.
    fn per_limit_gauge(&self, name: &'static str, scenes: usize) -> Gauge {
        let key = Key::from_parts(name, vec![Label::new("scenes", scenes.to_string())]);
        self.recorder.register_gauge(&key, &META)
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    /// Periodic maintenance the exporter needs (draining histogram samples).
    pub fn run_upkeep(&self) {
        self.handle.run_upkeep();
    }
}

fn describe(recorder: &PrometheusRecorder) {
    let counter = |name: &'static str, text: &'static str| {
        recorder.describe_counter(
            KeyName::from_const_str(name),
            None,
            SharedString::const_str(text),
        )
    };
    counter(
        names::REQUESTS,
        "RPC calls by method and the final gRPC status the client got (a stream counts once; a call dropped unanswered counts CANCELLED, or DEADLINE_EXCEEDED past its deadline).",
    );
    counter(names::SCENES, "Scenes answered, by RPC and gRPC status.");
    counter(
        names::REFUSED,
        "Scenes refused on arrival (RESOURCE_EXHAUSTED): the server held its limit of scenes or bytes, or the answer would have come after the deadline.",
    );
    counter(names::AGENTS, "Agents forecast.");
    counter(
        names::DROPPED,
        "Scenes dropped before compute: deadline passed or client gone.",
    );
    counter(
        names::BATCHES,
        "Model batches run (average batch size = scenes / batches).",
    );
    counter(
        names::LONE_BATCHES,
        "Batches run on the pool of lone batches (every other worker idle, nothing queued).",
    );
    counter(
        names::MAP_CACHE_HITS,
        "Scenes whose map encoding came from the cache.",
    );
    counter(
        names::MAP_CACHE_MISSES,
        "Scenes whose map went through the map encoder.",
    );
    counter(names::CAIP_KEPT, "Interaction edges CAIP kept.");
    counter(names::CAIP_PRUNED, "Interaction edges CAIP pruned.");
    counter(
        names::CONNECTIONS_REFUSED,
        "gRPC connections closed at once because the connection limit was reached.",
    );
    counter(
        names::CONNECTIONS_IDLE_CLOSED,
        "gRPC connections closed after the idle timeout.",
    );
    counter(
        names::ACCEPT_ERRORS,
        "Failed accepts of gRPC connections (e.g. out of file descriptors).",
    );
    counter(
        names::UNAUTHENTICATED,
        "Calls refused UNAUTHENTICATED (no or unknown bearer token).",
    );
    let histogram = |name: &'static str, unit: Option<Unit>, text: &'static str| {
        recorder.describe_histogram(
            KeyName::from_const_str(name),
            unit,
            SharedString::const_str(text),
        )
    };
    let s = Some(Unit::Seconds);
    histogram(
        names::REQUEST_SECONDS,
        s,
        "End-to-end latency of one scene, arrival to answer.",
    );
    histogram(
        names::PREPARE_SECONDS,
        s,
        "Decoding, validation and graph building of one scene.",
    );
    histogram(
        names::QUEUE_SECONDS,
        s,
        "Time a scene waited in the queue for a batch.",
    );
    histogram(names::MODEL_SECONDS, s, "Model forward pass of one batch.");
    histogram(
        names::BATCH_SCENES,
        Some(Unit::Count),
        "Scenes per model batch.",
    );
    histogram(
        names::BATCH_AGENTS,
        Some(Unit::Count),
        "Agents per model batch.",
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::QUEUE_DEPTH),
        Some(Unit::Count),
        SharedString::const_str("Scenes waiting in the queue."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::MAP_STORE_BYTES),
        Some(Unit::Bytes),
        SharedString::const_str("Bytes held by the stored maps (bounded by --map-store-mib)."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::MAP_STORE_MAPS),
        Some(Unit::Count),
        SharedString::const_str("Maps stored for map_id references."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::CONNECTIONS_OPEN),
        Some(Unit::Count),
        SharedString::const_str("Open client connections (gRPC and probe listeners)."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::HELD_SCENES),
        Some(Unit::Count),
        SharedString::const_str(
            "Scenes the server holds, admission to answer (waiting to prepare, preparing, queued, in the model).",
        ),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::HELD_BYTES),
        Some(Unit::Bytes),
        SharedString::const_str(
            "Bytes of the held scenes (encoded request until prepared, then the prepared input).",
        ),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::WORKERS),
        Some(Unit::Count),
        SharedString::const_str("Model workers of the engine (label: threads of each)."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::WORKERS_BUSY),
        Some(Unit::Count),
        SharedString::const_str("Model workers running a batch now."),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::WORKER_BUSY_SECONDS),
        Some(Unit::Seconds),
        SharedString::const_str(
            "Seconds each model worker has spent running batches since start (only grows; its rate is the worker's utilisation).",
        ),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::BATCHER_SECONDS_PER_AGENT),
        Some(Unit::Seconds),
        SharedString::const_str(
            "The batcher's moving average of forward seconds per agent of the batches formed under each limit of `scenes` scenes (present once that limit ran; batch sizes follow lanet_batcher_cost_vs_single).",
        ),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::BATCHER_COST_VS_SINGLE),
        None,
        SharedString::const_str(
            "What the batches formed under each limit of `scenes` scenes cost against the same scenes run one by one, by the batcher's fitted single-scene cost (batches form under a limit below 0.9; present once that limit and single scenes ran).",
        ),
    );
    recorder.describe_gauge(
        KeyName::from_const_str(names::MODEL_INFO),
        None,
        SharedString::const_str("The served model (value 1; the labels say which)."),
    );
}

/// Serves `GET /metrics` (Prometheus text format) on `listener` until the task is dropped. A minimal
/// HTTP/1.1 responder, one request per connection: all a Prometheus scrape needs.
pub async fn serve_metrics(listener: TcpListener, telemetry: Arc<Telemetry>) {
    loop {
        let Ok((stream, _)) = listener.accept().await else {
            // Accept errors (e.g. out of file descriptors) are transient; do not spin.
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let telemetry = telemetry.clone();
        tokio::spawn(async move {
            // A slow or silent peer must not hold a task forever.
            let _ = tokio::time::timeout(Duration::from_secs(10), answer(stream, &telemetry)).await;
        });
    }
}

async fn answer(mut stream: TcpStream, telemetry: &Telemetry) -> std::io::Result<()> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < 16 * 1024 {
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
    }
    let request_line = head.split(|&b| b == b'\r').next().unwrap_or_default();
    let mut parts = request_line.split(|&b| b == b' ');
    let (method, path) = (
        parts.next().unwrap_or_default(),
        parts.next().unwrap_or_default(),
    );
    let path = path.split(|&b| b == b'?').next().unwrap_or_default();
    let (status, body) = if method == b"GET" && (path == b"/metrics" || path == b"/") {
        telemetry.run_upkeep();
        ("200 OK", telemetry.render())
    } else {
        (
            "404 Not Found",
            "only GET /metrics is served here\n".to_string(),
        )
    };
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes()).await?;
    stream.shutdown().await
}

/// Log line format of the `lanet` binary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// Installs the process-wide tracing subscriber (filter from `RUST_LOG`, default `info`). Does
/// nothing if one is already installed.
pub fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
}
