//! Fused kernels of the edge-list attention (`model::attention::AttentionLayer::aggregate`), each a candle
//! custom op with a hand-written backward (the model is trained through them).
//!
//! Why: composed from candle ops, one attention layer gathered q per edge ([E, K·inner], K modes),
//! multiplied and summed it with k, copied the logits to the host for the per-destination maximum,
//! and zero-filled and `index_add`ed two [N, ·] tensors — about 15 ops, five of them over [E, K·inner]
//! tensors, while the useful work is two dot products per edge, head and mode. Here the same
//! arithmetic runs in three passes that read q, k, v in place:
//!
//! * [`EdgeScores`]: s[e, m·H + h] = (q[dst(e)·K + m, h] · k[e, h]) · scale;
//! * [`SegmentSoftmax`]: softmax of s over the edges into each destination, per column;
//! * [`SegmentAggregate`]: out[d·K + m, h] = Σ_{e → d} α[e, m·H + h] · v[e, h].
//!
//! The arithmetic (and its summation order: edges in list order within a destination) is the
//! composed version's, so results agree to the last bit or so. k and v may be column slices of one
//! wider [E, 2·inner] tensor (the fused K/V projection): rows only need a constant stride.

use super::parallel::{par_row_blocks, par_rows, uninit_row_blocks, uninit_rows};
use super::simd::avx2_dispatch;
use super::storage::f32_data;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Storage, Tensor};
use std::mem::MaybeUninit;
use std::sync::Arc;

/// The edges into each destination (CSR): `order[offsets[d]..offsets[d + 1]]` are the edges of `d`,
/// in edge-list order. Built once per layer call (O(E)) and shared by the three ops. (Grouping by
/// source instead serves [`GatherAdd`]'s backward.)
#[derive(Debug)]
pub struct Segments {
    dst: Vec<u32>,
    offsets: Vec<usize>,
    order: Vec<u32>,
}

impl Segments {
    pub fn new(dst: &[u32], num_dst: usize) -> Result<Arc<Self>> {
        let mut offsets = vec![0usize; num_dst + 1];
        for &d in dst {
            let Some(slot) = offsets.get_mut(d as usize + 1) else {
                candle_core::bail!("segments: destination {d} out of range (< {num_dst})");
            };
            *slot += 1;
        }
        for i in 0..num_dst {
            offsets[i + 1] += offsets[i];
        }
        let mut fill = offsets[..num_dst].to_vec();
        let mut order = vec![0u32; dst.len()];
        for (e, &d) in dst.iter().enumerate() {
            order[fill[d as usize]] = e as u32;
            fill[d as usize] += 1;
        }
        Ok(Arc::new(Self {
            dst: dst.to_vec(),
            offsets,
            order,
        }))
    }

    pub(super) fn num_dst(&self) -> usize {
        self.offsets.len() - 1
    }

    pub(super) fn num_edges(&self) -> usize {
        self.dst.len()
    }

    pub(super) fn edges_of(&self, d: usize) -> &[u32] {
        &self.order[self.offsets[d]..self.offsets[d + 1]]
    }

    /// The edges of destinations `ds` (consecutive), in CSR order, and where the first one's start.
    pub(super) fn edges_of_range(&self, ds: std::ops::Range<usize>) -> (&[u32], usize) {
        let start = self.offsets[ds.start];
        (&self.order[start..self.offsets[ds.end]], start)
    }

    /// Position of destination `d`'s first edge in CSR order.
    pub(super) fn offset(&self, d: usize) -> usize {
        self.offsets[d]
    }
}

/// Layout of the per-edge and per-destination tensors: `modes` query rows per destination,
/// `heads` × `head_dim` channels.
#[derive(Clone, Copy, Debug)]
pub struct HeadShape {
    pub modes: usize,
    pub heads: usize,
    pub head_dim: usize,
}

impl HeadShape {
    pub(super) fn inner(&self) -> usize {
        self.heads * self.head_dim
    }

    /// Columns of the score / weight tensors: one per mode and head.
    pub(super) fn cols(&self) -> usize {
        self.modes * self.heads
    }
}

