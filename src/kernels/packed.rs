//! The fused kernels' per-block matmuls against weights packed once. `gemm` packs its right-hand
//! side on every call; the fused embedding and attention kernels call it once per 128-row block
//! with the same weights every time, so re-packing was 6–7 % of a QCNet forward (perf) and the
//! call set-up a large share of the shipped model's tiny products (k = 18, n = 32). Here the
//! weights are laid out once, in panels of 16 output columns ([`PackedWeights::new`]), and an
//! AVX2/FMA micro-kernel (6 rows × 16 columns of accumulators, the shape of gemm's own) runs
//! straight over the block's rows. CPUs without AVX2 and FMA take gemm.
//!
//! The sums run over k in order, each a fused multiply-add, as gemm's kernel does; the results
//! agree with it to rounding (`tests`).

use super::gemm::{add_matmul_flops, block_matmul_into};
use super::parallel::par_row_blocks_when;
use super::storage::f32_contiguous;
use candle_core::{Result, Storage, Tensor};

/// Output columns per panel: two AVX vectors.
const NR: usize = 16;
/// Rows per micro-kernel tile: 6 × 2 accumulators + 2 weight vectors + 1 broadcast ≤ 16 registers.
pub(super) const MR: usize = 6;

/// A weight matrix w [n, k] (row-major, y = x · wᵀ) with its packed copy: panel p holds columns
/// 16·p.. of wᵀ, k-major (16 values per k, zeros past n).
#[derive(Debug, Clone)]
pub struct PackedWeights {
    n: usize,
    k: usize,
    w: Vec<f32>,
    panels: Vec<f32>,
}

impl PackedWeights {
    /// Packs `w`, row-major [n, k].
    pub fn new(w: Vec<f32>, n: usize, k: usize) -> Self {
        assert_eq!(
            w.len(),
            n * k,
            "packed weights: {} values for [{n}, {k}]",
            w.len()
        );
        let np = n.div_ceil(NR);
        let mut panels = vec![0f32; np * k * NR];
        for (j, row) in w.chunks_exact(k.max(1)).enumerate().take(n) {
            let (p, c) = (j / NR, j % NR);
            for (kk, &v) in row.iter().enumerate() {
                panels[(p * k + kk) * NR + c] = v;
            }
        }
        Self { n, k, w, panels }
    }

    /// Output width.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input width.
    pub fn k(&self) -> usize {
        self.k
    }

    /// y [m, n] (row-major, row stride n) = x [m, k] · wᵀ, plus y's previous values when
    /// `accumulate`.
    ///
    /// # Safety
    /// `y` must be valid for m·n writes (and reads, initialised, when `accumulate`).
    pub unsafe fn matmul(&self, m: usize, x: &[f32], y: *mut f32, accumulate: bool) {
        assert!(x.len() >= m * self.k, "packed matmul: x too short");
        if m == 0 || self.n == 0 {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked); x holds m·k values (asserted), the
            // panels np·k·16, and the caller guarantees y.
            unsafe {
                avx::matmul(
                    m,
                    self.n,
                    self.k,
                    x.as_ptr(),
                    self.panels.as_ptr(),
                    y,
                    accumulate,
                )
            };
            return;
        }
        // SAFETY: forwarded to the caller; x and w hold m·k and n·k values.
        unsafe { block_matmul_into(m, self.n, self.k, x, &self.w, y, accumulate) };
    }
}

