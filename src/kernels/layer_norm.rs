//! LayerNorm over the last dimension as one custom op with its own backward: candle's fused
//! `LayerNorm` and `ops::layer_norm` have *no* backward and fail silently (ARCHITECTURE.md,
//! engineering notes), and the composed `ops::layer_norm_slow` costs about 8 tensor ops per call
//! on the hottest path of the model. Optionally with the ReLU that follows most LayerNorms, and for
//! G stacked inputs written side by side (the Fourier embedding's first LayerNorms).

use super::ops::{check, with_rows};
use super::parallel::{uninit_row_blocks, uninit_rows};
use super::simd::avx2_dispatch;
use super::storage::f32_contiguous;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use std::mem::MaybeUninit;

/// PyTorch's default LayerNorm epsilon, which the reference uses everywhere.
pub const LN_EPS: f32 = 1e-5;

/// relu?(LayerNorm(x) · w + b) over the last dimension of `x` (any shape [.., D]), differentiable
/// in all three inputs.
pub fn forward(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Result<Tensor> {
    x.contiguous()?.apply_op3(w, b, LayerNormOp::plain(relu))
}

/// relu(LayerNorm_g(x[g])) for G stacked inputs `x` [G, N, D], one LayerNorm each (weights and
/// biases `w`, `b` [G·D], group after group), written side by side and followed by a column of 1s:
/// [N, G·D + 1]. Differentiable in all three inputs.
pub fn relu_groups_with_ones(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (g, _, d) = x.dims3()?;
    if w.dim(0)? != g * d {
        candle_core::bail!(
            "layer norm: norms of width {} for inputs of width {d}",
            w.dim(0)? / g.max(1)
        );
    }
    x.contiguous()?.apply_op3(
        w,
        b,
        LayerNormOp {
            relu: true,
            groups: Some(g),
        },
    )
}

/// The fused op: y = (x − mean) / sqrt(var + eps) · w + b per row of the last dimension, then
/// optionally ReLU. `groups: None`: any input shape [.., D], kept. `groups: Some(G)`: the input is
/// [G, N, D], the weight and bias [G·D] (one LayerNorm per group), group g's rows land in columns
/// g·D.. of a [N, G·D + 1] output whose last column is 1.
struct LayerNormOp {
    relu: bool,
    groups: Option<usize>,
}

impl LayerNormOp {
    fn plain(relu: bool) -> Self {
        Self { relu, groups: None }
    }

    fn num_groups(&self) -> usize {
        self.groups.unwrap_or(1)
    }

    /// Width of an output row: D, or G·D + 1 when grouped.
    fn out_width(&self, d: usize) -> usize {
        match self.groups {
            Some(g) => g * d + 1,
            None => d,
        }
    }
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    f32_contiguous(s, l, "layer norm", what)
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "lanet-layer-norm"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(sx, lx, "input")?;
        let w = f32_slice(sw, lw, "weight")?;
        let b = f32_slice(sb, lb, "bias")?;
        let g = self.num_groups();
        let d = w.len() / g.max(1);
        let dims = lx.dims();
        if d == 0
            || w.len() != g * d
            || x.len() % d != 0
            || b.len() != w.len()
            || dims.last() != Some(&d)
            || (self.groups.is_some() && (dims.len() != 3 || dims[0] != g))
        {
            candle_core::bail!(
                "layer norm: input {dims:?} does not match {g} group(s) of width {d}"
            );
        }
        let n = x.len() / (g * d);
        let width = self.out_width(d);
        let p = LnParams {
            x,
            w,
            b,
            n,
            d,
            relu: self.relu,
            ones: self.groups.is_some(),
        };
        // SAFETY: `ln_block` writes every slot of the rows it is given.
        let y = unsafe { uninit_row_blocks(n, width, |first, block| ln_block(&p, first, block)) };
        let shape: Shape = match self.groups {
            Some(_) => (n, width).into(),
            None => lx.shape().clone(),
        };
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.num_groups();
        let d = w.dim(0)? / g;
        let width = self.out_width(d);
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ws = w.to_vec1::<f32>()?;
        let bs = b.to_vec1::<f32>()?;
        let gs = grad.flatten_all()?.to_vec1::<f32>()?;
        let n = xs.len() / (g * d);
        let mut dx = vec![0f32; xs.len()];
        let mut dw = vec![0f32; g * d];
        let mut db = vec![0f32; g * d];
        let mut xhat = vec![0f32; d];
        let mut gh = vec![0f32; d];
        let mut gy = vec![0f32; d];
        for gi in 0..g {
            let (w, b) = (&ws[gi * d..(gi + 1) * d], &bs[gi * d..(gi + 1) * d]);
            for row in 0..n {
                let xr = &xs[(gi * n + row) * d..(gi * n + row + 1) * d];
                // Output row `row`, group gi's columns (the column of 1s has no gradient).
                let gr = &gs[row * width + gi * d..row * width + (gi + 1) * d];
                let dxr = &mut dx[(gi * n + row) * d..(gi * n + row + 1) * d];
                let (mean, rstd) = row_stats(xr);
                let (mut m1, mut m2) = (0f32, 0f32);
                for i in 0..d {
                    xhat[i] = (xr[i] - mean) * rstd;
                    // ReLU passes the gradient where its input is ≥ 0, as candle's `relu`.
                    gy[i] = if self.relu && xhat[i] * w[i] + b[i] < 0.0 {
                        0.0
                    } else {
                        gr[i]
                    };
                    gh[i] = gy[i] * w[i];
                    m1 += gh[i];
                    m2 += gh[i] * xhat[i];
                    dw[gi * d + i] += gy[i] * xhat[i];
                    db[gi * d + i] += gy[i];
                }
                m1 /= d as f32;
                m2 /= d as f32;
                for i in 0..d {
                    dxr[i] = rstd * (gh[i] - m1 - xhat[i] * m2);
                }
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, g * d, dev)?),
            Some(Tensor::from_vec(db, g * d, dev)?),
        ))
    }
}

