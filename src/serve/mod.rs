//! The prediction service (`lanet serve`): a thin tonic layer over a queue, a cross-client batcher and
//! a model behind a narrow interface (the shape of Hugging Face's text-embeddings-inference).
//!
//! ```text
//! accept loop (connection limit, idle timeout), TLS                  listener, tls
//!   ▼
//! gRPC (tower: trace, timeout, bearer token, load shed, limit)       auth
//!   │ decode → Scene::validate → Prepare (tokio blocking pool)        convert, service
//!   ▼
//! bounded Queue (full → RESOURCE_EXHAUSTED)                           queue
//!   │ batches from all clients, dead entries dropped before compute
//!   ▼
//! Engine thread: map-encoding cache → Backend::forecast → route back  engine, backend
//! ```
//! Maps are stored by content hash (`map_id`); [`telemetry`] serves Prometheus text on `/metrics`.

pub mod auth;
pub mod backend;
pub mod client;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod lanet_backend;
pub mod listener;
pub mod lru;
pub mod pb;
pub mod queue;
pub mod server;
pub mod service;
pub mod telemetry;
pub mod wire;
pub mod tls;

pub use backend::{
    AgentForecast, Backend, BatchOutput, Mode, ModelInfo, Prepare, SceneOutput, Work,
};
pub use config::ServeConfig;
pub use error::ServeError;
pub use server::Server;
