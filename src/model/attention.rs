//! The gated graph attention layer of MODEL.md §2.3 (the reference `AttentionLayer`): multi-head
//! attention along an edge list with relative-position embeddings r, a gated self-update, pre- and
//! post-LayerNorms and a feed-forward block.
//!
//! Formulation: edge lists (keys and values gathered per edge with `index_select`; logits, segment
//! softmax and the weighted sum per destination in the kernels of `crate::kernels::ops`). Padded neighbours
//! ([N_dst, deg_max, …] + mask, batched matmul, softmax) were the alternative: ARCHITECTURE.md (engineering notes) measured
//! both at the same cost for a uniform 32 neighbours, but on a pl2a-like skewed degree distribution
//! (1,900 nodes, 5–60 neighbours, 32,874 edges; `tests::bench_formulations`, `--ignored`) the edge
//! list took 34 ms (1 thread) / 52 ms (2 threads, loaded machine) against 96 / 113 ms padded — the
//! padding does the work of the highest degree for every node. The decoder's mode broadcast (below)
//! is also natural in edge form.
//!
//! Mode broadcast: with `modes = K > 1` the destinations are K query nodes per edge destination
//! (node `i·K + k`), while the edge list, the sources and the r embeddings are per agent. Keys and
//! values (including W_kr ρ and W_vr ρ, the most expensive per-edge work) are computed once per edge
//! and broadcast over the K modes — the reference repeats r K times, so this is ~K× less edge work
//! with identical results (MODEL.md §9).

use super::edges::Edges;
use super::layers::{dropout, linear, LayerNorm};
use super::Mode;
use crate::kernels::attention::{self as fused, Core, EdgeProjection};
use crate::kernels::gemm::{linear_forward, matmul};
use crate::kernels::ops::{
    EdgeScores, GatherAdd, HeadShape, SegmentAggregate, SegmentSoftmax, Segments,
};
use crate::kernels::packed::{PackedLinear, PackedWeights};
use candle_core::{DType, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use std::sync::{Arc, OnceLock};

/// Whether the layer attends within one node set (one shared pre-norm) or across two.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flavour {
    SelfAttn,
    Bipartite,
}

#[derive(Clone, Debug)]
pub struct AttentionLayer {
    heads: usize,
    head_dim: usize,
    dropout: f32,
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    /// (to_k_r, to_v_r) when the layer has an edge embedding.
    to_r: Option<(Linear, Linear)>,
    to_s: Linear,
    to_g: Linear,
    to_out: Linear,
    ff1: Linear,
    ff2: Linear,
    prenorm_src: LayerNorm,
    /// `None` for self-attention: the source norm serves both ends.
    prenorm_dst: Option<LayerNorm>,
    prenorm_r: Option<LayerNorm>,
    postnorm: LayerNorm,
    ff_prenorm: LayerNorm,
    ff_postnorm: LayerNorm,
    /// The joined projections ([`Joined`]), built once for inference.
    joined: OnceLock<Arc<Joined>>,
}

/// The layer's projections joined for its fused matmuls: [q | s | W_g,dn] with their biases, W_g,a,
/// [k | v] with both value biases on the node side, and [k_r | v_r]; for inference weights also
/// the host copies the fused kernel ([`fused`]) projects edge embeddings with.
#[derive(Debug)]
struct Joined {
    qsg: Linear,
    g_agg: Tensor,
    kv: Linear,
    r: Option<Linear>,
    fused_r: Option<EdgeProjection>,
    /// Inference's node projections packed once ([`PackedLinear`]), with the host copies.
    packed: Option<NodeProjections>,
}

/// The per-node projections of a layer for inference: [q | s | g_dn], W_g,a, [k | v], to_out and
/// the feed-forward pair.
#[derive(Debug)]
struct NodeProjections {
    qsg: PackedLinear,
    g_agg: PackedLinear,
    kv: PackedLinear,
    to_out: PackedLinear,
    ff1: PackedLinear,
    ff2: PackedLinear,
}

/// A layer's keys and values over one source set and edge list ([`AttentionLayer::keys_values`]),
/// for calls that attend to the same sources repeatedly: the decoder's recurrent propose steps
/// query the same agent history, map and agents with the same layers, so the per-edge
/// [k | v] projections (the most expensive part of a layer) are computed once instead of once per
/// step.
#[derive(Clone, Debug)]
pub struct KeysValues {
    /// [E, 2·inner] per edge (with an edge embedding), or [N_s, 2·inner] per source (without).
    kv: Tensor,
    per_edge: bool,
}

/// What a layer call attends over: normalised sources (and raw edge embeddings), or keys and
/// values computed before.
enum Sources<'a> {
    Fresh {
        sn: &'a Tensor,
        r: Option<&'a Tensor>,
    },
    Cached(&'a KeysValues),
}

