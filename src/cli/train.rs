//! `lanet train`: train a model on the synthetic world (generated on the fly) or on an AV2 split.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use lanet::model::loss::{ClsLoss, ClsStep};
use lanet::model::Config;
use lanet::train::run::{self, Event};
use lanet::train::{DataSource, OptimConfig, TrainConfig, Trainer};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run folder (config.json, train.json, metrics.jsonl, checkpoints/, model.safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Model preset: `small`, `paper` or `qcnet` (ignored with --model-config).
    #[arg(long, default_value = "small")]
    preset: String,
    /// A model configuration JSON (as written to config.json) instead of a preset.
    #[arg(long)]
    model_config: Option<PathBuf>,
    /// Dropout override. Default 0: data is generated fresh every step (nothing to over-fit), and
    /// candle's CPU dropout cannot be seeded, so any dropout makes the run non-reproducible.
    #[arg(long, default_value_t = 0.0)]
    dropout: f32,
    /// Training data, repeatable: `synthetic`, `synthetic:SEED` (training seeds SEED + step·batch …)
    /// or `av2:<root>/<split>`, each optionally `@WEIGHT` (its share of the scenes when several are
    /// given). Synthetic scenes go through a faulty tracker (wrong, stale or zero headings, noisy
    /// velocities, gaps) and AV2 scenarios are cut into time-shifted windows, unless --plain-data.
    #[arg(long, default_value = "synthetic:0")]
    data: Vec<String>,
    /// Synthetic scenes as the world's own tracker reports them and AV2 scenarios as recorded.
    #[arg(long)]
    plain_data: bool,
    /// Multiplies the share of synthetic tracks that get each tracker fault (1: shaped after real
    /// AV2 scenes; more teaches harder not to trust a reported heading).
    #[arg(long, default_value_t = 1.0)]
    fault_scale: f64,
    /// Start from the weights of this model folder (fine-tuning); its config.json is the model
    /// configuration unless --model-config is given (which must then be the same).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Also validate on the scenarios with a future of this AV2 split folder.
    #[arg(long)]
    val_av2: Option<PathBuf>,
    /// Where the mode probabilities are trained: `last` (QCNet: the last future step, no signal from
    /// an agent not observed there) or `last-observed` (each agent's last observed future step).
    #[arg(long, default_value = "last", value_parser = parse_cls_at)]
    cls_at: ClsStep,
    /// What teaches the mode probabilities: `mixture-nll` (QCNet) or `soft-nearest` (cross-entropy
    /// against softmax(−distance / 1 m) of each mode's distance to the truth, after HiVT).
    #[arg(long, default_value = "mixture-nll", value_parser = parse_cls_loss)]
    cls_loss: ClsLoss,
    /// Optimisation steps.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Scenes per step.
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// Peak learning rate (QCNet: 5e-4 at batch 32).
    #[arg(long, default_value_t = 5e-4)]
    lr: f64,
    /// Final learning rate of the cosine schedule.
    #[arg(long, default_value_t = 0.0)]
    min_lr: f64,
    /// Weight decay of Linear/GRU weights (QCNet: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    /// Linear warm-up steps of the learning rate.
    #[arg(long, value_name = "STEPS", alias = "warmup", default_value_t = 50)]
    warmup_steps: usize,
    /// Gradient clipping by global norm (0: off).
    #[arg(long, default_value_t = 5.0)]
    clip: f64,
    /// Seed of the parameter initialisation.
    #[arg(long, default_value_t = 2023)]
    seed: u64,
    /// Held-out synthetic validation scenes, seeds `--val-seed`, `--val-seed + 1`, ….
    #[arg(long, value_name = "N", alias = "val-count", default_value_t = 32)]
    val_synthetic: usize,
    /// First synthetic validation seed.
    #[arg(long, default_value_t = 1_000_000_000)]
    val_seed: u64,
    /// Validate every N steps (and at the end).
    #[arg(long, default_value_t = 200)]
    val_every: usize,
    /// Checkpoint every N steps (and at the end).
    #[arg(long, default_value_t = 100)]
    checkpoint_every: usize,
    /// Resume from a checkpoint folder, or from the newest checkpoint of a run folder. The run's own
    /// settings (train.json) are used; the other flags are ignored except --out.
    #[arg(long)]
    resume: Option<PathBuf>,
    #[command(flatten)]
    threads: super::args::Threads,
}

fn model_config(args: &Args) -> anyhow::Result<Config> {
    let mut cfg = match (&args.model_config, &args.init) {
        (Some(p), _) => Config::load(p)?,
        (None, Some(dir)) => Config::load(&dir.join("config.json"))?,
        (None, None) => match args.preset.as_str() {
            "small" => Config::small(),
            "paper" => Config::paper(),
            "qcnet" => Config::qcnet(),
            other => anyhow::bail!("--preset {other:?}: expected small, paper or qcnet"),
        },
    };
    cfg.dropout = args.dropout;
    cfg.validate()?;
    Ok(cfg)
}

fn parse_cls_at(s: &str) -> Result<ClsStep, String> {
    match s {
        "last" => Ok(ClsStep::Last),
        "last-observed" => Ok(ClsStep::LastObserved),
        other => Err(format!("{other:?}: expected `last` or `last-observed`")),
    }
}

