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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn v2(vm: &VarMap, n: &str) -> Vec<Vec<f64>> {
        let t = vm.data().lock().unwrap()[n].as_tensor().to_dtype(DType::F64).unwrap();
        if t.rank() == 1 {
            vec![t.to_vec1().unwrap()]
        } else {
            t.to_vec2().unwrap()
        }
    }

    fn lin(x: &[f64], w: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<f64> {
        w.iter().enumerate().map(|(o, r)| r.iter().zip(x).map(|(a, b)| a * b).sum::<f64>() + b[0][o]).collect()
    }

    fn ln_relu(x: &[f64], w: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<f64> {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / n;
        x.iter().enumerate().map(|(i, a)| ((a - m) / (v + 1e-5).sqrt() * w[0][i] + b[0][i]).max(0.0)).collect()
    }

    /// FE(3) with one categorical embedding against QCNET_SPEC §2.2 written out in f64.
    #[test]
    fn matches_hand_computed_embedding() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let (din, d, fb) = (3, 8, 4);
        let fe = FourierEmbedding::new(&vb.pp("fe"), din, d, fb).unwrap();
        // Larger frequencies than the init so that cos/sin vary.
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("freqs") || name.contains(".1.") || name.contains("to_out.0") {
                var.set(&(var.as_tensor() + Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap()).unwrap()).unwrap();
            }
        }
        let u = Tensor::new(&[[1.5f32, -0.3, 2.0], [0.0, 0.7, -1.2]], &dev).unwrap();
        let cat = Tensor::randn(0f32, 1.0, (2, d), &dev).unwrap();
        let ours = fe.forward(Some(&u), &[&cat]).unwrap().to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let g = |n: &str| v2(&vm, &format!("fe.{n}"));
        let freqs = g("freqs.weight");
        let uu = u.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let cc = cat.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        for row in 0..2 {
            let mut h = cc[row].clone();
            for dim in 0..din {
                let x = uu[row][dim];
                let mut z: Vec<f64> = freqs[dim].iter().map(|f| (2.0 * std::f64::consts::PI * x * f).cos()).collect();
                z.extend(freqs[dim].iter().map(|f| (2.0 * std::f64::consts::PI * x * f).sin()));
                z.push(x);
                let h1 = ln_relu(&lin(&z, &g(&format!("mlps.{dim}.0.weight")), &g(&format!("mlps.{dim}.0.bias"))), &g(&format!("mlps.{dim}.1.weight")), &g(&format!("mlps.{dim}.1.bias")));
                let h2 = lin(&h1, &g(&format!("mlps.{dim}.3.weight")), &g(&format!("mlps.{dim}.3.bias")));
                h.iter_mut().zip(h2).for_each(|(a, b)| *a += b);
            }
            let o = lin(&ln_relu(&h, &g("to_out.0.weight"), &g("to_out.0.bias")), &g("to_out.2.weight"), &g("to_out.2.bias"));
            for c in 0..d {
                assert!((ours[row][c] - o[c]).abs() < 1e-4, "row {row} ch {c}: {} vs {}", ours[row][c], o[c]);
            }
        }
    }
}
