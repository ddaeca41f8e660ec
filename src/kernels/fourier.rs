//! The Fourier embedding's kernels (MODEL.md §2.2): [`features`], the differentiable
//! [cos φ, sin φ, u, 1] op both paths share, and [`embed`], the inference kernel: the whole
//! embedding for a block of rows in one op — features, the per-dimension Linear + LayerNorm + ReLU, the joint second Linear, the
//! categorical sum, the closing LayerNorm + ReLU + Linear — with every intermediate in a small
//! per-block buffer that stays in cache.
//!
//! Why: the composed path (`FourierEmbedding::forward_composed`: six ops) writes four
//! full-size intermediates per embedding ([D_in, N, 2F + 2], [D_in, N, D], [N, D_in·D + 1],
//! [N, D + 1]) and dispatches each op to the worker pool separately. On the shipped model the
//! embeddings were ≈ 45 % of a forward's time (BENCHMARKS.md §1).
//!
//! [`embed`] is inference only: no backward (training keeps the composed ops, whose gradients are
//! tested); the two paths are checked against each other (`model::fourier`,
//! `tests::fused_matches_composed`).

use super::gemm::add_matmul_flops;
use super::layer_norm::norm_rows;
use super::packed::PackedWeights;
use super::parallel::uninit_row_blocks;
use super::simd::avx2_dispatch;
use super::storage::f32_contiguous;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use std::mem::MaybeUninit;
use std::sync::Arc;

/// Host copies of one embedding's weights, in the layouts the kernel multiplies with.
#[derive(Debug)]
pub struct FusedWeights {
    pub din: usize,
    pub nf: usize,
    pub d: usize,
    /// [D_in, F] frequencies.
    pub freqs: Vec<f32>,
    /// D_in × [D, 2F + 2]: each first Linear with its bias as the last column.
    pub w1: Vec<PackedWeights>,
    /// [D_in·D] LayerNorm weights and biases of the first Linears.
    pub ln1_w: Vec<f32>,
    pub ln1_b: Vec<f32>,
    /// [D, D_in·D + 1]: the second Linears side by side, their summed bias as the last column.
    pub w2: PackedWeights,
    pub ln_out_w: Vec<f32>,
    pub ln_out_b: Vec<f32>,
    /// [D, D + 1]: the closing Linear with its bias column.
    pub w_out: PackedWeights,
}

/// Rows per inner block: its buffers (≈ 64 · (D_in·D + 2F + 3·D) floats) stay in L1/L2.
const BLOCK: usize = 128;

struct Args<'a> {
    p: &'a FusedWeights,
    /// [N, D_in] inputs.
    u: &'a [f32],
    /// [N, D] categorical sum, or empty.
    cat: &'a [f32],
}

avx2_dispatch! {
    /// Output rows `first..first + block.len() / D`, every slot written.
    fn embed_rows(a: &Args, first: usize, block: &mut [MaybeUninit<f32>]) {
        let p = a.p;
        let (din, d) = (p.din, p.d);
        let zw = 2 * p.nf + 2;
        let cw = din * d + 1;
        let mut z = vec![MaybeUninit::<f32>::uninit(); BLOCK * zw];
        let mut h1 = vec![0f32; BLOCK * d];
        let mut hcat = vec![0f32; BLOCK * cw];
        let mut h = vec![0f32; BLOCK * d];
        let mut hn = vec![0f32; BLOCK * (d + 1)];
        let mut stats = Vec::with_capacity(2 * BLOCK);
        let rows = block.len() / d;
        let mut start = 0;
        while start < rows {
            let m = BLOCK.min(rows - start);
            let r0 = first + start;
            for dim in 0..din {
                let f = &p.freqs[dim * p.nf..(dim + 1) * p.nf];
                for (i, row) in z[..m * zw].chunks_exact_mut(zw).enumerate() {
                    feature_row(a.u[(r0 + i) * din + dim], f, row);
                }
                // SAFETY: `feature_row` wrote all m·zw slots just above.
                let zs = unsafe { std::slice::from_raw_parts(z.as_ptr() as *const f32, m * zw) };
                // SAFETY: zs is m × zw, the weights d × zw, h1 holds BLOCK·d ≥ m·d.
                unsafe { p.w1[dim].matmul(m, zs, h1.as_mut_ptr(), false) };
                let (lw, lb) = (&p.ln1_w[dim * d..(dim + 1) * d], &p.ln1_b[dim * d..(dim + 1) * d]);
                norm_rows(&h1[..m * d], lw, lb, true, &mut hcat, cw, dim * d, &mut stats);
            }
            for i in 0..m {
                hcat[i * cw + cw - 1] = 1.0;
            }
            // SAFETY: hcat is m × cw, w2 is d × cw, h holds BLOCK·d.
            unsafe { p.w2.matmul(m, &hcat[..m * cw], h.as_mut_ptr(), false) };
            if !a.cat.is_empty() {
                let c = &a.cat[r0 * d..(r0 + m) * d];
                for (hv, &cv) in h[..m * d].iter_mut().zip(c) {
                    *hv += cv;
                }
            }
            norm_rows(&h[..m * d], &p.ln_out_w, &p.ln_out_b, true, &mut hn, d + 1, 0, &mut stats);
            for i in 0..m {
                hn[i * (d + 1) + d] = 1.0;
            }
            let out = &mut block[start * d..(start + m) * d];
            // SAFETY: hn is m × (d + 1), w_out is d × (d + 1), `out` holds m·d slots, all written
            // (no accumulation).
            unsafe { p.w_out.matmul(m, &hn[..m * (d + 1)], out.as_mut_ptr() as *mut f32, false) };
            start += m;
        }
    }
}

