//! One training run: the model's parameters in a `VarMap`, the optimiser, the step function (forward,
//! QCNet loss + CAIP sparsity, backward, clipped AdamW update) and resumable checkpoints.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::data::DataSource;
use super::optim::{AdamW, OptimConfig};
use crate::graph::Batch;
use crate::model::loss::{qcnet_loss, ClsLoss, ClsStep, Targets};
use crate::model::{weights, Config, LaNet};

/// Everything that defines a run (saved as `train.json` in the run folder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: Config,
    pub optim: OptimConfig,
    /// Scenes per step.
    pub batch_size: usize,
    /// Seed of the parameter initialisation.
    pub init_seed: u64,
    pub data: DataSource,
    /// Held-out synthetic validation set: seeds `val_seed .. val_seed + val_count`.
    pub val_seed: u64,
    pub val_count: usize,
    /// Validate every this many steps (and at the end); 0 = only at the end.
    pub val_every: usize,
    /// Checkpoint every this many steps (and at the end); 0 = only at the end.
    pub checkpoint_every: usize,
    /// Start from the weights of this model folder (`config.json` must match `model`) instead of
    /// a seeded initialisation: fine-tuning.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Also validate on the scenes with a future of this AV2 split folder.
    #[serde(default)]
    pub val_av2: Option<PathBuf>,
    /// Where the mode logits are trained (QCNet: the last future step).
    #[serde(default)]
    pub cls_at: ClsStep,
    /// What teaches the mode logits (QCNet: the mixture NLL).
    #[serde(default)]
    pub cls_loss: ClsLoss,
}

impl TrainConfig {
    /// Refuses settings that cannot train or would validate on training scenes.
    pub fn check(&self) -> anyhow::Result<()> {
        self.model.validate()?;
        if self.batch_size == 0 || self.optim.total_steps == 0 {
            anyhow::bail!("batch size and step count must be positive");
        }
        let (lr, min_lr) = (self.optim.lr, self.optim.min_lr);
        if !lr.is_finite() || lr <= 0.0 || min_lr.is_nan() || min_lr < 0.0 || min_lr > lr {
            anyhow::bail!("learning rates must satisfy 0 ≤ min_lr ≤ lr, lr > 0");
        }
        for seed in self.data.synthetic_seeds() {
            let train =
                seed as u128..seed as u128 + (self.optim.total_steps * self.batch_size) as u128;
            let val = self.val_seed as u128..self.val_seed as u128 + self.val_count as u128;
            if train.start < val.end && val.start < train.end {
                anyhow::bail!(
                    "training seeds {}..{} overlap the validation seeds {}..{}: choose disjoint ranges",
                    train.start,
                    train.end,
                    val.start,
                    val.end
                );
            }
        }
        Ok(())
    }
}

/// Loss terms and timings of one step.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepStats {
    pub step: usize,
    pub loss: f64,
    pub reg_propose: f64,
    pub reg_refine: f64,
    pub cls: f64,
    /// λ·mean(w).
    pub caip_sparsity: Option<f64>,
    /// Mean CAIP soft weight w̄. Training keeps every edge (soft re-weighting).
    pub caip_mean_weight: Option<f64>,
    /// Share of this step's CAIP-scored edges with w > ½: what inference would keep (validation
    /// measures the same in evaluation mode on held-out scenes).
    #[serde(default)]
    pub caip_kept_fraction: Option<f64>,
    pub lr: f64,
    pub grad_norm: f64,
    pub scenes: usize,
    pub targets: usize,
    pub secs: f64,
}

/// A model being trained.
pub struct Trainer {
    cfg: TrainConfig,
    varmap: VarMap,
    model: LaNet,
    opt: AdamW,
}

fn scalar(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?
        .first()
        .copied()
        .ok_or_else(|| candle_core::Error::Msg("empty loss tensor".into()))
}

impl Trainer {
    /// A freshly initialised model (seeded by `cfg.init_seed`), or the weights of `cfg.init_from`.
    pub fn new(cfg: TrainConfig) -> anyhow::Result<Self> {
        let mut trainer = Self::initialised(cfg)?;
        if let Some(dir) = trainer.cfg.init_from.clone() {
            let saved = Config::load(&dir.join("config.json"))?;
            // Dropout, the heading repair and CAIP's sparsity weight λ change no parameter (θ and τ
            // are learned, their config values only initialise them): a fine-tune may set them anew.
            let mut ours = Config {
                dropout: saved.dropout,
                heading_repair: saved.heading_repair.clone(),
                ..trainer.cfg.model.clone()
            };
            if let (Some(o), Some(s)) = (ours.caip.as_mut(), saved.caip.as_ref()) {
                o.lambda = s.lambda;
            }
            if saved != ours {
                anyhow::bail!(
                    "{}: its config.json is not the model being trained (give the same --model-config)",
                    dir.display()
                );
            }
            let path = dir.join("model.safetensors");
            trainer
                .varmap
                .load(&path)
                .with_context(|| format!("{}: cannot start from these weights", path.display()))?;
        }
        Ok(trainer)
    }

