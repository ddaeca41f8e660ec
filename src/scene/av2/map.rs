//! The AV2 map archive (`log_map_archive_<id>.json`) as serde types, and its conversion to and from the
//! scene's [`Map`](crate::scene::Map).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::scene::{LaneType, MarkType, Point};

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
