//! Small building blocks shared by every module: Linear / Embedding / LayerNorm built from a
//! `VarBuilder` with the reference initialisation (MODEL.md §5), the two-layer MLP head (§2.4) and
//! dropout that is active only in training.
//!
//! LayerNorm runs as one op with its own backward ([`crate::kernels::layer_norm`]).

use super::Mode;
use crate::kernels::gemm::linear_forward;
use crate::kernels::layer_norm;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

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

/// Dropout that only acts in training and when `p > 0`.
pub fn dropout(x: &Tensor, p: f32, mode: Mode) -> Result<Tensor> {
    if mode == Mode::Training && p > 0.0 {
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

impl LayerNorm {
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm::forward(x, &self.weight, &self.bias, false)
    }
}

impl LayerNorm {
    /// relu(LayerNorm(x)) in one pass: the model applies ReLU after most of its LayerNorms, and a
    /// separate `relu` is one more full read and write of the tensor.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm::forward(x, &self.weight, &self.bias, true)
    }
}

impl LayerNorm {
    /// res + LayerNorm(x) in one pass, for inference (no backward): one full read and write of
    /// [N, D] fewer than the norm and an add.
    pub fn add_to(&self, res: &Tensor, x: &Tensor) -> Result<Tensor> {
        layer_norm::add_to_residual(res, x, &self.weight, &self.bias)
    }
}

/// relu(LayerNorm_g(x[g])) for G stacked inputs `x` [G, N, D], one LayerNorm each, written side by
/// side and followed by a column of 1s: [N, G·D + 1] — what the Fourier embedding feeds its
/// Linears: one op instead of G LayerNorms, G ReLUs and a `cat`, and the 1s let the next Linear's
/// bias ride inside its matmul ([`with_bias_column`]) instead of costing a broadcast add over the
/// whole output.
pub fn layer_norm_relu_cat(x: &Tensor, norms: &[&LayerNorm]) -> Result<Tensor> {
    let (g, _, d) = x.dims3()?;
    if g != norms.len() {
        candle_core::bail!("layer norm: {g} input groups for {} norms", norms.len());
    }
    let (w, b) = if g == 1 {
        (norms[0].weight.clone(), norms[0].bias.clone())
    } else {
        let w: Vec<&Tensor> = norms.iter().map(|n| &n.weight).collect();
        let b: Vec<&Tensor> = norms.iter().map(|n| &n.bias).collect();
        (Tensor::cat(&w, 0)?, Tensor::cat(&b, 0)?)
    };
    if w.dim(0)? != g * d {
        candle_core::bail!(
            "layer norm: norms of width {} for inputs of width {d}",
            w.dim(0)? / g
        );
    }
    layer_norm::relu_groups_with_ones(x, &w, &b)
}

/// [W | b]: a Linear's weight [out, in] with its bias as an extra input column, for inputs that
/// end in a column of 1s ([`layer_norm_relu_cat`]).
pub fn with_bias_column(l: &candle_nn::Linear) -> Result<Tensor> {
    match l.bias() {
        Some(b) => Tensor::cat(&[l.weight(), &b.unsqueeze(1)?], 1),
        None => candle_core::bail!("with_bias_column: Linear without a bias"),
    }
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
        linear_forward(
            &self.fc2,
            &self.norm.forward_relu(&linear_forward(&self.fc1, x)?)?,
        )
    }
}