/// Inputs of the LayerNorm kernel: `x` [G, N, D] (G = `w.len() / d`), one weight and bias row of
/// width D per group; `ones` appends a column of 1s to each output row.
struct LnParams<'a> {
    x: &'a [f32],
    w: &'a [f32],
    b: &'a [f32],
    n: usize,
    d: usize,
    relu: bool,
    ones: bool,
}

avx2_dispatch! {
    /// Output rows `first..` (each G·D (+ 1) wide, all slots written): group g's slice of row r is
    /// the normalised x[g, r], then the 1.
    fn ln_block(p: &LnParams, first: usize, block: &mut [MaybeUninit<f32>]) {
        let (n, d) = (p.n, p.d);
        let g = p.w.len() / d;
        let width = g * d + usize::from(p.ones);
        let rows = block.len() / width.max(1);
        // Eight rows at a time where AVX2 and the width allow ([`norm_rows`]'s path, the same
        // bits as the row-by-row loop below), then the rest row by row.
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if d % 8 == 0 && rows >= 8 && std::arch::is_x86_feature_detected!("avx2") {
            while done + 8 <= rows {
                for (gi, (w, b)) in p.w.chunks_exact(d).zip(p.b.chunks_exact(d)).enumerate() {
                    // SAFETY: AVX2 present (checked); rows first + done.. of group gi hold 8·d
                    // values of x; their outputs (d slots from gi·d, stride `width`) lie in
                    // `block`'s rows done..done + 8; writing through the raw pointer initialises
                    // the slots.
                    unsafe {
                        avx::norm8(
                            p.x.as_ptr().add((gi * n + first + done) * d),
                            w,
                            b,
                            p.relu,
                            block.as_mut_ptr().add(done * width + gi * d) as *mut f32,
                            width,
                        )
                    };
                }
                if p.ones {
                    for r in done..done + 8 {
                        block[r * width + g * d].write(1.0);
                    }
                }
                done += 8;
            }
        }
        for (i, yr) in block.chunks_exact_mut(width).enumerate().skip(done) {
            let row = first + i;
            if p.ones {
                yr[g * d].write(1.0);
            }
            for (gi, ((yg, w), b)) in yr
                .chunks_exact_mut(d)
                .zip(p.w.chunks_exact(d))
                .zip(p.b.chunks_exact(d))
                .enumerate()
            {
                let xr = &p.x[(gi * n + row) * d..(gi * n + row + 1) * d];
                let (mean, rstd) = row_stats(xr);
                for (((o, &xv), &wv), &bv) in yg.iter_mut().zip(xr).zip(w).zip(b) {
                    let v = (xv - mean) * rstd * wv + bv;
                    o.write(if p.relu { v.max(0.0) } else { v });
                }
            }
        }
    }
}

