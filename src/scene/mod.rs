//! The domain model: a driving scene (agents with their past and optional future, and the local vector
//! map), in the global frame, exactly as it enters the one path scene → graph → batch → model → forecast.
//!
//! Readers produce a [`Scene`] (AV2 files in [`av2`], the synthetic world in [`synth`], gRPC requests in
//! the service); [`Scene::validate`] is the single gate for bad input.

pub mod av2;
pub mod stats;
pub mod summary;
pub mod synth;
mod types;
mod validate;

pub use types::{AgentCategory, AgentType, LaneType, MarkType, RelationKind};
pub use validate::{quoted, Limits, SceneError, ValidationReport};

use serde::{Deserialize, Serialize};

/// History steps per agent (5 s at 10 Hz); index 49 is the current step.
pub const HISTORY_STEPS: usize = 50;
/// Future steps per agent (6 s at 10 Hz).
pub const FUTURE_STEPS: usize = 60;
/// A full AV2 scenario: history + future.
pub const TOTAL_STEPS: usize = HISTORY_STEPS + FUTURE_STEPS;
/// Index of the current (last observed) step.
pub const CURRENT_STEP: usize = HISTORY_STEPS - 1;
/// Sampling rate of every track.
pub const SAMPLE_HZ: f64 = 10.0;

/// A map vertex. `z` is carried so that AV2 maps round-trip; the model uses only x and y.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Point {
    pub fn new(x: f64, y: f64) -> Self {
        Point { x, y, z: 0.0 }
    }
}

/// One agent state at one time step. When `observed` is false the other fields carry no meaning
/// (readers store zeros there).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct State {
    pub x: f64,
    pub y: f64,
    /// Radians, global frame.
    pub heading: f64,
    pub vx: f64,
    pub vy: f64,
    pub observed: bool,
}

/// A road user: its identity, the 50 history states and, for training and evaluation, 60 future states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Agent {
    /// Track id as in AV2 (`"AV"` is the ego vehicle).
    pub id: String,
    pub agent_type: AgentType,
    pub category: AgentCategory,
    /// Exactly [`HISTORY_STEPS`] states, index = time step.
    pub history: Vec<State>,
    /// Exactly [`FUTURE_STEPS`] states when known (train/val), `None` on the test split and when serving.
    pub future: Option<Vec<State>>,
}

impl Agent {
    /// The state at the current step, if observed.
    pub fn current(&self) -> Option<&State> {
        self.history.get(CURRENT_STEP).filter(|s| s.observed)
    }

    /// Number of observed history steps.
    pub fn observed_history(&self) -> usize {
        self.history.iter().filter(|s| s.observed).count()
    }
}

/// What a map element is, with the attributes of its kind.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ElementKind {
    /// A lane segment's centerline; the element id is the AV2 lane segment id.
    LaneCenterline {
        lane_type: LaneType,
        is_intersection: bool,
    },
    /// A lane boundary polyline. A boundary shared by two neighbouring lanes is one element, related to
    /// both lanes (`LeftBoundaryOf` / `RightBoundaryOf`).
    LaneBoundary { mark_type: MarkType },
    /// A piece (≤ ~20 m) of the boundary ring of one drivable area. Pieces of one area share `area_id`,
    /// appear in ring order, and each starts where the previous one ends.
    RoadEdge { area_id: u64 },
    /// A pedestrian crossing: `points` is its first edge, `edge2` the second (AV2 `edge1` / `edge2`).
    Crosswalk { edge2: Vec<Point> },
}

/// The four element kinds without attributes, for counting and for the model's categorical features.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ElementClass {
    LaneCenterline,
    LaneBoundary,
    RoadEdge,
    Crosswalk,
}

impl ElementClass {
    pub const ALL: [ElementClass; 4] = [
        ElementClass::LaneCenterline,
        ElementClass::LaneBoundary,
        ElementClass::RoadEdge,
        ElementClass::Crosswalk,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ElementClass::LaneCenterline => "lane_centerline",
            ElementClass::LaneBoundary => "lane_boundary",
            ElementClass::RoadEdge => "road_edge",
            ElementClass::Crosswalk => "crosswalk",
        }
    }
}

impl ElementKind {
    pub fn class(&self) -> ElementClass {
        match self {
            ElementKind::LaneCenterline { .. } => ElementClass::LaneCenterline,
            ElementKind::LaneBoundary { .. } => ElementClass::LaneBoundary,
            ElementKind::RoadEdge { .. } => ElementClass::RoadEdge,
            ElementKind::Crosswalk { .. } => ElementClass::Crosswalk,
        }
    }
}

/// One map element: a polyline of at least two points with its kind.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapElement {
    /// Unique within the map. Lane centerlines keep their AV2 lane id, crosswalks their AV2 id; readers
    /// give boundaries and road edges ids of their own (see `scene::av2`).
    pub id: u64,
    pub kind: ElementKind,
    pub points: Vec<Point>,
}

impl MapElement {
    /// Number of points of the element, including a crosswalk's second edge.
    pub fn num_points(&self) -> usize {
        match &self.kind {
            ElementKind::Crosswalk { edge2 } => self.points.len() + edge2.len(),
            _ => self.points.len(),
        }
    }
}

/// A typed relation between two elements, read as "`from` is the `kind` of `to`": e.g.
/// `{from: a, to: b, kind: Predecessor}` says lane a precedes lane b, and `LeftBoundaryOf` says boundary
/// `from` is the left boundary of lane `to`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Relation {
    pub from: u64,
    pub to: u64,
    pub kind: RelationKind,
}

/// The local vector map of a scene.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Map {
    pub elements: Vec<MapElement>,
    pub relations: Vec<Relation>,
}

impl Map {
    /// Total number of points over all elements.
    pub fn num_points(&self) -> usize {
        self.elements.iter().map(MapElement::num_points).sum()
    }

    /// Number of elements of one class.
    pub fn count(&self, class: ElementClass) -> usize {
        self.elements
            .iter()
            .filter(|e| e.kind.class() == class)
            .count()
    }

    /// The element with this id, if any (linear scan: maps hold at most a few thousand elements).
    pub fn element(&self, id: u64) -> Option<&MapElement> {
        self.elements.iter().find(|e| e.id == id)
    }
}

/// A driving scene: agents and their local map, in the global (city) frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub scenario_id: String,
    /// City name as in AV2 (`austin`, `pittsburgh`, …); `synthetic` for the synthetic world.
    pub city: String,
    /// Timestamp of step 0 in nanoseconds (AV2 `start_timestamp`).
    pub start_timestamp_ns: f64,
    pub agents: Vec<Agent>,
    pub map: Map,
}

impl Scene {
    /// The focal agent (category [`AgentCategory::Focal`]), if the scene has one.
    pub fn focal(&self) -> Option<&Agent> {
        self.agents
            .iter()
            .find(|a| a.category == AgentCategory::Focal)
    }

    /// Whether any agent carries future states (train/val) or none does (test split, serving).
    pub fn has_future(&self) -> bool {
        self.agents.iter().any(|a| a.future.is_some())
    }
}
