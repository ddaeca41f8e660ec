pub mod eval;
pub mod graph;
pub mod import;
pub mod loadtest;
pub mod model;
pub mod scene;
pub mod serve;
pub mod train;
