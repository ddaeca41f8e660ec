//! Training objective (MODEL.md §5): winner-take-all Laplace regression for the propose and refine
//! stages, mixture NLL at the final step for the mode logits, von Mises NLL for headings when the
//! heading head is on, and CAIP's sparsity term λ·mean(w).

use super::lanet::ModelOutput;
use crate::graph::features::STEPS;
use crate::graph::SceneInputs;
use crate::scene::{CURRENT_STEP, FUTURE_STEPS, HISTORY_STEPS};
use candle_core::{DType, Device, Result, Tensor, D};

/// The forward clamps scales at this value (the clamp passes gradients through unchanged, as the
/// reference's in-place `no_grad` clamp does).
pub const SCALE_EPS: f64 = 1e-6;

/// Regression targets of the decoded agents, in their own frames.
#[derive(Debug)]
pub struct Targets {
    /// [T, F, 2] future positions, agent frame.
    pub pos: Tensor,
    /// [T, F] future headings relative to the current heading, wrapped.
    pub head: Tensor,
    /// [T, F] 1.0 where the step is a regression target (predict mask), else 0.0.
    pub mask: Tensor,
}

impl Targets {
    /// From the features' future states and predict mask, for `inputs.targets` in order.
    pub fn from_inputs(inputs: &SceneInputs, dev: &Device) -> Result<Self> {
        let f = &inputs.features;
        let a = f.num_agents();
        if f.agent_predict.len() != a * STEPS
            || f.agent_position.len() != a * STEPS
            || f.agent_heading.len() != a * STEPS
        {
            candle_core::bail!("features: agent arrays do not hold {a} agents × {STEPS} steps");
        }
        let t = inputs.targets.len();
        let (mut pos, mut head, mut mask) = (
            Vec::with_capacity(t * FUTURE_STEPS * 2),
            Vec::new(),
            Vec::new(),
        );
        for &agent in &inputs.targets {
            let i = agent as usize;
            if i >= a {
                candle_core::bail!("targets: agent {agent} out of range (< {a})");
            }
            let cur = i * STEPS + CURRENT_STEP;
            let o = f.agent_position[cur];
            let psi = f.agent_heading[cur];
            let (c, s) = (psi.cos(), psi.sin());
            for step in 0..FUTURE_STEPS {
                let k = i * STEPS + HISTORY_STEPS + step;
                let (dx, dy) = (f.agent_position[k][0] - o[0], f.agent_position[k][1] - o[1]);
                pos.push((c * dx + s * dy) as f32);
                pos.push((-s * dx + c * dy) as f32);
                let dh = f.agent_heading[k] - psi;
                head.push(
                    ((dh + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                        - std::f64::consts::PI) as f32,
                );
                mask.push(if f.agent_predict[k] { 1f32 } else { 0.0 });
            }
        }
        Ok(Self {
            pos: Tensor::from_vec(pos, (t, FUTURE_STEPS, 2), dev)?,
            head: Tensor::from_vec(head, (t, FUTURE_STEPS), dev)?,
            mask: Tensor::from_vec(mask, (t, FUTURE_STEPS), dev)?,
        })
    }
}

/// Scalar loss terms.
#[derive(Debug)]
pub struct LossParts {
    pub total: Tensor,
    pub reg_propose: Tensor,
    pub reg_refine: Tensor,
    pub cls: Tensor,
    /// λ·mean(w) when CAIP ran in training mode.
    pub caip_sparsity: Option<Tensor>,
}

/// `scale` with its values clamped to ≥ eps in the forward pass but the gradient of the identity.
fn clamp_pass_through(scale: &Tensor, eps: f64) -> Result<Tensor> {
    scale + (scale.clamp(eps, f64::INFINITY)? - scale)?.detach()
}

/// Elementwise Laplace NLL log(2b) + |y − μ| / b.
pub fn laplace_nll(y: &Tensor, loc: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let b = clamp_pass_through(scale, SCALE_EPS)?;
    (b.affine(2.0, 0.0)?.log()? + (y - loc)?.abs()?.div(&b)?)?.contiguous()
}

/// log I0(x) for x ≥ 0 by the classic two-branch polynomial approximation (Abramowitz & Stegun
/// 9.8.1/9.8.2), each branch evaluated on its own clamped argument so that neither overflows.
pub fn log_i0(x: &Tensor) -> Result<Tensor> {
    let small = x.clamp(0.0, 3.75)?;
    let t = (small / 3.75)?.sqr()?;
    let mut p = (t.ones_like()? * 0.0045813)?;
    for c in [0.0360768, 0.2659732, 1.2067492, 3.0899424, 3.5156229, 1.0] {
        p = ((p * &t)? + c)?;
    }
    let small_val = p.log()?;
    let large = x.clamp(3.75, f64::INFINITY)?;
    let u = (large.recip()? * 3.75)?;
    let mut q = (u.ones_like()? * 0.00392377)?;
    for c in [
        -0.01647633,
        0.02635537,
        -0.02057706,
        0.00916281,
        -0.00157565,
        0.00225319,
        0.01328592,
        0.39894228,
    ] {
        q = ((q * &u)? + c)?;
    }
    let large_val = ((&large - (large.log()? * 0.5)?)? + q.log()?)?;
    x.lt(3.75)?.where_cond(&small_val, &large_val)
}

/// Elementwise von Mises NLL −κ cos(ψ − μ) + log 2π + log I0(κ).
pub fn von_mises_nll(y: &Tensor, loc: &Tensor, conc: &Tensor) -> Result<Tensor> {
    let k = clamp_pass_through(conc, SCALE_EPS)?;
    ((k.mul(&(y - loc)?.cos()?)?.neg()? + (2.0 * std::f64::consts::PI).ln())? + log_i0(&k)?)?
        .contiguous()
}

/// Σ_t [ Σ_i mask·n / max(1, Σ_i mask) ] / F for n, mask [T, F].
fn masked_step_mean(n: &Tensor, mask: &Tensor) -> Result<Tensor> {
    // Sum over agents with the agent axis last (fast reduction axis).
    let num = (n * mask)?.t()?.contiguous()?.sum(D::Minus1)?;
    let den = mask
        .t()?
        .contiguous()?
        .sum(D::Minus1)?
        .clamp(1.0, f64::INFINITY)?;
    num.div(&den)?.mean_all()
}

/// Where the mode logits are trained (MODEL.md §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClsStep {
    /// QCNet: the last future step; an agent not observed there gives the logits no signal.
    #[default]
    Last,
    /// Each agent's last observed future step. The same as `Last` for complete futures; a track
    /// that ends early, or a training window whose future runs past its scenario, still teaches
    /// which mode was right.
    LastObserved,
}

