//! The load generator behind `lanet loadtest`: N clients drive a running server with scenes, unary
//! (`PredictOne`) or as `Predict` streams of ticks over one map per client, closed loop or open loop at
//! a target rate, and the result is checked, counted and timed.
//!
//! Open loop follows a fixed schedule (request `i` of all clients is due at `i / rate` seconds) and
//! measures latency from the due time, so a server that falls behind is charged for the requests it
//! delayed (no coordinated omission). `concurrency` bounds the requests in flight: each client sends
//! its next request when it is due and its previous one has been answered.
//!
//! Every request ends: each has a deadline (`timeout`), and the run stops after its duration or
//! request count. The server's view comes from its `/metrics`, scraped when the measured window
//! opens and after the last answer.

mod check;
pub mod prom;
pub mod report;
pub mod workload;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use anyhow::Context;
use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Code, Streaming};

pub use check::Shape;
pub use prom::ServerView;
pub use report::{Latency, Report, Tail};
pub use workload::Source;

use crate::client::connect::{AuthChannel, Client, ClientSecurity};
use crate::serve::error::code_label;
use crate::serve::pb::predictor_client::PredictorClient;
use crate::serve::pb::{self, SceneRequest, SceneResponse};

/// Largest response accepted (the server's default message limit).
const MAX_MESSAGE: usize = 64 << 20;
/// After UNAVAILABLE (server gone or draining) a closed-loop client waits this long before its next
/// request, instead of spinning on instant failures.
const UNAVAILABLE_PAUSE: Duration = Duration::from_millis(100);
/// Bound on each `/metrics` scrape.
const SCRAPE_TIMEOUT: Duration = Duration::from_secs(5);
/// Latencies are recorded in microseconds up to an hour (3 significant digits).
const MAX_LATENCY_US: u64 = 3_600_000_000;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// One `PredictOne` call per scene, map inline.
    Unary,
    /// One `Predict` stream per client: `PutMap` once, then ticks that refer to the map by id.
    Stream,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stop {
    /// Send for this long after the warm-up.
    Duration(Duration),
    /// Send this many requests after the warm-up.
    Requests(u64),
}

#[derive(Clone, Debug)]
pub struct Options {
    /// gRPC address, `host:port` or `http://host:port`.
    pub addr: String,
    /// The server's `/metrics` URL; `None`: no server view.
    pub metrics_url: Option<String>,
    /// Clients, each with its own connection and at most one request in flight.
    pub concurrency: usize,
    /// Target send rate over all clients, scenes/s; `None`: closed loop (each client sends its next
    /// request as soon as the previous one is answered).
    pub rate: Option<f64>,
    pub mode: Mode,
    pub stop: Stop,
    /// Sent but not counted, before the measured window.
    pub warmup: Duration,
    /// Deadline of each request (sent to the server as grpc-timeout, enforced here too).
    pub timeout: Duration,
    pub connect_timeout: Duration,
    /// Draw a progress bar on stderr (when it is a terminal).
    pub progress: bool,
    /// TLS and the bearer token.
    pub security: ClientSecurity,
    /// How a closed-loop client waits after RESOURCE_EXHAUSTED before its next request.
    pub backoff: Backoff,
}

/// Exponential backoff with full jitter after RESOURCE_EXHAUSTED, as gRPC's retry policy does it:
/// the n-th consecutive refusal is followed by a pause drawn uniformly from
/// `[0, min(initial · 2ⁿ⁻¹, max)]`; an answer of any other kind resets n. A refused client that
/// retried at once would spend the server's cores on refusals (and its own); spreading the retries
/// at random keeps clients from retrying in step. `initial` zero: retry at once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
}

impl Default for Backoff {
    /// gRPC's usual policy values (`initialBackoff` 0.1 s, multiplier 2) with a 5 s ceiling.
    fn default() -> Self {
        Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(5),
        }
    }
}

impl Backoff {
    /// The ceiling of the pause after `refusals` consecutive refusals (at least 1).
    pub fn ceiling(&self, refusals: u32) -> Duration {
        let doubled = self
            .initial
            .saturating_mul(1u32 << refusals.saturating_sub(1).min(20));
        doubled.min(self.max.max(self.initial))
    }

