//! The LANet model in candle: QCNet's query-centric encoder/decoder (`MODEL.md`) with LANet's
//! map elements, point-to-point attention and CAIP (`MODEL.md` §10–§13). One file per module; weights load
//! from safetensors under the reference parameter names (MODEL.md §9), so QCNet checkpoints load directly.

pub mod agent_encoder;
pub mod attention;
pub mod caip;
pub mod config;
pub mod decoder;
pub mod dir;
pub mod edges;
pub mod fourier;
pub mod golden;
pub mod gru;
pub mod lanet;
pub mod layers;
pub mod loss;
pub mod map_encoder;
pub mod weights;

pub use config::{CaipConfig, Config, Pt2ptConfig};
pub use dir::{ModelDir, Overrides};
pub use lanet::{LaNet, ModelOutput, StageTimes};
pub use map_encoder::MapEncoding;

/// How a forward computes. Chosen explicitly ([`LaNet::set_mode`]), never guessed from the weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Mode {
    /// Serving, evaluation, benchmarks: the fused kernels of [`crate::kernels`] where they apply
    /// (f32 on the CPU), no dropout, CAIP prunes. The fused kernels copy the weights into their
    /// own layouts on first use, so the weights must not change afterwards: evaluate a model in
    /// training through a fresh copy (`weights::detached`).
    #[default]
    Inference,
    /// Training: differentiable composed ops throughout (weights joined per call, so that updates
    /// are seen), dropout on, CAIP re-weights instead of pruning.
    Training,
}

/// Edges CAIP kept and removed in one forward (one edge set, whole batch).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CaipCounts {
    pub kept: usize,
    pub pruned: usize,
}
