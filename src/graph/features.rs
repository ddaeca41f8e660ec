//! Per-scene features before neighbour search: QCNet's preprocessed tensors (MODEL.md §1) with
//! LANet's map elements (MODEL.md §10). Field names follow the reference's `inputs.safetensors`
//! (`tests/data/qcnet-golden/`), so the golden fixture loads into this type one to one.
//!
//! Positions (relative to `origin`) and headings are f64; velocities and lengths are f32, as the model
//! consumes them. Positions and headings stay f64 because every relative feature is a difference of
//! two of them: for a parked agent the motion vector p_t − p_{t−1} is millimetres long, and f32
//! positions a few hundred metres from the origin (ulp ~1.5e-5 m) would turn its direction by up to
//! 1e-2 rad depending on where the scene sits; f32 headings (ulp ~2.4e-7 rad) would move an exact
//! half turn (a crosswalk against its reversed twin) across ±π. A rigidly moved scene would then not
//! give rigidly moved forecasts (DESIGN invariant 1). The graph builder forms every difference in f64
//! and casts the finished feature to f32. The model only consumes relative geometry, so the origin
//! never changes a forecast.

use crate::scene::Scene;

/// How the map becomes polygons and points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum MapStyle {
    /// QCNet: one polygon per lane (points = left boundary, right boundary, centerline segments) and
    /// every crosswalk twice (one per direction); road edges unused.
    Qcnet,
    /// LANet: centerlines, lane boundaries, road edges and crosswalks (both directions) as polygons of
    /// their own, each owning only its own segments.
    Lanet,
}

/// Features of one scene. `A` agents, `T` = 110 steps, `P` polygons, `Q` points, `E` topology edges.
/// Per-agent-step arrays are agent-major: index `a * T + t`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneFeatures {
    /// Global-frame point subtracted from every position below.
    pub origin: [f64; 2],

    // ---- agents ----
    /// Track ids, in scene order (the order forecasts come back in).
    pub agent_ids: Vec<String>,
    /// [A] AV2 type index (`AgentType::index`).
    pub agent_type: Vec<u8>,
    /// [A] AV2 category code (0 fragment … 3 focal).
    pub agent_category: Vec<u8>,
    /// [A·T] positions (zero where unobserved).
    pub agent_position: Vec<[f64; 2]>,
    /// [A·T] headings in radians (zero where unobserved).
    pub agent_heading: Vec<f64>,
    /// [A·T] velocities (zero where unobserved).
    pub agent_velocity: Vec<[f32; 2]>,
    /// [A·T] QCNet's vector-validity rule: a history step is valid iff observed at t and t−1; future
    /// steps carry the raw observed flag.
    pub agent_valid: Vec<bool>,
    /// [A·T] which future steps are regression targets (QCNet `predict_mask`).
    pub agent_predict: Vec<bool>,
    /// [A·T] the raw observed flags (before the vector rule). Added by the graph builder: the
    /// current-step flag decides which agents can be decoded (they need an anchor).
    pub agent_observed: Vec<bool>,

    // ---- polygons (map elements) ----
    /// [P] anchor (first point).
    pub polygon_position: Vec<[f64; 2]>,
    /// [P] heading of the first segment.
    pub polygon_orientation: Vec<f64>,
    /// [P] QCNet polygon type: VEHICLE 0, BIKE 1, BUS 2, PEDESTRIAN 3 (boundaries and road edges take
    /// the type of their lane, road edges VEHICLE).
    pub polygon_type: Vec<u8>,
    /// [P] QCNet is_intersection: true 0, false 1, none 2.
    pub polygon_is_intersection: Vec<u8>,
    /// [P] LANet element kind (`ElementClass` order: centerline 0, boundary 1, road edge 2, crosswalk 3).
    /// In `MapStyle::Qcnet` a lane polygon is 0 and a crosswalk 3.
    pub polygon_kind: Vec<u8>,
    /// [P] the id of the scene element a polygon comes from (a crosswalk's two polygons share it).
    pub polygon_element: Vec<u64>,

    // ---- points (one per polyline segment, at the segment's start) ----
    /// [Q] segment start.
    pub point_position: Vec<[f64; 2]>,
    /// [Q] segment heading.
    pub point_orientation: Vec<f64>,
    /// [Q] segment length.
    pub point_magnitude: Vec<f32>,
    /// [Q] QCNet's 17 point types (15 mark types, CROSSWALK 15, CENTERLINE 16) plus LANet's
    /// ROAD_EDGE 17.
    pub point_type: Vec<u8>,
    /// [Q] LEFT 0, RIGHT 1, CENTER 2.
    pub point_side: Vec<u8>,
    /// [Q] owning polygon (QCNet `map_point__to__map_polygon.edge_index` row 1; points are grouped by
    /// polygon in polygon order).
    pub point_polygon: Vec<u32>,

    // ---- typed polygon → polygon relations ----
    /// [E] (source, destination) polygon indices.
    pub pl2pl_edges: Vec<[u32; 2]>,
    /// [E] relation type. QCNet: NONE 0, PRED 1, SUCC 2, LEFT 3, RIGHT 4. LANet adds LEFT_BOUNDARY_OF 5,
    /// RIGHT_BOUNDARY_OF 6 and ROAD_EDGE_NEAR 7 (the last one only on radius edges, set by the model).
    pub pl2pl_type: Vec<u8>,
}

