pub mod graph;
pub mod scene;
