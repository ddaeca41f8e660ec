//! AdamW with QCNet's weight-decay split (MODEL.md §5), a warm-up + cosine learning-rate schedule and
//! gradient clipping by global norm.
//!
//! Written here rather than using `candle_nn::AdamW` because a resumable run needs the moment
//! estimates: candle's optimiser keeps them private, so a checkpoint could not hold them.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Whether a parameter gets weight decay: Linear and GRU weight matrices do; biases, LayerNorms,
/// embeddings (categorical tables, Fourier frequencies, mode queries) and the GRU's initial state
/// do not — the reference's split.
pub fn decays(name: &str, rank: usize) -> bool {
    if name.ends_with(".weight_ih_l0") || name.ends_with(".weight_hh_l0") {
        return true;
    }
    let Some(module) = name.strip_suffix(".weight") else {
        return false;
    };
    let last = module.rsplit('.').next().unwrap_or(module);
    // LayerNorm weights are vectors; embedding tables are matrices held by modules named `*_emb`
    // (and the Fourier embedding's `freqs`).
    rank == 2 && !last.ends_with("_emb") && last != "freqs"
}

/// Optimiser settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Peak learning rate (after warm-up).
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Linear warm-up from 0 over this many steps, then cosine annealing to `min_lr` at `total_steps`.
    pub warmup_steps: usize,
    pub total_steps: usize,
    pub min_lr: f64,
    /// Gradients are scaled down so that their global L2 norm is at most this (`None`: no clipping).
    pub clip_norm: Option<f64>,
}

impl OptimConfig {
    /// The learning rate of (0-based) step `step`.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / span as f64).min(1.0);
        self.min_lr
            + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

/// One parameter with its moment estimates.
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
    decay: bool,
}

/// AdamW (decoupled weight decay, bias-corrected moments, as `torch.optim.AdamW`).
pub struct AdamW {
    slots: Vec<Slot>,
    cfg: OptimConfig,
    /// Updates applied so far.
    step: usize,
}

/// What one update did.
#[derive(Clone, Copy, Debug)]
pub struct UpdateStats {
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

impl AdamW {
    /// Over the named variables (sorted by name, so the update order never depends on hashing).
    pub fn new(vars: HashMap<String, Var>, cfg: OptimConfig) -> Result<Self> {
        let mut named: Vec<(String, Var)> = vars.into_iter().collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let mut slots = Vec::with_capacity(named.len());
        for (name, var) in named {
            let decay = decays(&name, var.rank());
            let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
            let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
            slots.push(Slot {
                name,
                var,
                m,
                v,
                decay,
            });
        }
        Ok(Self {
            slots,
            cfg,
            step: 0,
        })
    }

    pub fn config(&self) -> &OptimConfig {
        &self.cfg
    }

    pub fn step_count(&self) -> usize {
        self.step
    }

    /// Number of scalar parameters with and without weight decay.
    pub fn group_sizes(&self) -> (usize, usize) {
        let count = |d: bool| {
            self.slots
                .iter()
                .filter(|s| s.decay == d)
                .map(|s| s.var.elem_count())
                .sum()
        };
        (count(true), count(false))
    }

