//! One-layer GRU with PyTorch's conventions (gate order r, z, n; the reset gate multiplies
//! W_hn h + b_hn), names `weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`.

use super::Mode;
use crate::kernels::gru::{gru_run, Recurrent};
use crate::kernels::packed::{PackedLinear, PackedWeights};
use candle_core::{DType, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use std::sync::{Arc, OnceLock};

#[derive(Clone, Debug)]
pub struct Gru {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
    /// Host copies of the weights for the inference kernel, made on the first inference call (in
    /// inference the weights do not change, see [`Mode::Inference`]).
    packed: OnceLock<Arc<Packed>>,
}

/// The input projection (W_ih, b_ih) packed once, and the recurrent weights of [`gru_run`].
#[derive(Debug)]
struct Packed {
    input: PackedLinear,
    recurrent: Recurrent,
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
            packed: OnceLock::new(),
        })
    }

    fn packed(&self) -> Result<Arc<Packed>> {
        if let Some(p) = self.packed.get() {
            return Ok(p.clone());
        }
        let (n, k) = self.w_hh.dims2()?;
        let p = Arc::new(Packed {
            input: PackedLinear::new(&self.w_ih, Some(&self.b_ih))?,
            recurrent: Recurrent {
                w_hh: PackedWeights::new(self.w_hh.flatten_all()?.to_vec1::<f32>()?, n, k),
                b_hh: self.b_hh.to_vec1::<f32>()?,
            },
        });
        // A concurrent first call may have won the race; either copy is the same.
        Ok(self.packed.get_or_init(|| p).clone())
    }

    /// Runs over `x` [N, T, input] from `h0` [N, hidden]; returns the final hidden state [N, hidden].
    /// Inference runs all steps in one kernel ([`crate::kernels::gru`]); training the composed,
    /// differentiable ops.
    pub fn forward(&self, x: &Tensor, h0: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, t, inp) = x.dims3()?;
        let hd = self.hidden;
        if mode == Mode::Inference && x.device().is_cpu() && x.dtype() == DType::F32 {
            let p = self.packed()?;
            // [N, T·3H]: step s of row i at columns s·3H..
            let gi = p
                .input
                .forward(&x.reshape((n * t, inp))?, false)?
                .reshape((n, t * 3 * hd))?;
            return gru_run(&gi, &p.recurrent, &h0.contiguous()?);
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::max_abs_diff;
    use candle_core::Device;
    use candle_nn::VarMap;

    /// The fused inference steps against the composed ops, with non-zero biases and h0.
    #[test]
    fn inference_matches_composed() {
        // Small (one block), and large enough for the rows to be split over the threads
        // (partial micro-kernel tiles, H not a multiple of 16 and one that is).
        for (n, t, inp, hd) in [(7, 5, 6, 8), (229, 12, 32, 32), (61, 9, 20, 24)] {
            inference_matches_composed_at(n, t, inp, hd);
        }
    }

    fn inference_matches_composed_at(n: usize, t: usize, inp: usize, hd: usize) {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let gru = Gru::new(&vb.pp("gru"), inp, hd).unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("bias") {
                var.set(&Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap())
                    .unwrap();
            }
        }
        // (`set` writes into the variables' storage, which the GRU's tensors share.)
        assert!(
            gru.b_hh
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        );
        let x = Tensor::randn(0f32, 1.0, (n, t, inp), &dev).unwrap();
        let h0 = Tensor::randn(0f32, 1.0, (n, hd), &dev).unwrap();
        let composed = gru.forward(&x, &h0, Mode::Training).unwrap();
        let fused = gru.forward(&x, &h0, Mode::Inference).unwrap();
        assert_eq!(fused.dims(), &[n, hd]);
        let d = max_abs_diff(&composed, &fused);
        assert!(d < 1e-5, "fused GRU differs by {d}");
        assert!(
            max_abs_diff(&fused, &h0) > 1e-2,
            "the GRU must move the state"
        );
    }
}