/// Number of time steps per agent in the feature arrays.
pub const STEPS: usize = crate::scene::TOTAL_STEPS;

impl SceneFeatures {
    /// The feature row of the agent with track id `id` (features skip agents never observed, so
    /// rows and scene indices differ).
    pub fn agent_index(&self, id: &str) -> Option<u32> {
        self.agent_ids
            .iter()
            .position(|a| a == id)
            .and_then(|i| u32::try_from(i).ok())
    }

    /// QCNet's preprocessing (MODEL.md §1) of a scene, with the map in `style`, recentred on
    /// [`scene_origin`](super::scene_origin) (every position is f64 relative to it). Never fails and never produces NaN on a validated scene; degenerate
    /// pieces (zero-length segments, single-vertex polylines) are kept with heading 0 and length 0.
    pub fn from_scene(scene: &Scene, style: MapStyle) -> SceneFeatures {
        let mut out = SceneFeatures {
            origin: super::agents::scene_origin(scene),
            ..SceneFeatures::default()
        };
        super::agents::fill_agents(scene, &mut out);
        match style {
            MapStyle::Qcnet => super::qcnet_map::fill_map(&scene.map, &mut out),
            MapStyle::Lanet => super::lanet_map::fill_map(&scene.map, &mut out),
        }
        out
    }

    pub fn num_agents(&self) -> usize {
        self.agent_type.len()
    }

    pub fn num_polygons(&self) -> usize {
        self.polygon_type.len()
    }

    pub fn num_points(&self) -> usize {
        self.point_type.len()
    }

    /// Bytes of its arrays. Every field is named, so a new one cannot be forgotten here.
    pub fn heap_bytes(&self) -> usize {
        let SceneFeatures {
            origin: _,
            agent_ids,
            agent_type,
            agent_category,
            agent_position,
            agent_heading,
            agent_velocity,
            agent_valid,
            agent_predict,
            agent_observed,
            polygon_position,
            polygon_orientation,
            polygon_type,
            polygon_is_intersection,
            polygon_kind,
            polygon_element,
            point_position,
            point_orientation,
            point_magnitude,
            point_type,
            point_side,
            point_polygon,
            pl2pl_edges,
            pl2pl_type,
        } = self;
        agent_ids
            .iter()
            .map(|id| size_of::<String>() + id.len())
            .sum::<usize>()
            + size_of_val(&agent_type[..])
            + size_of_val(&agent_category[..])
            + size_of_val(&agent_position[..])
            + size_of_val(&agent_heading[..])
            + size_of_val(&agent_velocity[..])
            + size_of_val(&agent_valid[..])
            + size_of_val(&agent_predict[..])
            + size_of_val(&agent_observed[..])
            + size_of_val(&polygon_position[..])
            + size_of_val(&polygon_orientation[..])
            + size_of_val(&polygon_type[..])
            + size_of_val(&polygon_is_intersection[..])
            + size_of_val(&polygon_kind[..])
            + size_of_val(&polygon_element[..])
            + size_of_val(&point_position[..])
            + size_of_val(&point_orientation[..])
            + size_of_val(&point_magnitude[..])
            + size_of_val(&point_type[..])
            + size_of_val(&point_side[..])
            + size_of_val(&point_polygon[..])
            + size_of_val(&pl2pl_edges[..])
            + size_of_val(&pl2pl_type[..])
    }
}
