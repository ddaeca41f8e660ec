//! Context-Aware Interaction Pruning (MODEL.md §12): a learned score s per agent–map edge, a learnable
//! threshold θ and temperature τ, soft weight w = σ((θ − s)/τ).
//!
//! * Training: every edge stays and is weighted by w twice: its attention logit gets log(w) (the
//!   paper's normalised re-weighting, written as a softmax) and its value is multiplied by w. The
//!   logit bias alone is blind to the level of w: a softmax is invariant to a log-w shift shared by
//!   all of a destination's edges, so only the sparsity term λ·mean(w) acted on θ, θ sank below every
//!   score and inference pruned every edge (measured: `models/runs/caip-small-cpu/`, MODEL_CARD.md).
//!   The value gate makes w's level matter — a destination whose edges all have small w receives
//!   little — so the loss now pushes w up on the edges it needs while λ·mean(w) pushes it down.
//! * Inference: edges with s ≥ θ (w ≤ ½) are removed *before* their relative embedding is computed
//!   (that is where the compute goes); kept edges keep their log(w) bias and value gate.
//!
//! Keeping everything: when (θ − s)/τ ≥ 17 for every edge, w == 1.0 in f32, log(w) == 0 and nothing
//! is pruned, so the forward is bit-identical to the model without CAIP (tested). τ is stored as
//! log τ so that it stays positive under gradient steps.

use super::edges::Edges;
use super::layers::linear;
use super::Mode;
use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// Width of the scorer's edge input: [distance / radius, cos/sin bearing, cos/sin heading diff,
/// heading alignment].
const SCORE_INPUTS: usize = 6;

#[derive(Clone, Debug)]
pub struct Caip {
    fc1: Linear,
    fc2: Linear,
    theta: Tensor,
    log_tau: Tensor,
    radius: f32,
}

/// Result of applying CAIP to one edge set.
#[derive(Debug)]
pub struct Pruned {
    pub edges: Edges,
    pub rel: Tensor,
    /// mean(w) over the input edges (training only; the sparsity term).
    pub mean_weight: Option<Tensor>,
    pub kept: usize,
    pub pruned: usize,
}

impl Caip {
    /// `radius` normalises the distance input (the edge set's search radius).
    pub fn new(vb: &VarBuilder, hidden: usize, theta: f32, tau: f32, radius: f32) -> Result<Self> {
        Ok(Self {
            fc1: linear(&vb.pp("score.0"), SCORE_INPUTS, hidden, true)?,
            fc2: linear(&vb.pp("score.2"), hidden, 1, true)?,
            theta: vb.get_with_hints(1, "theta", Init::Const(theta as f64))?,
            log_tau: vb.get_with_hints(1, "log_tau", Init::Const((tau as f64).ln()))?,
            radius,
        })
    }

    /// s ∈ (0, 1) for every edge of `rel` = [distance, bearing, heading difference] → [E].
    pub fn scores(&self, rel: &Tensor) -> Result<Tensor> {
        let dist = (rel.narrow(1, 0, 1)? / self.radius as f64)?;
        let bearing = rel.narrow(1, 1, 1)?;
        let dhead = rel.narrow(1, 2, 1)?;
        let align = dhead.cos()?;
        let x = Tensor::cat(
            &[
                &dist,
                &bearing.cos()?,
                &bearing.sin()?,
                &align,
                &dhead.sin()?,
                &align,
            ],
            1,
        )?;
        let logit = x.apply(&self.fc1)?.relu()?.apply(&self.fc2)?.squeeze(1)?;
        candle_nn::ops::sigmoid(&logit)
    }

    /// log w = log σ((θ − s)/τ), computed stably as min(x, 0) − log(1 + e^(−|x|)).
    fn log_weight(&self, s: &Tensor) -> Result<Tensor> {
        let x = s
            .broadcast_sub(&self.theta)?
            .neg()?
            .broadcast_div(&self.log_tau.exp()?)?;
        x.minimum(0f64)? - (x.abs()?.neg()?.exp()? + 1.0)?.log()?
    }

    /// Prunes (inference) or re-weights (training) `edges` with features `rel`; `num_src` is the
    /// source count (needed to rebuild the kept subset).
    pub fn apply(
        &self,
        name: &str,
        edges: Edges,
        rel: Tensor,
        num_src: usize,
        mode: Mode,
    ) -> Result<Pruned> {
        let total = edges.len();
        if total == 0 {
            return Ok(Pruned {
                edges,
                rel,
                mean_weight: None,
                kept: 0,
                pruned: 0,
            });
        }
        let s = self.scores(&rel)?;
        let log_w = self.log_weight(&s)?;
        let s_host = s.to_vec1::<f32>()?;
        let theta = self.theta.to_vec1::<f32>()?[0];
        let keep: Vec<u32> = (0..total as u32)
            .filter(|&e| s_host[e as usize] < theta)
            .collect();
        let kept = keep.len();
        if mode == Mode::Training {
            // Every edge stays; `kept`/`pruned` say what inference would do with these weights
            // (the kept fraction that training logs report).
            let w = log_w.exp()?;
            let mean_weight = Some(w.mean_all()?);
            let edges = Edges {
                bias: Some(log_w),
                gate: Some(w),
                ..edges
            };
            return Ok(Pruned {
                edges,
                rel,
                mean_weight,
                kept,
                pruned: total - kept,
            });
        }
        let dev: &Device = rel.device();
        if kept == 0 {
            let edges = edges.subset(name, &keep, num_src, dev)?;
            return Ok(Pruned {
                edges,
                rel: rel.narrow(0, 0, 0)?,
                mean_weight: None,
                kept,
                pruned: total,
            });
        }
        let (edges, rel, log_w) = if kept == total {
            (edges, rel, log_w)
        } else {
            let idx = Tensor::from_slice(&keep, kept, dev)?;
            let sub = edges.subset(name, &keep, num_src, dev)?;
            (
                sub,
                rel.index_select(&idx, 0)?,
                log_w.index_select(&idx, 0)?,
            )
        };
        let edges = Edges {
            gate: Some(log_w.exp()?),
            bias: Some(log_w),
            ..edges
        };
        Ok(Pruned {
            edges,
            rel,
            mean_weight: None,
            kept,
            pruned: total - kept,
        })
    }
}

/// `caip` applied to an edge set, or the edges unchanged where CAIP is off: the edges, their features,
/// the kept/pruned counts and the mean soft weight (training), as both the agent encoder (pl2a) and
/// the decoder (pl2m) consume them.
pub fn prune_optional(
    caip: Option<&Caip>,
    name: &str,
    edges: Edges,
    rel: Tensor,
    num_src: usize,
    mode: Mode,
) -> Result<(Edges, Tensor, Option<super::CaipCounts>, Option<Tensor>)> {
    match caip {
        Some(c) => {
            let pr = c.apply(name, edges, rel, num_src, mode)?;
            let counts = super::CaipCounts {
                kept: pr.kept,
                pruned: pr.pruned,
            };
            Ok((pr.edges, pr.rel, Some(counts), pr.mean_weight))
        }
        None => Ok((edges, rel, None, None)),
    }
}