    /// The seeded initialisation alone.
    fn initialised(cfg: TrainConfig) -> anyhow::Result<Self> {
        cfg.check()?;
        let varmap = VarMap::new();
        let mut model = weights::init(&cfg.model, &varmap, &Device::Cpu, cfg.init_seed)?;
        model.set_mode(crate::model::Mode::Training);
        let vars = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?
            .clone();
        let opt = AdamW::new(vars, cfg.optim.clone())?;
        Ok(Self {
            cfg,
            varmap,
            model,
            opt,
        })
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Steps done so far.
    pub fn step_count(&self) -> usize {
        self.opt.step_count()
    }

    pub fn num_parameters(&self) -> usize {
        weights::count_parameters(&self.varmap, "")
    }

    /// Parameters with and without weight decay.
    pub fn decay_groups(&self) -> (usize, usize) {
        self.opt.group_sizes()
    }

    /// A snapshot of the current parameters in evaluation mode (CAIP prunes, no dropout), built as
    /// inference builds a model from saved weights: detached copies, so that it runs the same
    /// inference kernels (the fused Fourier embedding) and gives the same outputs bit for bit as
    /// the checkpoint or `model.safetensors` written from this state.
    pub fn eval_model(&self) -> anyhow::Result<LaNet> {
        Ok(weights::detached(
            &self.cfg.model,
            &self.varmap,
            &Device::Cpu,
        )?)
    }

    /// One optimisation step on `batch`.
    pub fn step(&mut self, batch: &Batch) -> anyhow::Result<StepStats> {
        let t0 = std::time::Instant::now();
        let step = self.opt.step_count();
        let inputs = &batch.inputs;
        let out = self
            .model
            .forward(inputs, None)
            .with_context(|| format!("step {step}: forward"))?;
        let tg = Targets::from_inputs(inputs, self.model.device())?;
        let lambda = self.cfg.model.caip.as_ref().map(|c| c.lambda);
        let parts = qcnet_loss(&out, &tg, lambda, self.cfg.cls_at, self.cfg.cls_loss)?;
        let loss = scalar(&parts.total)?;
        if !loss.is_finite() {
            anyhow::bail!("step {step}: the loss is {loss}");
        }
        let grads = parts.total.backward()?;
        let upd = self.opt.step(&grads)?;
        let caip_mean_weight = out.caip_mean_weight.as_ref().map(scalar).transpose()?;
        Ok(StepStats {
            step,
            loss,
            reg_propose: scalar(&parts.reg_propose)?,
            reg_refine: scalar(&parts.reg_refine)?,
            cls: scalar(&parts.cls)?,
            caip_sparsity: parts.caip_sparsity.as_ref().map(scalar).transpose()?,
            caip_mean_weight,
            caip_kept_fraction: out.caip.kept_fraction(),
            lr: upd.lr,
            grad_norm: upd.grad_norm,
            scenes: batch.scenes.len(),
            targets: inputs.targets.len(),
            secs: t0.elapsed().as_secs_f64(),
        })
    }

    /// The training objective on `batch` without updating anything (training-mode forward).
    pub fn loss(&self, batch: &Batch) -> anyhow::Result<f64> {
        let out = self.model.forward(&batch.inputs, None)?;
        let tg = Targets::from_inputs(&batch.inputs, self.model.device())?;
        let lambda = self.cfg.model.caip.as_ref().map(|c| c.lambda);
        let parts = qcnet_loss(&out, &tg, lambda, self.cfg.cls_at, self.cfg.cls_loss)?;
        Ok(scalar(&parts.total)?)
    }

    /// Saves the weights alone (the shipped `model.safetensors`).
    pub fn save_weights(&self, path: &Path) -> anyhow::Result<()> {
        self.varmap
            .save(path)
            .with_context(|| format!("{}: cannot write the weights", path.display()))
    }

    /// Writes a resumable checkpoint into `dir`: `state.safetensors` (weights as `model.<name>`,
    /// AdamW moments as `m.<name>` / `v.<name>`) and `state.json` (step and the run's configuration;
    /// the data order is a function of the step, so that is all the RNG state there is).
    pub fn save_checkpoint(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let mut tensors: HashMap<String, Tensor> = self.opt.state();
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
        for (name, var) in data.iter() {
            tensors.insert(format!("model.{name}"), var.as_tensor().clone());
        }
        let path = dir.join("state.safetensors");
        candle_core::safetensors::save(&tensors, &path)
            .with_context(|| format!("{}: cannot write", path.display()))?;
        let meta = CheckpointMeta {
            step: self.opt.step_count(),
            train: self.cfg.clone(),
        };
        let path = dir.join("state.json");
        std::fs::write(&path, serde_json::to_string_pretty(&meta)?)
            .with_context(|| format!("{}: cannot write", path.display()))?;
        Ok(())
    }

    /// Resumes from a checkpoint written by [`Trainer::save_checkpoint`].
    pub fn resume(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        let meta: CheckpointMeta = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a checkpoint", path.display()))?;
        // The checkpoint holds every weight: no need for the folder the run started from.
        let trainer = Self::initialised(meta.train)?;
        let path = dir.join("state.safetensors");
        let state = candle_core::safetensors::load(&path, &Device::Cpu)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        {
            let data = trainer
                .varmap
                .data()
                .lock()
                .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
            for (name, var) in data.iter() {
                let key = format!("model.{name}");
                let t = state
                    .get(&key)
                    .with_context(|| format!("{}: missing tensor {key}", path.display()))?;
                if t.shape() != var.shape() {
                    anyhow::bail!(
                        "{}: {key} has shape {:?}, the model expects {:?}",
                        path.display(),
                        t.dims(),
                        var.dims()
                    );
                }
                var.set(t)?;
            }
            let expected = 3 * data.len();
            if state.len() != expected {
                anyhow::bail!(
                    "{}: {} tensors, a checkpoint of this model has {expected}",
                    path.display(),
                    state.len()
                );
            }
        }
        let mut trainer = trainer;
        trainer
            .opt
            .load_state(&state, meta.step)
            .with_context(|| format!("{}", path.display()))?;
        Ok(trainer)
    }
}

#[derive(Serialize, Deserialize)]
struct CheckpointMeta {
    step: usize,
    train: TrainConfig,
}
