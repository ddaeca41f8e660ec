//! The attention layer's inference kernel: for a block of destinations (their edges consecutive in
//! the destination-sorted CSR order of [`Segments`]), the edge embedding's LayerNorm and [k_r | v_r]
//! projection, the gathered node keys and values, the scores, the segment softmax (with CAIP's
//! logit bias and value gate) and the weighted sum — with the per-edge rows in a small buffer that
//! stays in cache.
//!
//! Why: the composed path (`model::attention::AttentionLayer::aggregate` in training: LayerNorm, Linear,
//! gather-add, scores, softmax, aggregate, plus a bias add and a gate multiply under CAIP) writes
//! and reads back [E, D], [E, 2·inner] (twice) and [E, K·H] (three to five times) intermediates per
//! layer call and dispatches each op to the worker pool separately. Here only q, the node keys and
//! values, r and the output touch memory.
//!
//! Inference only: no backward (training keeps the composed ops, whose gradients are tested). The
//! arithmetic and its order (edges in list order within a destination) are the composed ops', so
//! the two paths agree to rounding of the edge projection's matmul and of the vectorised exp
//! ([`super::math`]; `tests::fused_matches_composed`).

use super::gemm::add_matmul_flops;
use super::layer_norm::norm_rows;
use super::math::{exp, sigmoid};
use super::ops::{axpy, check, dot, with_rows, HeadShape, Rows, Segments};
use super::packed::PackedWeights;
use super::parallel::{par_row_blocks_when, uninit_rows};
use super::simd::avx2_dispatch;
use candle_core::{Result, Tensor};

/// Host copies of a layer's edge-embedding path: `attn_prenorm_r` and [W_kr | W_vr] (no bias: the
/// value bias rides on the node side).
#[derive(Debug)]
pub struct EdgeProjection {
    pub d: usize,
    pub ln_w: Vec<f32>,
    pub ln_b: Vec<f32>,
    /// [2·inner, D], packed.
    pub w: PackedWeights,
}

/// What one call attends over.
pub struct Core<'a> {
    /// [N·K, inner] query rows (row d·K + m for mode m of destination d); rows may lie apart.
    pub q: &'a Tensor,
    /// [k | v] rows, 2·inner wide: per source when `src` is given, else one per edge.
    pub kv: &'a Tensor,
    pub src: Option<&'a [u32]>,
    /// The raw edge embeddings r [E, D] and the projection that turns them into [k_r | v_r]
    /// (added to the gathered rows).
    pub edge: Option<(&'a Tensor, &'a EdgeProjection)>,
    pub seg: &'a Segments,
    pub shape: HeadShape,
    pub scale: f32,
    /// Per-edge logit bias and value gate (CAIP), [E] each.
    pub bias: Option<&'a [f32]>,
    pub gate: Option<&'a [f32]>,
}

/// Edges per inner block: its buffers (≈ 64 · (D + 2·inner + K·H) floats) stay in L1/L2. A
/// destination with more edges gets a block of its own.
const EDGE_BLOCK: usize = 128;

struct Args<'a> {
    q: Rows<'a>,
    kv: Rows<'a>,
    src: Option<&'a [u32]>,
    edge: Option<(Rows<'a>, &'a EdgeProjection)>,
    seg: &'a Segments,
    shape: HeadShape,
    scale: f32,
    bias: Option<&'a [f32]>,
    gate: Option<&'a [f32]>,
}

impl Args<'_> {
    #[inline(always)]
    fn source(&self, e: usize) -> usize {
        match self.src {
            Some(s) => s[e] as usize,
            None => e,
        }
    }
}

