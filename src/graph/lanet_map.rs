//! `MapStyle::Lanet` (MODEL.md §10): every map element is a polygon of its own, owning only its own
//! segments. Layout `[centerlines | boundaries | road edges | crosswalks forward | crosswalks reversed]`,
//! each kind in scene element order.
//!
//! Decisions beyond the table in MODEL.md §10, kept here:
//! - A boundary's polygon type and is_intersection are those of the first lane (lowest polygon index)
//!   it bounds; a boundary bounding no lane is VEHICLE / none.
//! - A boundary's side (on its points): LEFT if it is only ever a left boundary, RIGHT if only a right
//!   one, CENTER if it is both (shared by two lanes) or neither. Its vertices keep their stored order.
//! - Road edges: type VEHICLE, is_intersection none, point type ROAD_EDGE, side CENTER.
//! - Typed edges: PRED/SUCC/LEFT/RIGHT between centerlines as in QCNet, plus boundary → lane with
//!   LEFT_BOUNDARY_OF / RIGHT_BOUNDARY_OF. ROAD_EDGE_NEAR is not set here (radius edges, see
//!   `SceneFeatures::pl2pl_type`).

use std::collections::HashMap;

use crate::scene::{ElementKind, Map, RelationKind};

use super::polygons::{
    first_segment, push_polygon, recentre, typed_edges, Crosswalk, Part, PolygonInfo,
    INTERSECTION_FALSE, INTERSECTION_NONE, INTERSECTION_TRUE, KIND_BOUNDARY, KIND_CENTERLINE,
    KIND_ROAD_EDGE, POINT_CENTERLINE, POINT_ROAD_EDGE, POLYGON_VEHICLE, SIDE_CENTER, SIDE_LEFT,
    SIDE_RIGHT,
};
use super::SceneFeatures;

pub fn fill_map(map: &Map, out: &mut SceneFeatures) {
    let origin = out.origin;
    let mut polygon_of = HashMap::new();
    for element in &map.elements {
        let ElementKind::LaneCenterline {
            lane_type,
            is_intersection,
        } = &element.kind
        else {
            continue;
        };
        let vertices = recentre(&element.points, origin);
        let (anchor, orientation) = first_segment(&vertices);
        let info = PolygonInfo {
            anchor,
            orientation,
            polygon_type: lane_type.index() as u8,
            is_intersection: if *is_intersection {
                INTERSECTION_TRUE
            } else {
                INTERSECTION_FALSE
            },
            kind: KIND_CENTERLINE,
            element: element.id,
        };
        let part = Part {
            vertices: &vertices,
            reversed: false,
            point_type: POINT_CENTERLINE,
            side: SIDE_CENTER,
        };
        polygon_of.insert(element.id, push_polygon(out, info, &[part]));
    }

    // For each boundary: (is a left boundary, is a right boundary, first lane polygon it bounds).
    let mut bounds: HashMap<u64, (bool, bool, Option<u32>)> = HashMap::new();
    for r in &map.relations {
        let left = match r.kind {
            RelationKind::LeftBoundaryOf => true,
            RelationKind::RightBoundaryOf => false,
            _ => continue,
        };
        let Some(&lane) = polygon_of.get(&r.to) else {
            continue;
        };
        let entry = bounds.entry(r.from).or_default();
        if left {
            entry.0 = true;
        } else {
            entry.1 = true;
        }
        entry.2 = Some(entry.2.map_or(lane, |l: u32| l.min(lane)));
    }
    for element in &map.elements {
        let ElementKind::LaneBoundary { mark_type } = &element.kind else {
            continue;
        };
        let vertices = recentre(&element.points, origin);
        let (anchor, orientation) = first_segment(&vertices);
        let (is_left, is_right, lane) = bounds.get(&element.id).copied().unwrap_or_default();
        let side = match (is_left, is_right) {
            (true, false) => SIDE_LEFT,
            (false, true) => SIDE_RIGHT,
            _ => SIDE_CENTER,
        };
        let (polygon_type, is_intersection) = match lane {
            Some(l) => (
                out.polygon_type[l as usize],
                out.polygon_is_intersection[l as usize],
            ),
            None => (POLYGON_VEHICLE, INTERSECTION_NONE),
        };
        let info = PolygonInfo {
            anchor,
            orientation,
            polygon_type,
            is_intersection,
            kind: KIND_BOUNDARY,
            element: element.id,
        };
        let part = Part {
            vertices: &vertices,
            reversed: false,
            point_type: mark_type.index() as u8,
            side,
        };
        polygon_of.insert(element.id, push_polygon(out, info, &[part]));
    }

    for element in &map.elements {
        let ElementKind::RoadEdge { .. } = &element.kind else {
            continue;
        };
        let vertices = recentre(&element.points, origin);
        let (anchor, orientation) = first_segment(&vertices);
        let info = PolygonInfo {
            anchor,
            orientation,
            polygon_type: POLYGON_VEHICLE,
            is_intersection: INTERSECTION_NONE,
            kind: KIND_ROAD_EDGE,
            element: element.id,
        };
        let part = Part {
            vertices: &vertices,
            reversed: false,
            point_type: POINT_ROAD_EDGE,
            side: SIDE_CENTER,
        };
        polygon_of.insert(element.id, push_polygon(out, info, &[part]));
    }

    let crosswalks: Vec<Crosswalk> = map
        .elements
        .iter()
        .filter_map(|e| match &e.kind {
            ElementKind::Crosswalk { edge2 } => {
                Some(Crosswalk::new(e.id, &e.points, edge2, origin))
            }
            _ => None,
        })
        .collect();
    for c in &crosswalks {
        c.push_forward(out);
    }
    for c in &crosswalks {
        c.push_reversed(out);
    }
    typed_edges(map, &polygon_of, true, out);
}
