//! The CPU kernels under the model: candle custom ops and the helpers they share. `model/` composes
//! them and holds no `unsafe`; everything here that touches uninitialised memory or raw pointers
//! says why it is sound in a `SAFETY` note.
//!
//! * [`gemm`]: matmuls straight into `gemm` (no zero-filled output, bias fused), the FLOP counter
//!   `lanet bench` reads, and the small-block matmul the fused kernels call;
//! * [`layer_norm`]: LayerNorm (+ ReLU, + stacked groups) with its backward;
//! * [`fourier`]: the Fourier features op (with its backward) and the fused inference embedding;
//! * [`ops`]: the edge-list attention ops with their backward (training);
//! * [`gru`]: one GRU step's gates in one pass (inference);
//! * [`attention`]: the fused inference kernels of an attention layer;
//! * [`caip`]: CAIP's edge scorer (inference);
//! * [`packed`]: the fused kernels' per-block matmuls against weights packed once;
//! * [`math`]: exp, sigmoid and tanh that vectorise;
//! * [`parallel`], [`simd`], [`storage`]: row-parallel loops over candle's thread pool, output
//!   buffers without a zero-fill, the AVX2 dispatch, the f32 view of a CPU storage.
//!
//! Inference runs the fused kernels, training the differentiable ones (`model::Mode`); each fused
//! kernel is tested against its composed counterpart.

pub mod attention;
pub mod caip;
pub mod fourier;
pub mod gemm;
pub mod gru;
pub mod layer_norm;
pub(crate) mod math;
pub mod ops;
pub mod packed;
pub mod parallel;
pub(crate) mod simd;
pub(crate) mod storage;

#[cfg(test)]
pub(crate) mod testing {
    use candle_core::backprop::GradStore;
    use candle_core::Tensor;

    /// Gradients of Σ y·probe: a random probe checks every output element's backward at once.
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
}