impl AttentionLayer {
    pub fn new(
        vb: &VarBuilder,
        hidden: usize,
        heads: usize,
        head_dim: usize,
        dropout: f32,
        flavour: Flavour,
        has_r: bool,
    ) -> Result<Self> {
        let inner = heads * head_dim;
        let to_r = if has_r {
            Some((
                linear(&vb.pp("to_k_r"), hidden, inner, false)?,
                linear(&vb.pp("to_v_r"), hidden, inner, true)?,
            ))
        } else {
            None
        };
        Ok(Self {
            heads,
            head_dim,
            dropout,
            to_q: linear(&vb.pp("to_q"), hidden, inner, true)?,
            to_k: linear(&vb.pp("to_k"), hidden, inner, false)?,
            to_v: linear(&vb.pp("to_v"), hidden, inner, true)?,
            to_r,
            to_s: linear(&vb.pp("to_s"), hidden, inner, true)?,
            to_g: linear(&vb.pp("to_g"), inner + hidden, inner, true)?,
            to_out: linear(&vb.pp("to_out"), inner, hidden, true)?,
            ff1: linear(&vb.pp("ff_mlp.0"), hidden, 4 * hidden, true)?,
            ff2: linear(&vb.pp("ff_mlp.3"), 4 * hidden, hidden, true)?,
            prenorm_src: LayerNorm::new(&vb.pp("attn_prenorm_x_src"), hidden)?,
            prenorm_dst: match flavour {
                Flavour::Bipartite => Some(LayerNorm::new(&vb.pp("attn_prenorm_x_dst"), hidden)?),
                Flavour::SelfAttn => None,
            },
            prenorm_r: if has_r {
                Some(LayerNorm::new(&vb.pp("attn_prenorm_r"), hidden)?)
            } else {
                None
            },
            postnorm: LayerNorm::new(&vb.pp("attn_postnorm"), hidden)?,
            ff_prenorm: LayerNorm::new(&vb.pp("ff_prenorm"), hidden)?,
            ff_postnorm: LayerNorm::new(&vb.pp("ff_postnorm"), hidden)?,
            joined: OnceLock::new(),
        })
    }

    /// Joins the projections. The gate's input cat(a, dn) · W_gᵀ splits into a · W_g,aᵀ +
    /// dn · W_g,dnᵀ, so everything computed from dn is one matmul [q | s | W_g,dn · dn + b_g] (no
    /// [N, inner + D] cat of the input, two matmul calls fewer). Keys and values side by side:
    /// k_j = W_k x_j + W_kr ρ, v_j = W_v x_j + b_v + W_vr ρ + b_vr, both biases on the node side
    /// (N_s rows instead of E), the edge matmul without one.
    fn join(&self, host_copies: bool) -> Result<Joined> {
        let inner = self.heads * self.head_dim;
        let wg = self.to_g.weight();
        let w = Tensor::cat(
            &[
                self.to_q.weight(),
                self.to_s.weight(),
                &wg.narrow(1, inner, wg.dim(1)? - inner)?,
            ],
            0,
        )?;
        let b = Tensor::cat(
            &[bias(&self.to_q)?, bias(&self.to_s)?, bias(&self.to_g)?],
            0,
        )?;
        let bv = bias(&self.to_v)?;
        let bv = match self.to_r.as_ref().and_then(|(_, v)| v.bias()) {
            Some(b) => (bv + b)?,
            None => bv,
        };
        let kv_b = Tensor::cat(&[&Tensor::zeros(inner, bv.dtype(), bv.device())?, &bv], 0)?;
        let kv_w = Tensor::cat(&[self.to_k.weight(), self.to_v.weight()], 0)?;
        let r = match &self.to_r {
            Some((k, v)) => Some(Linear::new(
                Tensor::cat(&[k.weight(), v.weight()], 0)?,
                None,
            )),
            None => None,
        };
        let fused_r = match (&r, &self.prenorm_r) {
            (Some(r), Some(norm)) if host_copies => {
                let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
                Some(EdgeProjection {
                    d: r.weight().dim(1)?,
                    ln_w: flat(norm.weight())?,
                    ln_b: flat(norm.bias())?,
                    w: {
                        let (n, k) = r.weight().dims2()?;
                        PackedWeights::new(flat(r.weight())?, n, k)
                    },
                })
            }
            _ => None,
        };
        let qsg = Linear::new(w, Some(b));
        let g_agg = wg.narrow(1, 0, inner)?;
        let kv = Linear::new(kv_w, Some(kv_b));
        let packed = if host_copies {
            let p = |l: &Linear| PackedLinear::new(l.weight(), l.bias());
            Some(NodeProjections {
                qsg: p(&qsg)?,
                g_agg: PackedLinear::new(&g_agg, None)?,
                kv: p(&kv)?,
                to_out: p(&self.to_out)?,
                ff1: p(&self.ff1)?,
                ff2: p(&self.ff2)?,
            })
        } else {
            None
        };
        Ok(Joined {
            qsg,
            g_agg,
            kv,
            r,
            fused_r,
            packed,
        })
    }