/// A 2-D f32 tensor whose rows are contiguous but may lie `stride` apart (a column slice).
pub(super) struct Rows<'a> {
    data: &'a [f32],
    stride: usize,
    pub(super) rows: usize,
    pub(super) width: usize,
}

impl Rows<'_> {
    #[inline]
    pub(super) fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.stride..i * self.stride + self.width]
    }
}

fn rows<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<Rows<'a>> {
    let v = f32_data(s, "attention kernel", what)?;
    let &[rows, width] = l.dims() else {
        candle_core::bail!("attention kernel: {what} must be 2-D, got {:?}", l.dims());
    };
    let st = l.stride();
    if width > 1 && st[1] != 1 {
        candle_core::bail!("attention kernel: {what} rows must be contiguous (strides {st:?})");
    }
    let stride = if rows > 1 { st[0] } else { width };
    let data = &v[l.start_offset()..];
    if rows > 0 && (rows - 1) * stride + width > data.len() {
        candle_core::bail!("attention kernel: {what} layout exceeds its storage");
    }
    Ok(Rows {
        data,
        stride,
        rows,
        width,
    })
}

/// Runs `f` on the rows of a CPU tensor without copying it (the backward passes get tensors).
pub(super) fn with_rows<R>(t: &Tensor, what: &str, f: impl FnOnce(Rows) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(rows(s, layout, what)?),
        _ => candle_core::bail!("attention kernel: {what} must be on the CPU"),
    }
}

pub(super) fn check(r: &Rows, rows: usize, width: usize, what: &str) -> Result<()> {
    if r.rows != rows || r.width != width {
        candle_core::bail!(
            "attention kernel: {what} is [{}, {}], expected [{rows}, {width}]",
            r.rows,
            r.width
        );
    }
    Ok(())
}

/// a · b with 8 independent partial sums, so that the loop vectorises (a float sum may not be
/// reordered by the compiler on its own).
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .fold(0.0, |acc, (x, y)| acc + x * y);
    let mut acc = [0f32; 8];
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
pub(super) fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

fn tensor(v: Vec<f32>, shape: (usize, usize), like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, shape, like.device())
}

/// What the score kernel reads.
struct ScoreArgs<'a> {
    q: Rows<'a>,
    k: Rows<'a>,
    dst: &'a [u32],
    shape: HeadShape,
    scale: f32,
}

avx2_dispatch! {
    /// Score rows `first..` of `block` (K·H slots each, all written).
    fn score_rows(p: &ScoreArgs, first: usize, block: &mut [MaybeUninit<f32>]) {
        let HeadShape { modes, heads, head_dim: hd } = p.shape;
        for (i, row) in block.chunks_exact_mut(modes * heads).enumerate() {
            let ei = first + i;
            let kr = p.k.row(ei);
            let base = p.dst[ei] as usize * modes;
            for (m, slots) in row.chunks_exact_mut(heads).enumerate() {
                let qr = p.q.row(base + m);
                // q and k rows hold exactly `heads` chunks of `hd`: one per slot.
                for ((o, qh), kh) in slots.iter_mut().zip(qr.chunks_exact(hd)).zip(kr.chunks_exact(hd)) {
                    o.write(dot(qh, kh) * p.scale);
                }
            }
        }
    }
}

/// What the aggregation kernel reads.
struct AggregateArgs<'a> {
    a: Rows<'a>,
    v: Rows<'a>,
    seg: &'a Segments,
    shape: HeadShape,
}

avx2_dispatch! {
    /// Output blocks (K rows of `inner`) of destinations `first..`: Σ over the destination's edges of
    /// α[e, m·H + h] · v[e, h].
    fn aggregate_rows(p: &AggregateArgs, first: usize, block: &mut [f32]) {
        let HeadShape { modes, heads, head_dim: hd } = p.shape;
        let inner = heads * hd;
        for (i, out) in block.chunks_exact_mut(modes * inner).enumerate() {
            for &ei in p.seg.edges_of(first + i) {
                let (ar, vr) = (p.a.row(ei as usize), p.v.row(ei as usize));
                for (om, am) in out.chunks_exact_mut(inner).zip(ar.chunks_exact(heads)) {
                    for ((oh, vh), &w) in om.chunks_exact_mut(hd).zip(vr.chunks_exact(hd)).zip(am) {
                        axpy(w, vh, oh);
                    }
                }
            }
        }
    }
}

