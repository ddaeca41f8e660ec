//! Several scenes in one forward pass: [`Batch::collate`] concatenates their [`SceneInputs`] with every
//! index offset, so no edge joins two scenes, and records where each scene's nodes went.
//!
//! A batch *is* a [`SceneInputs`] (plus the per-scene ranges) because the model then has exactly one
//! input type: a single scene is a batch of one, and the batch-equals-alone invariant holds by
//! construction as long as the model is a function of the edge sets only.

use std::ops::Range;
use std::sync::Arc;

use super::{EdgeSet, MapInputs, SceneFeatures, SceneInputs};
use crate::scene::HISTORY_STEPS;

/// Where one scene's nodes lie in the batch.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneSpan {
    /// The scene's global-frame origin (its positions in the batch stay relative to it).
    pub origin: [f64; 2],
    pub agents: Range<usize>,
    /// Positions in `Batch::inputs.targets` (and so rows of the decoder's output).
    pub targets: Range<usize>,
    pub polygons: Range<usize>,
    pub points: Range<usize>,
}

/// Collated scenes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// All scenes as one. Its `features.origin` is (0, 0) and means nothing: each scene's positions are
    /// relative to its own origin (`scenes[i].origin`), which is harmless because no edge crosses
    /// scenes and the model reads only relative geometry.
    pub inputs: SceneInputs,
    pub scenes: Vec<SceneSpan>,
}

fn append_edges(out: &mut EdgeSet, e: &EdgeSet, src_offset: u32, dst_offset: u32) {
    out.width = e.width;
    out.src.extend(e.src.iter().map(|s| s + src_offset));
    out.dst.extend(e.dst.iter().map(|d| d + dst_offset));
    out.rel.extend_from_slice(&e.rel);
}

fn append_features(out: &mut SceneFeatures, f: &SceneFeatures, polygon_offset: u32) {
    out.agent_ids.extend_from_slice(&f.agent_ids);
    out.agent_type.extend_from_slice(&f.agent_type);
    out.agent_category.extend_from_slice(&f.agent_category);
    out.agent_position.extend_from_slice(&f.agent_position);
    out.agent_heading.extend_from_slice(&f.agent_heading);
    out.agent_velocity.extend_from_slice(&f.agent_velocity);
    out.agent_valid.extend_from_slice(&f.agent_valid);
    out.agent_predict.extend_from_slice(&f.agent_predict);
    out.agent_observed.extend_from_slice(&f.agent_observed);
    out.polygon_position.extend_from_slice(&f.polygon_position);
    out.polygon_orientation
        .extend_from_slice(&f.polygon_orientation);
    out.polygon_type.extend_from_slice(&f.polygon_type);
    out.polygon_is_intersection
        .extend_from_slice(&f.polygon_is_intersection);
    out.polygon_kind.extend_from_slice(&f.polygon_kind);
    out.polygon_element.extend_from_slice(&f.polygon_element);
    out.point_position.extend_from_slice(&f.point_position);
    out.point_orientation
        .extend_from_slice(&f.point_orientation);
    out.point_magnitude.extend_from_slice(&f.point_magnitude);
    out.point_type.extend_from_slice(&f.point_type);
    out.point_side.extend_from_slice(&f.point_side);
    out.point_polygon
        .extend(f.point_polygon.iter().map(|p| p + polygon_offset));
    out.pl2pl_edges.extend(
        f.pl2pl_edges
            .iter()
            .map(|[s, d]| [s + polygon_offset, d + polygon_offset]),
    );
    out.pl2pl_type.extend_from_slice(&f.pl2pl_type);
}

impl Batch {
    /// Concatenates `scenes`. Each edge set stays sorted by (dst, src) because offsets grow with the
    /// scene index.
    pub fn collate<'a>(scenes: impl IntoIterator<Item = &'a SceneInputs>) -> Batch {
        let scenes: Vec<&SceneInputs> = scenes.into_iter().collect();
        let mut inputs = SceneInputs::default();
        // A batch of one shares its scene's map edge sets instead of copying them (they need no
        // offsets): serving's usual batch, whose forward does not even read them when the map's
        // encoding is cached.
        let shared = match scenes.as_slice() {
            [one] => Some(one.map.clone()),
            _ => None,
        };
        let mut map = MapInputs::default();
        let mut spans = Vec::with_capacity(scenes.len());
        let (mut agents, mut targets, mut polygons, mut points) = (0usize, 0usize, 0usize, 0usize);
        for s in scenes {
            let f = &s.features;
            let (a, p, q) = (agents as u32, polygons as u32, points as u32);
            let node = a * HISTORY_STEPS as u32;
            let m = targets as u32;
            append_features(&mut inputs.features, f, p);
            inputs.targets.extend(s.targets.iter().map(|t| t + a));
            if shared.is_none() {
                append_edges(&mut map.pt2pl, &s.map.pt2pl, q, p);
                append_edges(&mut map.pl2pl, &s.map.pl2pl, p, p);
                map.pl2pl_type.extend_from_slice(&s.map.pl2pl_type);
                append_edges(&mut map.pt2pt, &s.map.pt2pt, q, q);
            }
            append_edges(&mut inputs.t2t, &s.t2t, node, node);
            append_edges(&mut inputs.pl2a, &s.pl2a, p, node);
            append_edges(&mut inputs.a2a, &s.a2a, node, node);
            append_edges(&mut inputs.t2m, &s.t2m, node, m);
            append_edges(&mut inputs.pl2m, &s.pl2m, p, m);
            append_edges(&mut inputs.a2m, &s.a2m, a, m);
            let span = SceneSpan {
                origin: f.origin,
                agents: agents..agents + f.num_agents(),
                targets: targets..targets + s.targets.len(),
                polygons: polygons..polygons + f.num_polygons(),
                points: points..points + f.num_points(),
            };
            agents = span.agents.end;
            targets = span.targets.end;
            polygons = span.polygons.end;
            points = span.points.end;
            spans.push(span);
        }
        inputs.map = shared.unwrap_or_else(|| Arc::new(map));
        Batch {
            inputs,
            scenes: spans,
        }
    }
}