    /// [`Self::join`], once in inference; per call in training, so that updates are seen and
    /// gradients reach the reference-named tensors.
    fn joined(&self, mode: Mode) -> Result<Arc<Joined>> {
        if mode == Mode::Training {
            return Ok(Arc::new(self.join(false)?));
        }
        if let Some(j) = self.joined.get() {
            return Ok(j.clone());
        }
        let j = Arc::new(self.join(self.to_q.weight().dtype() == DType::F32)?);
        Ok(self.joined.get_or_init(|| j).clone())
    }

    /// Self-attention over one node set `x` [N, D] (K = 1).
    pub fn forward_self(
        &self,
        x: &Tensor,
        r: Option<&Tensor>,
        edges: &Edges,
        mode: Mode,
    ) -> Result<Tensor> {
        let xn = x.apply(&self.prenorm_src)?;
        self.attend(x, Sources::Fresh { sn: &xn, r }, &xn, edges, 1, mode)
    }

    /// Bipartite attention from `x_src` [N_s, D] to `x_dst` [N_d·modes, D].
    pub fn forward_bipartite(
        &self,
        x_src: &Tensor,
        x_dst: &Tensor,
        r: Option<&Tensor>,
        edges: &Edges,
        modes: usize,
        mode: Mode,
    ) -> Result<Tensor> {
        let sn = x_src.apply(&self.prenorm_src)?;
        let dn = x_dst.apply(self.prenorm_dst()?)?;
        self.attend(
            x_dst,
            Sources::Fresh { sn: &sn, r },
            &dn,
            edges,
            modes,
            mode,
        )
    }

    fn prenorm_dst(&self) -> Result<&LayerNorm> {
        match &self.prenorm_dst {
            Some(n) => Ok(n),
            None => candle_core::bail!("bipartite forward on a self-attention layer"),
        }
    }

    /// The keys and values of a bipartite layer over sources `x_src` [N_s, D] (with edge
    /// embeddings `r`), for [`Self::forward_bipartite_with`]: what [`Self::forward_bipartite`]
    /// computes from its sources on every call.
    pub fn keys_values(
        &self,
        x_src: &Tensor,
        r: Option<&Tensor>,
        edges: &Edges,
        mode: Mode,
    ) -> Result<KeysValues> {
        let joined = self.joined(mode)?;
        if edges.is_empty() {
            // Nothing to attend to (r is absent then): the layer's call gives a_i = 0.
            let w = joined.kv.weight();
            return Ok(KeysValues {
                kv: Tensor::zeros((0, w.dim(0)?), w.dtype(), w.device())?,
                per_edge: true,
            });
        }
        let sn = x_src.apply(&self.prenorm_src)?;
        let node = self.project_kv(&joined, &sn, mode)?;
        match (r, &joined.r, &self.prenorm_r) {
            (Some(r), Some(to_r), Some(norm)) => {
                let edge = linear_forward(to_r, &r.apply(norm)?)?;
                let src = edges.src_host.clone();
                Ok(KeysValues {
                    kv: node.apply_op2(&edge, GatherAdd { src })?,
                    per_edge: true,
                })
            }
            (None, None, None) => Ok(KeysValues {
                kv: node,
                per_edge: false,
            }),
            _ => candle_core::bail!(
                "attention: edge embedding given to a layer without one, or missing"
            ),
        }
    }

    /// [`Self::forward_bipartite`] with the sources' keys and values computed before (by
    /// [`Self::keys_values`] of this layer, on the same edges): the same result.
    pub fn forward_bipartite_with(
        &self,
        kv: &KeysValues,
        x_dst: &Tensor,
        edges: &Edges,
        modes: usize,
        mode: Mode,
    ) -> Result<Tensor> {
        let expected = if kv.per_edge {
            edges.len()
        } else {
            edges
                .src_host
                .iter()
                .map(|&s| s as usize + 1)
                .max()
                .unwrap_or(0)
        };
        if (kv.per_edge && kv.kv.dim(0)? != expected) || (!kv.per_edge && kv.kv.dim(0)? < expected)
        {
            candle_core::bail!(
                "attention: keys and values of {} rows for {} edges",
                kv.kv.dim(0)?,
                edges.len()
            );
        }
        let dn = x_dst.apply(self.prenorm_dst()?)?;
        self.attend(x_dst, Sources::Cached(kv), &dn, edges, modes, mode)
    }