/// res + LayerNorm(x) · w + b for 2-D `res`, `x` [N, D] in one pass (the attention layer's residual
/// connections around its post-norms): inference only, no backward. The arithmetic is the
/// composed ops' (LayerNorm, then one add), so the two agree exactly.
pub fn add_to_residual(res: &Tensor, x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (n, d) = x.dims2()?;
    let (w, b) = (w.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
    if w.len() != d || b.len() != d {
        candle_core::bail!(
            "layer norm: norm of width {} for rows of width {d}",
            w.len()
        );
    }
    let out = with_rows(res, "residual", |r| {
        with_rows(x, "input", |xr| {
            check(&r, n, d, "residual")?;
            // SAFETY: every slot of each row is written.
            Ok(unsafe {
                uninit_rows(n, d, |i, row| {
                    let xi = xr.row(i);
                    let (mean, rstd) = row_stats(xi);
                    for ((((o, &xv), &wv), &bv), &rv) in
                        row.iter_mut().zip(xi).zip(&w).zip(&b).zip(r.row(i))
                    {
                        o.write(rv + ((xv - mean) * rstd * wv + bv));
                    }
                })
            })
        })
    })?;
    Tensor::from_vec(out, (n, d), x.device())
}

/// Sum of a row with 8 independent accumulators (lets the compiler vectorise a float reduction,
/// which it may not reorder on its own), the accumulators added pairwise ([`tree8`]) as
/// [`avx::norm8`] adds them for eight rows at once.
#[inline(always)]
fn sum8(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += f(c[i]);
        }
    }
    tree8(&acc) + tail.iter().map(|&v| f(v)).sum::<f32>()
}

/// ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7)): the order of two rounds of `hadd` and one
/// add across the 128-bit halves.
#[inline(always)]
fn tree8(a: &[f32; 8]) -> f32 {
    ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
}

/// Mean and 1/sqrt(biased variance + eps) of one row, two-pass (mean, then centred squares) as
/// PyTorch's CPU kernel, which keeps parity with the reference at 1e-6.
#[inline(always)]
pub(crate) fn row_stats(x: &[f32]) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum8(x, |v| v) / n;
    let var = sum8(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + LN_EPS).sqrt())
}

