//! A map's share of graph building, done once: its polygon and point features and its edge sets
//! ([`MapInputs`]), for every later scene on the same map. A served map (sent inline again or named
//! by `map_id`) then costs only the agents' features and edge sets per scene.
//!
//! The map's features are recentred on the map's first point ([`scene_origin`]), which does not
//! depend on the agents, so a scene built on a [`MapGraph`] is bit for bit the scene built from
//! scratch (`tests/graph.rs`, `a_cached_map_graph_builds_what_a_fresh_scene_builds`).
//!
//! [`scene_origin`]: super::scene_origin

use std::sync::Arc;

use super::build::{MapInputs, PolygonGrids};
use super::geometry::Angles;
use super::{GraphConfig, MapStyle, SceneFeatures, SceneInputs};
use crate::scene::{Map, Scene};

/// One map's features, edge sets and polygon grids, with the settings they were built with.
pub struct MapGraph {
    /// Origin and the polygon, point and relation arrays; no agents.
    features: SceneFeatures,
    /// Shared with every scene built on it (not copied per scene).
    inputs: Arc<MapInputs>,
    grids: PolygonGrids,
    style: MapStyle,
    cfg: GraphConfig,
}

impl MapGraph {
    /// The map's graph with `cfg`'s map settings; `None` for a map without points (its scenes take
    /// their origin from the agents, so nothing about them can be built ahead).
    pub fn new(map: &Map, style: MapStyle, cfg: &GraphConfig) -> Option<MapGraph> {
        let first = map.elements.first()?.points.first()?;
        let mut features = SceneFeatures {
            origin: [first.x, first.y],
            ..SceneFeatures::default()
        };
        match style {
            MapStyle::Qcnet => super::qcnet_map::fill_map(map, &mut features),
            MapStyle::Lanet => super::lanet_map::fill_map(map, &mut features),
        }
        let inputs = Arc::new(MapInputs::build(&features, cfg, Angles::Invariant));
        let grids = PolygonGrids::new(&features, cfg);
        Some(MapGraph {
            features,
            inputs,
            grids,
            style,
            cfg: cfg.clone(),
        })
    }

    /// [`SceneInputs::build`] of `scene` (whose map must be this graph's map) with `cfg`, reusing
    /// the map's share when `style` and `cfg`'s map settings are the ones it was built with.
    pub fn scene_inputs(&self, scene: &Scene, style: MapStyle, cfg: &GraphConfig) -> SceneInputs {
        if style != self.style || !MapInputs::same_settings(cfg, &self.cfg) {
            return SceneInputs::build(SceneFeatures::from_scene(scene, style), cfg);
        }
        let mut features = self.features.clone();
        super::agents::fill_agents(scene, &mut features);
        SceneInputs::build_on_map(
            features,
            self.inputs.clone(),
            Some(&self.grids),
            cfg,
            Angles::Invariant,
        )
    }

    /// Bytes of its arrays (what a cache of map graphs counts; the grids hold about two more
    /// copies of the polygon positions).
    pub fn heap_bytes(&self) -> usize {
        self.features.heap_bytes()
            + self.inputs.heap_bytes()
            + 2 * size_of_val(&self.features.polygon_position[..])
    }
}