    /// A pause drawn for `refusals` consecutive refusals.
    fn pause(&self, refusals: u32) -> Duration {
        self.ceiling(refusals).mul_f64(rand::random::<f64>())
    }
}

/// `http://host:port` for a bare `host:port`: the server speaks plaintext HTTP/2.
pub fn endpoint_uri(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// `lanet serve`'s default `/metrics` on the gRPC address's host: `http://<host>:9090/metrics`.
pub fn default_metrics_url(addr: &str) -> String {
    let uri = endpoint_uri(addr);
    let authority = uri
        .split_once("://")
        .map_or(uri.as_str(), |(_, rest)| rest)
        .split('/')
        .next()
        .unwrap_or_default();
    // `[::1]:50051` keeps its brackets; `host:port` loses its port.
    let host = match authority.rsplit_once(':') {
        Some((host, port)) if port.chars().all(|c| c.is_ascii_digit()) => host,
        _ => authority,
    };
    let host = if host.is_empty() || host == "0.0.0.0" {
        "127.0.0.1"
    } else {
        host
    };
    format!("http://{host}:9090/metrics")
}

impl Options {
    fn check(&self, sources: &[Source]) -> anyhow::Result<()> {
        if sources.is_empty() {
            anyhow::bail!("no scenes to send");
        }
        if self.concurrency == 0 {
            anyhow::bail!("concurrency: at least one client is needed");
        }
        if let Some(r) = self.rate {
            if !(r.is_finite() && r > 0.0) {
                anyhow::bail!("rate: {r} is not a positive number of scenes per second");
            }
        }
        match self.stop {
            Stop::Duration(d) if d.is_zero() => anyhow::bail!("duration: must be more than 0"),
            Stop::Requests(0) => anyhow::bail!("requests: must be at least 1"),
            _ => {}
        }
        if self.timeout.is_zero() || self.connect_timeout.is_zero() {
            anyhow::bail!("timeouts must be more than 0");
        }
        Ok(())
    }
}

/// How a request failed: a gRPC code (the call's status, or an in-band `SceneResponse.error`) or an
/// answer that fails the checks (`invalid_response`).
struct Failure {
    category: String,
    message: String,
}

impl Failure {
    fn status(s: &tonic::Status) -> Failure {
        Failure {
            category: code_label(s.code()).to_string(),
            message: s.message().to_string(),
        }
    }
    fn code(code: Code, message: impl Into<String>) -> Failure {
        Failure {
            category: code_label(code).to_string(),
            message: message.into(),
        }
    }
    fn invalid(message: String) -> Failure {
        Failure {
            category: "invalid_response".to_string(),
            message,
        }
    }
    fn timeout(limit: Duration) -> Failure {
        Failure::code(
            Code::DeadlineExceeded,
            format!("no answer within {limit:?} (client-side deadline)"),
        )
    }
}

/// Agents forecast and the server's timings of the answer, or why not.
type Outcome = Result<(usize, Option<pb::Timings>), Failure>;

/// Counters and histograms, shared by the clients and the progress bar.
struct Stats {
    latency: Histogram<u64>,
    sent: u64,
    ok: u64,
    agents: u64,
    errors: BTreeMap<String, u64>,
    examples: BTreeMap<String, String>,
    warmup_sent: u64,
    warmup_errors: u64,
    last_answer: Option<Instant>,
    /// Latency (µs) and server timings of every measured answer that had timings.
    timed: Vec<(u64, pb::Timings)>,
    /// Since the progress bar last looked (both phases): latencies and count of successes.
    recent: Histogram<u64>,
    recent_ok: u64,
}

struct Shared {
    options: Options,
    sources: Vec<Source>,
    shape: Shape,
    start: Instant,
    window_start: Instant,
    /// End of the measured window (duration runs).
    end: Option<Instant>,
    /// Measured requests handed out so far (request-count runs).
    tickets: AtomicU64,
    stats: Mutex<Stats>,
}

impl Shared {
    fn stats(&self) -> MutexGuard<'_, Stats> {
        // A panicking client cannot leave the counters half-updated in a way that matters here.
        self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn record(&self, measured: bool, from: Instant, outcome: Outcome) {
        let now = Instant::now();
        let micros = u64::try_from(now.saturating_duration_since(from).as_micros())
            .unwrap_or(u64::MAX)
            .max(1);
        let mut s = self.stats();
        if outcome.is_ok() {
            s.recent.saturating_record(micros);
            s.recent_ok += 1;
        }
        if !measured {
            s.warmup_sent += 1;
            s.warmup_errors += u64::from(outcome.is_err());
            return;
        }
        s.sent += 1;
        s.last_answer = Some(s.last_answer.map_or(now, |t| t.max(now)));
        match outcome {
            Ok((agents, timings)) => {
                s.ok += 1;
                s.agents += agents as u64;
                s.latency.saturating_record(micros);
                if let Some(t) = timings {
                    s.timed.push((micros, t));
                }
            }
            Err(f) => {
                *s.errors.entry(f.category.clone()).or_default() += 1;
                s.examples
                    .entry(f.category)
                    .or_insert_with(|| example(&f.message));
            }
        }
    }
}

/// The means of the server's timings over the answers at or above the p99 of `latency`.
fn tail(latency: &Histogram<u64>, timed: &[(u64, pb::Timings)]) -> Option<report::Tail> {
    if latency.is_empty() {
        return None;
    }
    // The histogram's p99 is the highest value equivalent to it: compare on the lowest one.
    let p99 = latency.lowest_equivalent(latency.value_at_quantile(0.99));
    let slow: Vec<&(u64, pb::Timings)> = timed.iter().filter(|(us, _)| *us >= p99).collect();
    if slow.is_empty() {
        return None;
    }
    let n = slow.len() as f64;
    let mean = |f: &dyn Fn(&(u64, pb::Timings)) -> f64| slow.iter().map(|x| f(x)).sum::<f64>() / n;
    Some(report::Tail {
        count: slow.len() as u64,
        latency_ms: mean(&|(us, _)| *us as f64 / 1e3),
        server_ms: mean(&|(_, t)| t.total_seconds * 1e3),
        prepare_ms: mean(&|(_, t)| t.prepare_seconds * 1e3),
        queue_ms: mean(&|(_, t)| t.queue_seconds * 1e3),
        model_ms: mean(&|(_, t)| t.model_seconds * 1e3),
        batch_scenes: mean(&|(_, t)| f64::from(t.batch_scenes)),
        batch_agents: mean(&|(_, t)| f64::from(t.batch_agents)),
    })
}

/// The first line of an error message, at most 300 characters: some servers append a backtrace.
fn example(message: &str) -> String {
    let line = message.lines().next().unwrap_or_default();
    match line.char_indices().nth(300) {
        Some((end, _)) => format!("{}…", &line[..end]),
        None => line.to_string(),
    }
}

/// Connects, runs the load, and reports. Fails only when the server cannot be reached or does not
/// answer `GetModelInfo`; failures of individual requests are counted in the report.
pub async fn run(options: &Options, sources: Vec<Source>) -> anyhow::Result<Report> {
    options.check(&sources)?;
    let uri = options.security.uri(&options.addr)?;
    let bearer = options.security.bearer()?;
    let endpoint = options
        .security
        .endpoint(&options.addr)?
        .connect_timeout(options.connect_timeout)
        .tcp_nodelay(true);
    // One connection per client, as separate simulators or planners would hold.
    let channels = futures_util::future::try_join_all(
        (0..options.concurrency)
            .map(|_| tokio::time::timeout(options.connect_timeout, endpoint.connect())),
    )
    .await
    .map_err(|_| {
        anyhow::anyhow!(
            "cannot connect to {uri}: no connection within {:?}",
            options.connect_timeout
        )
    })?
    .into_iter()
    .collect::<Result<Vec<Channel>, _>>()
    .with_context(|| format!("cannot connect to {uri}"))?
    .into_iter()
    .map(|channel| InterceptedService::new(channel, bearer.clone()))
    .collect::<Vec<AuthChannel>>();
    let info = {
        let mut c = PredictorClient::new(channels[0].clone());
        let mut req = tonic::Request::new(pb::GetModelInfoRequest {});
        req.set_timeout(options.timeout);
        tokio::time::timeout(options.timeout, c.get_model_info(req))
            .await
            .map_err(|_| {
                anyhow::anyhow!(
                    "{uri}: GetModelInfo had no answer within {:?}",
                    options.timeout
                )
            })?
            .with_context(|| format!("{uri}: GetModelInfo failed"))?
            .into_inner()
    };
    let shape = Shape {
        modes: info.num_modes as usize,
        horizon: info.horizon_steps as usize,
    };
    let histogram =
        Histogram::new_with_bounds(1, MAX_LATENCY_US, 3).context("cannot create a histogram")?;
    let start = Instant::now();
    let window_start = start + options.warmup;
    let shared = Arc::new(Shared {
        options: options.clone(),
        sources,
        shape,
        start,
        window_start,
        end: match options.stop {
            Stop::Duration(d) => Some(window_start + d),
            Stop::Requests(_) => None,
        },
        tickets: AtomicU64::new(0),
        stats: Mutex::new(Stats {
            latency: histogram.clone(),
            sent: 0,
            ok: 0,
            agents: 0,
            errors: BTreeMap::new(),
            examples: BTreeMap::new(),
            warmup_sent: 0,
            warmup_errors: 0,
            last_answer: None,
            timed: Vec::new(),
            recent: histogram,
            recent_ok: 0,
        }),
    });

    // The first scrape is taken when the measured window opens.
    let before = options.metrics_url.clone().map(|url| {
        tokio::spawn(async move {
            tokio::time::sleep_until(window_start).await;
            prom::Scrape::parse(&prom::get(&url, SCRAPE_TIMEOUT).await?)
        })
    });
    let bar = progress_bar(options);
    let progress = tokio::spawn(progress(shared.clone(), bar.clone()));
    let clients: Vec<_> = channels
        .into_iter()
        .enumerate()
        .map(|(c, channel)| tokio::spawn(client(c, channel, shared.clone())))
        .collect();
    for c in clients {
        c.await.context("a load-test client panicked")?;
    }
    progress.abort();
    bar.finish_and_clear();

    let server = match (&options.metrics_url, before) {
        (Some(url), Some(before)) => {
            let after = async { prom::Scrape::parse(&prom::get(url, SCRAPE_TIMEOUT).await?) };
            match (before.await, after.await) {
                (Ok(Ok(b)), Ok(a)) => Ok(Some(ServerView::between(&b, &a, url))),
                (Ok(Err(e)), _) | (_, Err(e)) => Err(format!("{e:#}")),
                (Err(e), _) => Err(format!("the scrape task failed: {e}")),
            }
        }
        _ => Ok(None),
    };
    let s = shared.stats();
    let last = s.last_answer.map_or(0.0, |t| {
        t.saturating_duration_since(window_start).as_secs_f64()
    });
    // A duration run measures its whole window, even when the last answer came early in it.
    let elapsed = match options.stop {
        Stop::Duration(d) if s.sent > 0 => last.max(d.as_secs_f64()),
        _ => last,
    };
    let per_s = |n: u64| {
        if elapsed > 0.0 {
            n as f64 / elapsed
        } else {
            0.0
        }
    };
    Ok(Report {
        addr: uri,
        mode: match options.mode {
            Mode::Unary => "unary",
            Mode::Stream => "stream",
        }
        .to_string(),
        concurrency: options.concurrency,
        target_rate: options.rate,
        warmup_s: options.warmup.as_secs_f64(),
        scenes: shared.sources.len(),
        model: report::Model {
            model_id: info.model_id,
            num_modes: info.num_modes,
            horizon_steps: info.horizon_steps,
        },
        elapsed_s: elapsed,
        sent: s.sent,
        ok: s.ok,
        errors: s.errors.clone(),
        error_examples: s.examples.clone(),
        scenes_per_s: per_s(s.ok),
        agents_per_s: per_s(s.agents),
        latency_ms: Latency::from_micros(&s.latency),
        tail: tail(&s.latency, &s.timed),
        behind_schedule: match (options.rate, options.stop) {
            (Some(r), Stop::Duration(d)) => {
                // Schedule numbers due in the window: ⌈warm-up·r⌉ … ⌈(warm-up + d)·r⌉ − 1.
                let first = (options.warmup.as_secs_f64() * r).ceil();
                let end = ((options.warmup + d).as_secs_f64() * r).ceil();
                ((end - first) as u64).saturating_sub(s.sent)
            }
            _ => 0,
        },
        warmup_sent: s.warmup_sent,
        warmup_errors: s.warmup_errors,
        server_error: server.as_ref().err().cloned(),
        server: server.ok().flatten(),
    })
}

/// The open stream of a client: requests go in through `tx`, answers come out of `responses`.
struct Open {
    tx: mpsc::Sender<SceneRequest>,
    responses: Streaming<SceneResponse>,
    map_id: String,
}

async fn client(c: usize, channel: AuthChannel, shared: Arc<Shared>) {
    let o = &shared.options;
    let mut client = PredictorClient::new(channel).max_decoding_message_size(MAX_MESSAGE);
    let mut stream: Option<Open> = None;
    let mut refusals = 0u32;
    for k in 0u64.. {
        // Request `k` of client `c` is number `k·C + c` of the whole schedule.
        let seq = k * o.concurrency as u64 + c as u64;
        let due = o
            .rate
            .map(|r| shared.start + Duration::from_secs_f64(seq as f64 / r));
        if let Some(due) = due {
            tokio::time::sleep_until(due).await;
        }
        let at = due.unwrap_or_else(Instant::now);
        // A client behind its schedule stops at the end too (what it did not send is reported as
        // `behind_schedule`), so that an overloaded server cannot stretch the run.
        if shared
            .end
            .is_some_and(|end| at >= end || Instant::now() >= end)
        {
            break;
        }
        let measured = at >= shared.window_start;
        if let (true, Stop::Requests(n)) = (measured, o.stop) {
            if shared.tickets.fetch_add(1, Ordering::Relaxed) >= n {
                break;
            }
        }
        let request_id = format!("c{c}-{k}");
        let (from, outcome) = match o.mode {
            Mode::Unary => {
                let n = shared.sources.len();
                let source = &shared.sources[(seq % n as u64) as usize];
                let tick = (seq / n as u64) as usize;
                let request = source.request(tick, None, request_id.clone());
                let expected = &source.ticks[tick % source.ticks.len()].expected;
                let from = due.unwrap_or_else(Instant::now);
                (from, unary(&mut client, request, expected, &shared).await)
            }
            Mode::Stream => {
                let source = &shared.sources[c % shared.sources.len()];
                // Opening (PutMap + the call) is not part of a closed-loop tick's latency; an open-loop
                // tick waits for it, and the wait counts.
                let opened = match stream.take() {
                    Some(open) => Ok(open),
                    None => open(&mut client, source, o.timeout).await,
                };
                let from = due.unwrap_or_else(Instant::now);
                match opened {
                    Ok(mut open) => {
                        let tick = k as usize;
                        let request = source.request(tick, Some(&open.map_id), request_id.clone());
                        let expected = &source.ticks[tick % source.ticks.len()].expected;
                        let (outcome, keep) =
                            stream_tick(&mut open, request, expected, &shared).await;
                        if keep {
                            stream = Some(open);
                        }
                        (from, outcome)
                    }
                    Err(f) => (from, Err(f)),
                }
            }
        };
        let unavailable = matches!(&outcome, Err(f) if f.category == code_label(Code::Unavailable));
        let refused =
            matches!(&outcome, Err(f) if f.category == code_label(Code::ResourceExhausted));
        shared.record(measured, from, outcome);
        refusals = if refused { refusals + 1 } else { 0 };
        if o.rate.is_none() {
            if unavailable {
                tokio::time::sleep(UNAVAILABLE_PAUSE).await;
            } else if refused && !o.backoff.initial.is_zero() {
                tokio::time::sleep(o.backoff.pause(refusals)).await;
            }
        }
    }
}

async fn unary(
    client: &mut Client,
    request: SceneRequest,
    expected: &[String],
    shared: &Shared,
) -> Outcome {
    let limit = shared.options.timeout;
    let id = request.request_id.clone();
    let mut call = tonic::Request::new(request);
    call.set_timeout(limit);
    match tokio::time::timeout(limit, client.predict_one(call)).await {
        Err(_) => Err(Failure::timeout(limit)),
        Ok(Err(status)) => Err(Failure::status(&status)),
        Ok(Ok(r)) => check::response(r.get_ref(), &id, expected, shared.shape)
            .map(|agents| (agents, r.get_ref().timings))
            .map_err(Failure::invalid),
    }
}

/// `PutMap` the source's map, then open a `Predict` stream that refers to it.
async fn open(client: &mut Client, source: &Source, limit: Duration) -> Result<Open, Failure> {
    let mut put = tonic::Request::new(pb::PutMapRequest {
        map: Some(source.map.clone()),
    });
    put.set_timeout(limit);
    let map_id = match tokio::time::timeout(limit, client.put_map(put)).await {
        Err(_) => return Err(Failure::timeout(limit)),
        Ok(Err(status)) => return Err(Failure::status(&status)),
        Ok(Ok(r)) => r.into_inner().map_id,
    };
    // One request in flight: the client waits for each tick's answer, as a lock-step simulator does.
    let (tx, rx) = mpsc::channel(1);
    let responses = match tokio::time::timeout(limit, client.predict(ReceiverStream::new(rx))).await
    {
        Err(_) => return Err(Failure::timeout(limit)),
        Ok(Err(status)) => return Err(Failure::status(&status)),
        Ok(Ok(r)) => r.into_inner(),
    };
    Ok(Open {
        tx,
        responses,
        map_id,
    })
}

/// Sends one tick and waits for its answer. The second value says whether the stream can go on:
/// after a broken stream or a missing answer it is dropped and the next tick opens a new one.
async fn stream_tick(
    open: &mut Open,
    request: SceneRequest,
    expected: &[String],
    shared: &Shared,
) -> (Outcome, bool) {
    let limit = shared.options.timeout;
    let id = request.request_id.clone();
    let answer = async {
        if open.tx.send(request).await.is_err() {
            return Err(Failure::code(
                Code::Unavailable,
                "the stream closed before the tick was sent",
            ));
        }
        match open.responses.message().await {
            Ok(Some(r)) => Ok(r),
            Ok(None) => Err(Failure::code(
                Code::Unavailable,
                "the server ended the stream",
            )),
            Err(status) => Err(Failure::status(&status)),
        }
    };
    match tokio::time::timeout(limit, answer).await {
        Err(_) => (Err(Failure::timeout(limit)), false),
        Ok(Err(f)) => (Err(f), false),
        Ok(Ok(r)) => match &r.error {
            Some(e) => {
                // In-band: the stream goes on, except that a forgotten map must be sent again.
                let code = Code::from_i32(e.code);
                (
                    Err(Failure::code(code, e.message.clone())),
                    code != Code::NotFound,
                )
            }
            None => (
                check::response(&r, &id, expected, shared.shape)
                    .map(|agents| (agents, r.timings))
                    .map_err(Failure::invalid),
                true,
            ),
        },
    }
}

/// The progress bar of a run: hidden unless asked for (and stderr is a terminal).
fn progress_bar(o: &Options) -> ProgressBar {
    if !o.progress {
        return ProgressBar::hidden();
    }
    let (len, template) = match o.stop {
        Stop::Duration(d) => (
            (o.warmup + d).as_millis() as u64,
            "[{elapsed_precise}] {bar:30} {msg}",
        ),
        Stop::Requests(n) => (n, "[{elapsed_precise}] {bar:30} {pos}/{len} {msg}"),
    };
    let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

/// Updates `bar` with the live throughput, p50 and errors, twice a second, until aborted.
async fn progress(shared: Arc<Shared>, bar: ProgressBar) {
    let mut last = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tick.tick().await;
        let now = Instant::now();
        let dt = now.saturating_duration_since(last).as_secs_f64().max(1e-3);
        last = now;
        let mut s = shared.stats();
        let phase = if now < shared.window_start {
            "warm-up  "
        } else {
            ""
        };
        let p50 = if s.recent.is_empty() {
            "-".to_string()
        } else {
            format!("{:.1} ms", s.recent.value_at_quantile(0.5) as f64 / 1e3)
        };
        bar.set_message(format!(
            "{phase}{:.1} scenes/s  p50 {p50}  errors {}",
            s.recent_ok as f64 / dt,
            s.warmup_errors + s.errors.values().sum::<u64>()
        ));
        bar.set_position(match shared.options.stop {
            Stop::Duration(_) => now.saturating_duration_since(shared.start).as_millis() as u64,
            Stop::Requests(_) => s.sent,
        });
        s.recent.reset();
        s.recent_ok = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_its_ceiling_and_draws_below_it() {
        let b = Backoff::default();
        let ms = |n| b.ceiling(n).as_millis();
        assert_eq!(
            [ms(1), ms(2), ms(3), ms(6), ms(7), ms(100)],
            [100, 200, 400, 3200, 5000, 5000]
        );
        for n in 1..10 {
            assert!(b.pause(n) <= b.ceiling(n));
        }
    }

    #[test]
    fn the_tail_is_the_answers_at_or_above_the_p99_with_their_server_timings() {
        let mut latency = Histogram::<u64>::new_with_bounds(1, 3_600_000_000, 3).unwrap();
        let mut timed = Vec::new();
        for ms in 1..=200u64 {
            let us = ms * 1000;
            latency.saturating_record(us);
            let t = pb::Timings {
                total_seconds: ms as f64 / 1e3,
                prepare_seconds: 0.001,
                queue_seconds: if ms > 190 { 0.1 } else { 0.0 },
                model_seconds: 0.02,
                batch_scenes: if ms > 190 { 3 } else { 1 },
                batch_agents: 40,
                map_cache_hit: true,
            };
            timed.push((us, t));
        }
        let t = tail(&latency, &timed).unwrap();
        // The p99 of 200 answers is the 198th (198 ms): it and the two above it.
        assert_eq!(t.count, 3, "{t:?}");
        assert!((t.latency_ms - 199.0).abs() < 1e-9, "{t:?}");
        assert!((t.queue_ms - 100.0).abs() < 1e-9 && (t.batch_scenes - 3.0).abs() < 1e-9);
        assert!((t.prepare_ms - 1.0).abs() < 1e-9 && (t.model_ms - 20.0).abs() < 1e-9);
        assert_eq!(tail(&Histogram::new(3).unwrap(), &[]), None);
    }

    #[test]
    fn addresses_get_a_scheme_and_the_metrics_url_the_same_host() {
        assert_eq!(endpoint_uri("127.0.0.1:50051"), "http://127.0.0.1:50051");
        assert_eq!(endpoint_uri("http://lanet:50051"), "http://lanet:50051");
        for (addr, url) in [
            ("127.0.0.1:50051", "http://127.0.0.1:9090/metrics"),
            ("http://lanet:50051", "http://lanet:9090/metrics"),
            ("http://[::1]:50051/", "http://[::1]:9090/metrics"),
            ("0.0.0.0:50051", "http://127.0.0.1:9090/metrics"),
        ] {
            assert_eq!(default_metrics_url(addr), url, "{addr}");
        }
    }

    #[test]
    fn error_examples_keep_the_first_line_only() {
        assert_eq!(
            example("the model failed: x\n   0: bt"),
            "the model failed: x"
        );
        let long = "é".repeat(400);
        assert_eq!(example(&long).chars().count(), 301);
    }
}
