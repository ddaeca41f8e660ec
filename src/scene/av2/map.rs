//! The AV2 map archive (`log_map_archive_<id>.json`) as serde types, read and written as JSON. Its
//! conversion to and from the scene's [`Map`](crate::scene::Map) is in `convert.rs`.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::geometry::cut_ring_points;
use super::Av2Error;
use crate::scene::{LaneType, Limits, MarkType, Point};

/// A whole map archive. Keys are the element ids as strings, as in the files; unknown fields are ignored.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LogMap {
    #[serde(default)]
    pub lane_segments: BTreeMap<String, LaneSegment>,
    #[serde(default)]
    pub pedestrian_crossings: BTreeMap<String, PedestrianCrossing>,
    #[serde(default)]
    pub drivable_areas: BTreeMap<String, DrivableArea>,
}

/// One AV2 lane segment. Sensor-log maps have no `centerline`; the reader derives it from the boundaries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LaneSegment {
    pub id: u64,
    pub is_intersection: bool,
    pub lane_type: LaneType,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centerline: Option<Vec<Point>>,
    pub left_lane_boundary: Vec<Point>,
    pub right_lane_boundary: Vec<Point>,
    pub left_lane_mark_type: MarkType,
    pub right_lane_mark_type: MarkType,
    #[serde(default)]
    pub left_neighbor_id: Option<u64>,
    #[serde(default)]
    pub right_neighbor_id: Option<u64>,
    #[serde(default)]
    pub predecessors: Vec<u64>,
    #[serde(default)]
    pub successors: Vec<u64>,
}

/// A pedestrian crossing: two edges of (usually) two points each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PedestrianCrossing {
    pub id: u64,
    pub edge1: Vec<Point>,
    pub edge2: Vec<Point>,
}

/// A drivable area: an open ring (the first point is not repeated); its edges are the road edges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    pub id: u64,
    pub area_boundary: Vec<Point>,
}

/// Reads and checks a map archive: every table key must be its element's id, every lane boundary,
/// centerline and crossing edge must have points, and every drivable area at least one.
pub fn read_log_map(path: &Path) -> Result<LogMap, Av2Error> {
    let bytes = std::fs::read(path).map_err(|e| Av2Error::io(path, e))?;
    let map: LogMap = serde_json::from_slice(&bytes).map_err(|source| Av2Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    map.check()
        .map_err(|problem| Av2Error::content(path, problem))?;
    Ok(map)
}

/// Writes `map` as JSON (compact; floats in their shortest exact form, so they read back bit for bit).
pub fn write_log_map(map: &LogMap, path: &Path) -> Result<(), Av2Error> {
    let file = std::fs::File::create(path).map_err(|e| Av2Error::io(path, e))?;
    let mut out = BufWriter::new(file);
    serde_json::to_writer(&mut out, map).map_err(|source| Av2Error::Json {
        path: path.to_path_buf(),
        source,
    })?;
    out.flush().map_err(|e| Av2Error::io(path, e))
}

impl LogMap {
    fn check(&self) -> Result<(), String> {
        fn key(table: &str, key: &str, id: u64) -> Result<(), String> {
            if key != id.to_string() {
                return Err(format!("{table}[{key:?}] holds id {id}"));
            }
            Ok(())
        }
        // Coordinates beyond what a scene accepts are refused here already: geometry derived from
        // them (a densified ring) could not even be held in memory.
        let bound = Limits::default().max_abs_coordinate;
        let points = |what: &str, id: u64, points: &[Point]| -> Result<(), String> {
            if points.is_empty() {
                return Err(format!("{what} of {id} has no points"));
            }
            for (i, p) in points.iter().enumerate() {
                for (axis, v) in [("x", p.x), ("y", p.y), ("z", p.z)] {
                    if !(v.is_finite() && v.abs() <= bound) {
                        return Err(format!(
                            "{what} of {id}: point {i} has {axis} = {v}, not finite within ±{bound} m"
                        ));
                    }
                }
            }
            Ok(())
        };
        for (k, lane) in &self.lane_segments {
            key("lane_segments", k, lane.id)?;
            points("left_lane_boundary", lane.id, &lane.left_lane_boundary)?;
            points("right_lane_boundary", lane.id, &lane.right_lane_boundary)?;
            if let Some(centerline) = &lane.centerline {
                points("centerline", lane.id, centerline)?;
            }
        }
        for (k, crossing) in &self.pedestrian_crossings {
            key("pedestrian_crossings", k, crossing.id)?;
            points("edge1", crossing.id, &crossing.edge1)?;
            points("edge2", crossing.id, &crossing.edge2)?;
        }
        let max_points = Limits::default().max_points as f64;
        let mut edge_points = 0.0;
        for (k, area) in &self.drivable_areas {
            key("drivable_areas", k, area.id)?;
            points("area_boundary", area.id, &area.area_boundary)?;
            edge_points += cut_ring_points(&area.area_boundary);
            if edge_points > max_points {
                return Err(format!(
                    "the drivable areas' boundaries (up to area {}) make more than {max_points} \
                     road-edge points",
                    area.id
                ));
            }
        }
        Ok(())
    }
}
