//! Subcommands of the `lanet` binary. Each lives in its own file (the flags they share in `args.rs`);
//! this one only parses and dispatches.

mod args;
mod bench;
mod eval;
mod health;
mod import;
mod inspect;
mod loadtest;
mod predict;
mod record;
mod render;
mod serve;
mod synth;
mod train;

use clap::{Parser, Subcommand};

/// LANet trajectory forecasting: where every road user in a driving scene goes in the next 6 seconds.
///
/// Scenes are Argoverse 2 scenarios (a folder holding `scenario_<id>.parquet` and
/// `log_map_archive_<id>.json`), from the AV2 dataset or from the built-in synthetic world.
#[derive(Debug, Parser)]
#[command(name = "lanet", version, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

impl Cli {
    /// Whether the command is `lanet serve` (a long-running process: its allocator returns memory).
    pub fn serves(&self) -> bool {
        matches!(self.command, Command::Serve(_))
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve forecasts over gRPC (Predict stream, PredictOne, PutMap, GetModelInfo, health,
    /// reflection) with Prometheus metrics.
    Serve(serve::Args),
    /// Ask a running server's grpc.health.v1 service whether it is SERVING (exit 0) or not (exit 1).
    Health(health::Args),
    /// Send scenario files to a running server and print the forecasts.
    Predict(predict::Args),
    /// Drive a running server with recorded or synthetic scenes; report throughput, latency
    /// percentiles, errors and the server's own view (batching, queue, CAIP, map cache).
    Loadtest(loadtest::Args),
    /// Convert AV2 or synthetic scenes into recorded request files (protobuf).
    Record(record::Args),
    /// Generate synthetic driving scenes and write them as AV2 scenario folders.
    Synth(synth::Args),
    /// Draw a scene and its forecasts (from `lanet predict --json` or a model) as PNG or SVG.
    Render(render::Args),
    /// Print a summary of scenes: agents by type and category, map elements by kind, points, relations.
    Inspect(inspect::Args),
    /// Train a model (synthetic world or an AV2 split) into a run folder.
    Train(train::Args),
    /// Score a model and the baselines (AV2 metrics) on synthetic or AV2 scenes.
    Eval(eval::Args),
    /// Time the forward pass per preset and per stage, with edge counts and CAIP pruning.
    Bench(bench::Args),
    /// Import weights trained elsewhere (an official QCNet checkpoint) into a model folder.
    Import(import::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    args::refuse_renamed_variables()?;
    match cli.command {
        Command::Serve(args) => serve::run(args),
        Command::Health(args) => health::run(args),
        Command::Predict(args) => predict::run(args),
        Command::Loadtest(args) => loadtest::run(args),
        Command::Record(args) => record::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Render(args) => render::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Import(args) => import::run(args),
    }
}
