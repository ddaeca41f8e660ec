//! One GRU step's gate arithmetic for inference, in one pass: the composed path
//! (`model::gru::Gru::forward` in training) runs nine elementwise ops per step (three sums, two
//! sigmoids, a product, a tanh, a difference and a product plus sum), each a full pass over
//! [N, H] or [N, 3·H], over the decoder's F steps. The arithmetic and its order are the composed
//! ops', so the two paths agree exactly (`model::gru::tests`).

use super::ops::{check, with_rows};
use super::parallel::uninit_rows;
use candle_core::{Result, Tensor};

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
                        for (j, o) in row.iter_mut().enumerate() {
                            // candle's sigmoid: 1 / (exp(−x) + 1).
                            let r = ((-(a[j] + b[j])).exp() + 1.0).recip();
                            let z = ((-(a[hd + j] + b[hd + j])).exp() + 1.0).recip();
                            let c = (a[2 * hd + j] + r * b[2 * hd + j]).tanh();
                            o.write(c + z * (hr[j] - c));
                        }
                    })
                })
            })
        })
    })?;
    Tensor::from_vec(out, (n, hd), h.device())
}
