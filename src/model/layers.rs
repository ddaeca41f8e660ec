//! Small building blocks shared by every module: Linear / Embedding / LayerNorm built from a
//! `VarBuilder` with the reference initialisation (MODEL.md §5), the two-layer MLP head (§2.4) and
//! dropout that is active only in training.
//!
//! LayerNorm is a fused custom op with its own backward: candle's fused `LayerNorm` and
//! `ops::layer_norm` have *no* backward and fail silently (ARCHITECTURE.md, engineering notes), and the composed
//! `ops::layer_norm_slow` costs about 8 tensor ops per call on the hottest path of the model.

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor, D};
use candle_nn::{Init, VarBuilder};
use std::cell::Cell;
use std::mem::MaybeUninit;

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

thread_local! {
    /// Matmul FLOPs (2·m·n·k) run on this thread through [`matmul`] and [`linear_forward`]:
    /// `lanet bench` compares them with the CPU's matmul peak. A forward runs its ops on the
    /// calling thread (candle parallelises inside ops), so a per-thread count is the forward's.
    static MATMUL_FLOPS: Cell<u64> = const { Cell::new(0) };
}

fn count_matmul(out: &Tensor, k: usize) {
    add_matmul_flops(2 * (out.elem_count() * k) as u64);
}

/// Adds matmul FLOPs done outside [`matmul`] / [`linear_forward`] (kernels that call gemm
/// themselves) to this thread's count.
pub fn add_matmul_flops(flops: u64) {
    MATMUL_FLOPS.with(|c| c.set(c.get() + flops));
}

/// The matmul FLOPs counted on this thread since the previous call (which resets the count).
pub fn take_matmul_flops() -> u64 {
    MATMUL_FLOPS.with(|c| c.replace(0))
}

/// `a.matmul(b)` without a zero-filled output ([`super::gemm`]), counted in [`take_matmul_flops`].
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let out = super::gemm::matmul(a, b)?;
    count_matmul(&out, a.dim(D::Minus1)?);
    Ok(out)
}

/// `l.forward(x)` with the bias fused into the matmul ([`super::gemm`]), counted in
/// [`take_matmul_flops`]. `x` should be 2-D (rows × features): candle's 3-D Linear runs a slow
/// batched loop.
pub fn linear_forward(l: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    let out = super::gemm::linear(l, x)?;
    count_matmul(&out, x.dim(D::Minus1)?);
    Ok(out)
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
/// count (RAYON_NUM_THREADS) when the tensor is big enough to pay for the dispatch; the custom ops
/// would otherwise be the only single-threaded steps of the forward.
pub fn par_rows<T: Send>(out: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    par_row_blocks(out, width, |first, block| {
        block
            .chunks_exact_mut(width)
            .enumerate()
            .for_each(|(i, r)| f(first + i, r))
    })
}

/// As [`par_rows`], but `f(first_row, block)` gets blocks of consecutive rows (for kernels that
/// vectorise across rows or set up per-block state). Runs on candle's persistent worker pool, the
/// one its own elementwise ops use: spawning threads per call cost tens of µs, and an op runs
/// hundreds of times per forward.
pub fn par_row_blocks<T: Send>(out: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let big = out.len() >= 1 << 16;
    par_row_blocks_when(out, width, big, f)
}

/// As [`par_row_blocks`], split over the threads only when `big` (for kernels whose work is not
/// proportional to the size of their output).
pub fn par_row_blocks_when<T: Send>(
    out: &mut [T],
    width: usize,
    big: bool,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    let width = width.max(1);
    let rows = out.len() / width;
    if candle_core::utils::get_num_threads() == 1 || !big || rows < 2 {
        f(0, out);
        return;
    }
    let base = out.as_mut_ptr() as usize;
    candle_core::utils::barrier_pool().execute_chunked(rows, |range| {
        // SAFETY: `execute_chunked` hands out disjoint row ranges within 0..rows, each exactly once,
        // and returns only when all are done, so these slices never overlap and `out` (borrowed
        // mutably for the whole call) outlives them.
        let block = unsafe {
            std::slice::from_raw_parts_mut(
                (base as *mut T).add(range.start * width),
                range.len() * width,
            )
        };
        f(range.start, block);
    });
}

/// `$vis fn $name(args) $body`, with the body compiled twice: for baseline x86-64 (SSE2, 4 f32
/// lanes) and for AVX2 (8 lanes), the latter picked at run time when the CPU has it. The kernels'
/// loops auto-vectorise; this doubles their width without a `target-cpu` build flag. Both versions
/// give the same bits: Rust never contracts a·b + c into an FMA, so only the vector width changes.
macro_rules! avx2_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) {
            #[inline(always)]
            fn imp($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($a: $t),*) {
                imp($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                return unsafe { avx2($($a),*) };
            }
            imp($($a),*)
        }
    };
}
pub(crate) use avx2_dispatch;

