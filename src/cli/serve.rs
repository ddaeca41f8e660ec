//! `lanet serve`: the gRPC prediction service (API: `proto/lanet/v1/`).

use std::path::{Path, PathBuf};

use lanet::model::{Config, Overrides};
use lanet::scene::synth::{self, SynthConfig};
use lanet::serve::backend::{Backend, Prepare, Work};
use lanet::serve::lanet_backend::{LanetBackend, LanetPrepare, LoadedModel};
use lanet::serve::telemetry::{init_tracing, LogFormat};
use lanet::serve::{ServeConfig, Server};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model folder: `config.json` and `model.safetensors` (a finished training run folder).
    /// Default: the shipped `models/lanet-small`; when that has no `model.safetensors` yet, the
    /// server starts with randomly initialised `small` weights and says so loudly. A folder given
    /// here (or in LANET_MODEL) must load.
    #[arg(long, env = "LANET_MODEL")]
    model: Option<PathBuf>,
    /// Replace the model's learned CAIP thresholds θ by this value (to measure what pruning buys;
    /// a large value such as 2 keeps every edge).
    #[arg(long, env = "LANET_CAIP_THETA")]
    caip_theta: Option<f32>,
    /// Log lines as text or as JSON objects (one per line); the level comes from RUST_LOG.
    #[arg(long, env = "LANET_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    #[command(flatten)]
    config: ServeConfig,
}

/// The shipped model, served when no `--model` is given.
const DEFAULT_MODEL: &str = "models/lanet-small";

fn load(dir: &Path, caip_theta: Option<f32>) -> anyhow::Result<LoadedModel> {
    LoadedModel::open(dir, &Overrides { caip_theta })
}

/// One forward on a synthetic scene before the server accepts requests. A process's first forward
/// pays for the first touch of every activation page (kernel page faults and zeroing: 0.14–0.66 s
/// for the shipped model on this project's VMs against ≈ 0.1 s warm, BENCHMARKS.md §1); without
/// this the first client would.
fn warm_up(prepare: &LanetPrepare, backend: &mut LanetBackend) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let scene = synth::generate(0, &SynthConfig::default());
    let targets: Vec<usize> = (0..scene.agents.len())
        .filter(|&i| scene.agents[i].current().is_some())
        .collect();
    let input = prepare.prepare(&scene, &targets)?;
    backend
        .forecast(&[Work {
            input,
            cached_map: None,
        }])
        .map_err(|e| e.context("warm-up forward on a synthetic scene failed"))?;
    tracing::info!(
        agents = scene.agents.len(),
        ms = started.elapsed().as_millis() as u64,
        "warm-up forward done"
    );
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    init_tracing(args.log_format);
    args.config.check()?;
    // Each connection holds a descriptor: the soft limit (often 1,024) would cap the server far
    // below what the hard limit allows.
    match lanet::serve::listener::raise_fd_limit() {
        Ok(limit) => tracing::info!(open_files = limit, "open-file limit"),
        Err(e) => tracing::warn!(error = %e, "cannot raise the open-file limit"),
    }
    // candle's matmul and the model's kernels read their thread count from RAYON_NUM_THREADS at
    // every op: each worker's forward gets `--threads` threads on its own rayon pool. candle's
    // elementwise ops stay on the calling worker thread (CANDLE_NUM_THREADS = 1, as `main` sets
    // it): candle's one shared pool for them would spin beside every worker's pool. Unset, every
    // matmul would also re-read /proc/cpuinfo (ARCHITECTURE.md, engineering notes). Set before any
    // thread starts.
    let threads = args.config.threads_per_worker.to_string();
    if let Some(given) = std::env::var_os("RAYON_NUM_THREADS").filter(|v| *v != *threads) {
        tracing::warn!(
            RAYON_NUM_THREADS = %given.to_string_lossy(),
            threads = %threads,
            "RAYON_NUM_THREADS is replaced by --threads (LANET_THREADS) in lanet serve"
        );
    }
    std::env::set_var("RAYON_NUM_THREADS", &threads);
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    let loaded = match &args.model {
        Some(dir) => load(dir, args.caip_theta)?,
        None if Path::new(DEFAULT_MODEL).join("model.safetensors").exists() => {
            load(Path::new(DEFAULT_MODEL), args.caip_theta)?
        }
        None => {
            tracing::warn!(
                "MODEL NOT FOUND: {DEFAULT_MODEL}/model.safetensors does not exist; serving RANDOMLY \
                 INITIALISED `small` weights, whose forecasts are meaningless. Pass --model DIR (or \
                 LANET_MODEL) with config.json and model.safetensors."
            );
            LoadedModel::random(&Config::small(), "small", 0)?
        }
    };
    tracing::info!(
        model = %loaded.info.model_id,
        parameters = loaded.info.parameter_count,
        "model loaded"
    );
    let (prepare, mut backend, info) = loaded.into_parts();
    // The map's share of graph building is kept for as many maps as their encodings.
    let prepare = prepare.with_map_graphs(args.config.map_cache_capacity as usize);
    warm_up(&prepare, &mut backend)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let server = Server::start(&args.config, prepare, backend, info).await?;
        server.run_until_signal().await
    })
}
