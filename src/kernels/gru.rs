//! A GRU's recurrence for inference, all steps in one op ([`gru_run`]): the composed path
//! (`model::gru::Gru::forward` in training) runs a matmul, a bias add and nine elementwise ops
//! per step (three sums, two sigmoids, a product, a tanh, a difference and a product plus sum),
//! each a full pass over [N, H] or [N, 3·H], over the decoder's F steps. The gate arithmetic and
//! its order are the composed ops', with exp and tanh from [`super::math`] (the loop
//! vectorises), so the two paths agree to within 1e-6 (`model::gru::tests`).

use super::gemm::add_matmul_flops;
use super::math::{sigmoid, tanh};
use super::ops::{check, with_rows};
use super::packed::PackedWeights;
use super::parallel::par_row_blocks_when;
use super::simd::avx2_dispatch;
use candle_core::{Result, Tensor};
use std::mem::MaybeUninit;

avx2_dispatch! {
    /// One row of one step: h' = (1 − z) ⊙ n + z ⊙ h with r = σ(gi_r + gh_r), z = σ(gi_z + gh_z),
    /// n = tanh(gi_n + r ⊙ gh_n) (PyTorch's gate order r, z, n); `a` = gi, `b` = gh (3·H each),
    /// `h` the state (H), h' written to `out` (H).
    fn gates(a: &[f32], b: &[f32], h: &[f32], out: &mut [MaybeUninit<f32>]) {
        let hd = out.len();
        let (ar, az, an) = (&a[..hd], &a[hd..2 * hd], &a[2 * hd..3 * hd]);
        let (br, bz, bn) = (&b[..hd], &b[hd..2 * hd], &b[2 * hd..3 * hd]);
        // Eight columns at a time through fixed-size arrays, so that the body vectorises at any
        // H (a loop over 0..H stayed scalar at H = 32, perf), then the rest.
        let n8 = hd / 8 * 8;
        let cell = |a: f32, az: f32, an: f32, b: f32, bz: f32, bn: f32, h: f32| {
            let r = sigmoid(a + b);
            let z = sigmoid(az + bz);
            let c = tanh(an + r * bn);
            c + z * (h - c)
        };
        let arr = |s: &[f32], j: usize| -> [f32; 8] {
            let mut v = [0f32; 8];
            v.copy_from_slice(&s[j..j + 8]);
            v
        };
        for j in (0..n8).step_by(8) {
            let (a, az, an) = (arr(ar, j), arr(az, j), arr(an, j));
            let (b, bz, bn, h8) = (arr(br, j), arr(bz, j), arr(bn, j), arr(h, j));
            let mut o = [0f32; 8];
            for i in 0..8 {
                o[i] = cell(a[i], az[i], an[i], b[i], bz[i], bn[i], h8[i]);
            }
            for (s, &v) in out[j..j + 8].iter_mut().zip(&o) {
                s.write(v);
            }
        }
        for j in n8..hd {
            out[j].write(cell(ar[j], az[j], an[j], br[j], bz[j], bn[j], h[j]));
        }
    }
}

/// The recurrent weights of a GRU for [`gru_run`]: W_hh [3·H, H] packed, and b_hh [3·H].
#[derive(Debug)]
pub struct Recurrent {
    pub w_hh: PackedWeights,
    pub b_hh: Vec<f32>,
}

/// All T steps of a GRU in one op: `gi` [N, T·3·H] (step s of row i at columns s·3·H..), `h0`
/// [N, H] → the final state [N, H]. Rows are independent, so each block of rows runs every step
/// with its state, W_hh h + b_hh and the gates in a per-block buffer, and blocks run on the
/// threads without meeting between steps (a step at a time was 2·T ops, each a parallel
/// dispatch, over only N = targets · K rows). Per step the arithmetic is the composed ops' after
/// gh = b_hh + h · W_hhᵀ. Inference only: no backward.
pub fn gru_run(gi: &Tensor, rec: &Recurrent, h0: &Tensor) -> Result<Tensor> {
    let (n, hd) = h0.dims2()?;
    let g3 = 3 * hd;
    if (rec.w_hh.n(), rec.w_hh.k()) != (g3, hd) || rec.b_hh.len() != g3 {
        candle_core::bail!("gru: recurrent weights do not match hidden size {hd}");
    }
    let steps = gi.dim(1)? / g3.max(1);
    let mut out = vec![0f32; n * hd];
    with_rows(gi, "gru input projections", |gi| {
        with_rows(h0, "gru state", |h0| {
            check(&gi, n, steps * g3, "gru input projections")?;
            check(&h0, n, hd, "gru state")?;
            let work = n * steps * g3 * hd;
            par_row_blocks_when(&mut out, hd, work >= 1 << 20, |first, block| {
                let m = block.len() / hd.max(1);
                for (i, row) in block.chunks_exact_mut(hd).enumerate() {
                    row.copy_from_slice(h0.row(first + i));
                }
                let mut next = vec![0f32; m * hd];
                let mut gh = vec![0f32; m * g3];
                for step in 0..steps {
                    for row in gh.chunks_exact_mut(g3) {
                        row.copy_from_slice(&rec.b_hh);
                    }
                    // SAFETY: `block` is m × H, W_hh is 3H × H, gh holds m·3H initialised values.
                    unsafe { rec.w_hh.matmul(m, block, gh.as_mut_ptr(), true) };
                    for (i, o) in next.chunks_exact_mut(hd).enumerate() {
                        let a = &gi.row(first + i)[step * g3..(step + 1) * g3];
                        let h = &block[i * hd..(i + 1) * hd];
                        // SAFETY: `MaybeUninit<f32>` has f32's layout; every slot of an
                        // initialised row may be overwritten.
                        let o = unsafe {
                            std::slice::from_raw_parts_mut(
                                o.as_mut_ptr() as *mut MaybeUninit<f32>,
                                hd,
                            )
                        };
                        gates(a, &gh[i * g3..(i + 1) * g3], h, o);
                    }
                    block.copy_from_slice(&next);
                }
            });
            Ok(())
        })
    })?;
    add_matmul_flops(2 * (n * steps * g3 * hd) as u64);
    Tensor::from_vec(out, (n, hd), h0.device())
}
