#![deny(unsafe_op_in_unsafe_fn, clippy::undocumented_unsafe_blocks)]

pub mod client;
pub mod duration;
pub mod eval;
pub mod forecast;
pub mod graph;
pub mod import;
pub mod kernels;
pub mod loadtest;
pub mod model;
pub mod render;
pub mod scene;
pub mod serve;
pub mod train;
