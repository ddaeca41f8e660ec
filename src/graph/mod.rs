//! From a [`Scene`](crate::scene::Scene) to model inputs: per-element features ([`features`]), then
//! neighbour lists and relative geometry ([`inputs`]), per scene, and batches of scenes.

pub mod features;
pub mod inputs;

pub use features::{MapStyle, SceneFeatures};
pub use inputs::{EdgeSet, SceneInputs};
