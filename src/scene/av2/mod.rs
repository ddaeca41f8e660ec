//! Argoverse 2 motion-forecasting files: `scenario_<id>.parquet` (tracks) and
//! `log_map_archive_<id>.json` (the local vector map), read into a [`Scene`](super::Scene) and written
//! back so that the official `av2` Python package reads what we write.
//!
//! Reading does not validate: call [`Scene::validate`](super::Scene::validate) on what you read (it
//! also drops the relations to lanes outside the local map, which the reader keeps so that a scene
//! read and written again gives back the same archive). How map elements, their ids and relations are
//! built from the archive is documented in `convert.rs` ([`LogMap::to_map`]).

mod columns;
mod convert;
mod dataset;
mod error;
pub mod geometry;
pub mod map;
mod scenario;
mod write;

pub use dataset::Dataset;
pub use error::Av2Error;
pub use map::{read_log_map, write_log_map, DrivableArea, LaneSegment, LogMap, PedestrianCrossing};
pub use scenario::{
    read_scenario, read_scenario_dir, read_tracks, scenario_files, ScenarioTracks, Track,
};
pub use write::write_scenario;