avx2_dispatch! {
    /// Rows `first..` of node[src[e]] + edge[e] (all slots written).
    fn gather_add_rows(
        node: &Rows,
        edge: &Rows,
        src: &[u32],
        first: usize,
        block: &mut [MaybeUninit<f32>],
    ) {
        for (i, row) in block.chunks_exact_mut(node.width).enumerate() {
            let ei = first + i;
            let (a, b) = (node.row(src[ei] as usize), edge.row(ei));
            for ((o, &x), &y) in row.iter_mut().zip(a).zip(b) {
                o.write(x + y);
            }
        }
    }
}

/// Attention logits per edge: `q` [N·K, inner] (query rows), `k` [E, inner] → [E, K·H].
pub struct EdgeScores {
    pub seg: Arc<Segments>,
    pub shape: HeadShape,
    pub scale: f32,
}

impl CustomOp2 for EdgeScores {
    fn name(&self) -> &'static str {
        "lanet-edge-scores"
    }

    fn cpu_fwd(
        &self,
        sq: &CpuStorage,
        lq: &Layout,
        sk: &CpuStorage,
        lk: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let modes = self.shape.modes;
        let (e, c) = (self.seg.num_edges(), self.shape.cols());
        let q = rows(sq, lq, "q")?;
        let k = rows(sk, lk, "k")?;
        check(&q, self.seg.num_dst() * modes, self.shape.inner(), "q")?;
        check(&k, e, self.shape.inner(), "k")?;
        let args = ScoreArgs {
            q,
            k,
            dst: &self.seg.dst,
            shape: self.shape,
            scale: self.scale,
        };
        // SAFETY: `score_rows` writes every slot of its rows.
        let out =
            unsafe { uninit_row_blocks(e, c, |first, block| score_rows(&args, first, block)) };
        Ok((CpuStorage::F32(out), (e, c).into()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let HeadShape {
            modes,
            heads,
            head_dim: hd,
        } = self.shape;
        let inner = self.shape.inner();
        let (e, n) = (self.seg.num_edges(), self.seg.num_dst());
        let seg = &self.seg;
        let scale = self.scale;
        let grad = grad.contiguous()?;
        let (gq, gk) = with_rows(&grad, "score gradient", |g| {
            with_rows(q, "q", |q| {
                with_rows(k, "k", |k| {
                    // dq[d·K + m, h] = scale · Σ_{e → d} g[e, m·H + h] · k[e, h]: one output block per
                    // destination, so destinations run in parallel without write conflicts.
                    let mut gq = vec![0f32; n * modes * inner];
                    par_rows(&mut gq, modes * inner, |d, block| {
                        for &ei in seg.edges_of(d) {
                            let (gr, kr) = (g.row(ei as usize), k.row(ei as usize));
                            for m in 0..modes {
                                for h in 0..heads {
                                    let span = h * hd..(h + 1) * hd;
                                    let o = m * inner;
                                    axpy(
                                        scale * gr[m * heads + h],
                                        &kr[span.clone()],
                                        &mut block[o + span.start..o + span.end],
                                    );
                                }
                            }
                        }
                    });
                    // dk[e, h] = scale · Σ_m g[e, m·H + h] · q[dst(e)·K + m, h].
                    let mut gk = vec![0f32; e * inner];
                    par_rows(&mut gk, inner, |ei, row| {
                        let gr = g.row(ei);
                        let base = seg.dst[ei] as usize * modes;
                        for m in 0..modes {
                            let qr = q.row(base + m);
                            for h in 0..heads {
                                let span = h * hd..(h + 1) * hd;
                                axpy(scale * gr[m * heads + h], &qr[span.clone()], &mut row[span]);
                            }
                        }
                    });
                    Ok((gq, gk))
                })
            })
        })?;
        Ok((
            Some(tensor(gq, (n * modes, inner), q)?),
            Some(tensor(gk, (e, inner), k)?),
        ))
    }
}

/// Softmax of logits [E, C] over the edges into each destination, per column. The maximum is
/// subtracted first (exactly as the reference's `softmax` of PyG does), so exp never overflows.
pub struct SegmentSoftmax {
    pub seg: Arc<Segments>,
}

impl CustomOp1 for SegmentSoftmax {
    fn name(&self) -> &'static str {
        "lanet-segment-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = rows(s, l, "scores")?;
        let (e, n, c) = (self.seg.num_edges(), self.seg.num_dst(), x.width);
        check(&x, e, c, "scores")?;
        let dst = &self.seg.dst;
        // Max and sum per destination in edge order (serial: C is the number of heads × modes, so
        // this is a small fraction of the layer), exp and division per edge in parallel.
        let mut mx = vec![f32::NEG_INFINITY; n * c];
        for (ei, &d) in dst.iter().enumerate() {
            let m = &mut mx[d as usize * c..(d as usize + 1) * c];
            for (a, &b) in m.iter_mut().zip(x.row(ei)) {
                *a = a.max(b);
            }
        }
        // SAFETY: the zip runs over all c slots of the row (x's rows and mx's blocks have c).
        let mut out = unsafe {
            uninit_rows(e, c, |ei, row| {
                let d = dst[ei] as usize;
                let m = &mx[d * c..(d + 1) * c];
                for ((o, &v), &mv) in row.iter_mut().zip(x.row(ei)).zip(m) {
                    o.write((v - mv).exp());
                }
            })
        };
        let mut den = vec![0f32; n * c];
        for (row, &d) in out.chunks_exact(c).zip(dst) {
            for (a, &b) in den[d as usize * c..(d as usize + 1) * c]
                .iter_mut()
                .zip(row)
            {
                *a += b;
            }
        }
        par_rows(&mut out, c, |ei, row| {
            let d = dst[ei] as usize;
            for (o, &z) in row.iter_mut().zip(&den[d * c..(d + 1) * c]) {
                *o /= z;
            }
        });
        Ok((CpuStorage::F32(out), (e, c).into()))
    }

    fn bwd(&self, _x: &Tensor, alpha: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (e, n) = (self.seg.num_edges(), self.seg.num_dst());
        let dst = &self.seg.dst;
        let grad = grad.contiguous()?;
        let gx = with_rows(alpha, "softmax output", |a| {
            with_rows(&grad, "softmax gradient", |g| {
                let c = a.width;
                check(&g, e, c, "softmax gradient")?;
                // dx = α ⊙ (g − Σ_{e' → d} α g), per destination d and column.
                let mut dots = vec![0f32; n * c];
                for (ei, &d) in dst.iter().enumerate() {
                    let acc = &mut dots[d as usize * c..(d as usize + 1) * c];
                    for ((s, &av), &gv) in acc.iter_mut().zip(a.row(ei)).zip(g.row(ei)) {
                        *s += av * gv;
                    }
                }
                let mut gx = vec![0f32; e * c];
                par_rows(&mut gx, c, |ei, row| {
                    let d = dst[ei] as usize;
                    let s = &dots[d * c..(d + 1) * c];
                    for (i, o) in row.iter_mut().enumerate() {
                        *o = a.row(ei)[i] * (g.row(ei)[i] - s[i]);
                    }
                });
                Ok((gx, c))
            })
        })?;
        Ok(Some(tensor(gx.0, (e, gx.1), alpha)?))
    }
}

