//! From a [`Scene`](crate::scene::Scene) to model inputs: per-element features ([`features`]), then
//! neighbour lists and relative geometry ([`inputs`]), per scene, and batches of scenes.

mod agents;
pub mod batch;
mod build;
pub mod features;
pub mod geometry;
pub mod inputs;
mod lanet_map;
mod polygons;
mod polyline;
mod qcnet_map;
mod spatial;

pub use agents::scene_origin;
pub use batch::{Batch, SceneSpan};
pub use build::{GraphConfig, TargetError, Targets, ZeroAngle};
pub use features::{MapStyle, SceneFeatures};
pub use inputs::{EdgeSet, SceneInputs};
