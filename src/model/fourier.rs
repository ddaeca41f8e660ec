//! Fourier embedding (QCNET_SPEC §2.2): continuous features → D through learnable frequencies and one
//! small MLP per input dimension, plus categorical embeddings, then LayerNorm → ReLU → Linear.

use super::layers::{linear, LayerNorm};
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

#[derive(Clone, Debug)]
pub struct FourierEmbedding {
    /// [D_in, F] frequencies (`freqs.weight`); `None` when D_in = 0.
    freqs: Option<Tensor>,
    /// Per input dimension: Linear(2F+1 → D) and LayerNorm (`mlps.d.0`, `mlps.d.1`).
    first: Vec<(Linear, LayerNorm)>,
    /// Per input dimension: the closing Linear(D → D) (`mlps.d.3`); applied as one matmul, see forward.
    second: Vec<Linear>,
    out_norm: LayerNorm,
    out: Linear,
}

impl FourierEmbedding {
    pub fn new(vb: &VarBuilder, input_dim: usize, hidden: usize, num_freq_bands: usize) -> Result<Self> {
        let freqs = if input_dim > 0 {
            Some(vb.pp("freqs").get_with_hints(
                (input_dim, num_freq_bands),
                "weight",
                Init::Randn { mean: 0.0, stdev: 0.02 },
            )?)
        } else {
            None
        };
        let mut first = Vec::with_capacity(input_dim);
        let mut second = Vec::with_capacity(input_dim);
        for d in 0..input_dim {
            let vb = vb.pp(format!("mlps.{d}"));
            first.push((
                linear(&vb.pp("0"), 2 * num_freq_bands + 1, hidden, true)?,
                LayerNorm::new(&vb.pp("1"), hidden)?,
            ));
            second.push(linear(&vb.pp("3"), hidden, hidden, true)?);
        }
        Ok(Self {
            freqs,
            first,
            second,
            out_norm: LayerNorm::new(&vb.pp("to_out.0"), hidden)?,
            out: linear(&vb.pp("to_out.2"), hidden, hidden, true)?,
        })
    }

    /// `continuous`: [N, D_in] (required iff D_in > 0); `categorical`: embeddings [N, D] to add.
    pub fn forward(&self, continuous: Option<&Tensor>, categorical: &[&Tensor]) -> Result<Tensor> {
        let mut h: Option<Tensor> = None;
        if let Some(freqs) = &self.freqs {
            let Some(u) = continuous else {
                candle_core::bail!("Fourier embedding: continuous input missing");
            };
            let mut hs = Vec::with_capacity(self.first.len());
            for (d, (fc, norm)) in self.first.iter().enumerate() {
                let ud = u.narrow(1, d, 1)?.contiguous()?;
                // Same association as the reference: (u · Φ) · 2 · π.
                let phase = ud.broadcast_mul(&freqs.narrow(0, d, 1)?)?.affine(2.0, 0.0)?.affine(std::f64::consts::PI, 0.0)?;
                let z = Tensor::cat(&[&phase.cos()?, &phase.sin()?, &ud], 1)?;
                hs.push(z.apply(fc)?.apply(norm)?.relu()?);
            }
            // Σ_d Linear_d(h_d) = [h_1 … h_n] · [W_1 … W_n]ᵀ + Σ b_d: one matmul instead of n plus a
            // stack-and-sum. The weights are concatenated per call so that training updates are seen.
            let (w, b) = if self.second.len() == 1 {
                (self.second[0].weight().clone(), self.second[0].bias().cloned())
            } else {
                let ws: Vec<&Tensor> = self.second.iter().map(|l| l.weight()).collect();
                let mut b: Option<Tensor> = None;
                for l in &self.second {
                    if let Some(bd) = l.bias() {
                        b = Some(match b {
                            Some(acc) => (acc + bd)?,
                            None => bd.clone(),
                        });
                    }
                }
                (Tensor::cat(&ws, 1)?, b)
            };
            let hcat = if hs.len() == 1 { hs.swap_remove(0) } else { Tensor::cat(&hs, 1)? };
            h = Some(Linear::new(w, b).forward(&hcat)?);
        }
        for c in categorical {
            h = Some(match h {
                Some(acc) => (acc + *c)?,
                None => (*c).clone(),
            });
        }
        let Some(h) = h else {
            candle_core::bail!("Fourier embedding: neither continuous nor categorical input");
        };
        h.apply(&self.out_norm)?.relu()?.apply(&self.out)
    }
}
