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
//!   (that is where the compute goes); kept edges keep their log(w) bias and value gate. On the
//!   CPU the candidates are scored from the host edge set and only the kept ones are uploaded
//!   ([`upload_pruned`]).
//!
//! Keeping everything: when (θ − s)/τ ≥ 17 for every edge, w == 1.0 in f32, log(w) == 0 and nothing
//! is pruned, so the forward is bit-identical to the model without CAIP (tested). τ is stored as
//! log τ so that it stays positive under gradient steps.

use super::edges::{check, upload, Edges};
use super::layers::linear;
use super::Mode;
use crate::graph::EdgeSet;
use crate::kernels::caip::{self as kernel, Scorer};
use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use std::sync::{Arc, OnceLock};

/// Width of the scorer's edge input: [distance / radius, cos/sin bearing, cos/sin heading diff,
/// heading alignment].
const SCORE_INPUTS: usize = 6;

/// Width of the scored edge sets' features: [distance, bearing, heading difference].
const SCORED_FEATURES: usize = 3;

#[derive(Clone, Debug)]
pub struct Caip {
    fc1: Linear,
    fc2: Linear,
    theta: Tensor,
    log_tau: Tensor,
    radius: f32,
    /// Host copies for inference ([`Host`]), made on the first inference call.
    host: OnceLock<Arc<Host>>,
}