impl ClsStep {
    /// Per target: the step scored and its weight (1, or 0 where that step is not a target).
    fn steps(self, mask: &Tensor) -> Result<(Vec<usize>, Vec<f32>)> {
        let rows = mask.to_vec2::<f32>()?;
        Ok(rows
            .iter()
            .map(|m| {
                let last = m.len() - 1;
                match self {
                    ClsStep::Last => (last, m[last]),
                    ClsStep::LastObserved => m
                        .iter()
                        .rposition(|&w| w > 0.0)
                        .map_or((last, 0.0), |s| (s, 1.0)),
                }
            })
            .unzip())
    }
}

/// What teaches the mode logits (MODEL.md §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClsLoss {
    /// QCNet: the mixture NLL of the refined trajectories. Its responsibilities are set by the
    /// predicted scales, so where every mode's scale is metres wide they are nearly uniform and so
    /// is what π learns.
    #[default]
    MixtureNll,
    /// Cross-entropy against softmax(−d_k / τ) of each mode's distance d_k to the truth (τ =
    /// [`SOFT_NEAREST_TAU_M`]), after HiVT's soft classification target: the nearer mode is the
    /// likelier whatever the scales say.
    SoftNearest,
}

/// The temperature of [`ClsLoss::SoftNearest`]: a mode 1 m nearer the truth is e times likelier.
pub const SOFT_NEAREST_TAU_M: f64 = 1.0;