/// The op: (u [N, D_in], categorical sum [N, D] or a [0] placeholder) → [N, D].
struct FusedEmbedding(Arc<FusedWeights>);

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    f32_contiguous(s, l, "fused Fourier embedding", what)
}

impl CustomOp2 for FusedEmbedding {
    fn name(&self) -> &'static str {
        "lanet-fourier-embedding-fused"
    }

    fn cpu_fwd(
        &self,
        su: &CpuStorage,
        lu: &Layout,
        sc: &CpuStorage,
        lc: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = &*self.0;
        let (n, din) = lu.shape().dims2()?;
        if din != p.din {
            candle_core::bail!(
                "fused Fourier embedding: {din} input dimensions, weights for {}",
                p.din
            );
        }
        let u = contiguous(su, lu, "input")?;
        let cat = contiguous(sc, lc, "categorical sum")?;
        if !cat.is_empty() && cat.len() != n * p.d {
            candle_core::bail!(
                "fused Fourier embedding: categorical sum {:?} for {n} rows",
                lc.dims()
            );
        }
        let args = Args { p, u, cat };
        // SAFETY: `embed_rows` writes every slot of its block.
        let out =
            unsafe { uninit_row_blocks(n, p.d, |first, block| embed_rows(&args, first, block)) };
        Ok((CpuStorage::F32(out), (n, p.d).into()))
    }
}

/// Runs the fused op; `cat` is the categorical sum [N, D], if any.
pub fn embed(w: &Arc<FusedWeights>, u: &Tensor, cat: Option<&Tensor>) -> Result<Tensor> {
    let cat = match cat {
        Some(c) => c.contiguous()?,
        None => Tensor::zeros(0, u.dtype(), u.device())?,
    };
    let out = u
        .contiguous()?
        .apply_op2_no_bwd(&cat, &FusedEmbedding(w.clone()))?;
    // The three block matmuls per row, as `lanet bench` counts the composed path's.
    let (n, d, din, zw) = (
        u.dim(0)? as u64,
        w.d as u64,
        w.din as u64,
        2 * w.nf as u64 + 2,
    );
    add_matmul_flops(2 * n * d * (din * zw + din * d + 1 + d + 1));
    Ok(out)
}

/// For u [N, D_in] and frequencies Φ [D_in, F]: z [D_in, N, 2F + 2] with
/// z[d, i] = [cos φ (F), sin φ (F), u_id, 1], φ = (u_id · Φ_d) · 2 · π rounded in f32 step by step
/// as the reference does. One pass instead of mul/affine/cos/sin/cat per dimension, with cos and
/// sin from one shared range reduction (libm's scalar f32 cos and sin were the largest single cost
/// of the edge embeddings), vectorised (AVX2 where available, see `simd::avx2_dispatch`).
struct FourierFeatures;

/// The features z [D_in, N, 2F + 2] of u [N, D_in] for frequencies Φ [D_in, F] (see
/// [`FourierFeatures`]), differentiable in both.
pub fn features(u: &Tensor, freqs: &Tensor) -> Result<Tensor> {
    u.contiguous()?.apply_op2(freqs, FourierFeatures)
}