/// `rows × width` values whose row `i` is written by `f(i, slots)` (in parallel, as
/// [`par_rows`]), without zero-filling the buffer first: a zero-fill is one more full write of
/// every output, and zeroed allocations were ≈ 20 % of a `lanet-small` forward's instructions
/// (callgrind; matmul outputs included).
///
/// # Safety
/// `f` must initialise every slot of the row it is given.
pub unsafe fn uninit_rows(
    rows: usize,
    width: usize,
    f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    // SAFETY: forwarded to the caller.
    unsafe {
        uninit_row_blocks(rows, width, |first, block| {
            block
                .chunks_exact_mut(width)
                .enumerate()
                .for_each(|(i, r)| f(first + i, r))
        })
    }
}

/// As [`uninit_rows`], with blocks of rows as [`par_row_blocks`].
///
/// # Safety
/// `f` must initialise every slot of the block it is given.
pub unsafe fn uninit_row_blocks(
    rows: usize,
    width: usize,
    f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    if rows * width == 0 {
        return Vec::new();
    }
    let mut buf = Box::<[f32]>::new_uninit_slice(rows * width);
    par_row_blocks(&mut buf, width, f);
    // SAFETY: `par_row_blocks` passed every row to `f` (the length is a multiple of `width`), and
    // the caller guarantees that `f` wrote all of them.
    unsafe { buf.assume_init() }.into_vec()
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
        x.contiguous()?
            .apply_op3(&self.weight, &self.bias, LayerNormOp::plain(false))
    }
}

impl LayerNorm {
    /// relu(LayerNorm(x)) in one pass: the model applies ReLU after most of its LayerNorms, and a
    /// separate `relu` is one more full read and write of the tensor.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?
            .apply_op3(&self.weight, &self.bias, LayerNormOp::plain(true))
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
    x.contiguous()?.apply_op3(
        &w,
        &b,
        LayerNormOp {
            relu: true,
            groups: Some(g),
        },
    )
}

/// [W | b]: a Linear's weight [out, in] with its bias as an extra input column, for inputs that
/// end in a column of 1s ([`layer_norm_relu_cat`]).
pub fn with_bias_column(l: &candle_nn::Linear) -> Result<Tensor> {
    match l.bias() {
        Some(b) => Tensor::cat(&[l.weight(), &b.unsqueeze(1)?], 1),
        None => candle_core::bail!("with_bias_column: Linear without a bias"),
    }
}

/// The fused op: y = (x − mean) / sqrt(var + eps) · w + b per row of the last dimension, then
/// optionally ReLU. `groups: None`: any input shape [.., D], kept. `groups: Some(G)`: the input is
/// [G, N, D], the weight and bias [G·D] (one LayerNorm per group), group g's rows land in columns
/// g·D.. of a [N, G·D + 1] output whose last column is 1.
struct LayerNormOp {
    relu: bool,
    groups: Option<usize>,
}

impl LayerNormOp {
    fn plain(relu: bool) -> Self {
        Self { relu, groups: None }
    }

    fn num_groups(&self) -> usize {
        self.groups.unwrap_or(1)
    }

