//! The LANet model in candle: QCNet's query-centric encoder/decoder (`MODEL.md`) with LANet's
//! map elements, point-to-point attention and CAIP (`MODEL.md` §10–§13). One file per module; weights load
//! from safetensors under the reference parameter names (MODEL.md §9), so QCNet checkpoints load directly.

pub mod agent_encoder;
pub mod attention;
pub mod attention_fused;
pub mod caip;
pub mod config;
pub mod decoder;
pub mod edges;
pub mod fourier;
pub mod fourier_fused;
pub mod gemm;
pub mod golden;
pub mod gru;
pub mod lanet;
pub mod layers;
pub mod loss;
pub mod map_encoder;
pub mod ops;
pub mod weights;

pub use config::{CaipConfig, Config, Pt2ptConfig};
pub use lanet::{Forecast, LaNet, ModelOutput, StageTimes};
pub use map_encoder::MapEncoding;

/// Edges CAIP kept and removed in one forward (one edge set, whole batch).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CaipCounts {
    pub kept: usize,
    pub pruned: usize,
}