#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{MR, NR};
    use std::arch::x86_64::*;

    /// # Safety
    /// AVX2 and FMA present; x [m, k], panels [⌈n/16⌉, k, 16], y [m, n] valid (initialised when
    /// `acc`).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn matmul(
        m: usize,
        n: usize,
        k: usize,
        x: *const f32,
        panels: *const f32,
        y: *mut f32,
        acc: bool,
    ) {
        for p in 0..n.div_ceil(NR) {
            let cols = (n - p * NR).min(NR);
            // SAFETY: (every call below) row r0's tile reads rows r0.. of x and writes columns
            // 16·p.. (`cols` of them) of rows r0.. of y, all inside the operands.
            unsafe {
                let panel = panels.add(p * k * NR);
                let tile_at = |r0: usize| (x.add(r0 * k), y.add(r0 * n + p * NR));
                let mut r0 = 0;
                while r0 + MR <= m {
                    let (xt, yt) = tile_at(r0);
                    tile::<MR>(k, xt, panel, yt, n, cols, acc);
                    r0 += MR;
                }
                let (xt, yt) = tile_at(r0);
                match m - r0 {
                    1 => tile::<1>(k, xt, panel, yt, n, cols, acc),
                    2 => tile::<2>(k, xt, panel, yt, n, cols, acc),
                    3 => tile::<3>(k, xt, panel, yt, n, cols, acc),
                    4 => tile::<4>(k, xt, panel, yt, n, cols, acc),
                    5 => tile::<5>(k, xt, panel, yt, n, cols, acc),
                    _ => {}
                }
            }
        }
    }

    /// R rows × 16 columns: y[r, 0..cols] (+)= Σ_kk x[r, kk] · panel[kk, 0..cols].
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const R: usize>(
        k: usize,
        x: *const f32,
        panel: *const f32,
        y: *mut f32,
        ldy: usize,
        cols: usize,
        acc: bool,
    ) {
        // SAFETY: as the caller's: R rows of x (stride k), k·16 panel values, R rows of y
        // (stride ldy) with `cols` columns; a partial tile goes through a 16-wide copy.
        unsafe {
            let mut c0 = [_mm256_setzero_ps(); R];
            let mut c1 = [_mm256_setzero_ps(); R];
            if acc {
                for r in 0..R {
                    let yr = y.add(r * ldy);
                    if cols == NR {
                        c0[r] = _mm256_loadu_ps(yr);
                        c1[r] = _mm256_loadu_ps(yr.add(8));
                    } else {
                        let mut t = [0f32; NR];
                        std::ptr::copy_nonoverlapping(yr, t.as_mut_ptr(), cols);
                        c0[r] = _mm256_loadu_ps(t.as_ptr());
                        c1[r] = _mm256_loadu_ps(t.as_ptr().add(8));
                    }
                }
            }
            for kk in 0..k {
                let b0 = _mm256_loadu_ps(panel.add(kk * NR));
                let b1 = _mm256_loadu_ps(panel.add(kk * NR + 8));
                for r in 0..R {
                    let a = _mm256_broadcast_ss(&*x.add(r * k + kk));
                    c0[r] = _mm256_fmadd_ps(a, b0, c0[r]);
                    c1[r] = _mm256_fmadd_ps(a, b1, c1[r]);
                }
            }
            for r in 0..R {
                let yr = y.add(r * ldy);
                if cols == NR {
                    _mm256_storeu_ps(yr, c0[r]);
                    _mm256_storeu_ps(yr.add(8), c1[r]);
                } else {
                    let mut t = [0f32; NR];
                    _mm256_storeu_ps(t.as_mut_ptr(), c0[r]);
                    _mm256_storeu_ps(t.as_mut_ptr().add(8), c1[r]);
                    std::ptr::copy_nonoverlapping(t.as_ptr(), yr, cols);
                }
            }
        }
    }
}

/// Rows per pass of the weights in [`PackedLinear::forward`]: 48 rows of k = 128 (24 KiB) stay
/// in L1 while every panel of the weights streams past them once.
const ROW_CHUNK: usize = 8 * MR;

/// A Linear (weight [n, k], optional bias [n]) packed once, for inference's node projections:
/// `kernels::gemm::linear_forward` goes through `gemm`, which packs the weights again on every
/// call and parallelises inside the product; the decoder's projections run on the decoder
/// groups' own threads over targets · K rows, and the shipped model's are tiny (k = n = 32), so
/// the re-packing and the call set-up were a large share of them (perf, BENCHMARKS.md §1i).
#[derive(Debug)]
pub struct PackedLinear {
    w: PackedWeights,
    bias: Vec<f32>,
}

