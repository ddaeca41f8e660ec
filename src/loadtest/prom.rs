//! The server's own view of a load test: two scrapes of its Prometheus `/metrics` (before and after
//! the measured window) and what their difference says about batching, queueing, CAIP and the map
//! cache. A minimal HTTP/1.0 GET and text-format parser: counters and histogram `_sum` / `_count`
//! series are all it reads.

use std::time::Duration;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::serve::telemetry::names;

/// A scrape bigger than this is not a lanet server's `/metrics`.
const MAX_BODY: u64 = 64 << 20;

/// One sample line: `name{label="value",…} value [timestamp]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub name: String,
    pub labels: Vec<(String, String)>,
    pub value: f64,
}

/// A parsed exposition.
#[derive(Clone, Debug, Default)]
pub struct Scrape {
    pub samples: Vec<Sample>,
}

impl Scrape {
    /// Parses the Prometheus text format; comments and blank lines are skipped.
    pub fn parse(text: &str) -> anyhow::Result<Scrape> {
        let samples = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'))
            .map(|(i, l)| sample(l).with_context(|| format!("/metrics line {}: {l:?}", i + 1)))
            .collect::<anyhow::Result<_>>()?;
        Ok(Scrape { samples })
    }

    /// The sum of every series named `name` whose labels include all of `labels`.
    pub fn sum(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.samples
            .iter()
            .filter(|s| s.name == name)
            .filter(|s| {
                labels
                    .iter()
                    .all(|(k, v)| s.labels.iter().any(|(a, b)| a == k && b == v))
            })
            .map(|s| s.value)
            .sum()
    }
}

fn sample(line: &str) -> anyhow::Result<Sample> {
    let line = line.trim();
    let name_end = line
        .find(|c: char| c == '{' || c.is_whitespace())
        .context("no value")?;
    let name = &line[..name_end];
    let mut rest = &line[name_end..];
    let mut labels = Vec::new();
    if let Some(inner) = rest.strip_prefix('{') {
        let (parsed, after) = label_set(inner)?;
        labels = parsed;
        rest = after;
    }
    let value = rest.split_whitespace().next().context("no value")?;
    let value = match value {
        "+Inf" => f64::INFINITY,
        "-Inf" => f64::NEG_INFINITY,
        v => v.parse().with_context(|| format!("bad value {v:?}"))?,
    };
    Ok(Sample {
        name: name.to_string(),
        labels,
        value,
    })
}

/// Parses `k="v",…}` (label values may hold escaped quotes, commas and spaces); returns the labels
/// and the text after the closing brace.
fn label_set(mut text: &str) -> anyhow::Result<(Vec<(String, String)>, &str)> {
    let mut labels = Vec::new();
    loop {
        text = text.trim_start_matches([' ', ',']);
        if let Some(after) = text.strip_prefix('}') {
            return Ok((labels, after));
        }
        let (key, after) = text.split_once('=').context("label without '='")?;
        let mut chars = after
            .strip_prefix('"')
            .context("unquoted label value")?
            .char_indices();
        let mut value = String::new();
        let end = loop {
            match chars.next().context("unterminated label value")? {
                (i, '"') => break i,
                (_, '\\') => match chars.next().context("unterminated label value")?.1 {
                    'n' => value.push('\n'),
                    c => value.push(c),
                },
                (_, c) => value.push(c),
            }
        };
        labels.push((key.trim().to_string(), value));
        text = &after[1 + end + 1..];
    }
}

/// `GET url` (plain `http://host[:port]/path` only), the body of a 200 answer.
pub async fn get(url: &str, timeout: Duration) -> anyhow::Result<String> {
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("{url}: only http:// metrics URLs are supported"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let host_port = if authority
        .rsplit_once(':')
        .is_some_and(|(_, p)| p.parse::<u16>().is_ok())
    {
        authority.to_string()
    } else {
        format!("{authority}:80")
    };
    let fetch = async {
        let mut stream = tokio::net::TcpStream::connect(&host_port)
            .await
            .with_context(|| format!("cannot connect to {host_port}"))?;
        // HTTP/1.0: the answer ends where the connection does, never chunked.
        let request =
            format!("GET {path} HTTP/1.0\r\nHost: {authority}\r\nAccept: text/plain\r\n\r\n");
        stream.write_all(request.as_bytes()).await?;
        let mut raw = Vec::new();
        (&mut stream).take(MAX_BODY).read_to_end(&mut raw).await?;
        anyhow::Ok(raw)
    };
    let raw = tokio::time::timeout(timeout, fetch)
        .await
        .with_context(|| format!("{url}: no answer within {timeout:?}"))?
        .with_context(|| format!("GET {url}"))?;
    let text = String::from_utf8(raw).with_context(|| format!("{url}: the answer is not UTF-8"))?;
    let (head, body) = text
        .split_once("\r\n\r\n")
        .with_context(|| format!("{url}: not an HTTP answer"))?;
    let status = head.lines().next().unwrap_or_default();
    if status.split_whitespace().nth(1) != Some("200") {
        anyhow::bail!("{url}: answered {status:?}");
    }
    Ok(body.to_string())
}

/// What the server measured during the window, from the difference of two scrapes. Means are
/// `None` where the window held nothing to average.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ServerView {
    pub metrics_url: String,
    /// Scenes the server answered (every RPC and code).
    pub scenes: f64,
    /// Model batches run.
    pub batches: f64,
    /// Scenes and agents per batch.
    pub mean_batch_scenes: Option<f64>,
    pub mean_batch_agents: Option<f64>,
    /// Per scene: decoding + validation + graph building, and the wait in the queue.
    pub mean_prepare_ms: Option<f64>,
    pub mean_queue_wait_ms: Option<f64>,
    /// Per batch: the forward pass.
    pub mean_model_ms: Option<f64>,
    /// Per scene or unary call: arrival to answer, as the server measures it.
    pub mean_server_latency_ms: Option<f64>,
    /// CAIP: pruned / (kept + pruned) interaction edges; `None` when no edge was counted (CAIP off).
    pub caip_pruned_fraction: Option<f64>,
    /// Map-encoding cache: hits / (hits + misses).
    pub map_cache_hit_rate: Option<f64>,
    /// Scenes dropped before compute (deadline passed, client gone).
    pub dropped: f64,
}

