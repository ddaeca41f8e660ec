//! A training run on disk: `<run>/config.json` (the model configuration, loadable by
//! [`Config::load`](crate::model::Config::load)), `train.json` (the whole [`TrainConfig`]),
//! `metrics.jsonl` (one JSON object per step and per validation), `checkpoints/step-NNNNNNN/` and
//! finally `model.safetensors` — so a finished run folder is a model folder.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::data::{av2_set, synthetic_set, BatchMaker, Prefetch};
use super::trainer::{StepStats, Trainer};
use crate::eval::evaluate::{model_forecasts, Evaluator, Method, Report};
use crate::scene::Scene;

/// Checkpoints kept on disk (older ones are deleted).
const KEEP_CHECKPOINTS: usize = 3;
/// Batches the data thread builds ahead.
const PREFETCH: usize = 2;

/// What the run reports while it goes.
pub enum Event<'a> {
    Step(&'a StepStats),
    /// `real`: on the AV2 validation split (else the synthetic held-out set).
    Validation {
        step: usize,
        real: bool,
        report: &'a Report,
    },
    Checkpoint(&'a Path),
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum LogLine<'a> {
    Step(&'a StepStats),
    Validation {
        step: usize,
        report: &'a Report,
    },
    /// On the AV2 validation split (`val_av2`).
    ValidationAv2 {
        step: usize,
        report: &'a Report,
    },
}

/// Scores the model alone on held-out scenes (evaluation mode: CAIP prunes).
pub fn validate(trainer: &Trainer, scenes: &[Scene]) -> anyhow::Result<Report> {
    let model = trainer.eval_model()?;
    let mut ev = Evaluator::new(&[Method::Model], model.config().num_modes);
    for scene in scenes {
        let t0 = std::time::Instant::now();
        let (f, caip) = model_forecasts(&model, scene)?;
        ev.record_model_run(caip, t0.elapsed().as_secs_f64());
        ev.add_scene(scene, Some(&f));
    }
    Ok(ev.report())
}

/// The checkpoint folder of `step`.
pub fn checkpoint_dir(run: &Path, step: usize) -> PathBuf {
    run.join("checkpoints").join(format!("step-{step:07}"))
}

/// The newest checkpoint under `<run>/checkpoints`, if any.
pub fn latest_checkpoint(run: &Path) -> anyhow::Result<Option<PathBuf>> {
    Ok(checkpoints(run)?.pop())
}

fn checkpoints(run: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let dir = run.join("checkpoints");
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("{}: cannot list", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.join("state.json").is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("step-"))
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Trains until the configured step count, writing the run folder. `trainer` may come from
/// [`Trainer::new`] (fresh: the folder is initialised) or [`Trainer::resume`] (continues in place).
/// Returns the final validation report.
pub fn run(
    trainer: &mut Trainer,
    run_dir: &Path,
    mut on_event: impl FnMut(Event),
) -> anyhow::Result<Report> {
    let cfg = trainer.config().clone();
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("{}: cannot create the run folder", run_dir.display()))?;
    cfg.model.save(&run_dir.join("config.json"))?;
    let train_json = run_dir.join("train.json");
    std::fs::write(&train_json, serde_json::to_string_pretty(&cfg)?)
        .with_context(|| format!("{}: cannot write", train_json.display()))?;
    let log_path = run_dir.join("metrics.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("{}: cannot open", log_path.display()))?;
    let mut write_log = |line: &LogLine| -> anyhow::Result<()> {
        writeln!(log, "{}", serde_json::to_string(line)?)
            .with_context(|| format!("{}: cannot write", log_path.display()))
    };

    let val_scenes = synthetic_set(cfg.val_seed, cfg.val_count);
    let val_real = cfg.val_av2.as_deref().map(av2_set).transpose()?;
    let total = cfg.optim.total_steps;
    let start = trainer.step_count();
    let maker = BatchMaker::new(&cfg.data, &cfg.model, cfg.batch_size)?;
    let data = Prefetch::spawn(maker, start, total, PREFETCH);
    let mut last_report = None;
    for step in start..total {
        let batch = data.next_batch()?;
        debug_assert_eq!(batch.step, step);
        let stats = trainer.step(&batch.batch)?;
        write_log(&LogLine::Step(&stats))?;
        on_event(Event::Step(&stats));
        let done = step + 1;
        let last = done == total;
        if cfg.val_count > 0 && ((cfg.val_every > 0 && done % cfg.val_every == 0) || last) {
            let report = validate(trainer, &val_scenes)?;
            write_log(&LogLine::Validation {
                step: done,
                report: &report,
            })?;
            on_event(Event::Validation {
                step: done,
                real: false,
                report: &report,
            });
            last_report = Some(report);
        }
        let validate_real = (cfg.val_every > 0 && done % cfg.val_every == 0) || last;
        if let (Some(real), true) = (&val_real, validate_real) {
            let report = validate(trainer, real)?;
            write_log(&LogLine::ValidationAv2 {
                step: done,
                report: &report,
            })?;
            on_event(Event::Validation {
                step: done,
                real: true,
                report: &report,
            });
        }
        if (cfg.checkpoint_every > 0 && done % cfg.checkpoint_every == 0) || last {
            let dir = checkpoint_dir(run_dir, done);
            trainer.save_checkpoint(&dir)?;
            let all = checkpoints(run_dir)?;
            for old in all.iter().take(all.len().saturating_sub(KEEP_CHECKPOINTS)) {
                std::fs::remove_dir_all(old).with_context(|| {
                    format!("{}: cannot remove an old checkpoint", old.display())
                })?;
            }
            on_event(Event::Checkpoint(&dir));
        }
    }
    trainer.save_weights(&run_dir.join("model.safetensors"))?;
    match last_report {
        Some(r) => Ok(r),
        None => validate(trainer, &val_scenes),
    }
}