/// (cos x, sin x) for an f32 argument, in f32 (8 lanes under AVX2; the f64 version this replaced
/// had 4 and converted every lane twice): reduction by π/2 in three parts (Cody–Waite with Cephes'
/// constants: k·P1 and k·P2 are exact for |k| < 2¹³, so the reduced argument is exact to f32
/// rounding for |x| < 12,868; beyond, its error stays below the f32 resolution of x itself), then
/// Taylor polynomials on [−π/4, π/4]; error < 2.5e-7 (`fast_cos_sin_is_accurate`). The quadrant
/// trick needs |x| < 2²²·π/2 (≈ 6.6e6; an f32 phase that large carries no angle: its ulp is 0.5).
/// Branch-free (the quadrant picks and signs are bit operations), so that loops over it vectorise.
#[inline(always)]
pub(crate) fn cos_sin(x: f32) -> (f32, f32) {
    // Round to nearest by the 1.5·2²³ trick; the low mantissa bits of t then hold k mod 4.
    const MAGIC: f32 = 12_582_912.0;
    const P1: f32 = 1.570_312_5;
    const P2: f32 = 4.837_513e-4;
    const P3: f32 = 7.549_79e-8;
    let t = x * std::f32::consts::FRAC_2_PI + MAGIC;
    let k = t - MAGIC;
    let q = t.to_bits();
    let r = ((x - k * P1) - k * P2) - k * P3;
    let r2 = r * r;
    let s = r
        * (1.0
            + r2 * (-1.0 / 6.0
                + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0)))));
    let c = 1.0
        + r2 * (-0.5
            + r2 * (1.0 / 24.0
                + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40320.0 - r2 * (1.0 / 3_628_800.0)))));
    // Quadrant k: (cos, sin) = (c, s), (−s, c), (−c, −s), (s, −c) for k mod 4 = 0, 1, 2, 3.
    let (a, b) = if q & 1 == 0 { (c, s) } else { (s, c) };
    let a = f32::from_bits(a.to_bits() ^ (((q + 1) & 2) << 30));
    let b = f32::from_bits(b.to_bits() ^ ((q & 2) << 30));
    (a, b)
}

#[inline(always)]
fn phase(u: f32, f: f32) -> f32 {
    u * f * 2.0 * std::f32::consts::PI
}

/// One feature row: `row` (2F + 2 slots, all written) = [cos φ, sin φ, x, 1] for the frequencies
/// `f`.
#[inline(always)]
fn feature_row(x: f32, f: &[f32], row: &mut [MaybeUninit<f32>]) {
    let nf = f.len();
    let (cos, rest) = row.split_at_mut(nf);
    let (sin, tail) = rest.split_at_mut(nf);
    for ((c, s), &fk) in cos.iter_mut().zip(sin.iter_mut()).zip(f) {
        let (cv, sv) = cos_sin(phase(x, fk));
        c.write(cv);
        s.write(sv);
    }
    tail[0].write(x);
    tail[1].write(1.0);
}

avx2_dispatch! {
    /// Rows `first..` of the features of one input dimension (`u` strided by `du`); writes every
    /// slot of `out`.
    fn feature_rows(u: &[f32], du: usize, f: &[f32], first: usize, out: &mut [MaybeUninit<f32>]) {
        let w = 2 * f.len() + 2;
        for (i, row) in out.chunks_exact_mut(w).enumerate() {
            feature_row(u[(first + i) * du], f, row);
        }
    }
}

