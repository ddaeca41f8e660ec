//! `lanet bench`: forward latency per preset and per stage, on the real AV2 fixtures and on an AV2-size
//! synthetic scene, with edge counts and CAIP kept/pruned edges. Presets get freshly initialised
//! weights (latency does not depend on their values, except through CAIP's pruning, which is
//! reported); a model folder is timed with its trained weights when it has them, so its CAIP prunes
//! what it learned to prune.
//!
//! It also counts the forward's matmul FLOPs (2·m·n·k of every matmul that goes through
//! `kernels::gemm`), in total and per stage (map encoder, agent encoder, decoder), and sets the
//! achieved rates against this CPU's matmul peak, measured at start-up at the same thread count.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use candle_core::Device;
use candle_nn::VarMap;
use lanet::graph::{Batch, SceneFeatures, SceneInputs, Targets};
use lanet::kernels::gemm;
use lanet::model::{weights, Config, LaNet, ModelDir, Overrides};
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::{av2, Limits, Scene};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Presets to time: qcnet (the spec's QCNet AV2 model, LANet additions off), paper, small, or a
    /// model folder holding a config.json and, optionally, its model.safetensors (e.g.
    /// models/lanet-small, the shipped model).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "qcnet,paper,small,models/lanet-small"
    )]
    presets: Vec<String>,
    /// Scenario folders to time besides the synthetic AV2-size scene.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "tests/data/av2/scenarios/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    )]
    scenes: Vec<PathBuf>,
    /// Timed runs per measurement (after one warm-up run).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Also time a batch of this many copies of each scene (0: skip).
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Replaces every learned CAIP threshold θ of a trained model folder (2 keeps every edge): to
    /// time what pruning saves, side by side with the learned θ.
    #[arg(long)]
    caip_theta: Option<f32>,
    #[command(flatten)]
    threads: super::args::Threads,
}

struct Case {
    name: String,
    scene: Scene,
}