avx2_dispatch! {
    /// Output blocks (K rows of `inner`, zero on entry) of destinations `first..`.
    fn attend_rows(p: &Args, first: usize, block: &mut [f32]) {
        let HeadShape { modes, heads, head_dim: hd } = p.shape;
        let inner = heads * hd;
        let (w2, cols) = (2 * inner, modes * heads);
        let nd = block.len() / (modes * inner);
        let (mut rn, mut kvb, mut sc) = (Vec::new(), Vec::new(), Vec::new());
        let (mut raw, mut stats) = (Vec::new(), Vec::new());
        let (mut mx, mut den) = (vec![0f32; cols], vec![0f32; cols]);
        let mut d0 = 0;
        while d0 < nd {
            // Destinations d0..d1: at least one, more while their edges fit one block.
            let base = p.seg.offset(first + d0);
            let mut d1 = d0 + 1;
            while d1 < nd && p.seg.offset(first + d1 + 1) - base <= EDGE_BLOCK {
                d1 += 1;
            }
            let (edges, _) = p.seg.edges_of_range(first + d0..first + d1);
            let m = edges.len();
            if let Some((r, proj)) = &p.edge {
                let d = proj.d;
                raw.resize(m * d, 0.0);
                rn.resize(m * d, 0.0);
                kvb.resize(m * w2, 0.0);
                // The edges' rows of r, gathered, then normalised.
                for (row, &e) in raw.chunks_exact_mut(d).zip(edges) {
                    row.copy_from_slice(r.row(e as usize));
                }
                norm_rows(&raw, &proj.ln_w, &proj.ln_b, false, &mut rn, d, 0, &mut stats);
                // The gathered node keys and values, then [k_r | v_r] accumulated onto them.
                for (row, &e) in kvb.chunks_exact_mut(w2).zip(edges) {
                    row.copy_from_slice(p.kv.row(p.source(e as usize)));
                }
                if m > 0 {
                    // SAFETY: rn is m × d, proj.w is w2 × d, kvb holds m·w2 initialised values.
                    unsafe { proj.w.matmul(m, &rn, kvb.as_mut_ptr(), true) };
                }
            }
            let kv_row = |i: usize| -> &[f32] {
                match p.edge {
                    Some(_) => &kvb[i * w2..(i + 1) * w2],
                    None => p.kv.row(p.source(edges[i] as usize)),
                }
            };
            sc.resize(m * cols, 0.0);
            for d in d0..d1 {
                let dst = first + d;
                let (lo, hi) = (p.seg.offset(dst) - base, p.seg.offset(dst + 1) - base);
                if lo == hi {
                    continue;
                }
                // Scores, then the softmax per column over this destination's edges.
                for i in lo..hi {
                    let k = &kv_row(i)[..inner];
                    let b = p.bias.map(|b| b[edges[i] as usize]);
                    let row = &mut sc[i * cols..(i + 1) * cols];
                    for (mo, slots) in row.chunks_exact_mut(heads).enumerate() {
                        let qr = p.q.row(dst * modes + mo);
                        for ((o, qh), kh) in slots.iter_mut().zip(qr.chunks_exact(hd)).zip(k.chunks_exact(hd)) {
                            let s = dot(qh, kh) * p.scale;
                            *o = match b {
                                Some(b) => s + b,
                                None => s,
                            };
                        }
                    }
                }
                mx.fill(f32::NEG_INFINITY);
                for row in sc[lo * cols..hi * cols].chunks_exact(cols) {
                    for (a, &b) in mx.iter_mut().zip(row) {
                        *a = a.max(b);
                    }
                }
                den.fill(0.0);
                for row in sc[lo * cols..hi * cols].chunks_exact_mut(cols) {
                    for ((v, &mv), z) in row.iter_mut().zip(&mx).zip(den.iter_mut()) {
                        *v = exp(*v - mv);
                        *z += *v;
                    }
                }
                let out = &mut block[d * modes * inner..(d + 1) * modes * inner];
                for i in lo..hi {
                    let row = &mut sc[i * cols..(i + 1) * cols];
                    for (v, &z) in row.iter_mut().zip(&den) {
                        *v /= z;
                    }
                    if let Some(g) = p.gate {
                        let g = g[edges[i] as usize];
                        for v in row.iter_mut() {
                            *v *= g;
                        }
                    }
                    let v = &kv_row(i)[inner..];
                    for (om, am) in out.chunks_exact_mut(inner).zip(row.chunks_exact(heads)) {
                        for ((oh, vh), &w) in om.chunks_exact_mut(hd).zip(v.chunks_exact(hd)).zip(am) {
                            axpy(w, vh, oh);
                        }
                    }
                }
            }
            d0 = d1;
        }
    }
}

fn check_len(v: Option<&[f32]>, e: usize, what: &str) -> Result<()> {
    match v {
        Some(v) if v.len() != e => {
            candle_core::bail!("fused attention: {} {what} values for {e} edges", v.len())
        }
        _ => Ok(()),
    }
}