impl CustomOp2 for FourierFeatures {
    fn name(&self) -> &'static str {
        "lanet-fourier-features"
    }

    fn cpu_fwd(
        &self,
        su: &CpuStorage,
        lu: &Layout,
        sf: &CpuStorage,
        lf: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let u = f32_contiguous(su, lu, "Fourier features", "input")?;
        let f = f32_contiguous(sf, lf, "Fourier features", "frequencies")?;
        let (n, din) = lu.shape().dims2()?;
        let (fd, nf) = lf.shape().dims2()?;
        if fd != din {
            candle_core::bail!("Fourier features: {din} input dimensions, {fd} frequency rows");
        }
        let w = 2 * nf + 2;
        // Rows of the [D_in·N, w] output in parallel blocks; a block may span two dimensions.
        // SAFETY: the loop covers the whole block (`take` rows at a time, until it is empty), and
        // `feature_rows` writes every slot of the rows it is given.
        let z = unsafe {
            uninit_row_blocks(din * n, w, |first, chunk| {
                let (mut row, mut rest) = (first, chunk);
                while !rest.is_empty() {
                    let (d, i) = (row / n, row % n);
                    let take = (n - i).min(rest.len() / w);
                    let (head, tail) = rest.split_at_mut(take * w);
                    feature_rows(&u[d..], din, &f[d * nf..(d + 1) * nf], i, head);
                    rest = tail;
                    row += take;
                }
            })
        };
        Ok((CpuStorage::F32(z), (din, n, w).into()))
    }

    fn bwd(
        &self,
        u: &Tensor,
        f: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, din) = u.dims2()?;
        let nf = f.dim(1)?;
        let uv = u.flatten_all()?.to_vec1::<f32>()?;
        let fv = f.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let w = 2 * nf + 2;
        let tau = 2.0 * std::f32::consts::PI;
        let mut gu = vec![0f32; uv.len()];
        let mut gf = vec![0f32; fv.len()];
        for d in 0..din {
            let fd = &fv[d * nf..(d + 1) * nf];
            let gfd = &mut gf[d * nf..(d + 1) * nf];
            for (i, gr) in g[d * n * w..(d + 1) * n * w].chunks_exact(w).enumerate() {
                // d/dφ: cos → −sin, sin → cos; dφ/du = 2πΦ, dφ/dΦ = 2πu; the constant column has
                // no gradient.
                let x = uv[i * din + d];
                let mut acc = gr[2 * nf];
                for (k, &fk) in fd.iter().enumerate() {
                    let (c, s) = cos_sin(phase(x, fk));
                    let dphi = -s * gr[k] + c * gr[nf + k];
                    acc += dphi * tau * fk;
                    gfd[k] += dphi * tau * x;
                }
                gu[i * din + d] = acc;
            }
        }
        Ok((
            Some(Tensor::from_vec(gu, u.shape(), u.device())?),
            Some(Tensor::from_vec(gf, f.shape(), f.device())?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_cos_sin_is_accurate() {
        // Up to the exact range (|x| < 12,868) in steps that land in every quadrant, then beyond
        // it, where the error must stay within the resolution of x (one ulp).
        for i in -250_000..250_000 {
            let x = i as f32 * 0.0514;
            let (c, s) = cos_sin(x);
            assert!(
                (c as f64 - (x as f64).cos()).abs() < 2.5e-7
                    && (s as f64 - (x as f64).sin()).abs() < 2.5e-7,
                "{x}"
            );
        }
        for i in 1..20_000 {
            let x = 12_868.0 + i as f32 * 97.3;
            let (c, s) = cos_sin(x);
            let tol = f32::from_bits(x.to_bits() + 1) as f64 - x as f64 + 2.5e-7;
            assert!(
                (c as f64 - (x as f64).cos()).abs() < tol
                    && (s as f64 - (x as f64).sin()).abs() < tol,
                "{x}"
            );
        }
    }

    /// The custom op's layout ([D_in, N, 2F + 2]) and its gradients against finite differences of
    /// its forward, with two input dimensions.
    #[test]
    fn fourier_features_backward() {
        let dev = Device::Cpu;
        let u = candle_core::Var::new(&[[0.3f32, 2.1], [-1.2, 0.4]], &dev).unwrap();
        let f = candle_core::Var::new(&[[0.7f32, -0.2, 1.1], [0.5, 0.9, -1.3]], &dev).unwrap();
        let z = u
            .as_tensor()
            .apply_op2(f.as_tensor(), FourierFeatures)
            .unwrap();
        assert_eq!(z.dims(), &[2, 2, 8]);
        let row = z.get(1).unwrap().get(0).unwrap().to_vec1::<f32>().unwrap();
        let phi = 2.1f64 * 0.9 * 2.0 * std::f64::consts::PI;
        assert!(
            (row[1] as f64 - phi.cos()).abs() < 1e-6 && (row[4] as f64 - phi.sin()).abs() < 1e-6
        );
        assert_eq!((row[6], row[7]), (2.1, 1.0));
        let probe = Tensor::randn(0f32, 1.0, (2, 2, 8), &dev).unwrap();
        let loss = |u: &Tensor, f: &Tensor| {
            u.apply_op2(f, FourierFeatures)
                .unwrap()
                .mul(&probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let g = u
            .as_tensor()
            .apply_op2(f.as_tensor(), FourierFeatures)
            .unwrap()
            .mul(&probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let h = 1e-3f32;
        for (var, is_u) in [(&u, true), (&f, false)] {
            let grad = g
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let base = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for i in 0..base.len() {
                let shifted = |d: f32| {
                    let mut v = base.clone();
                    v[i] += d;
                    Tensor::from_vec(v, var.shape(), &dev).unwrap()
                };
                let (up, dn) = if is_u {
                    (
                        loss(&shifted(h), f.as_tensor()),
                        loss(&shifted(-h), f.as_tensor()),
                    )
                } else {
                    (
                        loss(u.as_tensor(), &shifted(h)),
                        loss(u.as_tensor(), &shifted(-h)),
                    )
                };
                let fd = (up - dn) / (2.0 * h);
                assert!(
                    (fd - grad[i]).abs() < 2e-2 * fd.abs().max(1.0),
                    "{i}: {fd} vs {}",
                    grad[i]
                );
            }
        }
    }
}