/// The synthetic scene closest to AV2's size yardstick (≈ 50 agents) among the first seeds.
fn av2_size_scene() -> Scene {
    let config = SynthConfig::default();
    (0..200u64)
        .map(|seed| synth::generate(seed, &config))
        .min_by_key(|s| {
            s.agents.len().abs_diff(50) * 1000
                + 10_000usize.saturating_sub(s.map.num_points()) / 100
        })
        .expect("the seed range is not empty")
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The f32 matmul peak of this CPU at the current thread count, measured now (GFLOP/s): the best
/// of 30 products [2048, 512] · [512, 512] through the model's matmul (≈ 0.2 s at 2 threads).
/// Measured rather than quoted because the rate depends on the CPU (AVX2 or AVX-512, clock) and on
/// what else runs.
fn matmul_peak() -> anyhow::Result<f64> {
    let dev = Device::Cpu;
    let a = candle_core::Tensor::randn(0f32, 1.0, (2048, 512), &dev)?;
    let b = candle_core::Tensor::randn(0f32, 1.0, (512, 512), &dev)?;
    let mut best = f64::MAX;
    for _ in 0..30 {
        let t = Instant::now();
        gemm::matmul(&a, &b)?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    gemm::take_matmul_flops();
    Ok(2.0 * 2048.0 * 512.0 * 512.0 / best * 1e-9)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let threads = args.threads.set()?.to_string();
    let dev = Device::Cpu;
    let mut cases = Vec::new();
    for dir in &args.scenes {
        let mut scene = av2::read_scenario_dir(dir)?;
        scene
            .validate(&Limits::default())
            .with_context(|| format!("{}: invalid scene", dir.display()))?;
        cases.push(Case {
            name: format!("AV2 {}", &scene.scenario_id[..8]),
            scene,
        });
    }
    let mut synthetic = av2_size_scene();
    synthetic.validate(&Limits::default())?;
    cases.push(Case {
        name: "synthetic AV2-size".into(),
        scene: synthetic,
    });

    println!(
        "lanet bench — release build, RAYON_NUM_THREADS={threads}, median of {} runs",
        args.runs
    );
    println!(
        "% peak: the matmul rate against this CPU's matmul peak, measured beside each row (the \
         better of just before and just after its runs); per stage: that stage's matmul GFLOP \
         and their rate over its wall time"
    );
    println!(
        "{:<8} {:<20} {:>5} {:>5} {:>6} {:>7} {:>8} {:>8} {:>8} {:>8} {:>9} {:>17} {:>7} {:>8} {:>6}",
        "preset",
        "scene",
        "batch",
        "A",
        "P",
        "Q",
        "graph",
        "map",
        "agent",
        "decoder",
        "total",
        "CAIP kept/pruned",
        "GFLOP",
        "GFLOP/s",
        "%peak"
    );
    for preset in &args.presets {
        let (cfg, trained) = match preset.as_str() {
            "qcnet" => (Config::qcnet(), None),
            "paper" => (Config::paper(), None),
            "small" => (Config::small(), None),
            dir => {
                let dir = std::path::Path::new(dir);
                let cfg = Config::load(&dir.join("config.json")).with_context(|| {
                    format!("{dir:?} is neither a preset (qcnet, paper, small) nor a model folder")
                })?;
                let trained = dir.join("model.safetensors").exists().then_some(dir);
                (cfg, trained)
            }
        };
        let model = match trained {
            Some(dir) => {
                let overrides = Overrides {
                    caip_theta: args.caip_theta,
                };
                ModelDir::open(dir, &overrides)?.model
            }
            None if args.caip_theta.is_some() => {
                anyhow::bail!("--caip-theta applies to trained model folders, not to {preset:?}")
            }
            None => {
                let varmap = VarMap::new();
                weights::init(&cfg, &varmap, &dev, 2023)?;
                weights::detached(&cfg, &varmap, &dev)?
            }
        };
        for case in &cases {
            for batch in [1, args.batch].into_iter().filter(|&b| b > 0) {
                time_case(&model, &cfg, case, batch, args.runs, preset)?;
            }
        }
    }
    Ok(())
}

fn build(scene: &Scene, cfg: &Config) -> SceneInputs {
    let features = SceneFeatures::from_scene(scene, cfg.map_style);
    SceneInputs::build(features, &cfg.graph_config(Targets::CurrentObserved))
}

fn time_case(
    model: &LaNet,
    cfg: &Config,
    case: &Case,
    batch: usize,
    runs: usize,
    preset: &str,
) -> anyhow::Result<()> {
    // The peak beside the runs, not once at start-up: this project's 2-core VM runs at full rate
    // and at two thirds of it in phases of seconds, so one start-up measurement read 110–127
    // GFLOP/s in some processes (≈ 185 in others) and their stages then showed over 100 %
    // (BENCHMARKS.md §1m). Before and after, the better of the two, against the phase the runs
    // were in.
    let before = matmul_peak()?;
    let (mut graph, mut map, mut agent, mut dec, mut total) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut last = None;
    // Matmul FLOPs of the map encoder + forward, and per stage (the same every run).
    let (mut flops, mut map_flops, mut stage_flops) = (0u64, 0u64, (0u64, 0u64));
    for run in 0..=runs {
        let t0 = Instant::now();
        let scenes: Vec<SceneInputs> = (0..batch).map(|_| build(&case.scene, cfg)).collect();
        let inputs = Batch::collate(&scenes).inputs;
        gemm::take_matmul_flops();
        let t1 = Instant::now();
        let encoding = model.encode_map(&inputs)?;
        let t2 = Instant::now();
        map_flops = gemm::matmul_flops();
        let out = model.forward(&inputs, Some(&encoding))?;
        // Reading the outputs back forces every lazy op to finish inside the timed region.
        let _ = out.forecasts(&inputs)?;
        let t3 = Instant::now();
        flops = gemm::take_matmul_flops();
        stage_flops = (
            out.stage_times.agent_encoder_flops,
            out.stage_times.decoder_flops,
        );
        if run > 0 {
            graph.push(t1 - t0);
            map.push(t2 - t1);
            agent.push(out.stage_times.agent_encoder);
            dec.push(out.stage_times.decoder);
            total.push(t3 - t0);
        }
        last = Some((inputs, out.caip));
    }
    let Some((inputs, caip)) = last else {
        return Ok(());
    };
    let peak = before.max(matmul_peak()?);
    let f = &inputs.features;
    // Medians per column; the total is the median of whole runs (not the sum of the medians).
    let (g, m, a, d, t) = (
        median(graph),
        median(map),
        median(agent),
        median(dec),
        median(total),
    );
    // Both CAIP-scored edge sets (pl2a in the agent encoder, pl2m in the decoder) together.
    let scored: Vec<_> = [caip.pl2a, caip.pl2m].into_iter().flatten().collect();
    let pruned = if scored.is_empty() {
        "off".to_string()
    } else {
        let kept: usize = scored.iter().map(|c| c.kept).sum();
        let pruned: usize = scored.iter().map(|c| c.pruned).sum();
        format!("{kept}/{pruned}")
    };
    let gflop = flops as f64 * 1e-9;
    let rate = gflop / t.saturating_sub(g).as_secs_f64();
    let of_peak = format!("{:.0}", 100.0 * rate / peak);
    println!(
        "{:<8} {:<20} {:>5} {:>5} {:>6} {:>7} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>17} {:>7.2} {:>8.1} {:>6}",
        preset,
        case.name,
        batch,
        f.num_agents(),
        f.num_polygons(),
        f.num_points(),
        ms(g),
        ms(m),
        ms(a),
        ms(d),
        ms(t),
        pruned,
        gflop,
        rate,
        of_peak
    );
    let stage = |name: &str, flops: u64, time: Duration| {
        let (gflop, s) = (flops as f64 * 1e-9, time.as_secs_f64());
        format!(
            "{name} {gflop:.2} GFLOP {:.0} % peak",
            100.0 * gflop / s.max(1e-9) / peak
        )
    };
    println!(
        "         per stage (matmul peak {peak:.1} GFLOP/s): {} | {} | {}",
        stage("map", map_flops, m),
        stage("agent", stage_flops.0, a),
        stage("decoder", stage_flops.1, d)
    );
    if batch == 1 {
        println!(
            "         edges: pt2pl {} pl2pl {} pt2pt {} t2t {} pl2a {} a2a {} t2m {} pl2m {} a2m {} (targets {})",
            inputs.map.pt2pl.len(),
            inputs.map.pl2pl.len(),
            inputs.map.pt2pt.len(),
            inputs.t2t.len(),
            inputs.pl2a.len(),
            inputs.a2a.len(),
            inputs.t2m.len(),
            inputs.pl2m.len(),
            inputs.a2m.len(),
            inputs.targets.len()
        );
    }
    Ok(())
}
