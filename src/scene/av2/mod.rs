//! Argoverse 2 motion-forecasting files: `scenario_<id>.parquet` (tracks) and
//! `log_map_archive_<id>.json` (the local vector map), read into a [`Scene`](super::Scene) and written
//! back so that the official `av2` Python package reads what we write.

pub mod map;

pub use map::{DrivableArea, LaneSegment, LogMap, PedestrianCrossing};