/// Weighted sum of edge values into their destinations: `alpha` [E, K·H], `v` [E, inner] →
/// [N·K, inner] (mode m of destination d in row d·K + m). Destinations without edges get zeros.
pub struct SegmentAggregate {
    pub seg: Arc<Segments>,
    pub shape: HeadShape,
}

impl CustomOp2 for SegmentAggregate {
    fn name(&self) -> &'static str {
        "lanet-segment-aggregate"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        la: &Layout,
        sv: &CpuStorage,
        lv: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (modes, inner) = (self.shape.modes, self.shape.inner());
        let (e, n) = (self.seg.num_edges(), self.seg.num_dst());
        let a = rows(sa, la, "alpha")?;
        let v = rows(sv, lv, "v")?;
        check(&a, e, self.shape.cols(), "alpha")?;
        check(&v, e, inner, "v")?;
        let mut out = vec![0f32; n * modes * inner];
        // One output block (K rows) per destination: parallel over destinations, edges in list
        // order within each (the order `index_add` sums in).
        let args = AggregateArgs {
            a,
            v,
            seg: &self.seg,
            shape: self.shape,
        };
        par_row_blocks(&mut out, modes * inner, |first, block| {
            aggregate_rows(&args, first, block)
        });
        Ok((CpuStorage::F32(out), (n * modes, inner).into()))
    }

    fn bwd(
        &self,
        alpha: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let HeadShape {
            modes,
            heads,
            head_dim: hd,
        } = self.shape;
        let (inner, cols) = (self.shape.inner(), self.shape.cols());
        let e = self.seg.num_edges();
        let dst = &self.seg.dst;
        let grad = grad.contiguous()?;
        let (ga, gv) = with_rows(&grad, "aggregate gradient", |g| {
            with_rows(alpha, "alpha", |a| {
                with_rows(v, "v", |v| {
                    // dα[e, m·H + h] = g[dst(e)·K + m, h] · v[e, h].
                    let mut ga = vec![0f32; e * cols];
                    par_rows(&mut ga, cols, |ei, row| {
                        let vr = v.row(ei);
                        let base = dst[ei] as usize * modes;
                        for m in 0..modes {
                            let gr = g.row(base + m);
                            for h in 0..heads {
                                let span = h * hd..(h + 1) * hd;
                                row[m * heads + h] = dot(&gr[span.clone()], &vr[span]);
                            }
                        }
                    });
                    // dv[e, h] = Σ_m α[e, m·H + h] · g[dst(e)·K + m, h].
                    let mut gv = vec![0f32; e * inner];
                    par_rows(&mut gv, inner, |ei, row| {
                        let ar = a.row(ei);
                        let base = dst[ei] as usize * modes;
                        for m in 0..modes {
                            let gr = g.row(base + m);
                            for h in 0..heads {
                                let span = h * hd..(h + 1) * hd;
                                axpy(ar[m * heads + h], &gr[span.clone()], &mut row[span]);
                            }
                        }
                    });
                    Ok((ga, gv))
                })
            })
        })?;
        Ok((
            Some(tensor(ga, (e, cols), alpha)?),
            Some(tensor(gv, (e, inner), v)?),
        ))
    }
}