    /// Width of an output row: D, or G·D + 1 when grouped.
    fn out_width(&self, d: usize) -> usize {
        match self.groups {
            Some(g) => g * d + 1,
            None => d,
        }
    }
}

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
        let g = self.num_groups();
        let d = w.len() / g.max(1);
        let dims = lx.dims();
        if d == 0
            || w.len() != g * d
            || x.len() % d != 0
            || b.len() != w.len()
            || dims.last() != Some(&d)
            || (self.groups.is_some() && (dims.len() != 3 || dims[0] != g))
        {
            candle_core::bail!(
                "layer norm: input {dims:?} does not match {g} group(s) of width {d}"
            );
        }
        let n = x.len() / (g * d);
        let width = self.out_width(d);
        let p = LnParams {
            x,
            w,
            b,
            n,
            d,
            relu: self.relu,
            ones: self.groups.is_some(),
        };
        // SAFETY: `ln_block` writes every slot of the rows it is given.
        let y = unsafe { uninit_row_blocks(n, width, |first, block| ln_block(&p, first, block)) };
        let shape: Shape = match self.groups {
            Some(_) => (n, width).into(),
            None => lx.shape().clone(),
        };
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.num_groups();
        let d = w.dim(0)? / g;
        let width = self.out_width(d);
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ws = w.to_vec1::<f32>()?;
        let bs = b.to_vec1::<f32>()?;
        let gs = grad.flatten_all()?.to_vec1::<f32>()?;
        let n = xs.len() / (g * d);
        let mut dx = vec![0f32; xs.len()];
        let mut dw = vec![0f32; g * d];
        let mut db = vec![0f32; g * d];
        let mut xhat = vec![0f32; d];
        let mut gh = vec![0f32; d];
        let mut gy = vec![0f32; d];
        for gi in 0..g {
            let (w, b) = (&ws[gi * d..(gi + 1) * d], &bs[gi * d..(gi + 1) * d]);
            for row in 0..n {
                let xr = &xs[(gi * n + row) * d..(gi * n + row + 1) * d];
                // Output row `row`, group gi's columns (the column of 1s has no gradient).
                let gr = &gs[row * width + gi * d..row * width + (gi + 1) * d];
                let dxr = &mut dx[(gi * n + row) * d..(gi * n + row + 1) * d];
                let (mean, rstd) = row_stats(xr);
                let (mut m1, mut m2) = (0f32, 0f32);
                for i in 0..d {
                    xhat[i] = (xr[i] - mean) * rstd;
                    // ReLU passes the gradient where its input is ≥ 0, as candle's `relu`.
                    gy[i] = if self.relu && xhat[i] * w[i] + b[i] < 0.0 {
                        0.0
                    } else {
                        gr[i]
                    };
                    gh[i] = gy[i] * w[i];
                    m1 += gh[i];
                    m2 += gh[i] * xhat[i];
                    dw[gi * d + i] += gy[i] * xhat[i];
                    db[gi * d + i] += gy[i];
                }
                m1 /= d as f32;
                m2 /= d as f32;
                for i in 0..d {
                    dxr[i] = rstd * (gh[i] - m1 - xhat[i] * m2);
                }
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, g * d, dev)?),
            Some(Tensor::from_vec(db, g * d, dev)?),
        ))
    }
}

/// Inputs of the LayerNorm kernel: `x` [G, N, D] (G = `w.len() / d`), one weight and bias row of
/// width D per group; `ones` appends a column of 1s to each output row.
struct LnParams<'a> {
    x: &'a [f32],
    w: &'a [f32],
    b: &'a [f32],
    n: usize,
    d: usize,
    relu: bool,
    ones: bool,
}

avx2_dispatch! {
    /// Output rows `first..` (each G·D (+ 1) wide, all slots written): group g's slice of row r is
    /// the normalised x[g, r], then the 1.
    fn ln_block(p: &LnParams, first: usize, block: &mut [MaybeUninit<f32>]) {
        let (n, d) = (p.n, p.d);
        let g = p.w.len() / d;
        for (i, yr) in block.chunks_exact_mut(g * d + usize::from(p.ones)).enumerate() {
            let row = first + i;
            if p.ones {
                yr[g * d].write(1.0);
            }
            for (gi, ((yg, w), b)) in yr
                .chunks_exact_mut(d)
                .zip(p.w.chunks_exact(d))
                .zip(p.b.chunks_exact(d))
                .enumerate()
            {
                let xr = &p.x[(gi * n + row) * d..(gi * n + row + 1) * d];
                let (mean, rstd) = row_stats(xr);
                for (((o, &xv), &wv), &bv) in yg.iter_mut().zip(xr).zip(w).zip(b) {
                    let v = (xv - mean) * rstd * wv + bv;
                    o.write(if p.relu { v.max(0.0) } else { v });
                }
            }
        }
    }
}