impl PackedLinear {
    /// From a Linear's weight [n, k] and bias [n] (none: zeros).
    pub fn new(weight: &Tensor, bias: Option<&Tensor>) -> Result<Self> {
        let (n, k) = weight.dims2()?;
        let bias = match bias {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; n],
        };
        if bias.len() != n {
            candle_core::bail!("packed linear: bias of {} for {n} outputs", bias.len());
        }
        let w = weight.flatten_all()?.to_vec1::<f32>()?;
        Ok(Self {
            w: PackedWeights::new(w, n, k),
            bias,
        })
    }

    /// x · wᵀ + b (then max(·, 0) with `relu`) for x [m, k]: each output row starts as the bias
    /// and the product accumulates into it, as `linear_forward` does; counted in the same matmul
    /// FLOPs (2·m·n·k). Rows are independent (each row's sums run over k in order whatever the
    /// block), so a row's result does not depend on the other rows.
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let (n, k) = (self.w.n(), self.w.k());
        let (m, kx) = x.dims2()?;
        if kx != k {
            candle_core::bail!("packed linear: input of width {kx} for weights [{n}, {k}]");
        }
        let x = x.contiguous()?;
        let mut out = Box::<[f32]>::new_uninit_slice(m * n);
        if m * n > 0 {
            let (storage, layout) = x.storage_and_layout();
            let Storage::Cpu(cpu) = &*storage else {
                candle_core::bail!("packed linear: the input must be on the CPU");
            };
            let data = f32_contiguous(cpu, layout, "packed linear", "input")?;
            let big = m * n * k >= 1 << 20;
            par_row_blocks_when(&mut out, n, big, |first, block| {
                for (c, chunk) in block.chunks_mut(ROW_CHUNK * n).enumerate() {
                    let rows = chunk.len() / n;
                    let r0 = first + c * ROW_CHUNK;
                    for row in chunk.chunks_exact_mut(n) {
                        for (o, &b) in row.iter_mut().zip(&self.bias) {
                            o.write(b);
                        }
                    }
                    let y = chunk.as_mut_ptr() as *mut f32;
                    // SAFETY: `chunk` holds rows × n values, all written above (`MaybeUninit<f32>`
                    // has f32's layout); x's rows r0.. hold rows × k.
                    unsafe { self.w.matmul(rows, &data[r0 * k..(r0 + rows) * k], y, true) };
                    if relu {
                        for o in chunk.iter_mut() {
                            // SAFETY: initialised by the bias fill and the product above.
                            let v = unsafe { o.assume_init() };
                            o.write(v.max(0.0));
                        }
                    }
                }
            });
        }
        add_matmul_flops(2 * (m * n * k) as u64);
        // SAFETY: every block of rows was filled (bias, then the product) above.
        let out = unsafe { out.assume_init() }.into_vec();
        Tensor::from_vec(out, (m, n), x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every tile shape (rows 1..=13 cover full and partial row tiles, n with and without a
    /// partial panel, k = 1 and long k), plain and accumulating, against a float64 reference and
    /// against gemm.
    #[test]
    fn packed_matmul_matches_reference_and_gemm() {
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for &(n, k) in &[(16, 1), (32, 18), (7, 5), (40, 33), (96, 32), (256, 129)] {
            let w: Vec<f32> = (0..n * k).map(|_| rnd()).collect();
            let pw = PackedWeights::new(w.clone(), n, k);
            assert_eq!((pw.n(), pw.k()), (n, k));
            for m in 1..=13 {
                let x: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
                let y0: Vec<f32> = (0..m * n).map(|_| rnd()).collect();
                for accumulate in [false, true] {
                    let mut y = y0.clone();
                    // SAFETY: y holds m·n initialised values.
                    unsafe { pw.matmul(m, &x, y.as_mut_ptr(), accumulate) };
                    let mut g = y0.clone();
                    // SAFETY: as above.
                    unsafe { block_matmul_into(m, n, k, &x, &w, g.as_mut_ptr(), accumulate) };
                    for i in 0..m {
                        for j in 0..n {
                            let mut r: f64 = if accumulate {
                                y0[i * n + j] as f64
                            } else {
                                0.0
                            };
                            for kk in 0..k {
                                r += x[i * k + kk] as f64 * w[j * k + kk] as f64;
                            }
                            let (ours, theirs) = (y[i * n + j] as f64, g[i * n + j] as f64);
                            let tol = 1e-5 * (1.0 + r.abs());
                            assert!(
                                (ours - r).abs() < tol && (theirs - ours).abs() < tol,
                                "n {n} k {k} m {m} acc {accumulate} [{i}, {j}]: {ours} vs {r} (gemm {theirs})"
                            );
                        }
                    }
                }
            }
        }
    }

    /// The packed Linear against `linear_forward` (gemm), and then ReLU, at sizes below
    /// and above the row chunk and the threads' split, with and without a bias.
    #[test]
    fn packed_linear_matches_linear_forward() {
        use crate::kernels::gemm::linear_forward;
        use crate::kernels::testing::max_abs_diff;
        let dev = candle_core::Device::Cpu;
        for &(m, n, k, with_bias) in &[
            (1, 32, 32, true),
            (7, 40, 33, false),
            (49, 96, 32, true),
            (150, 384, 128, true),
            (2000, 128, 129, true),
            (0, 16, 8, true),
        ] {
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
            let bias = with_bias.then_some(b);
            let lin = candle_nn::Linear::new(w.clone(), bias.clone());
            let p = PackedLinear::new(&w, bias.as_ref()).unwrap();
            for relu in [false, true] {
                let reference = linear_forward(&lin, &x).unwrap();
                let reference = if relu {
                    reference.relu().unwrap()
                } else {
                    reference
                };
                let ours = p.forward(&x, relu).unwrap();
                assert_eq!(ours.dims(), &[m, n]);
                if m > 0 {
                    let d = max_abs_diff(&ours, &reference);
                    assert!(d < 1e-4, "m {m} n {n} k {k} relu {relu}: differs by {d}");
                }
            }
            // A row's result does not depend on the rows beside it.
            if m > 1 {
                let one = p.forward(&x.narrow(0, m - 1, 1).unwrap(), false).unwrap();
                let all = p.forward(&x, false).unwrap().narrow(0, m - 1, 1).unwrap();
                assert_eq!(max_abs_diff(&one, &all), 0.0);
            }
        }
    }
}