/// The full objective for one forward. `caip_lambda`: the sparsity weight (config `caip.lambda`).
pub fn qcnet_loss(
    out: &ModelOutput,
    tg: &Targets,
    caip_lambda: Option<f32>,
    cls_at: ClsStep,
    cls_loss: ClsLoss,
) -> Result<LossParts> {
    let (t, k, f, _) = out.loc_propose_pos.dims4()?;
    let dev = out.loc_propose_pos.device();
    // 1. Winner-take-all mode from the proposals: argmin_k Σ_t mask · ‖loc − y‖.
    let diff = out
        .loc_propose_pos
        .detach()
        .broadcast_sub(&tg.pos.unsqueeze(1)?)?;
    let dist = diff
        .sqr()?
        .sum(D::Minus1)?
        .sqrt()?
        .broadcast_mul(&tg.mask.unsqueeze(1)?)?
        .sum(D::Minus1)?;
    let best = dist
        .argmin(D::Minus1)?
        .to_dtype(DType::U32)?
        .to_vec1::<u32>()?;
    let rows: Vec<u32> = best
        .iter()
        .enumerate()
        .map(|(i, &b)| i as u32 * k as u32 + b)
        .collect();
    let rows = Tensor::from_vec(rows, t, dev)?;
    let pick = |x: &Tensor, last: usize| -> Result<Tensor> {
        let shape: Vec<usize> = if last == 0 {
            vec![t * k, f]
        } else {
            vec![t * k, f, last]
        };
        x.reshape(shape)?.index_select(&rows, 0)
    };
    // 2. Regression per stage on the chosen mode.
    let stage =
        |loc: &Tensor, scale: &Tensor, head: Option<(&Tensor, &Tensor)>| -> Result<Tensor> {
            let mut n = laplace_nll(&tg.pos, &pick(loc, 2)?, &pick(scale, 2)?)?.sum(D::Minus1)?;
            if let Some((hl, hc)) = head {
                n = (n + von_mises_nll(&tg.head, &pick(hl, 0)?, &pick(hc, 0)?)?)?;
            }
            masked_step_mean(&n, &tg.mask)
        };
    let h = out.heading.as_ref();
    let reg_propose = stage(
        &out.loc_propose_pos,
        &out.scale_propose_pos,
        h.map(|h| (&h.loc_propose_head, &h.conc_propose_head)),
    )?;
    let reg_refine = stage(
        &out.loc_refine_pos,
        &out.scale_refine_pos,
        h.map(|h| (&h.loc_refine_head, &h.conc_refine_head)),
    )?;
    // 3. Mixture NLL at one future step per agent, refine trajectories detached (only pi learns
    // from it).
    let (steps, weights) = cls_at.steps(&tg.mask)?;
    let idx = |rows: Vec<u32>| Tensor::from_vec(rows, t * k, dev);
    // Row (i·K + m)·F + step_i of a [T·K·F, …] tensor, for every target i and mode m.
    let mode_rows = idx((0..t * k).map(|r| (r * f + steps[r / k]) as u32).collect())?;
    // Row i·F + step_i of a [T·F, …] target, repeated for every mode.
    let target_rows = idx((0..t * k)
        .map(|r| ((r / k) * f + steps[r / k]) as u32)
        .collect())?;
    let at_step = |x: &Tensor, rows: &Tensor, last: &[usize]| -> Result<Tensor> {
        let n = x.elem_count() / last.iter().product::<usize>();
        let mut shape = vec![n];
        shape.extend_from_slice(last);
        let mut out_shape = vec![t, k];
        out_shape.extend_from_slice(last);
        x.reshape(shape)?.index_select(rows, 0)?.reshape(out_shape)
    };
    let y = at_step(&tg.pos, &target_rows, &[2])?;
    let loc = at_step(&out.loc_refine_pos.detach(), &mode_rows, &[2])?;
    let mask_last = Tensor::from_vec(weights, (t, 1), dev)?;
    let log_pi = candle_nn::ops::log_softmax(&out.pi, D::Minus1)?;
    let per_agent = match cls_loss {
        ClsLoss::MixtureNll => {
            let scale = at_step(&out.scale_refine_pos.detach(), &mode_rows, &[2])?;
            let mut nll = laplace_nll(&y, &loc, &scale)?.sum(D::Minus1)?;
            if let Some(h) = h {
                nll = (nll
                    + von_mises_nll(
                        &at_step(&tg.head, &target_rows, &[])?,
                        &at_step(&h.loc_refine_head.detach(), &mode_rows, &[])?,
                        &at_step(&h.conc_refine_head.detach(), &mode_rows, &[])?,
                    )?)?;
            }
            let nll = nll.broadcast_mul(&mask_last)?;
            (log_pi - nll)?.log_sum_exp(D::Minus1)?.neg()?
        }
        ClsLoss::SoftNearest => {
            let dist = (y - loc)?.sqr()?.sum(D::Minus1)?.sqrt()?;
            let target =
                candle_nn::ops::softmax(&(dist * (-1.0 / SOFT_NEAREST_TAU_M))?, D::Minus1)?;
            (target * log_pi)?.sum(D::Minus1)?.neg()?
        }
    }; // [T]
    let m = mask_last.squeeze(1)?;
    let cls = ((per_agent * &m)?.sum_all()? / m.sum_all()?.clamp(1.0, f64::INFINITY)?)?;
    let mut total = ((&reg_propose + &reg_refine)? + &cls)?;
    let caip_sparsity = match (&out.caip_mean_weight, caip_lambda) {
        (Some(w), Some(l)) => {
            let s = (w * l as f64)?;
            total = (total + &s)?;
            Some(s)
        }
        _ => None,
    };
    Ok(LossParts {
        total,
        reg_propose,
        reg_refine,
        cls,
        caip_sparsity,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two targets, two modes, unit scales: target 0 observed over its whole future, modes 0 and
    /// 3 m off; target 1 observed for its first 20 steps only, modes 1 and 0 m off.
    fn two_targets() -> (ModelOutput, Targets) {
        let dev = Device::Cpu;
        let f = FUTURE_STEPS;
        let (mut y, mut mask, mut loc) = (Vec::new(), Vec::new(), Vec::new());
        for (i, offsets, observed) in [(0, [0f32, 3.0], f), (1, [1.0, 0.0], 20)] {
            for s in 0..f {
                let seen = s < observed;
                let p = if seen { [s as f32, i as f32] } else { [0.0; 2] };
                y.extend(p);
                mask.push(if seen { 1f32 } else { 0.0 });
            }
            for off in offsets {
                for s in 0..f {
                    loc.extend([y[(i * f + s) * 2] + off, y[(i * f + s) * 2 + 1]]);
                }
            }
        }
        let loc = Tensor::from_vec(loc, (2, 2, f, 2), &dev).unwrap();
        let scale = loc.ones_like().unwrap();
        let zeros = Tensor::zeros((1, 1), DType::F32, &dev).unwrap();
        let out = ModelOutput {
            targets: vec![0, 1],
            loc_propose_pos: loc.clone(),
            scale_propose_pos: scale.clone(),
            loc_refine_pos: loc,
            scale_refine_pos: scale,
            pi: Tensor::zeros((2, 2), DType::F32, &dev).unwrap(),
            heading: None,
            caip: Default::default(),
            caip_mean_weight: None,
            map: super::super::MapEncoding {
                x_pl: zeros.clone(),
                x_pt: zeros.clone(),
            },
            x_a: zeros,
            stage_times: Default::default(),
        };
        let tg = Targets {
            pos: Tensor::from_vec(y, (2, f, 2), &dev).unwrap(),
            head: Tensor::zeros((2, f), DType::F32, &dev).unwrap(),
            mask: Tensor::from_vec(mask, (2, f), &dev).unwrap(),
        };
        (out, tg)
    }

    #[test]
    fn mode_logits_learn_at_the_chosen_step() {
        let (out, tg) = two_targets();
        // −log Σ_k ½ exp(−nll_k), nll_k = 2 log 2 + offset_k (unit scales, two dimensions).
        let per_agent = |a: f64, b: f64| {
            -((0.5 * (-(2.0 * 2f64.ln() + a)).exp()) + 0.5 * (-(2.0 * 2f64.ln() + b)).exp()).ln()
        };
        let cls = |at| {
            scalar(
                &qcnet_loss(&out, &tg, None, at, ClsLoss::MixtureNll)
                    .unwrap()
                    .cls,
            )
        };
        // QCNet's rule: target 1 is not observed at the last step and gives nothing.
        assert!((cls(ClsStep::Last) - per_agent(0.0, 3.0)).abs() < 1e-5);
        let both = (per_agent(0.0, 3.0) + per_agent(1.0, 0.0)) / 2.0;
        assert!((cls(ClsStep::LastObserved) - both).abs() < 1e-5);
        // Soft-nearest: −Σ_k softmax(−d/τ)_k · log ½ = log 2 whatever the distances (uniform π).
        let soft =
            qcnet_loss(&out, &tg, None, ClsStep::LastObserved, ClsLoss::SoftNearest).unwrap();
        assert!((scalar(&soft.cls) - 2f64.ln()).abs() < 1e-5);
    }

    #[test]
    fn soft_nearest_pushes_the_nearer_mode_up() {
        let (out, tg) = two_targets();
        let pi = candle_core::Var::from_tensor(&out.pi).unwrap();
        let out = ModelOutput {
            pi: pi.as_tensor().clone(),
            ..out
        };
        let loss =
            qcnet_loss(&out, &tg, None, ClsStep::LastObserved, ClsLoss::SoftNearest).unwrap();
        let g = loss.cls.backward().unwrap();
        let g = g.get(pi.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        // Gradient descent raises the logit of the nearer mode: target 0's mode 0 (0 vs 3 m) and
        // target 1's mode 1 (0 vs 1 m), the more the larger the gap.
        assert!(g[0][0] < 0.0 && g[0][1] > 0.0, "{g:?}");
        assert!(g[1][1] < 0.0 && g[1][0] > 0.0, "{g:?}");
        assert!(g[0][0] < g[1][1], "{g:?}");
    }

    fn scalar(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0]
    }

    #[test]
    fn laplace_nll_values_and_clamp() {
        let dev = Device::Cpu;
        let y = Tensor::new(&[1.0f32], &dev).unwrap();
        let loc = Tensor::new(&[0.5f32], &dev).unwrap();
        // log(2·0.25) + 0.5/0.25 = −0.693147 + 2
        let v = scalar(&laplace_nll(&y, &loc, &Tensor::new(&[0.25f32], &dev).unwrap()).unwrap());
        assert!((v - (0.5f64.ln() + 2.0)).abs() < 1e-6, "{v}");
        // A zero scale is clamped to 1e-6 in the value …
        let s = candle_core::Var::new(&[0.0f32], &dev).unwrap();
        let v = laplace_nll(&y, &loc, s.as_tensor()).unwrap();
        let want = (2e-6f64).ln() + 0.5 / 1e-6;
        assert!((scalar(&v) - want).abs() / want < 1e-5);
        // … but the gradient still reaches the scale (pass-through clamp).
        let g = v.sum_all().unwrap().backward().unwrap();
        assert!(scalar(g.get(s.as_tensor()).unwrap()).abs() > 0.0);
    }

    #[test]
    fn log_i0_matches_series() {
        let dev = Device::Cpu;
        let xs = [0.0f64, 0.5, 2.0, 3.7, 3.8, 10.0, 50.0];
        let t = Tensor::new(
            xs.iter().map(|&x| x as f32).collect::<Vec<_>>().as_slice(),
            &dev,
        )
        .unwrap();
        let ours = log_i0(&t)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        for (x, o) in xs.iter().zip(ours) {
            // I0(x) = Σ (x²/4)^k / (k!)², summed in log space to stay finite for x = 50.
            let mut terms = Vec::new();
            let mut lt = 0.0f64;
            for k in 0..400 {
                if k > 0 {
                    lt += (x * x / 4.0).ln() - 2.0 * (k as f64).ln();
                }
                terms.push(if *x == 0.0 && k > 0 {
                    f64::NEG_INFINITY
                } else {
                    lt
                });
            }
            let m = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let want = m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln();
            assert!(
                (o - want).abs() < 1e-3 * want.abs().max(1.0),
                "x {x}: {o} vs {want}"
            );
        }
    }

    #[test]
    fn von_mises_nll_at_mode() {
        let dev = Device::Cpu;
        let z = Tensor::new(&[0.3f32], &dev).unwrap();
        let k = Tensor::new(&[2.0f32], &dev).unwrap();
        let v = scalar(&von_mises_nll(&z, &z, &k).unwrap());
        // −κ + log 2π + log I0(2), I0(2) = 2.2795853
        let want = -2.0 + (2.0 * std::f64::consts::PI).ln() + 2.2795853f64.ln();
        assert!((v - want).abs() < 1e-4, "{v} vs {want}");
    }
}