    /// Clips the gradients to the global norm and applies one AdamW update at the scheduled rate.
    /// A parameter without a gradient (not reached by this batch) keeps its value and moments, as in
    /// PyTorch, where such parameters have `grad = None`.
    pub fn step(&mut self, grads: &GradStore) -> Result<UpdateStats> {
        let mut sq = 0f64;
        for s in &self.slots {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                sq += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        let grad_norm = sq.sqrt();
        if !grad_norm.is_finite() {
            candle_core::bail!(
                "gradient norm is {grad_norm} at step {}: the loss diverged",
                self.step
            );
        }
        let scale = match self.cfg.clip_norm {
            Some(c) if grad_norm > c => c / (grad_norm + 1e-6),
            _ => 1.0,
        };
        let lr = self.cfg.lr_at(self.step);
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let g = (g * scale)?;
            let m = ((s.m.as_tensor() * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((s.v.as_tensor() * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let denom = ((&v / bc2)?.sqrt()? + self.cfg.eps)?;
            let update = ((&m / bc1)? / denom)?;
            let mut p = s.var.as_tensor().clone();
            if s.decay && self.cfg.weight_decay > 0.0 {
                p = (&p * (1.0 - lr * self.cfg.weight_decay))?;
            }
            s.var.set(&(p - (update * lr)?)?)?;
            s.m.set(&m)?;
            s.v.set(&v)?;
        }
        Ok(UpdateStats { lr, grad_norm })
    }

    /// The moment estimates as named tensors (`m.<name>`, `v.<name>`) for a checkpoint.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.as_tensor().clone());
            out.insert(format!("v.{}", s.name), s.v.as_tensor().clone());
        }
        out
    }

    /// Restores [`AdamW::state`] and the update count; every moment must be present with its shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for s in &self.slots {
            for (prefix, var) in [("m", &s.m), ("v", &s.v)] {
                let key = format!("{prefix}.{}", s.name);
                let Some(t) = state.get(&key) else {
                    candle_core::bail!("optimizer state: missing tensor {key}");
                };
                if t.shape() != var.shape() {
                    candle_core::bail!(
                        "optimizer state: {key} has shape {:?}, expected {:?}",
                        t.dims(),
                        var.dims()
                    );
                }
                var.set(t)?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn cfg() -> OptimConfig {
        OptimConfig {
            lr: 1e-2,
            weight_decay: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 10,
            total_steps: 110,
            min_lr: 0.0,
            clip_norm: Some(1.0),
        }
    }

    #[test]
    fn schedule_warms_up_then_anneals() {
        let c = cfg();
        assert!((c.lr_at(0) - 1e-3).abs() < 1e-12);
        assert!((c.lr_at(9) - 1e-2).abs() < 1e-12);
        assert!((c.lr_at(60) - 5e-3).abs() < 1e-9);
        assert!(c.lr_at(110).abs() < 1e-12);
        assert!(c.lr_at(500).abs() < 1e-12);
    }

    #[test]
    fn decay_split_follows_the_reference() {
        assert!(decays("decoder.to_loc_propose_pos.mlp.0.weight", 2));
        assert!(decays("encoder.map_encoder.x_pt_emb.mlps.0.0.weight", 2));
        assert!(decays("decoder.traj_emb.weight_hh_l0", 2));
        assert!(!decays("decoder.traj_emb.bias_hh_l0", 1));
        assert!(!decays("decoder.mode_emb.weight", 2));
        assert!(!decays("encoder.map_encoder.type_pt_emb.weight", 2));
        assert!(!decays("decoder.r_t2m_emb.freqs.weight", 2));
        assert!(!decays("encoder.map_encoder.x_pt_emb.mlps.0.1.weight", 1));
        assert!(!decays("decoder.traj_emb_h0", 2));
    }

    /// One step against PyTorch's AdamW formula computed by hand, with clipping.
    #[test]
    fn one_update_matches_the_formula() {
        let dev = Device::Cpu;
        let w = Var::new(&[[1.0f32, -2.0]], &dev).unwrap();
        let b = Var::new(&[0.5f32], &dev).unwrap();
        let vars = HashMap::from([
            ("l.weight".to_string(), w.clone()),
            ("l.bias".to_string(), b.clone()),
        ]);
        let mut opt = AdamW::new(vars, cfg()).unwrap();
        // loss = 3 w0 + 4 w1 + 0 b → grad (3, 4), norm 5 → clipped to (0.6, 0.8); b gets grad 0.
        let loss = ((w.as_tensor().sum_all().unwrap() * 0.0).unwrap()
            + (w.as_tensor().squeeze(0).unwrap() * Tensor::new(&[3.0f32, 4.0], &dev).unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
            + (b.as_tensor().sum_all().unwrap() * 0.0).unwrap())
        .unwrap();
        let stats = opt.step(&loss.backward().unwrap()).unwrap();
        assert!((stats.grad_norm - 5.0).abs() < 1e-5);
        // First step: m̂ = g, v̂ = g², update = g/(|g| + eps) = sign(g) → p ← p(1 − lr·wd) − lr.
        let lr = 1e-3;
        let got = w
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (g, p0) in got.iter().zip([1.0f64, -2.0]) {
            let want = p0 * (1.0 - lr * 0.1) - lr;
            assert!((*g as f64 - want).abs() < 1e-6, "{g} vs {want}");
        }
        // The bias has a zero gradient: no decay, zero update.
        assert!((b.as_tensor().to_vec1::<f32>().unwrap()[0] - 0.5).abs() < 1e-7);
    }
}