/// k/v rows per edge: out[e] = node[src[e]] + edge[e] for per-node projections `node` [N_s, W] and
/// per-edge ones `edge` [E, W] — `index_select` and `add` in one pass, without the gathered
/// [E, W] intermediate.
pub struct GatherAdd {
    pub src: Arc<[u32]>,
}

impl CustomOp2 for GatherAdd {
    fn name(&self) -> &'static str {
        "lanet-gather-add"
    }

    fn cpu_fwd(
        &self,
        sn: &CpuStorage,
        ln: &Layout,
        se: &CpuStorage,
        le: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let node = rows(sn, ln, "node rows")?;
        let edge = rows(se, le, "edge rows")?;
        let (e, w) = (self.src.len(), node.width);
        check(&edge, e, w, "edge rows")?;
        if let Some(&bad) = self.src.iter().find(|&&i| i as usize >= node.rows) {
            candle_core::bail!("gather-add: source {bad} out of range (< {})", node.rows);
        }
        // SAFETY: `gather_add_rows` writes every slot of its rows.
        let out = unsafe {
            uninit_row_blocks(e, w, |first, block| {
                gather_add_rows(&node, &edge, &self.src, first, block)
            })
        };
        Ok((CpuStorage::F32(out), (e, w).into()))
    }

    fn bwd(
        &self,
        node: &Tensor,
        _edge: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, w) = node.dims2()?;
        // Sum of the gradient rows per source, grouped like the attention's destinations (edges in
        // list order, as `index_add` sums).
        let by_src = Segments::new(&self.src, n)?;
        let grad = grad.contiguous()?;
        let gn = with_rows(&grad, "gather-add gradient", |g| {
            let mut gn = vec![0f32; n * w];
            par_rows(&mut gn, w, |s, row| {
                for &ei in by_src.edges_of(s) {
                    for (o, &v) in row.iter_mut().zip(g.row(ei as usize)) {
                        *o += v;
                    }
                }
            });
            Ok(gn)
        })?;
        Ok((Some(tensor(gn, (n, w), node)?), Some(grad)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::{max_abs_diff, probe_backward};
    use candle_core::{Device, Var, D};

    /// The composed candle version the kernels replace (the model's previous code path).
    fn composed(
        q: &Tensor,
        kv: &Tensor,
        src_dst: (&[u32], &[u32]),
        n: usize,
        shape: HeadShape,
        scale: f64,
    ) -> Tensor {
        let (dst_host, dev) = (src_dst.1, q.device());
        let HeadShape {
            modes,
            heads: h,
            head_dim: hd,
        } = shape;
        let inner = h * hd;
        let e = dst_host.len();
        let dst = Tensor::from_slice(dst_host, e, dev).unwrap();
        let k = kv.narrow(1, 0, inner).unwrap();
        let v = kv.narrow(1, inner, inner).unwrap();
        let qe = q
            .reshape((n, modes * inner))
            .unwrap()
            .index_select(&dst, 0)
            .unwrap()
            .reshape((e, modes, h, hd))
            .unwrap();
        let scores = (qe
            .broadcast_mul(&k.reshape((e, 1, h, hd)).unwrap())
            .unwrap()
            .sum(D::Minus1)
            .unwrap()
            * scale)
            .unwrap()
            .reshape((e, modes * h))
            .unwrap();
        // Per-destination max, detached, as the previous code computed it on the host.
        let s = scores.detach().to_vec2::<f32>().unwrap();
        let mut mx = vec![vec![f32::NEG_INFINITY; modes * h]; n];
        for (row, &d) in s.iter().zip(dst_host) {
            for (a, &b) in mx[d as usize].iter_mut().zip(row) {
                *a = a.max(b);
            }
        }
        let shift: Vec<f32> = dst_host
            .iter()
            .flat_map(|&d| mx[d as usize].clone())
            .collect();
        let shift = Tensor::from_vec(shift, (e, modes * h), dev).unwrap();
        let ex = (scores - shift).unwrap().exp().unwrap();
        let den = Tensor::zeros((n, modes * h), ex.dtype(), dev)
            .unwrap()
            .index_add(&dst, &ex, 0)
            .unwrap();
        let alpha = ex.div(&den.index_select(&dst, 0).unwrap()).unwrap();
        let msg = alpha
            .reshape((e, modes, h, 1))
            .unwrap()
            .broadcast_mul(&v.reshape((e, 1, h, hd)).unwrap())
            .unwrap()
            .reshape((e, modes * inner))
            .unwrap();
        Tensor::zeros((n, modes * inner), msg.dtype(), dev)
            .unwrap()
            .index_add(&dst, &msg, 0)
            .unwrap()
            .reshape((n * modes, inner))
            .unwrap()
    }

    fn fused(
        q: &Tensor,
        kv: &Tensor,
        dst: &[u32],
        n: usize,
        shape: HeadShape,
        scale: f32,
    ) -> Tensor {
        let seg = Segments::new(dst, n).unwrap();
        let inner = shape.inner();
        let k = kv.narrow(1, 0, inner).unwrap();
        let v = kv.narrow(1, inner, inner).unwrap();
        let s = q
            .apply_op2(
                &k,
                EdgeScores {
                    seg: seg.clone(),
                    shape,
                    scale,
                },
            )
            .unwrap();
        let a = s.apply_op1(SegmentSoftmax { seg: seg.clone() }).unwrap();
        a.apply_op2(&v, SegmentAggregate { seg, shape }).unwrap()
    }

    /// Kernels against the composed ops, values and gradients of q and of the joint [k | v]
    /// tensor (read through column slices, as the layer does): unsorted destinations, one
    /// destination without edges, K = 3 broadcast modes, and the K = 1 case.
    #[test]
    fn kernels_match_composed_ops_forward_and_backward() {
        let dev = Device::Cpu;
        let src = [2u32, 0, 1, 3, 0, 2, 1, 3, 3];
        let dst = [1u32, 0, 1, 3, 3, 0, 1, 1, 0]; // destination 2 has no edge
        let n = 4;
        for modes in [1usize, 3] {
            let shape = HeadShape {
                modes,
                heads: 2,
                head_dim: 3,
            };
            let inner = shape.inner();
            let q =
                Var::from_tensor(&(Tensor::randn(0f32, 1.5, (n * modes, inner), &dev).unwrap()))
                    .unwrap();
            let kv =
                Var::from_tensor(&Tensor::randn(0f32, 1.5, (src.len(), 2 * inner), &dev).unwrap())
                    .unwrap();
            let probe = Tensor::randn(0f32, 1.0, (n * modes, inner), &dev).unwrap();
            let scale = 0.5;
            let ours = fused(q.as_tensor(), kv.as_tensor(), &dst, n, shape, scale as f32);
            let theirs = composed(q.as_tensor(), kv.as_tensor(), (&src, &dst), n, shape, scale);
            let d = max_abs_diff(&ours, &theirs);
            assert!(d < 1e-6, "modes {modes}: forward differs by {d}");
            // The empty destination gets zeros in every mode.
            let empty = ours.narrow(0, 2 * modes, modes).unwrap();
            assert_eq!(max_abs_diff(&empty, &empty.zeros_like().unwrap()), 0.0);
            let g1 = probe_backward(&ours, &probe);
            let g2 = probe_backward(&theirs, &probe);
            for (var, name) in [(&q, "q"), (&kv, "kv")] {
                let a = g1.get(var.as_tensor()).expect("kernel gradient missing");
                let b = g2.get(var.as_tensor()).unwrap();
                let d = max_abs_diff(a, b);
                let size = max_abs_diff(b, &b.zeros_like().unwrap());
                assert!(size > 1e-3, "{name}: gradient is trivially zero");
                assert!(d < 1e-5, "modes {modes}: gradient of {name} differs by {d}");
            }
        }
    }

    /// GatherAdd against index_select + add, values and both gradients, reading `node` through a
    /// column slice.
    #[test]
    fn gather_add_matches_index_select_add() {
        let dev = Device::Cpu;
        let src = [2u32, 0, 2, 1, 2];
        let wide = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap()).unwrap();
        let edge = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap()).unwrap();
        let node = wide.as_tensor().narrow(1, 2, 3).unwrap();
        let idx = Tensor::from_slice(&src, 5, &dev).unwrap();
        let ours = node
            .apply_op2(
                edge.as_tensor(),
                GatherAdd {
                    src: Arc::from(&src[..]),
                },
            )
            .unwrap();
        let theirs =
            (node.contiguous().unwrap().index_select(&idx, 0).unwrap() + edge.as_tensor()).unwrap();
        assert_eq!(max_abs_diff(&ours, &theirs), 0.0);
        let probe = Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap();
        let g1 = probe_backward(&ours, &probe);
        let g2 = probe_backward(&theirs, &probe);
        for v in [&wide, &edge] {
            let a = g1.get(v.as_tensor()).expect("gather-add gradient missing");
            assert!(max_abs_diff(a, g2.get(v.as_tensor()).unwrap()) < 1e-6);
        }
        assert!(Tensor::zeros((2, 3), candle_core::DType::F32, &dev)
            .unwrap()
            .apply_op2(
                edge.as_tensor(),
                GatherAdd {
                    src: Arc::from(&src[..])
                }
            )
            .is_err());
    }

    #[test]
    fn segments_group_edges_in_list_order() {
        let seg = Segments::new(&[2, 0, 2, 1, 0], 4).unwrap();
        assert_eq!(seg.edges_of(0), &[1, 4]);
        assert_eq!(seg.edges_of(1), &[3]);
        assert_eq!(seg.edges_of(2), &[0, 2]);
        assert!(seg.edges_of(3).is_empty());
        assert!(Segments::new(&[4], 4).is_err());
    }
}
