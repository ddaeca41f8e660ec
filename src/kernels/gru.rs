//! One GRU step's gate arithmetic for inference, in one pass: the composed path
//! (`model::gru::Gru::forward` in training) runs nine elementwise ops per step (three sums, two
//! sigmoids, a product, a tanh, a difference and a product plus sum), each a full pass over
//! [N, H] or [N, 3·H], over the decoder's F steps. The arithmetic and its order are the composed
//! ops', with exp and tanh from [`super::math`] (the loop vectorises), so the two paths agree to
//! within 1e-6 (`model::gru::tests`).

use super::math::{sigmoid, tanh};
use super::ops::{check, with_rows};
use super::parallel::uninit_rows;
use super::simd::avx2_dispatch;
use candle_core::{Result, Tensor};
use std::mem::MaybeUninit;

avx2_dispatch! {
    /// One row: `a` = gi, `b` = gh (3·H each), `h` the state (H), written to `out` (H).
    fn gates(a: &[f32], b: &[f32], h: &[f32], out: &mut [MaybeUninit<f32>]) {
        let hd = out.len();
        let (ar, az, an) = (&a[..hd], &a[hd..2 * hd], &a[2 * hd..3 * hd]);
        let (br, bz, bn) = (&b[..hd], &b[hd..2 * hd], &b[2 * hd..3 * hd]);
        for j in 0..hd {
            let r = sigmoid(ar[j] + br[j]);
            let z = sigmoid(az[j] + bz[j]);
            let c = tanh(an[j] + r * bn[j]);
            out[j].write(c + z * (h[j] - c));
        }
    }
}

/// h' = (1 − z) ⊙ n + z ⊙ h with r = σ(gi_r + gh_r), z = σ(gi_z + gh_z),
/// n = tanh(gi_n + r ⊙ gh_n) (PyTorch's gate order r, z, n). `gi` [N, 3·H] are the input
/// projections of this step (rows may lie apart: a step's slice of all steps' projections), `gh`
/// [N, 3·H] = W_hh h + b_hh, `h` [N, H]. Inference only: no backward.
pub fn gru_step(gi: &Tensor, gh: &Tensor, h: &Tensor) -> Result<Tensor> {
    let (n, hd) = h.dims2()?;
    let out = with_rows(gi, "gru input projections", |gi| {
        with_rows(gh, "gru recurrent projections", |gh| {
            with_rows(h, "gru state", |hs| {
                check(&gi, n, 3 * hd, "gru input projections")?;
                check(&gh, n, 3 * hd, "gru recurrent projections")?;
                // SAFETY: every slot of each row is written.
                Ok(unsafe {
                    uninit_rows(n, hd, |i, row| {
                        let (a, b, hr) = (gi.row(i), gh.row(i), hs.row(i));
                        gates(a, b, hr, row)
                    })
                })
            })
        })
    })?;
    Tensor::from_vec(out, (n, hd), h.device())
}