    /// Steps 2–8 of §2.3 on normalised sources (or their keys and values) and destinations `dn`;
    /// `x_dst` is the residual.
    #[allow(clippy::too_many_arguments)]
    fn attend(
        &self,
        x_dst: &Tensor,
        sources: Sources,
        dn: &Tensor,
        edges: &Edges,
        modes: usize,
        mode: Mode,
    ) -> Result<Tensor> {
        let (nk, _) = dn.dims2()?;
        let inner = self.heads * self.head_dim;
        if nk != edges.num_dst * modes {
            candle_core::bail!(
                "attention: {nk} destination rows for {} nodes × {modes} modes",
                edges.num_dst
            );
        }
        let joined = self.joined(mode)?;
        let packed = self.packed(&joined, dn, mode);
        let qsg = match packed {
            Some(p) => p.qsg.forward(dn, false)?,
            None => linear_forward(&joined.qsg, dn)?,
        };
        let (q, s, g_dn) = (
            qsg.narrow(1, 0, inner)?,
            qsg.narrow(1, inner, inner)?,
            qsg.narrow(1, 2 * inner, inner)?,
        );
        let agg = if edges.is_empty() {
            // No incoming edge anywhere: a_i = 0 (the gated update below still runs).
            Tensor::zeros((nk, inner), dn.dtype(), dn.device())?
        } else {
            self.aggregate(&joined, sources, &q, edges, modes, mode)?
        };
        let g_agg = match packed {
            Some(p) => p.g_agg.forward(&agg, false)?,
            None => matmul(&agg, &joined.g_agg.t()?)?,
        };
        let u = if self.fused_runs(&agg, mode) {
            fused::gated_update(&agg, &g_agg, &qsg)?
        } else {
            let g = candle_nn::ops::sigmoid(&(g_agg + g_dn)?)?;
            (&agg + g.mul(&(s - &agg)?)?)?
        };
        if let Some(p) = packed {
            // The residual adds and the ReLU fused into the ops before them (one pool of
            // threads for the whole forward: candle's elementwise ops run on one thread).
            let y = self.postnorm.add_to(x_dst, &p.to_out.forward(&u, false)?)?;
            let h = p.ff1.forward(&y.apply(&self.ff_prenorm)?, true)?;
            let h = p.ff2.forward(&h, false)?;
            return self.ff_postnorm.add_to(&y, &h);
        }
        let y = (x_dst + linear_forward(&self.to_out, &u)?.apply(&self.postnorm)?)?;
        let h = linear_forward(&self.ff1, &y.apply(&self.ff_prenorm)?)?.relu()?;
        let h = linear_forward(&self.ff2, &dropout(&h, self.dropout, mode)?)?;
        y + h.apply(&self.ff_postnorm)?
    }

    /// a_i = Σ_j α_ij v_ij for every destination row, [N_d·modes, inner], from the queries `q`
    /// [N_d·modes, inner]: in inference the fused kernel of [`fused`], in training the
    /// differentiable kernels of [`crate::kernels::ops`].
    fn aggregate(
        &self,
        joined: &Joined,
        sources: Sources,
        q: &Tensor,
        edges: &Edges,
        modes: usize,
        mode: Mode,
    ) -> Result<Tensor> {
        let (h, hd) = (self.heads, self.head_dim);
        let inner = h * hd;
        let e = edges.len();
        let seg = Segments::new(&edges.dst_host, edges.num_dst)?;
        let shape = HeadShape {
            modes,
            heads: h,
            head_dim: hd,
        };
        let scale = 1.0 / (hd as f32).sqrt();
        if self.fused_runs(q, mode) {
            let host = |t: &Option<Tensor>| t.as_ref().map(|t| t.to_vec1::<f32>()).transpose();
            let (bias, gate) = (host(&edges.bias)?, host(&edges.gate)?);
            let gathered = Some(&edges.src_host[..]);
            let fresh;
            let (kv, src, edge) = match sources {
                Sources::Fresh { sn, r } => {
                    fresh = self.project_kv(joined, sn, mode)?;
                    let edge = match (r, &joined.fused_r) {
                        (Some(r), Some(proj)) => Some((r, proj)),
                        (None, None) => None,
                        _ => candle_core::bail!(
                            "attention: edge embedding given to a layer without one, or missing"
                        ),
                    };
                    (&fresh, gathered, edge)
                }
                Sources::Cached(c) => (&c.kv, if c.per_edge { None } else { gathered }, None),
            };
            return fused::attend(&Core {
                q,
                kv,
                src,
                edge,
                seg: &seg,
                shape,
                scale,
                bias: bias.as_deref(),
                gate: gate.as_deref(),
            });
        }
        // Keys and values side by side, [E, 2·inner]: one node matmul, one gather and one edge
        // matmul ([`Self::join`]).
        let kv = match sources {
            Sources::Cached(c) if c.per_edge => c.kv.clone(),
            Sources::Cached(c) => c.kv.index_select(&edges.src, 0)?,
            Sources::Fresh { sn, r } => match (r, &joined.r, &self.prenorm_r) {
                (Some(r), Some(to_r), Some(norm)) => {
                    let node = linear_forward(&joined.kv, sn)?;
                    let edge = linear_forward(to_r, &r.apply(norm)?)?;
                    let src = edges.src_host.clone();
                    node.apply_op2(&edge, GatherAdd { src })?
                }
                (None, None, None) => {
                    linear_forward(&joined.kv, sn)?.index_select(&edges.src, 0)?
                }
                _ => candle_core::bail!(
                    "attention: edge embedding given to a layer without one, or missing"
                ),
            },
        };
        let (k, v) = (kv.narrow(1, 0, inner)?, kv.narrow(1, inner, inner)?);
        let scores = q.apply_op2(
            &k,
            EdgeScores {
                seg: seg.clone(),
                shape,
                scale,
            },
        )?;
        let scores = match &edges.bias {
            Some(b) => scores.broadcast_add(&b.reshape((e, 1))?)?,
            None => scores,
        };
        let alpha = scores.apply_op1(SegmentSoftmax { seg: seg.clone() })?;
        let mut alpha = dropout(&alpha, self.dropout, mode)?;
        // CAIP's value gate w_e: Σ α (w v) = Σ (α w) v, applied on the [E, K·H] weights instead of
        // the [E, inner] values.
        if let Some(g) = &edges.gate {
            alpha = alpha.broadcast_mul(&g.reshape((e, 1))?)?;
        }
        alpha.apply_op2(&v, SegmentAggregate { seg, shape })
    }

