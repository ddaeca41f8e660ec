//! One-layer GRU with PyTorch's conventions (gate order r, z, n; the reset gate multiplies
//! W_hn h + b_hn), names `weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`.

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

#[derive(Clone, Debug)]
pub struct Gru {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
}

impl Gru {
    /// Initialisation as the reference: input weights xavier-uniform per gate block (each block is
    /// hidden × input, so one bound serves all three), biases 0. The recurrent weights start xavier
    /// here and are replaced by orthogonal blocks in `weights::init_varmap` (candle's `Init` has no
    /// orthogonal scheme).
    pub fn new(vb: &VarBuilder, input: usize, hidden: usize) -> Result<Self> {
        let b_in = (6.0 / (input + hidden) as f64).sqrt();
        let b_hh = (6.0 / (2 * hidden) as f64).sqrt();
        Ok(Self {
            w_ih: vb.get_with_hints(
                (3 * hidden, input),
                "weight_ih_l0",
                Init::Uniform {
                    lo: -b_in,
                    up: b_in,
                },
            )?,
            w_hh: vb.get_with_hints(
                (3 * hidden, hidden),
                "weight_hh_l0",
                Init::Uniform {
                    lo: -b_hh,
                    up: b_hh,
                },
            )?,
            b_ih: vb.get_with_hints(3 * hidden, "bias_ih_l0", Init::Const(0.0))?,
            b_hh: vb.get_with_hints(3 * hidden, "bias_hh_l0", Init::Const(0.0))?,
            hidden,
        })
    }

    /// Runs over `x` [N, T, input] from `h0` [N, hidden]; returns the final hidden state [N, hidden].
    pub fn forward(&self, x: &Tensor, h0: &Tensor) -> Result<Tensor> {
        let (n, t, inp) = x.dims3()?;
        let hd = self.hidden;
        // All input projections in one matmul.
        let gi = x
            .reshape((n * t, inp))?
            .matmul(&self.w_ih.t()?)?
            .broadcast_add(&self.b_ih)?
            .reshape((n, t, 3 * hd))?;
        let mut h = h0.clone();
        for step in 0..t {
            let gi_t = gi.narrow(1, step, 1)?.squeeze(1)?;
            let gh = h.matmul(&self.w_hh.t()?)?.broadcast_add(&self.b_hh)?;
            let r = candle_nn::ops::sigmoid(
                &(gi_t.narrow(D::Minus1, 0, hd)? + gh.narrow(D::Minus1, 0, hd)?)?,
            )?;
            let z = candle_nn::ops::sigmoid(
                &(gi_t.narrow(D::Minus1, hd, hd)? + gh.narrow(D::Minus1, hd, hd)?)?,
            )?;
            let cand = (gi_t.narrow(D::Minus1, 2 * hd, hd)?
                + r.mul(&gh.narrow(D::Minus1, 2 * hd, hd)?)?)?
            .tanh()?;
            // h' = (1 − z) ⊙ n + z ⊙ h
            h = (&cand + z.mul(&(h - &cand)?)?)?;
        }
        Ok(h)
    }

    /// Names of the recurrent weight (for orthogonal initialisation) relative to this module.
    pub const RECURRENT_WEIGHT: &'static str = "weight_hh_l0";
}
