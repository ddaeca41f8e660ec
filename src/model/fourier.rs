//! Fourier embedding (MODEL.md §2.2): continuous features → D through learnable frequencies and one
//! small MLP per input dimension, plus categorical embeddings, then LayerNorm → ReLU → Linear.

use super::layers::{layer_norm_relu_cat, linear, with_bias_column, LayerNorm};
use super::Mode;
use crate::kernels::fourier::{self as kernel, FusedWeights};
use crate::kernels::gemm::matmul;
use crate::kernels::packed::PackedWeights;
use candle_core::{Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use std::sync::{Arc, OnceLock};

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
    /// Host copies of the weights for the fused inference kernel, made on the first inference call
    /// (in inference the weights do not change, see [`Mode::Inference`]).
    fused: OnceLock<Arc<FusedWeights>>,
}

impl FourierEmbedding {
    pub fn new(
        vb: &VarBuilder,
        input_dim: usize,
        hidden: usize,
        num_freq_bands: usize,
    ) -> Result<Self> {
        let freqs = if input_dim > 0 {
            Some(vb.pp("freqs").get_with_hints(
                (input_dim, num_freq_bands),
                "weight",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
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
            fused: OnceLock::new(),
        })
    }

    /// Whether the fused kernel runs: in inference, for continuous inputs in f32 on the CPU (the
    /// only kernel written); training needs the composed ops' backward.
    fn fused_runs(&self, u: &Tensor, mode: Mode) -> bool {
        mode == Mode::Inference
            && self.freqs.is_some()
            && u.device().is_cpu()
            && u.dtype() == candle_core::DType::F32
    }

    /// [W_1 … W_n Σ b_d]: the second Linears side by side with their summed bias as a last column.
    fn joint_second(&self) -> Result<Tensor> {
        let mut ws: Vec<Tensor> = self.second.iter().map(|l| l.weight().clone()).collect();
        let w = self.out.weight();
        let mut b = Tensor::zeros(w.dim(0)?, w.dtype(), w.device())?;
        for l in &self.second {
            let Some(bd) = l.bias() else {
                candle_core::bail!("Fourier embedding: second Linear without bias");
            };
            b = (b + bd)?;
        }
        ws.push(b.unsqueeze(1)?);
        Tensor::cat(&ws, 1)
    }

    fn fused_weights(&self) -> Result<Arc<FusedWeights>> {
        if let Some(w) = self.fused.get() {
            return Ok(w.clone());
        }
        let Some(freqs) = &self.freqs else {
            candle_core::bail!("Fourier embedding: no continuous input to fuse");
        };
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        // A [n, k] weight, packed once for the kernel's per-block matmuls.
        let packed = |t: &Tensor| -> Result<PackedWeights> {
            let (n, k) = t.dims2()?;
            Ok(PackedWeights::new(flat(t)?, n, k))
        };
        let (din, nf) = freqs.dims2()?;
        let d = self.out.weight().dim(0)?;
        let (mut w1, mut ln1_w, mut ln1_b) = (Vec::new(), Vec::new(), Vec::new());
        for (fc, norm) in &self.first {
            w1.push(packed(&with_bias_column(fc)?)?);
            ln1_w.extend(flat(norm.weight())?);
            ln1_b.extend(flat(norm.bias())?);
        }
        let w = Arc::new(FusedWeights {
            din,
            nf,
            d,
            freqs: flat(freqs)?,
            w1,
            ln1_w,
            ln1_b,
            w2: packed(&self.joint_second()?)?,
            ln_out_w: flat(self.out_norm.weight())?,
            ln_out_b: flat(self.out_norm.bias())?,
            w_out: packed(&with_bias_column(&self.out)?)?,
        });
        // A concurrent first call may have won the race; either copy is the same.
        Ok(self.fused.get_or_init(|| w).clone())
    }

    /// `continuous`: [N, D_in] (required iff D_in > 0); `categorical`: embeddings [N, D] to add.
    /// Inference runs the fused kernel, training the composed ops.
    pub fn forward(
        &self,
        continuous: Option<&Tensor>,
        categorical: &[&Tensor],
        mode: Mode,
    ) -> Result<Tensor> {
        if let Some(u) = continuous.filter(|u| self.fused_runs(u, mode)) {
            let mut cat: Option<Tensor> = None;
            for c in categorical {
                cat = Some(match cat {
                    Some(acc) => (acc + *c)?,
                    None => (*c).clone(),
                });
            }
            return kernel::embed(&self.fused_weights()?, u, cat.as_ref());
        }
        self.forward_composed(continuous, categorical)
    }

    /// The embedding as differentiable tensor ops (training, and the reference for the fused
    /// kernel).
    pub fn forward_composed(
        &self,
        continuous: Option<&Tensor>,
        categorical: &[&Tensor],
    ) -> Result<Tensor> {
        let mut h: Option<Tensor> = None;
        if let Some(freqs) = &self.freqs {
            let Some(u) = continuous else {
                candle_core::bail!("Fourier embedding: continuous input missing");
            };
            // All input dimensions at once: features [D_in, N, 2F + 2] (the last column is 1, so
            // that each first Linear's bias rides inside its matmul), one batched matmul with the
            // per-dimension weights [W_d | b_d] → [D_in, N, D], then one op for the D_in
            // LayerNorms and ReLUs that writes the [N, D_in·D] input of the joint second Linear.
            let z = kernel::features(u, freqs)?;
            let w1 = self
                .first
                .iter()
                .map(|(fc, _)| match fc.bias() {
                    Some(b) => Tensor::cat(&[fc.weight(), &b.unsqueeze(1)?], 1),
                    None => candle_core::bail!("Fourier embedding: first Linear without bias"),
                })
                .collect::<Result<Vec<_>>>()?;
            let h1 = matmul(&z, &Tensor::stack(&w1, 0)?.t()?)?;
            let norms: Vec<&LayerNorm> = self.first.iter().map(|(_, n)| n).collect();
            let hcat = layer_norm_relu_cat(&h1, &norms)?;
            // Σ_d Linear_d(h_d) = [h_1 … h_n 1] · [W_1 … W_n Σ b_d]ᵀ: one matmul instead of n plus
            // a stack-and-sum, the biases riding on the 1s column. The weights are joined per call
            // so that training updates are seen.
            h = Some(matmul(&hcat, &self.joint_second()?.t()?)?);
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
        let hn = layer_norm_relu_cat(&h.unsqueeze(0)?, &[&self.out_norm])?;
        matmul(&hn, &with_bias_column(&self.out)?.t()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn v2(vm: &VarMap, n: &str) -> Vec<Vec<f64>> {
        let t = vm.data().lock().unwrap()[n]
            .as_tensor()
            .to_dtype(DType::F64)
            .unwrap();
        if t.rank() == 1 {
            vec![t.to_vec1().unwrap()]
        } else {
            t.to_vec2().unwrap()
        }
    }

    fn lin(x: &[f64], w: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<f64> {
        w.iter()
            .enumerate()
            .map(|(o, r)| r.iter().zip(x).map(|(a, b)| a * b).sum::<f64>() + b[0][o])
            .collect()
    }

    fn ln_relu(x: &[f64], w: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<f64> {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / n;
        x.iter()
            .enumerate()
            .map(|(i, a)| ((a - m) / (v + 1e-5).sqrt() * w[0][i] + b[0][i]).max(0.0))
            .collect()
    }

    /// FE(3) with one categorical embedding against MODEL.md §2.2 written out in f64.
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
                var.set(
                    &(var.as_tensor() + Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap())
                        .unwrap(),
                )
                .unwrap();
            }
        }
        let u = Tensor::new(&[[1.5f32, -0.3, 2.0], [0.0, 0.7, -1.2]], &dev).unwrap();
        let cat = Tensor::randn(0f32, 1.0, (2, d), &dev).unwrap();
        let ours = fe
            .forward(Some(&u), &[&cat], Mode::Training)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec2::<f64>()
            .unwrap();
        let g = |n: &str| v2(&vm, &format!("fe.{n}"));
        let freqs = g("freqs.weight");
        let uu = u.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        let cc = cat.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap();
        for row in 0..2 {
            let mut h = cc[row].clone();
            for dim in 0..din {
                let x = uu[row][dim];
                let mut z: Vec<f64> = freqs[dim]
                    .iter()
                    .map(|f| (2.0 * std::f64::consts::PI * x * f).cos())
                    .collect();
                z.extend(
                    freqs[dim]
                        .iter()
                        .map(|f| (2.0 * std::f64::consts::PI * x * f).sin()),
                );
                z.push(x);
                let h1 = ln_relu(
                    &lin(
                        &z,
                        &g(&format!("mlps.{dim}.0.weight")),
                        &g(&format!("mlps.{dim}.0.bias")),
                    ),
                    &g(&format!("mlps.{dim}.1.weight")),
                    &g(&format!("mlps.{dim}.1.bias")),
                );
                let h2 = lin(
                    &h1,
                    &g(&format!("mlps.{dim}.3.weight")),
                    &g(&format!("mlps.{dim}.3.bias")),
                );
                h.iter_mut().zip(h2).for_each(|(a, b)| *a += b);
            }
            let o = lin(
                &ln_relu(&h, &g("to_out.0.weight"), &g("to_out.0.bias")),
                &g("to_out.2.weight"),
                &g("to_out.2.bias"),
            );
            for c in 0..d {
                assert!(
                    (ours[row][c] - o[c]).abs() < 1e-4,
                    "row {row} ch {c}: {} vs {}",
                    ours[row][c],
                    o[c]
                );
            }
        }
    }

    /// The fused inference kernel against the composed ops, with every weight (LayerNorms
    /// included) random: several input widths, with and without categorical inputs, row counts
    /// that are not multiples of the kernel's block and large enough to run in parallel blocks.
    #[test]
    fn fused_matches_composed() {
        use crate::kernels::testing::{max_abs, max_abs_diff};
        let dev = Device::Cpu;
        for (din, d, nf, n, with_cat) in [
            (1, 16, 4, 5, false),
            (3, 32, 8, 1000, true),
            (4, 32, 8, 2500, false),
            (3, 64, 16, 130, true),
        ] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let emb = FourierEmbedding::new(&vb.pp("e"), din, d, nf).unwrap();
            for var in vm.data().lock().unwrap().values() {
                let t = (var.as_tensor() + Tensor::randn(0f32, 0.3, var.shape(), &dev).unwrap())
                    .unwrap();
                var.set(&t).unwrap();
            }
            let u = (Tensor::randn(0f32, 1.0, (n, din), &dev).unwrap() * 20.0).unwrap();
            let cat = Tensor::randn(0f32, 1.0, (n, d), &dev).unwrap();
            let cats: Vec<&Tensor> = if with_cat { vec![&cat] } else { vec![] };
            let composed = emb.forward_composed(Some(&u), &cats).unwrap();
            let training = emb.forward(Some(&u), &cats, Mode::Training).unwrap();
            assert_eq!(
                max_abs_diff(&composed, &training),
                0.0,
                "training runs the composed ops"
            );
            let fused = emb.forward(Some(&u), &cats, Mode::Inference).unwrap();
            let diff = max_abs_diff(&composed, &fused);
            let scale = max_abs(&composed);
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "din {din} d {d} n {n}: max diff {diff} (scale {scale})"
            );
        }
    }
}