fn parse_cls_loss(s: &str) -> Result<ClsLoss, String> {
    match s {
        "mixture-nll" => Ok(ClsLoss::MixtureNll),
        "soft-nearest" => Ok(ClsLoss::SoftNearest),
        other => Err(format!(
            "{other:?}: expected `mixture-nll` or `soft-nearest`"
        )),
    }
}

fn resume_dir(path: &Path) -> anyhow::Result<PathBuf> {
    if path.join("state.json").is_file() {
        return Ok(path.to_path_buf());
    }
    run::latest_checkpoint(path)?.with_context(|| {
        format!(
            "{}: neither a checkpoint nor a run folder with checkpoints",
            path.display()
        )
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let threads = args.threads.set()?;
    let mut trainer = match &args.resume {
        Some(p) => {
            let dir = resume_dir(p)?;
            eprintln!("resuming from {}", dir.display());
            Trainer::resume(&dir)?
        }
        None => {
            let cfg = TrainConfig {
                model: model_config(&args)?,
                optim: OptimConfig {
                    lr: args.lr,
                    weight_decay: args.weight_decay,
                    beta1: 0.9,
                    beta2: 0.999,
                    eps: 1e-8,
                    warmup_steps: args.warmup_steps,
                    total_steps: args.steps,
                    min_lr: args.min_lr,
                    clip_norm: (args.clip > 0.0).then_some(args.clip),
                },
                batch_size: args.batch_size,
                init_seed: args.seed,
                data: DataSource::from_args(&args.data, args.plain_data)?
                    .with_fault_scale(args.fault_scale),
                val_seed: args.val_seed,
                val_count: args.val_synthetic,
                val_every: args.val_every,
                checkpoint_every: args.checkpoint_every,
                init_from: args.init.clone(),
                val_av2: args.val_av2.clone(),
                cls_at: args.cls_at,
                cls_loss: args.cls_loss,
            };
            Trainer::new(cfg)?
        }
    };
    let cfg = trainer.config().clone();
    let (decay, no_decay) = trainer.decay_groups();
    eprintln!(
        "training {} parameters ({decay} with weight decay, {no_decay} without) for {} steps of {} scenes on {threads} thread(s); run folder {}",
        trainer.num_parameters(),
        cfg.optim.total_steps,
        cfg.batch_size,
        args.out.display()
    );
    let start = trainer.step_count();
    let bar = ProgressBar::new(cfg.optim.total_steps as u64);
    bar.set_position(start as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .context("progress bar template")?,
    );
    // Without a terminal (nohup, CI) the bar is hidden: print a plain line every few steps instead.
    let plain = !std::io::stderr().is_terminal();
    let started = Instant::now();
    let mut scenes = 0usize;
    let report = run::run(&mut trainer, &args.out, |event| match event {
        Event::Step(s) => {
            scenes += s.scenes;
            let rate = scenes as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let caip = match (s.caip_sparsity, s.caip_mean_weight, s.caip_kept_fraction) {
                (Some(sp), Some(w), Some(k)) => format!(" caip {sp:.4} w̄ {w:.3} kept {k:.3}"),
                _ => String::new(),
            };
            let msg = format!(
                "loss {:.3} (prop {:.3} ref {:.3} cls {:.3}{caip}) lr {:.2e} |g| {:.2} {rate:.2} scenes/s",
                s.loss, s.reg_propose, s.reg_refine, s.cls, s.lr, s.grad_norm
            );
            bar.set_position(s.step as u64 + 1);
            if plain {
                if s.step % 10 == 0 || s.step + 1 == cfg.optim.total_steps {
                    eprintln!(
                        "step {}/{} {msg} ({:.2} s/step)",
                        s.step + 1,
                        cfg.optim.total_steps,
                        s.secs
                    );
                }
            } else {
                bar.set_message(msg);
            }
        }
        Event::Validation { step, real, report } => {
            let line = |scope| {
                report
                    .row(lanet::eval::evaluate::Method::Model, scope)
                    .map(|r| {
                        format!(
                            "minADE6 {:.3} minFDE6 {:.3} MR6 {:.3} b-minFDE6 {:.3} minFDE1 {:.3}",
                            r.k6.min_ade,
                            r.k6.min_fde,
                            r.k6.miss_rate,
                            r.k6.brier_min_fde,
                            r.k1.min_fde
                        )
                    })
                    .unwrap_or_default()
            };
            let kept = report
                .caip_kept_fraction
                .map(|k| format!(" CAIP kept {:.3}", k))
                .unwrap_or_default();
            let text = format!(
                "validation{} @ {step} ({} scenes): focal {} | scored {}{kept}",
                if real { " (AV2)" } else { "" },
                report.scenes,
                line(lanet::eval::evaluate::Scope::Focal),
                line(lanet::eval::evaluate::Scope::Scored)
            );
            // A hidden bar drops `println`: print plainly then.
            if plain {
                eprintln!("{text}");
            } else {
                bar.println(text);
            }
        }
        Event::Checkpoint(dir) => {
            if plain {
                eprintln!("checkpoint {}", dir.display());
            }
        }
    })?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let steps = cfg.optim.total_steps - start;
    eprintln!(
        "done: {steps} steps in {secs:.0} s ({:.3} steps/s, {:.2} scenes/s); weights {}",
        steps as f64 / secs.max(1e-9),
        scenes as f64 / secs.max(1e-9),
        args.out.join("model.safetensors").display()
    );
    print!("{}", report.table());
    Ok(())
}