impl ServerView {
    pub fn between(before: &Scrape, after: &Scrape, metrics_url: &str) -> ServerView {
        let delta = |name: &str| after.sum(name, &[]) - before.sum(name, &[]);
        let ratio = |num: f64, den: f64| (den > 0.0).then(|| num / den);
        let mean = |histogram: &str, scale: f64| {
            let sum = delta(&format!("{histogram}_sum"));
            let count = delta(&format!("{histogram}_count"));
            ratio(sum * scale, count)
        };
        let (kept, pruned) = (delta(names::CAIP_KEPT), delta(names::CAIP_PRUNED));
        let (hits, misses) = (delta(names::MAP_CACHE_HITS), delta(names::MAP_CACHE_MISSES));
        ServerView {
            metrics_url: metrics_url.to_string(),
            scenes: delta(names::SCENES),
            batches: delta(names::BATCHES),
            mean_batch_scenes: mean(names::BATCH_SCENES, 1.0),
            mean_batch_agents: mean(names::BATCH_AGENTS, 1.0),
            mean_prepare_ms: mean(names::PREPARE_SECONDS, 1e3),
            mean_queue_wait_ms: mean(names::QUEUE_SECONDS, 1e3),
            mean_model_ms: mean(names::MODEL_SECONDS, 1e3),
            mean_server_latency_ms: mean(names::REQUEST_SECONDS, 1e3),
            caip_pruned_fraction: ratio(pruned, kept + pruned),
            map_cache_hit_rate: ratio(hits, hits + misses),
            dropped: delta(names::DROPPED),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_format_parses_with_labels_escapes_and_timestamps() {
        let text = "# HELP x help\n# TYPE x counter\nx 3\n\
                    y{rpc=\"Predict\",code=\"OK\"} 2.5\n\
                    y{rpc=\"PredictOne\",code=\"OK\"} 1 1700000000\n\
                    z{msg=\"a \\\"quoted\\\" , } value\"} +Inf\n\n";
        let s = Scrape::parse(text).unwrap();
        assert_eq!(s.samples.len(), 4);
        assert_eq!(s.sum("x", &[]), 3.0);
        assert_eq!(s.sum("y", &[]), 3.5);
        assert_eq!(s.sum("y", &[("rpc", "Predict")]), 2.5);
        assert_eq!(s.sum("y", &[("rpc", "Nope")]), 0.0);
        assert_eq!(s.samples[3].labels[0].1, "a \"quoted\" , } value");
        assert_eq!(s.samples[3].value, f64::INFINITY);
        assert!(Scrape::parse("x{a=\"1\" 2").is_err());
        assert!(Scrape::parse("x two").is_err());
    }

    #[test]
    fn the_server_view_is_the_difference_of_two_scrapes() {
        let before = Scrape::parse(
            "lanet_batches_total 10\nlanet_batch_scenes_sum 20\nlanet_batch_scenes_count 10\n\
             lanet_map_cache_hits_total 5\nlanet_map_cache_misses_total 5\n",
        )
        .unwrap();
        let after = Scrape::parse(
            "lanet_batches_total 14\nlanet_batch_scenes_sum 32\nlanet_batch_scenes_count 14\n\
             lanet_map_cache_hits_total 11\nlanet_map_cache_misses_total 7\n\
             lanet_queue_duration_seconds_sum 0.5\nlanet_queue_duration_seconds_count 0\n",
        )
        .unwrap();
        let v = ServerView::between(&before, &after, "u");
        assert_eq!(v.batches, 4.0);
        assert_eq!(v.mean_batch_scenes, Some(3.0));
        assert_eq!(v.map_cache_hit_rate, Some(0.75));
        assert_eq!(v.mean_queue_wait_ms, None);
        assert_eq!(v.caip_pruned_fraction, None);
    }
}
