//! Fourier embedding (MODEL.md §2.2): continuous features → D through learnable frequencies and one
//! small MLP per input dimension, plus categorical embeddings, then LayerNorm → ReLU → Linear.

use super::fourier_fused::{self, FusedWeights};
use super::layers::{
    avx2_dispatch, layer_norm_relu_cat, linear, matmul, with_bias_column, LayerNorm,
};
use candle_core::{Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use std::mem::MaybeUninit;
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
    /// (weights that are not training variables never change).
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

    /// Whether the fused inference kernel applies: continuous inputs, f32 on the CPU, and weights
    /// that are not training variables (those need the composed ops' backward and change per step).
    fn fusable(&self, u: &Tensor) -> bool {
        match &self.freqs {
            Some(f) => {
                !f.is_variable()
                    && !self.out.weight().is_variable()
                    && u.device().is_cpu()
                    && u.dtype() == candle_core::DType::F32
            }
            None => false,
        }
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
        let (din, nf) = freqs.dims2()?;
        let d = self.out.weight().dim(0)?;
        let (mut w1, mut ln1_w, mut ln1_b) = (Vec::new(), Vec::new(), Vec::new());
        for (fc, norm) in &self.first {
            w1.extend(flat(&with_bias_column(fc)?)?);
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
            w2: flat(&self.joint_second()?)?,
            ln_out_w: flat(self.out_norm.weight())?,
            ln_out_b: flat(self.out_norm.bias())?,
            w_out: flat(&with_bias_column(&self.out)?)?,
        });
        // A concurrent first call may have won the race; either copy is the same.
        Ok(self.fused.get_or_init(|| w).clone())
    }

    /// `continuous`: [N, D_in] (required iff D_in > 0); `categorical`: embeddings [N, D] to add.
    pub fn forward(&self, continuous: Option<&Tensor>, categorical: &[&Tensor]) -> Result<Tensor> {
        if let Some(u) = continuous.filter(|u| self.fusable(u)) {
            let mut cat: Option<Tensor> = None;
            for c in categorical {
                cat = Some(match cat {
                    Some(acc) => (acc + *c)?,
                    None => (*c).clone(),
                });
            }
            return fourier_fused::forward(&self.fused_weights()?, u, cat.as_ref());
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
            let z = u.contiguous()?.apply_op2(freqs, FourierFeatures)?;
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

/// For u [N, D_in] and frequencies Φ [D_in, F]: z [D_in, N, 2F + 2] with
/// z[d, i] = [cos φ (F), sin φ (F), u_id, 1], φ = (u_id · Φ_d) · 2 · π rounded in f32 step by step
/// as the reference does. One pass instead of mul/affine/cos/sin/cat per dimension, with cos and
/// sin from one shared range reduction (libm's scalar f32 cos and sin were the largest single cost
/// of the edge embeddings), vectorised (AVX2 where available, see `layers::avx2_dispatch`).
struct FourierFeatures;

/// (cos x, sin x) for an f32 argument: reduction by π/2 in f64 (exact enough for |x| < 10⁶), then
/// Taylor polynomials on [−π/4, π/4] (error < 1e-9, far below f32 resolution). Branch-free (the
/// quadrant picks and signs are bit operations), so that loops over it vectorise.
#[inline(always)]
fn cos_sin(x: f32) -> (f32, f32) {
    // Round to nearest by the 1.5·2⁵² trick: `f64::round` is a libm call on baseline x86-64. The
    // low mantissa bits of t then hold the quadrant k mod 4 (1.5·2⁵² is a multiple of 4).
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let x = x as f64;
    let t = x * std::f64::consts::FRAC_2_PI + MAGIC;
    let k = t - MAGIC;
    let q = t.to_bits();
    let r = x - k * std::f64::consts::FRAC_PI_2;
    let r2 = r * r;
    let s = r
        * (1.0
            + r2 * (-1.0 / 6.0
                + r2 * (1.0 / 120.0
                    + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362880.0 - r2 / 39916800.0)))));
    let c = 1.0
        + r2 * (-0.5
            + r2 * (1.0 / 24.0
                + r2 * (-1.0 / 720.0
                    + r2 * (1.0 / 40320.0 + r2 * (-1.0 / 3628800.0 + r2 / 479001600.0)))));
    // Quadrant k: (cos, sin) = (c, s), (−s, c), (−c, −s), (s, −c) for k mod 4 = 0, 1, 2, 3.
    let (a, b) = if q & 1 == 0 { (c, s) } else { (s, c) };
    let a = f64::from_bits(a.to_bits() ^ (((q + 1) & 2) << 62));
    let b = f64::from_bits(b.to_bits() ^ ((q & 2) << 62));
    (a as f32, b as f32)
}

#[inline(always)]
fn phase(u: f32, f: f32) -> f32 {
    u * f * 2.0 * std::f32::consts::PI
}

/// One feature row: `row` (2F + 2 slots, all written) = [cos φ, sin φ, x, 1] for the frequencies
/// `f`.
#[inline(always)]
pub(super) fn feature_row(x: f32, f: &[f32], row: &mut [MaybeUninit<f32>]) {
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

impl candle_core::CustomOp2 for FourierFeatures {
    fn name(&self) -> &'static str {
        "lanet-fourier-features"
    }

    fn cpu_fwd(
        &self,
        su: &candle_core::CpuStorage,
        lu: &candle_core::Layout,
        sf: &candle_core::CpuStorage,
        lf: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let u = f32_contiguous(su, lu, "input")?;
        let f = f32_contiguous(sf, lf, "frequencies")?;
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
            super::layers::uninit_row_blocks(din * n, w, |first, chunk| {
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
        Ok((candle_core::CpuStorage::F32(z), (din, n, w).into()))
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

fn f32_contiguous<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
    what: &str,
) -> Result<&'a [f32]> {
    let v = match s {
        candle_core::CpuStorage::F32(v) => v,
        _ => candle_core::bail!("Fourier features: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("Fourier features: {what} must be contiguous"),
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

    #[test]
    fn fast_cos_sin_is_accurate() {
        for i in -20000..20000 {
            let x = i as f32 * 0.0517;
            let (c, s) = cos_sin(x);
            assert!(
                (c as f64 - (x as f64).cos()).abs() < 2e-7
                    && (s as f64 - (x as f64).sin()).abs() < 2e-7,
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
            .forward(Some(&u), &[&cat])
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
        use crate::model::layers::tests::{max_abs, max_abs_diff};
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
            assert!(
                !emb.fusable(&u),
                "training variables must take the composed path"
            );
            let fused =
                fourier_fused::forward(&emb.fused_weights().unwrap(), &u, with_cat.then_some(&cat))
                    .unwrap();
            let diff = max_abs_diff(&composed, &fused);
            let scale = max_abs(&composed);
            assert!(
                diff <= 1e-5 * scale.max(1.0),
                "din {din} d {d} n {n}: max diff {diff} (scale {scale})"
            );
        }
    }
}
