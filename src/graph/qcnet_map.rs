//! `MapStyle::Qcnet`: one polygon per lane (left boundary, right boundary, centerline points) and every
//! crosswalk twice, laid out `[lanes (L) | crosswalks forward (C) | crosswalks reversed (C)]`
//! (MODEL.md §1.2). Lanes and crosswalks keep the scene's element order, which for AV2 is the map
//! archive's order — the order the av2 map API, and so the reference, enumerates them in (ascending id
//! in every archive we have).

use std::collections::HashMap;

use crate::scene::{ElementKind, Map, MapElement};

use super::polygons::{
    first_segment, lane_boundaries, push_polygon, recentre, typed_edges, Crosswalk, Part,
    PolygonInfo, INTERSECTION_FALSE, INTERSECTION_TRUE, KIND_CENTERLINE, POINT_CENTERLINE,
    SIDE_CENTER, SIDE_LEFT, SIDE_RIGHT,
};
use super::polyline::Vertex;
use super::SceneFeatures;

pub fn fill_map(map: &Map, out: &mut SceneFeatures) {
    let origin = out.origin;
    let boundaries = lane_boundaries(map);
    let mut polygon_of = HashMap::new();
    for element in &map.elements {
        let ElementKind::LaneCenterline {
            lane_type,
            is_intersection,
        } = &element.kind
        else {
            continue;
        };
        let centerline = recentre(&element.points, origin);
        let (left, right) = boundaries.get(&element.id).copied().unwrap_or_default();
        let left = boundary_part(left, &centerline, origin, SIDE_LEFT);
        let right = boundary_part(right, &centerline, origin, SIDE_RIGHT);
        let (anchor, orientation) = first_segment(&centerline);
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
        let mut parts: Vec<Part<'_>> = left
            .iter()
            .chain(right.iter())
            .map(|(vertices, point_type, side)| Part {
                vertices,
                reversed: false,
                point_type: *point_type,
                side: *side,
            })
            .collect();
        parts.push(Part {
            vertices: &centerline,
            reversed: false,
            point_type: POINT_CENTERLINE,
            side: SIDE_CENTER,
        });
        let index = push_polygon(out, info, &parts);
        polygon_of.insert(element.id, index);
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
    typed_edges(map, &polygon_of, false, out);
}

/// A lane boundary as QCNet reads it: the vertices in the lane's direction with the boundary's mark
/// type. A boundary element shared by two lanes of opposite directions is stored once, so for one of
/// them it runs backwards; it is turned round when its ends pair up better with the centerline's ends
/// reversed (robust also for U-turn lanes, where chord directions mislead). A lane without a boundary
/// relation for a side (e.g. a map sent without boundaries) contributes no points for that side.
fn boundary_part(
    boundary: Option<&MapElement>,
    centerline: &[Vertex],
    origin: [f64; 2],
    side: u8,
) -> Option<(Vec<Vertex>, u8, u8)> {
    let boundary = boundary?;
    let ElementKind::LaneBoundary { mark_type } = &boundary.kind else {
        return None;
    };
    let mut vertices = recentre(&boundary.points, origin);
    if let (Some(b0), Some(b1), Some(c0), Some(c1)) = (
        vertices.first(),
        vertices.last(),
        centerline.first(),
        centerline.last(),
    ) {
        let d = |a: &Vertex, b: &Vertex| (a[0] - b[0]).hypot(a[1] - b[1]);
        if d(b0, c1) + d(b1, c0) < d(b0, c0) + d(b1, c1) {
            vertices.reverse();
        }
    }
    Some((vertices, mark_type.index() as u8, side))
}
