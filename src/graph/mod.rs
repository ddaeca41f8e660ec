//! From a [`Scene`](crate::scene::Scene) to model inputs: per-element features, neighbour lists and
//! relative geometry, per scene; [`features`] holds the stage before neighbour search.

pub mod features;

pub use features::{MapStyle, SceneFeatures};
