//! Matmuls straight into `gemm`, without candle's zero-filled output. candle's CPU matmul allocates
//! its destination with `vec![0; m·n]` and a Linear adds its bias in a second pass, so every
//! projection wrote its output three times (zeros, product, product + bias) and allocated twice;
//! after the fused attention kernels, that memset was 4–6 % of a forward (BENCHMARKS.md §1b).
//! Here the destination is uninitialised (plain matmul, gemm's `read_dst = false`) or filled with
//! the bias rows and accumulated into (`read_dst = true`): one allocation, one fill at most.
//!
//! Anything these ops do not cover (non-f32, a non-CPU device, ranks other than 2 and 3, batch
//! strides gemm cannot step through) goes to candle's own matmul, so they are drop-in.
//! Backward passes are candle ops (training is not the latency path).
//!
//! Every matmul the model runs is counted here ([`take_matmul_flops`]), for `lanet bench`.

use super::parallel::uninit_rows;
use super::storage::f32_from_offset;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};
use std::cell::Cell;

/// The threads of the rayon pool the matmul runs in: the global pool (RAYON_NUM_THREADS) for the
/// CLI, a serving worker's own pool, or the pool of every core that a lone batch borrows
/// (ARCHITECTURE.md, serving). candle's process-wide count would keep a lone batch's matmuls on
/// one thread.
fn parallelism() -> gemm::Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    }
}

/// The f32 data of a storage, from the layout's start offset.
fn data<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    f32_from_offset(s, l, "gemm", what)
}

/// A rank-2 operand: rows × cols with row stride `rs` and column stride `cs` (any transposed view).
#[derive(Clone, Copy)]
struct Mat {
    rows: usize,
    cols: usize,
    rs: isize,
    cs: isize,
}

fn mat(l: &Layout) -> Option<Mat> {
    match (l.dims(), l.stride()) {
        (&[rows, cols], &[rs, cs]) => Some(Mat {
            rows,
            cols,
            rs: rs as isize,
            cs: cs as isize,
        }),
        _ => None,
    }
}

/// dst[m × n] (row-major, contiguous) = (read_dst ? dst : 0) + lhs · rhs.
///
/// # Safety
/// `dst` must hold m·n f32 (initialised when `read_dst`), and `lhs`, `rhs` must cover every element
/// their `Mat` strides address.
unsafe fn gemm_into(
    dst: *mut f32,
    read_dst: bool,
    lhs: *const f32,
    a: Mat,
    rhs: *const f32,
    b: Mat,
) {
    // SAFETY: forwarded to the caller: `dst` holds the m × n output (row stride n, column stride
    // 1) and the operands cover what their strides address.
    unsafe {
        gemm::gemm(
            a.rows,
            b.cols,
            a.cols,
            dst,
            1,
            b.cols as isize,
            read_dst,
            lhs,
            a.cs,
            a.rs,
            rhs,
            b.cs,
            b.rs,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism(),
        )
    }
}

/// `a · b` for rank-2 operands, or rank-3 ones whose batches gemm can step through one by one.
struct MatMul;

/// The per-batch operands and batch steps of `a · b` (rank 3: [B, m, k] · [B, k, n], batch stride
/// 0 allowed for a broadcast operand); `None` for shapes left to candle.
fn batched(la: &Layout, lb: &Layout) -> Option<(usize, Mat, usize, Mat, usize)> {
    match (la.dims(), la.stride(), lb.dims(), lb.stride()) {
        (&[_, _], _, &[_, _], _) => Some((1, mat(la)?, 0, mat(lb)?, 0)),
        (&[ba, m, k], &[sa, rsa, csa], &[bb, k2, n], &[sb, rsb, csb]) if ba == bb && k == k2 => {
            let a = Mat {
                rows: m,
                cols: k,
                rs: rsa as isize,
                cs: csa as isize,
            };
            let b = Mat {
                rows: k,
                cols: n,
                rs: rsb as isize,
                cs: csb as isize,
            };
            Some((ba, a, sa, b, sb))
        }
        _ => None,
    }
}

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "lanet-matmul"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        la: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Some((batches, a, step_a, b, step_b)) = batched(la, lb) else {
            candle_core::bail!("lanet matmul: unsupported layouts {la:?} · {lb:?}");
        };
        if a.cols != b.rows {
            candle_core::bail!(
                "lanet matmul: [{}, {}] · [{}, {}]",
                a.rows,
                a.cols,
                b.rows,
                b.cols
            );
        }
        let (lhs, rhs) = (data(sa, la, "lhs")?, data(sb, lb, "rhs")?);
        let (m, n) = (a.rows, b.cols);
        let shape: Shape = if la.dims().len() == 2 {
            (m, n).into()
        } else {
            (batches, m, n).into()
        };
        if a.cols == 0 || m * n == 0 {
            // Nothing to multiply (k = 0 gives zeros); gemm is not asked about empty products.
            return Ok((CpuStorage::F32(vec![0.0; batches * m * n]), shape));
        }
        let mut out: Vec<f32> = Vec::with_capacity(batches * m * n);
        for i in 0..batches {
            // SAFETY: batch i's block of `out` lies within its capacity; gemm writes all of it
            // (read_dst = false) before `set_len` below; the operand pointers are at offsets the
            // layouts describe, inside their storages.
            unsafe {
                gemm_into(
                    out.as_mut_ptr().add(i * m * n),
                    false,
                    lhs.as_ptr().add(i * step_a),
                    a,
                    rhs.as_ptr().add(i * step_b),
                    b,
                );
            }
        }
        // SAFETY: every element was written by gemm above.
        unsafe { out.set_len(batches * m * n) };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (r, c) = (a.rank() - 2, a.rank() - 1);
        let ga = grad.matmul(&b.transpose(r, c)?)?;
        let gb = a.transpose(r, c)?.matmul(grad)?;
        Ok((Some(ga), Some(gb)))
    }
}

