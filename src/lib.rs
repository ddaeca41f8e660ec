pub mod eval;
pub mod graph;
pub mod scene;
pub mod model;
pub mod serve;
pub mod train;