    /// Whether the fused kernels run: in inference, for f32 on the CPU (the only kernels
    /// written); training needs the composed ops' backward.
    fn fused_runs(&self, q: &Tensor, mode: Mode) -> bool {
        mode == Mode::Inference && q.device().is_cpu() && q.dtype() == DType::F32
    }

    /// The packed node projections of `joined`, where the fused kernels run on `x`.
    fn packed<'a>(
        &self,
        joined: &'a Joined,
        x: &Tensor,
        mode: Mode,
    ) -> Option<&'a NodeProjections> {
        joined.packed.as_ref().filter(|_| self.fused_runs(x, mode))
    }

    /// [k | v] of the normalised sources `sn`: packed in inference, `linear_forward` otherwise.
    fn project_kv(&self, joined: &Joined, sn: &Tensor, mode: Mode) -> Result<Tensor> {
        match self.packed(joined, sn, mode) {
            Some(p) => p.kv.forward(sn, false),
            None => linear_forward(&joined.kv, sn),
        }
    }
}

/// A layer's bias, refusing a layer built without one (every layer that calls this has one).
fn bias(l: &Linear) -> Result<Tensor> {
    match l.bias() {
        Some(b) => Ok(b.clone()),
        None => candle_core::bail!("attention: projection without the expected bias"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, D};
    use candle_nn::VarMap;

    type M = Vec<Vec<f64>>;

    fn get(vm: &VarMap, name: &str) -> M {
        let data = vm.data().lock().unwrap();
        let t = data[name].as_tensor().to_dtype(DType::F64).unwrap();
        match t.rank() {
            1 => vec![t.to_vec1::<f64>().unwrap()],
            _ => t.to_vec2::<f64>().unwrap(),
        }
    }

    fn lin(x: &[f64], w: &M, b: Option<&M>) -> Vec<f64> {
        w.iter()
            .enumerate()
            .map(|(o, row)| {
                row.iter().zip(x).map(|(a, b)| a * b).sum::<f64>() + b.map_or(0.0, |b| b[0][o])
            })
            .collect()
    }

    fn ln(x: &[f64], w: &M, b: &M) -> Vec<f64> {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / n;
        x.iter()
            .enumerate()
            .map(|(i, a)| (a - m) / (v + 1e-5).sqrt() * w[0][i] + b[0][i])
            .collect()
    }

    /// The layer against a direct transcription of MODEL.md §2.3 (f64, loops over edges), on a
    /// tiny bipartite graph with r, one destination without edges, and K = 2 broadcast modes.
    #[test]
    fn matches_hand_computed_attention() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let (d, heads, hd) = (8, 2, 4);
        let layer =
            AttentionLayer::new(&vb.pp("l"), d, heads, hd, 0.0, Flavour::Bipartite, true).unwrap();
        // Perturb every LayerNorm so none is the identity.
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("norm") {
                let t = (var.as_tensor() + Tensor::randn(0f32, 0.3, var.shape(), &dev).unwrap())
                    .unwrap();
                var.set(&t).unwrap();
            }
        }
        let (ns, nd, modes) = (3, 3, 2);
        let src = [0u32, 1, 2, 0, 2];
        let dst = [0u32, 0, 0, 1, 1]; // destination 2 has no edge
        let xs = Tensor::randn(0f32, 1.0, (ns, d), &dev).unwrap();
        let xd = Tensor::randn(0f32, 1.0, (nd * modes, d), &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (src.len(), d), &dev).unwrap();
        let edges = Edges::new("test", &src, &dst, ns, nd, &dev).unwrap();
        let ours = layer
            .forward_bipartite(&xs, &xd, Some(&r), &edges, modes, Mode::Training)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec2::<f64>()
            .unwrap();

        let g = |n: &str| get(&vm, &format!("l.{n}"));
        let xs = xs.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let xd = xd.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let r = r.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let sn: M = xs
            .iter()
            .map(|x| {
                ln(
                    x,
                    &g("attn_prenorm_x_src.weight"),
                    &g("attn_prenorm_x_src.bias"),
                )
            })
            .collect();
        let rn: M = r
            .iter()
            .map(|x| ln(x, &g("attn_prenorm_r.weight"), &g("attn_prenorm_r.bias")))
            .collect();
        for node in 0..nd * modes {
            let i = node / modes;
            let dn = ln(
                &xd[node],
                &g("attn_prenorm_x_dst.weight"),
                &g("attn_prenorm_x_dst.bias"),
            );
            let q = lin(&dn, &g("to_q.weight"), Some(&g("to_q.bias")));
            let mut agg = vec![0.0; heads * hd];
            let incoming: Vec<usize> = (0..src.len()).filter(|&e| dst[e] as usize == i).collect();
            for h in 0..heads {
                let mut logits = Vec::new();
                let mut vals = Vec::new();
                for &e in &incoming {
                    let j = src[e] as usize;
                    let k: Vec<f64> = lin(&sn[j], &g("to_k.weight"), None)
                        .iter()
                        .zip(lin(&rn[e], &g("to_k_r.weight"), None))
                        .map(|(a, b)| a + b)
                        .collect();
                    let v: Vec<f64> = lin(&sn[j], &g("to_v.weight"), Some(&g("to_v.bias")))
                        .iter()
                        .zip(lin(&rn[e], &g("to_v_r.weight"), Some(&g("to_v_r.bias"))))
                        .map(|(a, b)| a + b)
                        .collect();
                    logits.push(
                        (0..hd).map(|c| q[h * hd + c] * k[h * hd + c]).sum::<f64>()
                            / (hd as f64).sqrt(),
                    );
                    vals.push(v);
                }
                let z: f64 = logits.iter().map(|l| l.exp()).sum();
                for (l, v) in logits.iter().zip(&vals) {
                    for c in 0..hd {
                        agg[h * hd + c] += l.exp() / z * v[h * hd + c];
                    }
                }
            }
            let cat: Vec<f64> = agg.iter().chain(dn.iter()).copied().collect();
            let gate: Vec<f64> = lin(&cat, &g("to_g.weight"), Some(&g("to_g.bias")))
                .iter()
                .map(|a| 1.0 / (1.0 + (-a).exp()))
                .collect();
            let s = lin(&dn, &g("to_s.weight"), Some(&g("to_s.bias")));
            let u: Vec<f64> = (0..heads * hd)
                .map(|c| agg[c] + gate[c] * (s[c] - agg[c]))
                .collect();
            let o = ln(
                &lin(&u, &g("to_out.weight"), Some(&g("to_out.bias"))),
                &g("attn_postnorm.weight"),
                &g("attn_postnorm.bias"),
            );
            let y: Vec<f64> = xd[node].iter().zip(&o).map(|(a, b)| a + b).collect();
            let hdn: Vec<f64> = lin(
                &ln(&y, &g("ff_prenorm.weight"), &g("ff_prenorm.bias")),
                &g("ff_mlp.0.weight"),
                Some(&g("ff_mlp.0.bias")),
            )
            .into_iter()
            .map(|a| a.max(0.0))
            .collect();
            let ff = ln(
                &lin(&hdn, &g("ff_mlp.3.weight"), Some(&g("ff_mlp.3.bias"))),
                &g("ff_postnorm.weight"),
                &g("ff_postnorm.bias"),
            );
            for c in 0..d {
                let want = y[c] + ff[c];
                assert!(
                    (ours[node][c] - want).abs() < 1e-4,
                    "node {node} ch {c}: {} vs {want}",
                    ours[node][c]
                );
            }
        }
    }

    /// The layer twice: with training variables (run in [`Mode::Training`]: composed ops) and
    /// with the same values as plain tensors (run in [`Mode::Inference`]: the fused kernels).
    fn both_paths(
        d: usize,
        heads: usize,
        hd: usize,
        flavour: Flavour,
        has_r: bool,
    ) -> (AttentionLayer, AttentionLayer) {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let composed = AttentionLayer::new(&vb.pp("l"), d, heads, hd, 0.0, flavour, has_r).unwrap();
        // Perturb every weight, LayerNorms and biases included, so none is trivial.
        let mut tensors = std::collections::HashMap::new();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let t =
                (var.as_tensor() + Tensor::randn(0f32, 0.3, var.shape(), &dev).unwrap()).unwrap();
            var.set(&t).unwrap();
            tensors.insert(name.clone(), var.as_tensor().detach().copy().unwrap());
        }
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
        let fused = AttentionLayer::new(&vb.pp("l"), d, heads, hd, 0.0, flavour, has_r).unwrap();
        (composed, fused)
    }

    /// A skewed edge list: destination i gets (i · 37) mod 150 edges (some none, some more than
    /// the kernel's block of 64), sources spread over `ns`.
    fn skewed_edges(ns: usize, nd: usize) -> (Vec<u32>, Vec<u32>) {
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for i in 0..nd {
            for j in 0..(i * 37) % 150 {
                src.push(((i * 31 + j * 17) % ns) as u32);
                dst.push(i as u32);
            }
        }
        // Not destination-sorted, as the graph builder's lists need not be.
        let n = src.len();
        let perm: Vec<usize> = (0..n).map(|e| (e * 7919) % n).collect();
        (
            perm.iter().map(|&e| src[e]).collect(),
            perm.iter().map(|&e| dst[e]).collect(),
        )
    }

    /// The fused inference kernel against the composed ops at the shipped size (hidden 32, 2
    /// heads) and QCNet's (hidden 128, 8 heads): bipartite with edge embeddings, K = 1 and the
    /// decoder's K = 6, with CAIP's logit bias and value gate; self-attention without edge
    /// embeddings; and keys and values computed once ([`AttentionLayer::keys_values`]) on both
    /// paths.
    #[test]
    fn fused_matches_composed() {
        use crate::kernels::testing::{max_abs, max_abs_diff};
        let dev = Device::Cpu;
        for (d, heads, hd) in [(32, 2, 16), (128, 8, 16)] {
            let (ns, nd) = (45, 30);
            let (src, dst) = skewed_edges(ns, nd);
            let e = src.len();
            for (modes, caip) in [(1, false), (6, true), (1, true)] {
                let (composed, fused) = both_paths(d, heads, hd, Flavour::Bipartite, true);
                let mut edges = Edges::new("test", &src, &dst, ns, nd, &dev).unwrap();
                if caip {
                    let w = Tensor::rand(0.05f32, 1.0, e, &dev).unwrap();
                    edges.bias = Some(w.log().unwrap());
                    edges.gate = Some(w);
                }
                let xs = Tensor::randn(0f32, 1.0, (ns, d), &dev).unwrap();
                let xd = Tensor::randn(0f32, 1.0, (nd * modes, d), &dev).unwrap();
                let r = Tensor::randn(0f32, 1.0, (e, d), &dev).unwrap();
                let c = composed
                    .forward_bipartite(&xs, &xd, Some(&r), &edges, modes, Mode::Training)
                    .unwrap();
                let f = fused
                    .forward_bipartite(&xs, &xd, Some(&r), &edges, modes, Mode::Inference)
                    .unwrap();
                let diff = max_abs_diff(&c, &f);
                assert!(
                    diff < 1e-4 * max_abs(&c).max(1.0),
                    "hidden {d} modes {modes} caip {caip}: fused differs by {diff}"
                );
                for (layer, reference, mode) in [
                    (&composed, &c, Mode::Training),
                    (&fused, &f, Mode::Inference),
                ] {
                    let kv = layer.keys_values(&xs, Some(&r), &edges, mode).unwrap();
                    let y = layer
                        .forward_bipartite_with(&kv, &xd, &edges, modes, mode)
                        .unwrap();
                    let diff = max_abs_diff(&y, reference);
                    assert!(
                        diff < 1e-4 * max_abs(reference).max(1.0),
                        "hidden {d} modes {modes}: {mode:?} with cached keys differs by {diff}"
                    );
                }
            }
            let (composed, fused) = both_paths(d, heads, hd, Flavour::SelfAttn, false);
            let (src, dst) = skewed_edges(nd, nd);
            let edges = Edges::new("self", &src, &dst, nd, nd, &dev).unwrap();
            let x = Tensor::randn(0f32, 1.0, (nd, d), &dev).unwrap();
            let c = composed
                .forward_self(&x, None, &edges, Mode::Training)
                .unwrap();
            let f = fused
                .forward_self(&x, None, &edges, Mode::Inference)
                .unwrap();
            let diff = max_abs_diff(&c, &f);
            assert!(
                diff < 1e-4 * max_abs(&c).max(1.0),
                "hidden {d} self: {diff}"
            );
        }
    }

    /// Keys and values for other edges than a call's are refused, not read out of range.
    #[test]
    fn cached_keys_must_fit_the_edges() {
        let dev = Device::Cpu;
        let (_, layer) = both_paths(8, 2, 4, Flavour::Bipartite, true);
        let few = Edges::new("few", &[0, 1], &[0, 0], 2, 1, &dev).unwrap();
        let many = Edges::new("many", &[0, 1, 1], &[0, 0, 0], 2, 1, &dev).unwrap();
        let xs = Tensor::randn(0f32, 1.0, (2, 8), &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (2, 8), &dev).unwrap();
        let kv = layer
            .keys_values(&xs, Some(&r), &few, Mode::Inference)
            .unwrap();
        let xd = Tensor::randn(0f32, 1.0, (1, 8), &dev).unwrap();
        assert!(layer
            .forward_bipartite_with(&kv, &xd, &few, 1, Mode::Inference)
            .is_ok());
        assert!(layer
            .forward_bipartite_with(&kv, &xd, &many, 1, Mode::Inference)
            .is_err());
        // No edges (CAIP pruned them all): no edge embedding either, and the same result as the
        // uncached call.
        let none = Edges::new("none", &[], &[], 2, 1, &dev).unwrap();
        let kv = layer
            .keys_values(&xs, None, &none, Mode::Inference)
            .unwrap();
        let cached = layer
            .forward_bipartite_with(&kv, &xd, &none, 1, Mode::Inference)
            .unwrap();
        let fresh = layer
            .forward_bipartite(&xs, &xd, None, &none, 1, Mode::Inference)
            .unwrap();
        assert_eq!(crate::kernels::testing::max_abs_diff(&cached, &fresh), 0.0);
    }

    /// Edge list vs padded neighbours on the golden pl2a shape (24,531 edges into 1,900
    /// agent-time nodes, skewed degrees, D 128, 8 heads): the attention core, forward only.
    /// `cargo test --release --lib bench_formulations -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_formulations() {
        let dev = Device::Cpu;
        let (n, ns, h, hd) = (1900usize, 83usize, 8usize, 16usize);
        let inner = h * hd;
        // Skewed degrees like pl2a: most nodes see 5–20 polygons, some up to 60.
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for i in 0..n {
            let deg = if i % 10 == 0 { 60 } else { 5 + (i * 7) % 16 };
            for j in 0..deg {
                src.push(((i * 31 + j * 17) % ns) as u32);
                dst.push(i as u32);
            }
        }
        let e = src.len();
        let q = Tensor::randn(0f32, 1.0, (n, inner), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (ns, inner), &dev).unwrap();
        let kr = Tensor::randn(0f32, 1.0, (e, inner), &dev).unwrap();
        let edges = Edges::new("bench", &src, &dst, ns, n, &dev).unwrap();
        let time = |f: &dyn Fn() -> Tensor| {
            f();
            let t0 = std::time::Instant::now();
            for _ in 0..10 {
                f();
            }
            t0.elapsed().as_secs_f64() * 100.0
        };
        let seg = Segments::new(&edges.dst_host, n).unwrap();
        let shape = HeadShape {
            modes: 1,
            heads: h,
            head_dim: hd,
        };
        let edge_list = || {
            let ke = (k.index_select(&edges.src, 0).unwrap() + &kr).unwrap();
            let sc = q
                .apply_op2(
                    &ke,
                    EdgeScores {
                        seg: seg.clone(),
                        shape,
                        scale: 1.0,
                    },
                )
                .unwrap();
            let a = sc.apply_op1(SegmentSoftmax { seg: seg.clone() }).unwrap();
            a.apply_op2(
                &ke,
                SegmentAggregate {
                    seg: seg.clone(),
                    shape,
                },
            )
            .unwrap()
        };
        // Padded: [N, deg_max] slots, missing ones point at edge 0 and are masked with −1e9.
        let deg_max = 60;
        let mut slot = vec![0u32; n * deg_max];
        let mut mask = vec![-1e9f32; n * deg_max];
        let mut fill = vec![0usize; n];
        for (ei, &d) in dst.iter().enumerate() {
            let d = d as usize;
            slot[d * deg_max + fill[d]] = ei as u32;
            mask[d * deg_max + fill[d]] = 0.0;
            fill[d] += 1;
        }
        let slot = Tensor::from_vec(slot, n * deg_max, &dev).unwrap();
        let mask = Tensor::from_vec(mask, (n, 1, deg_max), &dev).unwrap();
        let padded = || {
            let ke = (k.index_select(&edges.src, 0).unwrap() + &kr).unwrap();
            let kp = ke
                .index_select(&slot, 0)
                .unwrap()
                .reshape((n, deg_max, h, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap();
            let qp = q.reshape((n, h, 1, hd)).unwrap();
            let sc = qp
                .matmul(&kp.transpose(2, 3).unwrap())
                .unwrap()
                .squeeze(2)
                .unwrap(); // [n, h, deg]
            let sc = sc.broadcast_add(&mask).unwrap();
            let a = candle_nn::ops::softmax(&sc, D::Minus1)
                .unwrap()
                .unsqueeze(2)
                .unwrap(); // [n, h, 1, deg]
            a.matmul(&kp).unwrap().reshape((n, inner)).unwrap()
        };
        let (a, b) = (edge_list(), padded());
        let diff = crate::kernels::testing::max_abs_diff(&a, &b);
        println!(
            "edges {e}: edge list {:.2} ms, padded {:.2} ms (max diff {diff:.1e})",
            time(&edge_list),
            time(&padded)
        );
    }
}