/// out[i] = relu?(LayerNorm(x[i]) · w + b) for the m rows of `x` (width D = `w.len()`), each output
/// row at `out[i · stride + offset..][..D]`. The same arithmetic as [`row_stats`] row by row, but
/// every row's mean and variance first, then all the 1/sqrt in one vectorised pass, then the
/// normalisation: the per-row sqrt and division no longer stall each row's chain (the fused
/// kernels' LayerNorms over 32-wide rows were latency-bound, perf). `stats` is scratch space.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn norm_rows(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    relu: bool,
    out: &mut [f32],
    stride: usize,
    offset: usize,
    stats: &mut Vec<f32>,
) {
    let d = w.len();
    let m = x.len() / d;
    let mut start = 0;
    #[cfg(target_arch = "x86_64")]
    if d % 8 == 0 && m >= 8 && b.len() == d && std::arch::is_x86_feature_detected!("avx2") {
        assert!(
            out.len() >= (m - 1) * stride + offset + d && stride >= d,
            "norm_rows: output too short"
        );
        while start + 8 <= m {
            // SAFETY: AVX2 present (checked); rows start.. of x hold 8·d values, and their output
            // rows (stride `stride` ≥ d, d slots from `offset`) lie inside `out` (asserted).
            unsafe {
                avx::norm8(
                    x.as_ptr().add(start * d),
                    w,
                    b,
                    relu,
                    out.as_mut_ptr().add(start * stride + offset),
                    stride,
                )
            };
            start += 8;
        }
    }
    if start == m {
        return;
    }
    let (x, out) = (&x[start * d..], &mut out[start * stride..]);
    let m = m - start;
    stats.resize(2 * m, 0.0);
    let (mean, rstd) = stats.split_at_mut(m);
    let n = d as f32;
    // Each pass over all rows, the divisions and square roots vectorised across rows.
    for (xr, mv) in x.chunks_exact(d).zip(mean.iter_mut()) {
        *mv = sum8(xr, |v| v);
    }
    for mv in mean.iter_mut() {
        *mv /= n;
    }
    for ((xr, &mu), vv) in x.chunks_exact(d).zip(mean.iter()).zip(rstd.iter_mut()) {
        *vv = sum8(xr, |v| (v - mu) * (v - mu));
    }
    for v in rstd.iter_mut() {
        *v = 1.0 / (*v / n + LN_EPS).sqrt();
    }
    for (i, xr) in x.chunks_exact(d).enumerate() {
        let (mu, rs) = (mean[i], rstd[i]);
        let o = &mut out[i * stride + offset..i * stride + offset + d];
        for (((o, &xv), &wv), &bv) in o.iter_mut().zip(xr).zip(w).zip(b) {
            let v = (xv - mu) * rs * wv + bv;
            *o = if relu { v.max(0.0) } else { v };
        }
    }
}

/// [`norm_rows`] eight rows at a time with the rows' reductions side by side: the scalar path
/// ends each row's two sums with a chain of horizontal adds, which at D = 32 left the shipped
/// model's LayerNorms latency-bound (a quarter of the fused Fourier embedding's time, perf,
/// BENCHMARKS.md §1k). The arithmetic is the scalar path's, operation for operation (the same
/// lane accumulators, [`tree8`]'s order, the same divisions and square root, no FMA), so both give
/// the same bits (`tests::norm_rows_equals_the_op`).
#[cfg(target_arch = "x86_64")]
mod avx {
    use super::LN_EPS;
    use std::arch::x86_64::*;