/// a_i = Σ_j α_ij v_ij for every query row, [N·K, inner] (zeros for destinations without edges).
pub fn attend(c: &Core) -> Result<Tensor> {
    let shape = c.shape;
    let HeadShape { modes, .. } = shape;
    let inner = shape.inner();
    let (e, n) = (c.seg.num_edges(), c.seg.num_dst());
    check_len(c.bias, e, "bias")?;
    check_len(c.gate, e, "gate")?;
    let mut out = vec![0f32; n * modes * inner];
    with_rows(c.q, "q", |q| {
        check(&q, n * modes, inner, "q")?;
        with_rows(c.kv, "kv", |kv| {
            if kv.width != 2 * inner {
                candle_core::bail!(
                    "fused attention: kv rows of {}, expected {}",
                    kv.width,
                    2 * inner
                );
            }
            match c.src {
                Some(src) => {
                    if src.len() != e {
                        candle_core::bail!("fused attention: {} sources for {e} edges", src.len());
                    }
                    if let Some(&bad) = src.iter().find(|&&s| s as usize >= kv.rows) {
                        candle_core::bail!(
                            "fused attention: source {bad} out of range (< {})",
                            kv.rows
                        );
                    }
                }
                None => check(&kv, e, 2 * inner, "per-edge kv")?,
            }
            let run = |edge: Option<(Rows, &EdgeProjection)>| -> Result<()> {
                // The work is per edge (and per edge projection), not per output row: split it
                // over the threads whenever there is enough of it.
                let width = edge.as_ref().map_or(0, |(r, _)| r.width);
                let work = e * (2 * inner) * (width + 2 * modes);
                let args = Args {
                    q,
                    kv,
                    src: c.src,
                    edge,
                    seg: c.seg,
                    shape,
                    scale: c.scale,
                    bias: c.bias,
                    gate: c.gate,
                };
                par_row_blocks_when(&mut out, modes * inner, work >= 1 << 18, |first, block| {
                    attend_rows(&args, first, block)
                });
                Ok(())
            };
            match c.edge {
                Some((r, proj)) => with_rows(r, "r", |r| {
                    check(&r, e, proj.d, "r")?;
                    if (proj.w.n(), proj.w.k()) != (2 * inner, proj.d)
                        || proj.ln_w.len() != proj.d
                        || proj.ln_b.len() != proj.d
                    {
                        candle_core::bail!(
                            "fused attention: edge projection weights do not match D {}",
                            proj.d
                        );
                    }
                    run(Some((r, proj)))
                }),
                None => run(None),
            }
        })
    })?;
    if let Some((_, proj)) = c.edge {
        add_matmul_flops(2 * (e * proj.d * 2 * inner) as u64);
    }
    Tensor::from_vec(out, (n * modes, inner), c.q.device())
}

/// The gated update u = a + σ(a · W_g,aᵀ + g_dn) ⊙ (s − a) in one pass (five elementwise ops in
/// the composed path): `agg` a and `g_agg` a · W_g,aᵀ [N, inner], `qsg` [N, 3·inner] = [q | s | g_dn].
pub fn gated_update(agg: &Tensor, g_agg: &Tensor, qsg: &Tensor) -> Result<Tensor> {
    let (n, inner) = agg.dims2()?;
    let out = with_rows(agg, "aggregate", |a| {
        with_rows(g_agg, "gate input", |ga| {
            with_rows(qsg, "q/s/gate rows", |qsg| {
                check(&ga, n, inner, "gate input")?;
                check(&qsg, n, 3 * inner, "q/s/gate rows")?;
                // SAFETY: the zip runs over all `inner` slots of each row.
                Ok(unsafe {
                    uninit_rows(n, inner, |i, row| {
                        let (ar, gr, sg) = (a.row(i), ga.row(i), qsg.row(i));
                        let (s, gd) = (&sg[inner..2 * inner], &sg[2 * inner..]);
                        for ((((o, &av), &gv), &sv), &dv) in
                            row.iter_mut().zip(ar).zip(gr).zip(s).zip(gd)
                        {
                            let g = sigmoid(gv + dv);
                            o.write(av + g * (sv - av));
                        }
                    })
                })
            })
        })
    })?;
    Tensor::from_vec(out, (n, inner), agg.device())
}
