//! The load test's result: what the clients saw, what the server says, as text and as JSON.

use std::collections::BTreeMap;
use std::fmt;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use super::prom::ServerView;

/// Latency percentiles of the successful requests of the measured window, in milliseconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    pub count: u64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Latency {
    /// From a histogram of microseconds.
    pub fn from_micros(h: &Histogram<u64>) -> Latency {
        let ms = |us: u64| us as f64 / 1e3;
        if h.is_empty() {
            return Latency::default();
        }
        Latency {
            count: h.len(),
            mean: h.mean() / 1e3,
            p50: ms(h.value_at_quantile(0.5)),
            p90: ms(h.value_at_quantile(0.9)),
            p99: ms(h.value_at_quantile(0.99)),
            p999: ms(h.value_at_quantile(0.999)),
            max: ms(h.max()),
        }
    }
}

/// What the slowest answers were made of: the means of the server's own timings
/// (`SceneResponse.timings`) over the answers at or above the client-side p99.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tail {
    /// Answers in the tail (those with timings).
    pub count: u64,
    /// Their client-side latency, mean.
    pub latency_ms: f64,
    /// Their server-side arrival to answer, decoding and graph building, queue wait, forward.
    pub server_ms: f64,
    pub prepare_ms: f64,
    pub queue_ms: f64,
    pub model_ms: f64,
    /// The batches they ran in.
    pub batch_scenes: f64,
    pub batch_agents: f64,
}

/// The model the server reported (`GetModelInfo`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Model {
    pub model_id: String,
    pub num_modes: u32,
    pub horizon_steps: u32,
}

/// Everything a run measured. Counts and latencies cover the measured window only (after warm-up);
/// `sent == ok + errors.values().sum()`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub addr: String,
    /// `unary` (PredictOne) or `stream` (Predict, ticks over one map per client).
    pub mode: String,
    pub concurrency: usize,
    /// Target send rate over all clients (scenes/s); `None`: closed loop.
    pub target_rate: Option<f64>,
    pub warmup_s: f64,
    pub scenes: usize,
    pub model: Model,
    /// From the start of the measured window to the last answer of a measured request (at least
    /// the window's duration).
    pub elapsed_s: f64,
    pub sent: u64,
    pub ok: u64,
    /// Failed requests by gRPC code (`RESOURCE_EXHAUSTED`, …) or `invalid_response`.
    pub errors: BTreeMap<String, u64>,
    /// The first message seen for each error category (its first line, at most 300 characters).
    pub error_examples: BTreeMap<String, String>,
    pub scenes_per_s: f64,
    pub agents_per_s: f64,
    /// Latency of successful requests: from the intended send time with `--rate` (so a server that
    /// falls behind is charged for the wait: no coordinated omission), from the send otherwise.
    pub latency_ms: Latency,
    /// The answers at or above the p99, broken down by the server's timings; `None` without any.
    pub tail: Option<Tail>,
    /// Open loop with a duration: requests due in the window that were not sent by its end,
    /// because the server fell behind the rate (their latency is in no percentile).
    pub behind_schedule: u64,
    /// Requests sent during the warm-up (not counted above), and how many of them failed.
    pub warmup_sent: u64,
    pub warmup_errors: u64,
    /// The server's view over the measured window, when its `/metrics` could be read.
    pub server: Option<ServerView>,
    /// Why there is no server view.
    pub server_error: Option<String>,
}

impl Report {
    pub fn error_count(&self) -> u64 {
        self.errors.values().sum()
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

fn opt(v: Option<f64>, unit: &str, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.digits$}{unit}"))
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let pacing = match self.target_rate {
            Some(r) if self.mode == "stream" => format!(
                "open loop at {r} scenes/s ({} Hz per client)",
                r / self.concurrency.max(1) as f64
            ),
            Some(r) => format!("open loop at {r} scenes/s"),
            None => "closed loop".to_string(),
        };
        let rpc = if self.mode == "stream" {
            "Predict streams"
        } else {
            "PredictOne"
        };
        writeln!(
            f,
            "{}: {rpc}, {} client{}, {pacing}, {} scene{}; {:.1} s measured after {:.1} s warm-up",
            self.addr,
            self.concurrency,
            plural(self.concurrency),
            self.scenes,
            plural(self.scenes),
            self.elapsed_s,
            self.warmup_s
        )?;
        writeln!(
            f,
            "model       {} (K = {}, {} steps)",
            self.model.model_id, self.model.num_modes, self.model.horizon_steps
        )?;
        writeln!(
            f,
            "requests    {} sent, {} ok, {} errors  (warm-up: {} sent, {} errors, not counted)",
            self.sent,
            self.ok,
            self.error_count(),
            self.warmup_sent,
            self.warmup_errors
        )?;
        if self.behind_schedule > 0 {
            writeln!(
                f,
                "            {} due requests not sent by the end: the server fell behind the rate",
                self.behind_schedule
            )?;
        }
        writeln!(
            f,
            "throughput  {:.2} scenes/s, {:.1} agents/s",
            self.scenes_per_s, self.agents_per_s
        )?;
        let l = &self.latency_ms;
        writeln!(
            f,
            "latency ms  p50 {:.1}  p90 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  (mean {:.1})",
            l.p50, l.p90, l.p99, l.p999, l.max, l.mean
        )?;
        if let Some(t) = &self.tail {
            writeln!(
                f,
                "slowest 1 % {} answers, mean {:.1} ms: server {:.1} = prepare {:.1} + queue {:.1} \
                 + forward {:.1} ms; batches of {:.2} scenes, {:.1} agents",
                t.count,
                t.latency_ms,
                t.server_ms,
                t.prepare_ms,
                t.queue_ms,
                t.model_ms,
                t.batch_scenes,
                t.batch_agents
            )?;
        }
        if self.errors.is_empty() {
            writeln!(f, "errors      none")?;
        } else {
            for (code, n) in &self.errors {
                let example = self.error_examples.get(code).map_or("", String::as_str);
                writeln!(f, "errors      {code}: {n}  (e.g. {example})")?;
            }
        }
        match (&self.server, &self.server_error) {
            (Some(s), _) => {
                writeln!(
                    f,
                    "server      (from {}, over the measured window)",
                    s.metrics_url
                )?;
                writeln!(
                    f,
                    "  batches   {}: mean {} scenes, {} agents",
                    s.batches,
                    opt(s.mean_batch_scenes, "", 2),
                    opt(s.mean_batch_agents, "", 1)
                )?;
                writeln!(
                    f,
                    "  per scene prepare {}, queue wait {}, end to end {}; forward {} per batch",
                    opt(s.mean_prepare_ms, " ms", 2),
                    opt(s.mean_queue_wait_ms, " ms", 2),
                    opt(s.mean_server_latency_ms, " ms", 2),
                    opt(s.mean_model_ms, " ms", 2)
                )?;
                match s.caip_pruned_fraction {
                    Some(p) => writeln!(
                        f,
                        "  CAIP      {:.1} % of interaction edges pruned",
                        p * 100.0
                    )?,
                    None => writeln!(
                        f,
                        "  CAIP      no edges counted (the model runs without CAIP)"
                    )?,
                }
                writeln!(
                    f,
                    "  map cache {} hit rate; {} scenes answered, {} dropped",
                    opt(s.map_cache_hit_rate.map(|p| p * 100.0), " %", 1),
                    s.scenes,
                    s.dropped
                )?;
            }
            (None, Some(e)) => writeln!(f, "server      metrics unavailable: {e}")?,
            (None, None) => writeln!(f, "server      metrics not read")?,
        }
        Ok(())
    }
}
