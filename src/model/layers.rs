//! Small building blocks shared by every module: Linear / Embedding / LayerNorm built from a
//! `VarBuilder` with the reference initialisation (QCNET_SPEC §5), the two-layer MLP head (§2.4) and
//! dropout that is active only in training.
//!
//! LayerNorm is a fused custom op with its own backward: candle's fused `LayerNorm` and
//! `ops::layer_norm` have *no* backward and fail silently (FIELD_NOTES), and the composed
//! `ops::layer_norm_slow` costs about 8 tensor ops per call on the hottest path of the model.

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

/// PyTorch's default LayerNorm epsilon, which the reference uses everywhere.
pub const LN_EPS: f32 = 1e-5;

/// `nn.Linear` with xavier-uniform weight and zero bias (the reference's `init_weights`).
pub fn linear(vb: &VarBuilder, inp: usize, out: usize, bias: bool) -> Result<candle_nn::Linear> {
    let bound = (6.0 / (inp + out) as f64).sqrt();
    let w = vb.get_with_hints(
        (out, inp),
        "weight",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let b = if bias {
        Some(vb.get_with_hints(out, "bias", Init::Const(0.0))?)
    } else {
        None
    };
    Ok(candle_nn::Linear::new(w, b))
}

/// `nn.Embedding` initialised N(0, 0.02²).
pub fn embedding(vb: &VarBuilder, n: usize, dim: usize) -> Result<candle_nn::Embedding> {
    let w = vb.get_with_hints(
        (n, dim),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )?;
    Ok(candle_nn::Embedding::new(w, dim))
}

/// Fills `out` (rows of `width`) in parallel: row `i` is `f(i, row)`. Spread over candle's thread
/// count (RAYON_NUM_THREADS) when the tensor is big enough to pay for the thread start-up; the custom
/// ops below would otherwise be the only single-threaded steps of the forward.
pub fn par_rows(out: &mut [f32], width: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let rows = out.len() / width.max(1);
    let threads = candle_core::utils::get_num_threads().clamp(1, 16);
    if threads == 1 || out.len() < 1 << 16 {
        out.chunks_exact_mut(width)
            .enumerate()
            .for_each(|(i, r)| f(i, r));
        return;
    }
    let per = rows.div_ceil(threads);
    std::thread::scope(|scope| {
        for (c, chunk) in out.chunks_mut(per * width).enumerate() {
            let f = &f;
            scope.spawn(move || {
                chunk
                    .chunks_exact_mut(width)
                    .enumerate()
                    .for_each(|(i, r)| f(c * per + i, r))
            });
        }
    });
}

/// Dropout that only acts when `train` is set and `p > 0`.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        candle_nn::ops::dropout(x, p)
    } else {
        Ok(x.clone())
    }
}

/// LayerNorm over the last dimension with weight and bias, differentiable in all three inputs.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(vb: &VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?
            .apply_op3(&self.weight, &self.bias, LayerNormOp)
    }
}

/// The fused op: y = (x − mean) / sqrt(var + eps) · w + b per row of the last dimension.
struct LayerNormOp;

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("layer norm: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("layer norm: {what} must be contiguous"),
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "lanet-layer-norm"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(sx, lx, "input")?;
        let w = f32_slice(sw, lw, "weight")?;
        let b = f32_slice(sb, lb, "bias")?;
        let d = w.len();
        if d == 0 || x.len() % d != 0 || b.len() != d || lx.dims().last() != Some(&d) {
            candle_core::bail!("layer norm: input {:?} does not end in {d}", lx.dims());
        }
        let mut y = vec![0f32; x.len()];
        par_rows(&mut y, d, |row, yr| {
            let xr = &x[row * d..(row + 1) * d];
            let (mean, rstd) = row_stats(xr);
            for i in 0..d {
                yr[i] = (xr[i] - mean) * rstd * w[i] + b[i];
            }
        });
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.dim(0)?;
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ws = w.to_vec1::<f32>()?;
        let gs = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut dx = vec![0f32; xs.len()];
        let mut dw = vec![0f32; d];
        let mut db = vec![0f32; d];
        let mut xhat = vec![0f32; d];
        let mut gh = vec![0f32; d];
        for ((xr, gr), dxr) in xs
            .chunks_exact(d)
            .zip(gs.chunks_exact(d))
            .zip(dx.chunks_exact_mut(d))
        {
            let (mean, rstd) = row_stats(xr);
            let (mut m1, mut m2) = (0f32, 0f32);
            for i in 0..d {
                xhat[i] = (xr[i] - mean) * rstd;
                gh[i] = gr[i] * ws[i];
                m1 += gh[i];
                m2 += gh[i] * xhat[i];
                dw[i] += gr[i] * xhat[i];
                db[i] += gr[i];
            }
            m1 /= d as f32;
            m2 /= d as f32;
            for i in 0..d {
                dxr[i] = rstd * (gh[i] - m1 - xhat[i] * m2);
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, d, dev)?),
            Some(Tensor::from_vec(db, d, dev)?),
        ))
    }
}

/// Sum of a row with 8 independent accumulators (lets the compiler vectorise a float reduction,
/// which it may not reorder on its own).
#[inline]
fn sum8(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += f(c[i]);
        }
    }
    acc.iter().sum::<f32>() + tail.iter().map(|&v| f(v)).sum::<f32>()
}

/// Mean and 1/sqrt(biased variance + eps) of one row, two-pass (mean, then centred squares) as
/// PyTorch's CPU kernel, which keeps parity with the reference at 1e-6.
fn row_stats(x: &[f32]) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum8(x, |v| v) / n;
    let var = sum8(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + LN_EPS).sqrt())
}

/// The reference `MLPLayer`: Linear(D→D) → LayerNorm → ReLU → Linear(D→out), names `mlp.0/1/3`.
#[derive(Clone, Debug)]
pub struct MlpHead {
    fc1: candle_nn::Linear,
    norm: LayerNorm,
    fc2: candle_nn::Linear,
}

impl MlpHead {
    pub fn new(vb: &VarBuilder, inp: usize, hidden: usize, out: usize) -> Result<Self> {
        let vb = vb.pp("mlp");
        Ok(Self {
            fc1: linear(&vb.pp("0"), inp, hidden, true)?,
            norm: LayerNorm::new(&vb.pp("1"), hidden)?,
            fc2: linear(&vb.pp("3"), hidden, out, true)?,
        })
    }
}

impl Module for MlpHead {
    /// `x` must be 2-D (rows × features): candle's 3-D Linear runs a slow batched loop.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.apply(&self.fc1)?
            .apply(&self.norm)?
            .relu()?
            .apply(&self.fc2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The fused op against candle's composed (differentiable) LayerNorm: same values, same
    /// gradients for input, weight and bias.
    #[test]
    fn layer_norm_forward_and_backward_match_composed_ops() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (5, 7), &dev).unwrap() + 3.0).unwrap())
            .unwrap();
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.3, 7, &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.3, 7, &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (5, 7), &dev).unwrap();
        let ln = LayerNorm {
            weight: w.as_tensor().clone(),
            bias: b.as_tensor().clone(),
        };
        let ours = ln.forward(x.as_tensor()).unwrap();
        let theirs =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), LN_EPS)
                .unwrap();
        let diff = (&ours - &theirs)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-5, "forward differs by {diff}");
        let g1 = (ours * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (theirs * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&x, &w, &b] {
            let a = g1
                .get(v.as_tensor())
                .expect("fused LayerNorm gradient missing");
            let c = g2.get(v.as_tensor()).unwrap();
            let d = (a - c)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-4, "gradient differs by {d}");
        }
    }
}