    /// Lane r: row r's eight accumulators summed in [`super::tree8`]'s order.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn hsum8(v: &[__m256; 8]) -> __m256 {
        let h01 = _mm256_hadd_ps(v[0], v[1]);
        let h23 = _mm256_hadd_ps(v[2], v[3]);
        let h45 = _mm256_hadd_ps(v[4], v[5]);
        let h67 = _mm256_hadd_ps(v[6], v[7]);
        // [r0..r3 (a0+a1)+(a2+a3) | r0..r3 (a4+a5)+(a6+a7)], and for rows 4..7.
        let g0 = _mm256_hadd_ps(h01, h23);
        let g1 = _mm256_hadd_ps(h45, h67);
        let lo = _mm256_permute2f128_ps(g0, g1, 0x20);
        let hi = _mm256_permute2f128_ps(g0, g1, 0x31);
        _mm256_add_ps(lo, hi)
    }

    /// Eight rows of width D = `w.len()` (a multiple of 8) from `x` (contiguous), each written
    /// to `out` + r·`stride`.
    ///
    /// # Safety
    /// AVX2 present; x holds 8·D values; out + r·stride .. + D is writable for r < 8; b.len() = D.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn norm8(
        x: *const f32,
        w: &[f32],
        b: &[f32],
        relu: bool,
        out: *mut f32,
        stride: usize,
    ) {
        let d = w.len();
        // SAFETY: (every load and store below) inside x's 8·D values, w, b (D each) and the
        // output rows, as the caller guarantees.
        unsafe {
            let n = _mm256_set1_ps(d as f32);
            let zero = _mm256_setzero_ps();
            let mut acc = [zero; 8];
            for (r, a) in acc.iter_mut().enumerate() {
                for c in (0..d).step_by(8) {
                    *a = _mm256_add_ps(*a, _mm256_loadu_ps(x.add(r * d + c)));
                }
            }
            let mut mean = [0f32; 8];
            _mm256_storeu_ps(mean.as_mut_ptr(), _mm256_div_ps(hsum8(&acc), n));
            for (r, a) in acc.iter_mut().enumerate() {
                let mu = _mm256_set1_ps(mean[r]);
                *a = zero;
                for c in (0..d).step_by(8) {
                    let t = _mm256_sub_ps(_mm256_loadu_ps(x.add(r * d + c)), mu);
                    *a = _mm256_add_ps(*a, _mm256_mul_ps(t, t));
                }
            }
            let var = _mm256_div_ps(hsum8(&acc), n);
            let rstd = _mm256_div_ps(
                _mm256_set1_ps(1.0),
                _mm256_sqrt_ps(_mm256_add_ps(var, _mm256_set1_ps(LN_EPS))),
            );
            let mut rs = [0f32; 8];
            _mm256_storeu_ps(rs.as_mut_ptr(), rstd);
            for r in 0..8 {
                let (mu, s) = (_mm256_set1_ps(mean[r]), _mm256_set1_ps(rs[r]));
                for c in (0..d).step_by(8) {
                    let t = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(x.add(r * d + c)), mu), s);
                    let v = _mm256_add_ps(
                        _mm256_mul_ps(t, _mm256_loadu_ps(w.as_ptr().add(c))),
                        _mm256_loadu_ps(b.as_ptr().add(c)),
                    );
                    let v = if relu { _mm256_max_ps(v, zero) } else { v };
                    _mm256_storeu_ps(out.add(r * stride + c), v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::{max_abs_diff, probe_backward};
    use candle_core::{Device, Var};

    /// The fused op against candle's composed (differentiable) LayerNorm: same values, same
    /// gradients for input, weight and bias.
    #[test]
    fn layer_norm_forward_and_backward_match_composed_ops() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (5, 7), &dev).unwrap() + 3.0).unwrap())
            .unwrap();
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.3, 7, &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.3, 7, &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (5, 7), &dev).unwrap();
        let ours = forward(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).unwrap();
        let theirs =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), LN_EPS)
                .unwrap();
        let diff = max_abs_diff(&ours, &theirs);
        assert!(diff < 1e-5, "forward differs by {diff}");
        let g1 = probe_backward(&ours, &probe);
        let g2 = probe_backward(&theirs, &probe);
        for v in [&x, &w, &b] {
            let a = g1
                .get(v.as_tensor())
                .expect("fused LayerNorm gradient missing");
            let c = g2.get(v.as_tensor()).unwrap();
            let d = max_abs_diff(a, c);
            assert!(d < 1e-4, "gradient differs by {d}");
        }
    }

    /// relu(LayerNorm) fused, alone and for stacked groups written side by side (plus the column
    /// of 1s), against the composed ops: values and gradients of input, weights and biases.
    #[test]
    fn layer_norm_relu_and_groups_match_composed_ops() {
        let dev = Device::Cpu;
        let (g, n, d) = (3, 4, 6);
        let x = Var::from_tensor(&Tensor::randn(0.5f32, 1.0, (g, n, d), &dev).unwrap()).unwrap();
        let norms: Vec<(Var, Var)> = (0..g)
            .map(|_| {
                (
                    Var::from_tensor(&Tensor::randn(1f32, 0.3, d, &dev).unwrap()).unwrap(),
                    Var::from_tensor(&Tensor::randn(0f32, 0.5, d, &dev).unwrap()).unwrap(),
                )
            })
            .collect();
        let cat = |pick: fn(&(Var, Var)) -> &Var| {
            let ts: Vec<&Tensor> = norms.iter().map(|n| pick(n).as_tensor()).collect();
            Tensor::cat(&ts, 0).unwrap()
        };
        let (wcat, bcat) = (cat(|n| &n.0), cat(|n| &n.1));
        let with_ones = relu_groups_with_ones(x.as_tensor(), &wcat, &bcat).unwrap();
        let ours = with_ones.narrow(1, 0, g * d).unwrap();
        let parts: Vec<Tensor> = (0..g)
            .map(|i| {
                candle_nn::ops::layer_norm_slow(
                    &x.as_tensor().get(i).unwrap(),
                    norms[i].0.as_tensor(),
                    norms[i].1.as_tensor(),
                    LN_EPS,
                )
                .unwrap()
                .relu()
                .unwrap()
            })
            .collect();
        let theirs = Tensor::cat(&parts, 1).unwrap();
        // Group 1 alone through `forward` with ReLU matches its slice of the grouped output.
        let (w1, b1) = (norms[1].0.as_tensor(), norms[1].1.as_tensor());
        let single = forward(&x.as_tensor().get(1).unwrap(), w1, b1, true).unwrap();
        let max = max_abs_diff;
        assert_eq!(with_ones.dims(), &[n, g * d + 1]);
        let ones = with_ones.narrow(1, g * d, 1).unwrap();
        assert_eq!(max(&ones, &ones.ones_like().unwrap()), 0.0);
        assert!(max(&ours, &theirs) < 1e-5);
        assert!(max(&single, &ours.narrow(1, d, d).unwrap()) == 0.0);
        let probe = Tensor::randn(0f32, 1.0, (n, g * d), &dev).unwrap();
        let g1 = probe_backward(&ours, &probe);
        let g2 = probe_backward(&theirs, &probe);
        let mut vars = vec![&x];
        for (w, b) in &norms {
            vars.push(w);
            vars.push(b);
        }
        for v in vars {
            let a = g1.get(v.as_tensor()).expect("fused gradient missing");
            let c = g2.get(v.as_tensor()).unwrap();
            assert!(max(a, c) < 1e-4, "gradient differs by {}", max(a, c));
        }
    }

    /// The op's eight-row AVX2 groups give the bits of the row-by-row formula (`row_stats`, then
    /// (x − mean) · rstd · w + b, ReLU), plain and for stacked groups with the column of 1s, with
    /// row counts that leave rows after the last group.
    #[test]
    fn layer_norm_op_rows_in_groups_equal_row_by_row() {
        let dev = Device::Cpu;
        let reference = |xr: &[f32], w: &[f32], b: &[f32], relu: bool| -> Vec<f32> {
            let (mean, rstd) = row_stats(xr);
            xr.iter()
                .zip(w)
                .zip(b)
                .map(|((&xv, &wv), &bv)| {
                    let v = (xv - mean) * rstd * wv + bv;
                    if relu {
                        v.max(0.0)
                    } else {
                        v
                    }
                })
                .collect()
        };
        for (n, d) in [(21usize, 32usize), (16, 128), (9, 16)] {
            let x = (Tensor::randn(0f32, 2.0, (n, d), &dev).unwrap() + 0.7).unwrap();
            let w = Tensor::randn(1f32, 0.3, d, &dev).unwrap();
            let b = Tensor::randn(0f32, 0.3, d, &dev).unwrap();
            let (xs, wv, bv) = (
                x.to_vec2::<f32>().unwrap(),
                w.to_vec1::<f32>().unwrap(),
                b.to_vec1::<f32>().unwrap(),
            );
            for relu in [false, true] {
                let ours = forward(&x, &w, &b, relu).unwrap().to_vec2::<f32>().unwrap();
                for (o, xr) in ours.iter().zip(&xs) {
                    assert_eq!(o, &reference(xr, &wv, &bv, relu), "n {n} d {d}");
                }
            }
            // Three stacked groups with the column of 1s.
            let g = 3;
            let xg = Tensor::randn(0f32, 1.5, (g, n, d), &dev).unwrap();
            let wg = Tensor::randn(1f32, 0.3, g * d, &dev).unwrap();
            let bg = Tensor::randn(0f32, 0.3, g * d, &dev).unwrap();
            let ours = relu_groups_with_ones(&xg, &wg, &bg)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            let (xgv, wgv, bgv) = (
                xg.to_vec3::<f32>().unwrap(),
                wg.to_vec1::<f32>().unwrap(),
                bg.to_vec1::<f32>().unwrap(),
            );
            for (r, row) in ours.iter().enumerate() {
                assert_eq!(row[g * d], 1.0);
                for gi in 0..g {
                    let want = reference(
                        &xgv[gi][r],
                        &wgv[gi * d..(gi + 1) * d],
                        &bgv[gi * d..(gi + 1) * d],
                        true,
                    );
                    assert_eq!(&row[gi * d..(gi + 1) * d], &want[..], "group {gi} row {r}");
                }
            }
        }
    }

    /// The fused kernels' block LayerNorm gives the op's bits, with and without ReLU, into a
    /// strided output.
    #[test]
    fn norm_rows_equals_the_op() {
        // Eight-row AVX2 groups and the rows after them (13, 40 at D = 32, 128, 16), rows of a
        // width the groups do not take (12), and fewer rows than a group (7).
        for (m, d) in [(13, 32), (40, 128), (17, 16), (11, 12), (7, 32)] {
            norm_rows_case(m, d);
        }
    }

    fn norm_rows_case(m: usize, d: usize) {
        let dev = Device::Cpu;
        let x = (Tensor::randn(0f32, 2.0, (m, d), &dev).unwrap() + 1.5).unwrap();
        let w = Tensor::randn(1f32, 0.3, d, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.3, d, &dev).unwrap();
        let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (wv, bv) = (w.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
        for relu in [false, true] {
            let want = forward(&x, &w, &b, relu).unwrap().to_vec2::<f32>().unwrap();
            let (stride, offset) = (d + 3, 2);
            let mut out = vec![f32::NAN; m * stride];
            norm_rows(
                &xs,
                &wv,
                &bv,
                relu,
                &mut out,
                stride,
                offset,
                &mut Vec::new(),
            );
            for (i, row) in want.iter().enumerate() {
                assert_eq!(&out[i * stride + offset..i * stride + offset + d], &row[..]);
            }
        }
    }

    /// res + LayerNorm(x) in one pass equals the norm then the add, bit for bit, also for a
    /// residual whose rows lie apart (a column slice).
    #[test]
    fn add_to_residual_matches_norm_then_add() {
        let dev = Device::Cpu;
        let x = (Tensor::randn(0f32, 2.0, (300, 16), &dev).unwrap() + 1.0).unwrap();
        let wide = Tensor::randn(0f32, 1.0, (300, 40), &dev).unwrap();
        let res = wide.narrow(1, 8, 16).unwrap();
        let w = Tensor::randn(1f32, 0.3, 16, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.3, 16, &dev).unwrap();
        let ours = add_to_residual(&res, &x, &w, &b).unwrap();
        let theirs = (&res + forward(&x, &w, &b, false).unwrap()).unwrap();
        assert_eq!(max_abs_diff(&ours, &theirs), 0.0);
        assert!(add_to_residual(&res, &x, &w.narrow(0, 0, 8).unwrap(), &b).is_err());
    }

    /// Throughput of the fused LayerNorm (+ReLU) on edge-sized inputs, 1 thread:
    /// `RAYON_NUM_THREADS=1 cargo test --release --lib bench_layer_norm -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_layer_norm() {
        let dev = Device::Cpu;
        for (g, n, d) in [
            (1usize, 44_000usize, 32usize),
            (3, 44_000, 32),
            (1, 24_000, 128),
        ] {
            let x = Tensor::randn(0f32, 1.0, (g, n, d), &dev).unwrap();
            let w = Tensor::randn(1f32, 0.3, g * d, &dev).unwrap();
            let b = Tensor::randn(0f32, 0.3, g * d, &dev).unwrap();
            relu_groups_with_ones(&x, &w, &b).unwrap();
            let t0 = std::time::Instant::now();
            for _ in 0..20 {
                relu_groups_with_ones(&x, &w, &b).unwrap();
            }
            let ns = t0.elapsed().as_secs_f64() * 1e9 / 20.0 / (g * n * d) as f64;
            println!("groups {g} rows {n} width {d}: {ns:.2} ns/element");
        }
    }
}