/// `x · wᵀ + bias` for x [N, in], w [out, in], bias [out]: the output starts as the bias rows and
/// gemm accumulates the product into it.
struct Affine;

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "lanet-affine"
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
        let (Some(x), Some(w)) = (mat(lx), mat(lw)) else {
            candle_core::bail!("lanet affine: x and w must be rank 2");
        };
        // wᵀ as a view: rows ↔ columns.
        let wt = Mat {
            rows: w.cols,
            cols: w.rows,
            rs: w.cs,
            cs: w.rs,
        };
        if x.cols != wt.rows || !lb.is_contiguous() || lb.dims() != [wt.cols] {
            candle_core::bail!(
                "lanet affine: x [{}, {}], w {:?}, bias {:?}",
                x.rows,
                x.cols,
                lw.dims(),
                lb.dims()
            );
        }
        let (xs, ws, bias) = (
            data(sx, lx, "x")?,
            data(sw, lw, "w")?,
            data(sb, lb, "bias")?,
        );
        let bias = &bias[..wt.cols];
        // In parallel like candle's own bias add was: on QCNet's edge projections the output is
        // tens of MB, and a one-thread fill cost more than the memset it replaces.
        // SAFETY: every row is written in full.
        let mut out = unsafe {
            uninit_rows(x.rows, wt.cols, |_, row| {
                for (o, &b) in row.iter_mut().zip(bias) {
                    o.write(b);
                }
            })
        };
        if x.cols > 0 && !out.is_empty() {
            // SAFETY: `out` holds x.rows × out initialised values; the operand pointers are at the
            // offsets their layouts describe.
            unsafe { gemm_into(out.as_mut_ptr(), true, xs.as_ptr(), x, ws.as_ptr(), wt) };
        }
        Ok((CpuStorage::F32(out), (x.rows, wt.cols).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gx = grad.matmul(w)?;
        let gw = grad.t()?.matmul(x)?;
        let gb = grad.sum(0)?;
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// y = (accumulate ? y : 0) + x · wᵀ for a block: x [m, k] row-major, w [n, k] row-major, y [m, n]
/// row-major, on the calling thread (the fused kernels call it per block of rows, from their own
/// threads; `packed` uses it where its micro-kernel cannot run).
///
/// # Safety
/// `y` must be valid for writes of m·n values (and initialised when `accumulate`).
pub(crate) unsafe fn block_matmul_into(
    m: usize,
    n: usize,
    k: usize,
    x: &[f32],
    w: &[f32],
    y: *mut f32,
    accumulate: bool,
) {
    assert!(
        x.len() >= m * k && w.len() >= n * k,
        "block_matmul: operands too short"
    );
    // SAFETY: x and w hold the m·k and n·k values the strides address (asserted above); the
    // caller guarantees that `y` has room for m·n (initialised when read).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            y,
            1,
            n as isize,
            accumulate,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

fn on_cpu_f32(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32)
}

/// `a · b` (rank 2, or rank 3 with matching batches), falling back to candle's matmul elsewhere.
fn matmul_uncounted(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if on_cpu_f32(&[a, b]) && batched(a.layout(), b.layout()).is_some() {
        a.apply_op2(b, MatMul)
    } else {
        a.matmul(b)
    }
}

/// `x · wᵀ (+ bias)` for a 2-D x, falling back to candle's Linear elsewhere.
fn linear_uncounted(l: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    use candle_core::Module;
    match l.bias() {
        Some(b) if x.rank() == 2 && on_cpu_f32(&[x, l.weight(), b]) => {
            x.apply_op3(l.weight(), b, Affine)
        }
        None if x.rank() == 2 => matmul_uncounted(x, &l.weight().t()?),
        _ => l.forward(x),
    }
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

/// `a.matmul(b)` without a zero-filled output (this module), counted in [`take_matmul_flops`].
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let out = matmul_uncounted(a, b)?;
    count_matmul(&out, a.dim(D::Minus1)?);
    Ok(out)
}

/// `l.forward(x)` with the bias fused into the matmul (this module), counted in
/// [`take_matmul_flops`]. `x` should be 2-D (rows × features): candle's 3-D Linear runs a slow
/// batched loop.
pub fn linear_forward(l: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    let out = linear_uncounted(l, x)?;
    count_matmul(&out, x.dim(D::Minus1)?);
    Ok(out)
}

/// The matmul FLOPs counted on this thread so far, without resetting the count (for the
/// per-stage counts of a forward; [`take_matmul_flops`] resets).
pub fn matmul_flops() -> u64 {
    MATMUL_FLOPS.with(|c| c.get())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::{max_abs_diff, probe_backward};
    use candle_core::{Device, Var};

    /// Forward and backward against candle's matmul, on contiguous, transposed and batched (one
    /// side broadcast) operands.
    #[test]
    fn matmul_matches_candle() {
        let dev = Device::Cpu;
        let a = Var::randn(0f32, 1.0, (37, 19), &dev).unwrap();
        let bt = Var::randn(0f32, 1.0, (23, 19), &dev).unwrap();
        let a3 = Var::randn(0f32, 1.0, (3, 11, 19), &dev).unwrap();
        let b3 = Var::randn(0f32, 1.0, (3, 19, 5), &dev).unwrap();
        let cases: Vec<(Tensor, Tensor, Vec<&Var>)> = vec![
            (a.as_tensor().clone(), bt.t().unwrap(), vec![&a, &bt]),
            (
                a.t().unwrap().t().unwrap(),
                bt.t().unwrap().contiguous().unwrap(),
                vec![&a, &bt],
            ),
            (
                a3.as_tensor().clone(),
                b3.as_tensor().clone(),
                vec![&a3, &b3],
            ),
            (
                a3.as_tensor().clone(),
                b3.narrow(0, 0, 1)
                    .unwrap()
                    .broadcast_as((3, 19, 5))
                    .unwrap(),
                vec![&a3, &b3],
            ),
        ];
        for (i, (x, y, vars)) in cases.iter().enumerate() {
            let ours = matmul(x, y).unwrap();
            let theirs = x.matmul(&y.contiguous().unwrap()).unwrap();
            assert!(max_abs_diff(&ours, &theirs) < 1e-5, "case {i} forward");
            let probe = Tensor::randn(0f32, 1.0, ours.shape(), &dev).unwrap();
            let (g1, g2) = (
                probe_backward(&ours, &probe),
                probe_backward(&theirs, &probe),
            );
            for v in vars {
                let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
                assert!(max_abs_diff(a, b) < 1e-4, "case {i} gradient");
            }
        }
    }

    #[test]
    fn affine_matches_candle_linear() {
        use candle_core::Module;
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (41, 13), &dev).unwrap();
        let w = Var::randn(0f32, 1.0, (7, 13), &dev).unwrap();
        let b = Var::randn(0f32, 1.0, 7, &dev).unwrap();
        let l = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        // A transposed view as x too: the strides go straight to gemm.
        let xt = x.t().unwrap().contiguous().unwrap().t().unwrap();
        for input in [x.as_tensor().clone(), xt] {
            let ours = linear_forward(&l, &input).unwrap();
            let theirs = l.forward(&input).unwrap();
            assert!(max_abs_diff(&ours, &theirs) < 1e-5);
            let probe = Tensor::randn(0f32, 1.0, ours.shape(), &dev).unwrap();
            let (g1, g2) = (
                probe_backward(&ours, &probe),
                probe_backward(&theirs, &probe),
            );
            for v in [&x, &w, &b] {
                assert!(max_abs_diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-4);
            }
        }
    }
}

#[cfg(test)]
mod bench {
    use super::*;
    use candle_core::{Device, Module};

    /// `cargo test --release --lib gemm::bench -- --ignored --nocapture`: candle's Linear against
    /// ours on the shapes of QCNet's edge and node projections.
    #[test]
    #[ignore]
    fn bench_affine() {
        let dev = Device::Cpu;
        for (n, i, o) in [
            (24531, 128, 256),
            (1900, 128, 384),
            (40000, 32, 64),
            (300, 32, 96),
        ] {
            let x = Tensor::randn(0f32, 1.0, (n, i), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (o, i), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, o, &dev).unwrap();
            let l = candle_nn::Linear::new(w, Some(b));
            let time = |f: &dyn Fn() -> Tensor| {
                let mut best = f64::MAX;
                for _ in 0..15 {
                    let t = std::time::Instant::now();
                    let _ = f();
                    best = best.min(t.elapsed().as_secs_f64() * 1e3);
                }
                best
            };
            let c = time(&|| l.forward(&x).unwrap());
            let ours = time(&|| linear_forward(&l, &x).unwrap());
            let mm_c = time(&|| x.matmul(&l.weight().t().unwrap()).unwrap());
            let mm = time(&|| matmul(&x, &l.weight().t().unwrap()).unwrap());
            println!("[{n}, {i}] -> {o}: linear candle {c:.3} ms ours {ours:.3} | matmul candle {mm_c:.3} ours {mm:.3}");
        }
    }
}
