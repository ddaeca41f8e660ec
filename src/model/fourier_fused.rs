//! The Fourier embedding's inference kernel: the whole of MODEL.md §2.2 for a block of rows in one
//! op — features, the per-dimension Linear + LayerNorm + ReLU, the joint second Linear, the
//! categorical sum, the closing LayerNorm + ReLU + Linear — with every intermediate in a small
//! per-block buffer that stays in cache.
//!
//! Why: the composed path (`FourierEmbedding::forward_composed`: six ops) writes four
//! full-size intermediates per embedding ([D_in, N, 2F + 2], [D_in, N, D], [N, D_in·D + 1],
//! [N, D + 1]) and dispatches each op to the worker pool separately. On the shipped model the
//! embeddings were ≈ 45 % of a forward's time (BENCHMARKS.md §1).
//!
//! Inference only: no backward (training keeps the composed ops, whose gradients are tested); the
//! two paths are checked against each other (`tests::fused_matches_composed`).

use super::fourier::feature_row;
use super::layers::{add_matmul_flops, avx2_dispatch, row_stats, uninit_row_blocks};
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
    /// [D_in][D, 2F + 2]: each first Linear with its bias as the last column.
    pub w1: Vec<f32>,
    /// [D_in·D] LayerNorm weights and biases of the first Linears.
    pub ln1_w: Vec<f32>,
    pub ln1_b: Vec<f32>,
    /// [D, D_in·D + 1]: the second Linears side by side, their summed bias as the last column.
    pub w2: Vec<f32>,
    pub ln_out_w: Vec<f32>,
    pub ln_out_b: Vec<f32>,
    /// [D, D + 1]: the closing Linear with its bias column.
    pub w_out: Vec<f32>,
}

/// Rows per inner block: its buffers (≈ 64 · (D_in·D + 2F + 3·D) floats) stay in L1/L2.
const BLOCK: usize = 64;

/// y = x · wᵀ for a block: x [m, k] row-major, w [n, k] row-major, y [m, n] row-major (written).
///
/// # Safety
/// The slices must hold m·k, n·k and m·n values.
pub(super) unsafe fn block_matmul(m: usize, n: usize, k: usize, x: &[f32], w: &[f32], y: *mut f32) {
    debug_assert!(x.len() >= m * k && w.len() >= n * k);
    gemm::gemm(
        m,
        n,
        k,
        y,
        1,
        n as isize,
        false,
        x.as_ptr(),
        1,
        k as isize,
        w.as_ptr(),
        k as isize,
        1,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// relu(LayerNorm(x) · w + b) of one row into `out`.
#[inline(always)]
fn ln_relu(x: &[f32], w: &[f32], b: &[f32], out: &mut [f32]) {
    let (mean, rstd) = row_stats(x);
    for (((o, &xv), &wv), &bv) in out.iter_mut().zip(x).zip(w).zip(b) {
        *o = ((xv - mean) * rstd * wv + bv).max(0.0);
    }
}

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
                let w1 = &p.w1[dim * d * zw..(dim + 1) * d * zw];
                // SAFETY: zs is m × zw, w1 is d × zw, h1 holds BLOCK·d ≥ m·d.
                unsafe { block_matmul(m, d, zw, zs, w1, h1.as_mut_ptr()) };
                let (lw, lb) = (&p.ln1_w[dim * d..(dim + 1) * d], &p.ln1_b[dim * d..(dim + 1) * d]);
                for i in 0..m {
                    let dst = &mut hcat[i * cw + dim * d..i * cw + (dim + 1) * d];
                    ln_relu(&h1[i * d..(i + 1) * d], lw, lb, dst);
                }
            }
            for i in 0..m {
                hcat[i * cw + cw - 1] = 1.0;
            }
            // SAFETY: hcat is m × cw, w2 is d × cw, h holds BLOCK·d.
            unsafe { block_matmul(m, d, cw, &hcat, &p.w2, h.as_mut_ptr()) };
            if !a.cat.is_empty() {
                let c = &a.cat[r0 * d..(r0 + m) * d];
                for (hv, &cv) in h[..m * d].iter_mut().zip(c) {
                    *hv += cv;
                }
            }
            for i in 0..m {
                let dst = &mut hn[i * (d + 1)..(i + 1) * (d + 1)];
                ln_relu(&h[i * d..(i + 1) * d], &p.ln_out_w, &p.ln_out_b, &mut dst[..d]);
                dst[d] = 1.0;
            }
            let out = &mut block[start * d..(start + m) * d];
            // SAFETY: hn is m × (d + 1), w_out is d × (d + 1), `out` holds m·d slots, all written
            // by gemm (read_dst = false).
            unsafe { block_matmul(m, d, d + 1, &hn, &p.w_out, out.as_mut_ptr() as *mut f32) };
            start += m;
        }
    }
}

/// The op: (u [N, D_in], categorical sum [N, D] or a [0] placeholder) → [N, D].
struct FusedEmbedding(Arc<FusedWeights>);

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("fused Fourier embedding: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fused Fourier embedding: {what} must be contiguous"),
    }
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
pub fn forward(w: &Arc<FusedWeights>, u: &Tensor, cat: Option<&Tensor>) -> Result<Tensor> {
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
