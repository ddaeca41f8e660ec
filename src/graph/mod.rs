//! From a [`Scene`](crate::scene::Scene) to model inputs: per-element features ([`features`]), then
//! neighbour lists and relative geometry ([`inputs`]), per scene, and batches of scenes ([`batch`]).
//!
//! ```text
//! SceneFeatures::from_scene(&scene, MapStyle)  →  SceneInputs::build(features, &GraphConfig)
//!                                              →  Batch::collate(&[SceneInputs])
//! ```
//!
//! Ordering conventions (the model relies on them; the golden test checks the first four against the
//! reference's own preprocessing of AV2 scenario `0a1e6f0a-…`):
//! - Agents: the scene's agents observed at least once in the history, in scene order (the AV2 reader
//!   keeps first-appearance order, as QCNet).
//! - Polygons: `MapStyle::Qcnet` = `[lanes | crosswalks forward | crosswalks reversed]`; `MapStyle::Lanet`
//!   = `[centerlines | boundaries | road edges | crosswalks forward | crosswalks reversed]`; each kind in
//!   scene element order, which the AV2 reader makes ascending id — the av2 map API's (file) order.
//! - Points: grouped by polygon in polygon order; within a QCNet lane: left boundary, right boundary,
//!   centerline segments.
//! - Typed pl2pl relations: by destination polygon, then type (PRED, SUCC, LEFT, RIGHT, boundary-of),
//!   then relation order.
//! - Every edge set of [`SceneInputs`]: sorted by (dst, src); agent-time nodes are agent-major
//!   (`a * 50 + t`); decoder destinations are positions in `SceneInputs::targets` (ascending agent
//!   index); one decoder edge per target, not per mode.
//! - Origin: [`scene_origin`] (the map's first point, so a map's encoding is independent of the
//!   agents), in f64; positions are f64 relative to it, every feature computed from them f32.

mod agents;
pub mod batch;
mod build;
pub mod features;
pub mod geometry;
pub mod inputs;
mod lanet_map;
mod map_graph;
mod polygons;
mod polyline;
mod qcnet_map;
mod spatial;

pub use agents::{has_features, scene_origin, HeadingRepair};
pub use batch::{Batch, SceneSpan};
pub use build::{GraphConfig, MapInputs, PolygonGrids, TargetError, Targets};
pub use features::{MapStyle, SceneFeatures};
pub use geometry::Angles;
pub use inputs::{EdgeSet, SceneInputs};
pub use map_graph::MapGraph;