/// The scorer's weights, θ and τ on the host, for inference: the edges are scored, pruned and
/// weighted in one pass over their host features ([`kernel::scores`]), and only the kept ones
/// become tensors.
#[derive(Debug)]
struct Host {
    scorer: Scorer,
    theta: f32,
    tau: f32,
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
            host: OnceLock::new(),
        })
    }

    fn host(&self) -> Result<Arc<Host>> {
        if let Some(h) = self.host.get() {
            return Ok(h.clone());
        }
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let (hidden, inputs) = self.fc1.weight().dims2()?;
        if inputs != SCORE_INPUTS || self.fc2.weight().dims2()? != (1, hidden) {
            candle_core::bail!("caip: scorer weights of unexpected shapes");
        }
        let bias = |l: &Linear| match l.bias() {
            Some(b) => flat(b),
            None => candle_core::bail!("caip: scorer Linear without a bias"),
        };
        let scalar = |t: &Tensor| -> Result<f32> { Ok(flat(t)?[0]) };
        let h = Arc::new(Host {
            scorer: Scorer {
                hidden,
                w1t: flat(&self.fc1.weight().t()?.contiguous()?)?,
                b1: bias(&self.fc1)?,
                w2: flat(self.fc2.weight())?,
                b2: bias(&self.fc2)?[0],
                inv_radius: (1.0 / self.radius as f64) as f32,
            },
            theta: scalar(&self.theta)?,
            // exp in f32, as the composed path's `log_tau.exp()`.
            tau: scalar(&self.log_tau)?.exp(),
        });
        Ok(self.host.get_or_init(|| h).clone())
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

impl Caip {
    /// [`Self::apply`] in inference on the host, from the candidate edge set itself: the scores
    /// in one pass over its host features, and only the kept edges (indices, features, log w and
    /// w) made into tensors. The pruned edges cost their checks and their scoring, nothing else:
    /// no upload, no copy back of the features (`apply` takes uploaded tensors, as training and
    /// the composed scorer need, and gathers the kept rows from them).
    fn prune_set(
        &self,
        name: &str,
        set: &EdgeSet,
        num_src: usize,
        num_dst: usize,
        dev: &Device,
    ) -> Result<Pruned> {
        // What `upload` would refuse, refused for the whole candidate set.
        check(name, set, SCORED_FEATURES, num_src, num_dst)?;
        let total = set.len();
        let host = self.host()?;
        let s = kernel::scores(&host.scorer, &set.rel);
        // Sized once: growing the four lists edge by edge was 8 % of this function (perf).
        let kept = s.iter().filter(|&&v| v < host.theta).count();
        let (mut src, mut dst) = (Vec::with_capacity(kept), Vec::with_capacity(kept));
        let (mut rows, mut log_w) = (Vec::with_capacity(3 * kept), Vec::with_capacity(kept));
        for (e, &se) in s.iter().enumerate() {
            if se < host.theta {
                src.push(set.src[e]);
                dst.push(set.dst[e]);
                rows.extend_from_slice(&set.rel[3 * e..3 * e + 3]);
                // log w = log σ(x), x = −(s − θ) / τ, as `log_weight` computes it.
                let x = -(se - host.theta) / host.tau;
                log_w.push(x.min(0.0) - ((-x.abs()).exp() + 1.0).ln());
            }
        }
        let edges = Edges::new(name, &src, &dst, num_src, num_dst, dev)?;
        let rel = Tensor::from_vec(rows, (kept, SCORED_FEATURES), dev)?;
        let (bias, gate) = if kept == 0 {
            (None, None)
        } else {
            let w: Vec<f32> = log_w.iter().map(|v| v.exp()).collect();
            (
                Some(Tensor::from_vec(log_w, kept, dev)?),
                Some(Tensor::from_vec(w, kept, dev)?),
            )
        };
        Ok(Pruned {
            edges: Edges {
                bias,
                gate,
                ..edges
            },
            rel,
            mean_weight: None,
            kept,
            pruned: total - kept,
        })
    }
}

/// The edge set `set` ([distance, bearing, heading difference] per edge) uploaded and, where
/// `caip` is given, pruned (inference) or re-weighted (training) by it: the edges, their
/// features, the kept/pruned counts and the mean soft weight (training), as both the agent
/// encoder (pl2a) and the decoder (pl2m) consume them. In inference on the CPU the candidates are
/// scored on the host and only the kept edges are uploaded ([`Caip::prune_set`]).
pub fn upload_pruned(
    caip: Option<&Caip>,
    name: &str,
    set: &EdgeSet,
    num_src: usize,
    num_dst: usize,
    dev: &Device,
    mode: Mode,
) -> Result<(Edges, Tensor, Option<super::CaipCounts>, Option<Tensor>)> {
    let pr = match caip {
        Some(c) if mode == Mode::Inference && dev.is_cpu() && !set.is_empty() => {
            c.prune_set(name, set, num_src, num_dst, dev)?
        }
        Some(c) => {
            let (edges, rel) = upload(name, set, SCORED_FEATURES, num_src, num_dst, dev)?;
            c.apply(name, edges, rel, num_src, mode)?
        }
        None => {
            let (edges, rel) = upload(name, set, SCORED_FEATURES, num_src, num_dst, dev)?;
            return Ok((edges, rel, None, None));
        }
    };
    let counts = super::CaipCounts {
        kept: pr.kept,
        pruned: pr.pruned,
    };
    Ok((pr.edges, pr.rel, Some(counts), pr.mean_weight))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    /// A CAIP scorer of hidden width 16 (θ 0.5, τ 0.1, radius 80 m), with the map of its variables.
    fn scorer(dev: &Device) -> (VarMap, Caip) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
        let caip = Caip::new(&vb.pp("c"), 16, 0.5, 0.1, 80.0).unwrap();
        (vm, caip)
    }

    /// Inference's host scorer and pruning against the composed scorer and `log_weight` (what
    /// training runs): the same scores to f32 rounding, the same kept edges (away from θ, where
    /// rounding cannot flip the choice) and the same log w and w on them.
    #[test]
    fn host_pruning_matches_the_composed_scorer() {
        let dev = Device::Cpu;
        let (vm, caip) = scorer(&dev);
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.ends_with("bias") {
                let t = Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap();
                var.set(&t).unwrap();
            }
        }
        let (e, ns, nd) = (3000usize, 40usize, 25usize);
        let u = |lo: f32, hi: f32| Tensor::rand(lo, hi, (e, 1), &dev).unwrap();
        let pi = std::f32::consts::PI;
        let rel = Tensor::cat(&[u(0.0, 80.0), u(-pi, pi), u(-pi, pi)], 1).unwrap();
        let composed = caip.scores(&rel).unwrap();
        let s_ref = composed.to_vec1::<f32>().unwrap();
        // θ in the widest gap between the middle fifth of the scores: no edge within rounding of
        // it, and about half of them kept.
        let mut sorted = s_ref.clone();
        sorted.sort_by(f32::total_cmp);
        let (lo, hi) = (e * 2 / 5, e * 3 / 5);
        let i = (lo..hi)
            .max_by(|&a, &b| (sorted[a + 1] - sorted[a]).total_cmp(&(sorted[b + 1] - sorted[b])))
            .unwrap();
        let theta = 0.5 * (sorted[i] + sorted[i + 1]);
        assert!(
            sorted[i + 1] - sorted[i] > 1e-5,
            "scores too close together"
        );
        vm.data().lock().unwrap()["c.theta"]
            .set(&Tensor::new(&[theta], &dev).unwrap())
            .unwrap();
        let host = caip.host().unwrap();
        assert_eq!(host.theta, theta);
        let s_host = kernel::scores(&host.scorer, &rel.flatten_all().unwrap().to_vec1().unwrap());
        for (a, b) in s_ref.iter().zip(&s_host) {
            assert!((a - b).abs() < 1e-6, "score {a} vs {b}");
        }
        let log_w_ref = caip
            .log_weight(&composed)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let src: Vec<u32> = (0..e as u32).map(|i| i * 7 % ns as u32).collect();
        let dst: Vec<u32> = (0..e as u32).map(|i| i % nd as u32).collect();
        let set = EdgeSet {
            src: src.clone(),
            dst: dst.clone(),
            rel: rel.flatten_all().unwrap().to_vec1().unwrap(),
            width: 3,
        };
        // The host path (inference on the CPU: only the kept edges uploaded) …
        let (edges, rel_kept, counts, mean) =
            upload_pruned(Some(&caip), "t", &set, ns, nd, &dev, Mode::Inference).unwrap();
        assert!(mean.is_none());
        let keep: Vec<usize> = (0..e).filter(|&i| s_ref[i] < theta).collect();
        assert!(
            keep.len() > e / 10 && keep.len() < e * 9 / 10,
            "kept {}",
            keep.len()
        );
        let counts = counts.unwrap();
        assert_eq!((counts.kept, counts.pruned), (keep.len(), e - keep.len()));
        // … keeps the edges that the composed path (`apply` on the uploaded set) keeps.
        let (all, _) = upload("t", &set, 3, ns, nd, &dev).unwrap();
        let composed_pr = caip
            .apply("t", all, rel.clone(), ns, Mode::Inference)
            .unwrap();
        assert_eq!(composed_pr.edges.dst_host, edges.dst_host);
        assert_eq!(&composed_pr.edges.src_host[..], &edges.src_host[..]);
        assert_eq!(edges.src.to_vec1::<u32>().unwrap()[..], edges.src_host[..]);
        assert_eq!(edges.dst.to_vec1::<u32>().unwrap(), edges.dst_host);
        let bias = edges.bias.as_ref().unwrap().to_vec1::<f32>().unwrap();
        let gate = edges.gate.as_ref().unwrap().to_vec1::<f32>().unwrap();
        let rel_kept = rel_kept.to_vec2::<f32>().unwrap();
        let rel_all = rel.to_vec2::<f32>().unwrap();
        assert_eq!(rel_kept.len(), keep.len());
        for (j, &i) in keep.iter().enumerate() {
            assert_eq!(edges.src_host[j], src[i]);
            assert_eq!(edges.dst_host[j], dst[i]);
            assert_eq!(rel_kept[j], rel_all[i]);
            assert!(
                (bias[j] - log_w_ref[i]).abs() < 1e-4,
                "log w {} vs {}",
                bias[j],
                log_w_ref[i]
            );
            assert!((gate[j] - log_w_ref[i].exp()).abs() < 1e-4);
        }
    }

    /// The host path refuses what `upload` refuses, for pruned candidates too: an index out of
    /// range or a non-finite feature anywhere in the set.
    #[test]
    fn host_pruning_checks_every_candidate() {
        let dev = Device::Cpu;
        let (_vm, caip) = scorer(&dev);
        let good = EdgeSet {
            src: vec![0, 1, 2],
            dst: vec![0, 0, 1],
            rel: vec![1.0, 0.1, 0.2, 5.0, -0.3, 0.4, 9.0, 1.0, -1.0],
            width: 3,
        };
        let run = |set: &EdgeSet| {
            upload_pruned(Some(&caip), "t", set, 3, 2, &dev, Mode::Inference).map(|r| r.2)
        };
        let counts = run(&good).unwrap().unwrap();
        assert_eq!(counts.kept + counts.pruned, 3);
        let mut bad_src = good.clone();
        bad_src.src[2] = 3;
        assert!(run(&bad_src).is_err());
        let mut bad_dst = good.clone();
        bad_dst.dst[1] = 2;
        assert!(run(&bad_dst).is_err());
        let mut bad_rel = good.clone();
        bad_rel.rel[7] = f32::NAN;
        assert!(run(&bad_rel).is_err());
        let mut bad_width = good;
        bad_width.width = 4;
        assert!(run(&bad_width).is_err());
    }
}