/// Sum of a row with 8 independent accumulators (lets the compiler vectorise a float reduction,
/// which it may not reorder on its own).
#[inline(always)]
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
#[inline(always)]
pub(crate) fn row_stats(x: &[f32]) -> (f32, f32) {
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
        linear_forward(
            &self.fc2,
            &self.norm.forward_relu(&linear_forward(&self.fc1, x)?)?,
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::backprop::GradStore;
    use candle_core::{Device, Var};

    /// Gradients of Σ y·probe: a random probe checks every output element's backward at once
    /// (shared by the kernel tests here and in `ops`).
    pub(crate) fn probe_backward(y: &Tensor, probe: &Tensor) -> GradStore {
        (y * probe).unwrap().sum_all().unwrap().backward().unwrap()
    }

    /// max |t| over all elements.
    pub(crate) fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// max |a − b| over all elements (the kernel tests' comparison with composed ops).
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        max_abs(&(a - b).unwrap())
    }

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
        let g1 = probe_backward(&ours, &probe);
        let g2 = probe_backward(&theirs, &probe);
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

    /// relu(LayerNorm) fused, alone and for stacked groups written side by side (plus the column
    /// of 1s), against the composed ops: values and gradients of input, weights and biases.
    #[test]
    fn layer_norm_relu_and_groups_match_composed_ops() {
        let dev = Device::Cpu;
        let (g, n, d) = (3, 4, 6);
        let x = Var::from_tensor(&Tensor::randn(0.5f32, 1.0, (g, n, d), &dev).unwrap()).unwrap();
        let norms: Vec<(Var, Var)> = (0..g)
            .map(|_| {
                (
                    Var::from_tensor(&Tensor::randn(1f32, 0.3, d, &dev).unwrap()).unwrap(),
                    Var::from_tensor(&Tensor::randn(0f32, 0.5, d, &dev).unwrap()).unwrap(),
                )
            })
            .collect();
        let lns: Vec<LayerNorm> = norms
            .iter()
            .map(|(w, b)| LayerNorm {
                weight: w.as_tensor().clone(),
                bias: b.as_tensor().clone(),
            })
            .collect();
        let refs: Vec<&LayerNorm> = lns.iter().collect();
        let with_ones = layer_norm_relu_cat(x.as_tensor(), &refs).unwrap();
        let ours = with_ones.narrow(1, 0, g * d).unwrap();
        let parts: Vec<Tensor> = (0..g)
            .map(|i| {
                candle_nn::ops::layer_norm_slow(
                    &x.as_tensor().get(i).unwrap(),
                    norms[i].0.as_tensor(),
                    norms[i].1.as_tensor(),
                    LN_EPS,
                )
                .unwrap()
                .relu()
                .unwrap()
            })
            .collect();
        let theirs = Tensor::cat(&parts, 1).unwrap();
        // Row 0 of group 1 alone through forward_relu matches its slice of the grouped output.
        let single = lns[1].forward_relu(&x.as_tensor().get(1).unwrap()).unwrap();
        let max = max_abs_diff;
        assert_eq!(with_ones.dims(), &[n, g * d + 1]);
        let ones = with_ones.narrow(1, g * d, 1).unwrap();
        assert_eq!(max(&ones, &ones.ones_like().unwrap()), 0.0);
        assert!(max(&ours, &theirs) < 1e-5);
        assert!(max(&single, &ours.narrow(1, d, d).unwrap()) == 0.0);
        let probe = Tensor::randn(0f32, 1.0, (n, g * d), &dev).unwrap();
        let g1 = probe_backward(&ours, &probe);
        let g2 = probe_backward(&theirs, &probe);
        let mut vars = vec![&x];
        for (w, b) in &norms {
            vars.push(w);
            vars.push(b);
        }
        for v in vars {
            let a = g1.get(v.as_tensor()).expect("fused gradient missing");
            let c = g2.get(v.as_tensor()).unwrap();
            assert!(max(a, c) < 1e-4, "gradient differs by {}", max(a, c));
        }
    }

    /// Throughput of the fused LayerNorm (+ReLU) on edge-sized inputs, 1 thread:
    /// `RAYON_NUM_THREADS=1 cargo test --release --lib bench_layer_norm -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_layer_norm() {
        let dev = Device::Cpu;
        for (g, n, d) in [
            (1usize, 44_000usize, 32usize),
            (3, 44_000, 32),
            (1, 24_000, 128),
        ] {
            let x = Tensor::randn(0f32, 1.0, (g, n, d), &dev).unwrap();
            let lns: Vec<LayerNorm> = (0..g)
                .map(|_| LayerNorm {
                    weight: Tensor::randn(1f32, 0.3, d, &dev).unwrap(),
                    bias: Tensor::randn(0f32, 0.3, d, &dev).unwrap(),
                })
                .collect();
            let refs: Vec<&LayerNorm> = lns.iter().collect();
            layer_norm_relu_cat(&x, &refs).unwrap();
            let t0 = std::time::Instant::now();
            for _ in 0..20 {
                layer_norm_relu_cat(&x, &refs).unwrap();
            }
            let ns = t0.elapsed().as_secs_f64() * 1e9 / 20.0 / (g * n * d) as f64;
            println!("groups {g} rows {n} width {d}: {ns:.2} ns/element");
        }
    }
}
