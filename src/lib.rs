pub mod eval;
pub mod graph;
pub mod loadtest;
pub mod model;
pub mod render;
pub mod scene;
pub mod serve;
pub mod train;
