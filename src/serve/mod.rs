//! The prediction service (`lanet serve`): a thin tonic layer over a queue, a cross-client batcher and
//! a model behind a narrow interface (the shape of Hugging Face's text-embeddings-inference).
//!
//! ```text
//! gRPC (tower: trace, timeout, load shed, concurrency limit)
//!   │ decode → Scene::validate → Prepare (tokio blocking pool)        convert, service
//!   ▼
//! bounded Queue (full → RESOURCE_EXHAUSTED)                           queue
//!   │ batches from all clients, dead entries dropped before compute
//!   ▼
//! Engine thread: map-encoding cache → Backend::forecast → route back  engine, backend
//! ```
//! Maps are stored by content hash (`map_id`); [`telemetry`] serves Prometheus text on `/metrics`.

pub mod backend;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod lanet_backend;
pub mod lru;
pub mod pb;
pub mod queue;
pub mod server;
pub mod service;
pub mod telemetry;
pub mod wire;

pub use backend::{
    AgentForecast, Backend, BatchOutput, Mode, ModelInfo, Prepare, SceneOutput, Work,
};
pub use config::ServeConfig;
pub use error::ServeError;
pub use server::Server;
