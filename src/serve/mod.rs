//! The prediction service (`lanet serve`): a thin tonic layer over a queue, a cross-client batcher and
//! a model behind a narrow interface (the shape of Hugging Face's text-embeddings-inference).
//!
//! ```text
//! accept loop (connection limit, idle timeout), TLS                  listener, tls
//!   ▼
//! gRPC (tower: trace, timeout, call counting, bearer token, early      calls, auth, refuse
//!   refusal under overload, load shed, limit)
//!   │ admission: bounded in scenes and bytes, refuses at once what     admission
//!   │ cannot meet its deadline (measured costs) → RESOURCE_EXHAUSTED
//!   │ decode → Scene::validate → Prepare (bounded prepare pool)       convert, service
//!   ▼
//! Queue                                                               queue
//!   │ batches from all clients (size by measured cost), dead entries  batcher
//!   │ dropped before compute
//!   ▼
//! Engine workers (one per core, sharing the weights):                 engine, backend
//!   map-encoding cache → Backend::forecast → route back
//! ```
//! Maps are stored by content hash (`map_id`); [`telemetry`] serves Prometheus text on `/metrics`.

pub mod admission;
pub mod auth;
pub mod backend;
pub mod batcher;
pub mod calls;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod health;
pub mod idle;
pub mod lanet_backend;
pub mod listener;
pub mod lru;
pub mod pb;
pub mod prepare_pool;
pub mod queue;
pub mod refuse;
pub mod server;
pub mod service;
pub mod telemetry;
pub mod tls;
pub mod wire;

pub use backend::{Backend, BatchOutput, ModelInfo, Prepare, SceneOutput, Work};
pub use config::ServeConfig;
pub use error::ServeError;
pub use server::Server;
