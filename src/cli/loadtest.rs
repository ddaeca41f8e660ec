//! `lanet loadtest`: drive a running `lanet serve` with recorded or synthetic scenes and report
//! throughput, latency percentiles, errors and the server's own view (`lanet::loadtest`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lanet::client::connect::Connect;
use lanet::duration::parse as parse_duration;
use lanet::loadtest::{self, workload, Mode, Options, Stop};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenes to send: request files (`*.pb`, from `lanet record`), AV2 scenario folders or
    /// `scenario_<id>.parquet` files, or folders of them. Repeatable.
    #[arg(long, value_name = "PATH")]
    scenes: Vec<PathBuf>,
    /// Also (or instead) send this many synthetic scenes, seeds `--seed`, `--seed + 1`, …. With
    /// neither `--scenes` nor `--synthetic`, 8 synthetic scenes are sent.
    #[arg(long, value_name = "N", default_value_t = 0)]
    synthetic: u64,
    /// First synthetic seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Concurrent clients, each with its own connection and one request in flight.
    #[arg(long, short = 'c', default_value_t = 1)]
    concurrency: usize,
    /// Open loop: send this many scenes per second over all clients, on a fixed schedule (latency is
    /// measured from each scene's due time). Default: closed loop (unary) or `--tick-hz` (stream).
    #[arg(long, value_name = "SCENES_PER_S")]
    rate: Option<f64>,
    /// Stream mode: one `Predict` stream per client, the client's map sent once (`PutMap`), then
    /// ticks that advance its agents in time, like a simulator. Default: unary `PredictOne` calls.
    #[arg(long)]
    stream: bool,
    /// Stream mode: ticks per second per client (0: closed loop, each tick right after the last
    /// answer). Default 10, unless `--rate` is given.
    #[arg(long, value_name = "HZ", conflicts_with = "rate", requires = "stream")]
    tick_hz: Option<f64>,
    /// How long to measure after the warm-up (`30s`, `2m`, `500ms`).
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "30s", conflicts_with = "requests")]
    duration: Duration,
    /// Measure this many requests (after the warm-up) instead of a duration.
    #[arg(long, value_name = "N")]
    requests: Option<u64>,
    /// Send, but leave out of the report, for this long first.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "5s")]
    warmup: Duration,
    /// Deadline of each request.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "30s")]
    timeout: Duration,
    /// Closed loop: after RESOURCE_EXHAUSTED (the server is overloaded) wait a random time up to
    /// this before the next request, doubling the ceiling with every refusal in a row up to
    /// `--max-backoff` (gRPC's retry backoff, full jitter); `0s`: retry at once.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "100ms")]
    backoff: Duration,
    /// The most a refused client waits (see `--backoff`).
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "5s")]
    max_backoff: Duration,
    /// How long to wait for each connection.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, default_value = "5s")]
    connect_timeout: Duration,
    /// The server's Prometheus endpoint. Default: port 9090 of the `--addr` host.
    #[arg(long, value_name = "URL")]
    metrics_url: Option<String>,
    /// Do not read the server's `/metrics` (no server view in the report).
    #[arg(long, conflicts_with = "metrics_url")]
    no_metrics: bool,
    /// Print the report as JSON instead of text.
    #[arg(long)]
    json: bool,
    /// Also write the report as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json_out: Option<PathBuf>,
    #[command(flatten)]
    connect: Connect,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.scenes.is_empty() && args.synthetic == 0 {
        eprintln!(
            "no --scenes or --synthetic given: sending {} synthetic scenes (seeds {}..)",
            workload::DEFAULT_SYNTHETIC,
            args.seed
        );
    }
    let sources = workload::select(&args.scenes, args.synthetic, args.seed)?;
    let rate = match (args.stream, args.rate, args.tick_hz) {
        (_, Some(r), _) => Some(r),
        (true, None, hz) => {
            let hz = hz.unwrap_or(10.0);
            if !(hz.is_finite() && hz >= 0.0) {
                anyhow::bail!("--tick-hz: {hz} is not a rate (0 for closed loop)");
            }
            (hz > 0.0).then_some(hz * args.concurrency as f64)
        }
        (false, None, _) => None,
    };
    let options = Options {
        metrics_url: if args.no_metrics {
            None
        } else {
            Some(
                args.metrics_url
                    .clone()
                    .unwrap_or_else(|| loadtest::default_metrics_url(&args.connect.addr)),
            )
        },
        addr: args.connect.addr,
        concurrency: args.concurrency,
        rate,
        mode: if args.stream {
            Mode::Stream
        } else {
            Mode::Unary
        },
        stop: match args.requests {
            Some(n) => Stop::Requests(n),
            None => Stop::Duration(args.duration),
        },
        warmup: args.warmup,
        timeout: args.timeout,
        connect_timeout: args.connect_timeout,
        progress: true,
        security: args.connect.security,
        backoff: loadtest::Backoff {
            initial: args.backoff,
            max: args.max_backoff,
        },
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let report = runtime.block_on(loadtest::run(&options, sources))?;
    let json = serde_json::to_string_pretty(&report)? + "\n";
    if args.json {
        print!("{json}");
    } else {
        print!("{report}");
    }
    if let Some(path) = &args.json_out {
        std::fs::write(path, json)
            .with_context(|| format!("{}: cannot write the report", path.display()))?;
    }
    if report.sent > 0 && report.ok == 0 {
        anyhow::bail!("every measured request failed");
    }
    Ok(())
}
