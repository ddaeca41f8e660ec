//! Building the polygon and point arrays of [`SceneFeatures`]: the pieces both map styles share (a
//! polygon with its points, QCNet's crosswalk rule, typed relations between polygons).

use std::collections::HashMap;

use crate::scene::{Map, MapElement, Point, RelationKind};

use super::polyline::{midpoint_line, segments, Vertex};
use super::SceneFeatures;

/// QCNet polygon types.
pub const POLYGON_VEHICLE: u8 = 0;
pub const POLYGON_PEDESTRIAN: u8 = 3;
/// QCNet is_intersection codes.
pub const INTERSECTION_TRUE: u8 = 0;
pub const INTERSECTION_FALSE: u8 = 1;
pub const INTERSECTION_NONE: u8 = 2;
/// Point types beyond the 15 mark types.
pub const POINT_CROSSWALK: u8 = 15;
pub const POINT_CENTERLINE: u8 = 16;
pub const POINT_ROAD_EDGE: u8 = 17;
/// Point sides.
pub const SIDE_LEFT: u8 = 0;
pub const SIDE_RIGHT: u8 = 1;
pub const SIDE_CENTER: u8 = 2;
/// `polygon_kind` codes (`ElementClass` order).
pub const KIND_CENTERLINE: u8 = 0;
pub const KIND_BOUNDARY: u8 = 1;
pub const KIND_ROAD_EDGE: u8 = 2;
pub const KIND_CROSSWALK: u8 = 3;
/// pl2pl relation types.
pub const REL_PRED: u8 = 1;
pub const REL_SUCC: u8 = 2;
pub const REL_LEFT: u8 = 3;
pub const REL_RIGHT: u8 = 4;
pub const REL_LEFT_BOUNDARY_OF: u8 = 5;
pub const REL_RIGHT_BOUNDARY_OF: u8 = 6;

/// The attributes of one polygon.
pub struct PolygonInfo {
    pub anchor: [f64; 2],
    pub orientation: f64,
    pub polygon_type: u8,
    pub is_intersection: u8,
    pub kind: u8,
    pub element: u64,
}

/// One polyline contributing points to a polygon.
pub struct Part<'a> {
    pub vertices: &'a [Vertex],
    pub reversed: bool,
    pub point_type: u8,
    pub side: u8,
}

/// Scene points → recentred vertices (f64).
pub fn recentre(points: &[Point], origin: [f64; 2]) -> Vec<Vertex> {
    points
        .iter()
        .map(|p| [p.x - origin[0], p.y - origin[1], p.z])
        .collect()
}

/// Anchor and heading of a polyline's first segment (heading 0 for a single vertex or a zero-length
/// first segment).
pub fn first_segment(vertices: &[Vertex]) -> ([f64; 2], f64) {
    match segments(vertices, false).next() {
        Some(s) => (s.start, s.orientation),
        None => {
            let v = vertices.first().copied().unwrap_or([0.0; 3]);
            ([v[0], v[1]], 0.0)
        }
    }
}

/// Appends one polygon and its points (parts in order) to `out`; returns the polygon index.
pub fn push_polygon(out: &mut SceneFeatures, info: PolygonInfo, parts: &[Part<'_>]) -> u32 {
    let index = out.polygon_type.len() as u32;
    out.polygon_position.push(info.anchor);
    out.polygon_orientation.push(info.orientation);
    out.polygon_type.push(info.polygon_type);
    out.polygon_is_intersection.push(info.is_intersection);
    out.polygon_kind.push(info.kind);
    out.polygon_element.push(info.element);
    for part in parts {
        for s in segments(part.vertices, part.reversed) {
            out.point_position.push(s.start);
            out.point_orientation.push(s.orientation);
            out.point_magnitude.push(s.magnitude);
            out.point_type.push(part.point_type);
            out.point_side.push(part.side);
            out.point_polygon.push(index);
        }
    }
    index
}

/// A crosswalk's two directed polygons as QCNet builds them (MODEL.md §1.2), returned as
/// (forward, reversed) so a caller can lay out `[… | forward (C) | reversed (C)]`.
pub struct Crosswalk {
    pub id: u64,
    pub start: Vertex,
    pub end: Vertex,
    pub left: Vec<Vertex>,
    pub right: Vec<Vertex>,
    pub centerline: Vec<Vertex>,
}

impl Crosswalk {
    pub fn new(id: u64, edge1: &[Point], edge2: &[Point], origin: [f64; 2]) -> Crosswalk {
        let e1 = recentre(edge1, origin);
        let e2 = recentre(edge2, origin);
        let mid = |a: Vertex, b: Vertex| {
            [
                (a[0] + b[0]) / 2.0,
                (a[1] + b[1]) / 2.0,
                (a[2] + b[2]) / 2.0,
            ]
        };
        let zero = [0.0; 3];
        let first = |v: &[Vertex]| v.first().copied().unwrap_or(zero);
        let last = |v: &[Vertex]| v.last().copied().unwrap_or(zero);
        let start = mid(first(&e1), first(&e2));
        let end = mid(last(&e1), last(&e2));
        // edge1 is the left boundary iff its midpoint lies strictly left of start → end.
        let m1 = mid(first(&e1), last(&e1));
        let cross =
            (end[0] - start[0]) * (m1[1] - start[1]) - (m1[0] - start[0]) * (end[1] - start[1]);
        let (left, right) = if cross > 0.0 { (e1, e2) } else { (e2, e1) };
        // ⌈|end − start| / 2 m⌉ + 1 vertices; the reference measures this length in 3-D.
        let length = ((end[0] - start[0]).powi(2)
            + (end[1] - start[1]).powi(2)
            + (end[2] - start[2]).powi(2))
        .sqrt();
        let n = (length / 2.0).ceil() as usize + 1;
        let centerline = midpoint_line(&left, &right, n);
        Crosswalk {
            id,
            start,
            end,
            left,
            right,
            centerline,
        }
    }

    fn heading(from: Vertex, to: Vertex) -> f64 {
        (to[1] - from[1]).atan2(to[0] - from[0])
    }

    pub fn push_forward(&self, out: &mut SceneFeatures) -> u32 {
        let info = PolygonInfo {
            anchor: [self.start[0], self.start[1]],
            orientation: Self::heading(self.start, self.end),
            polygon_type: POLYGON_PEDESTRIAN,
            is_intersection: INTERSECTION_NONE,
            kind: KIND_CROSSWALK,
            element: self.id,
        };
        let parts = [
            Part {
                vertices: &self.left,
                reversed: false,
                point_type: POINT_CROSSWALK,
                side: SIDE_LEFT,
            },
            Part {
                vertices: &self.right,
                reversed: false,
                point_type: POINT_CROSSWALK,
                side: SIDE_RIGHT,
            },
            Part {
                vertices: &self.centerline,
                reversed: false,
                point_type: POINT_CENTERLINE,
                side: SIDE_CENTER,
            },
        ];
        push_polygon(out, info, &parts)
    }

    /// The reversed direction: the right boundary walked backwards becomes the left one, and so on.
    pub fn push_reversed(&self, out: &mut SceneFeatures) -> u32 {
        let info = PolygonInfo {
            anchor: [self.end[0], self.end[1]],
            orientation: Self::heading(self.end, self.start),
            polygon_type: POLYGON_PEDESTRIAN,
            is_intersection: INTERSECTION_NONE,
            kind: KIND_CROSSWALK,
            element: self.id,
        };
        let parts = [
            Part {
                vertices: &self.right,
                reversed: true,
                point_type: POINT_CROSSWALK,
                side: SIDE_LEFT,
            },
            Part {
                vertices: &self.left,
                reversed: true,
                point_type: POINT_CROSSWALK,
                side: SIDE_RIGHT,
            },
            Part {
                vertices: &self.centerline,
                reversed: true,
                point_type: POINT_CENTERLINE,
                side: SIDE_CENTER,
            },
        ];
        push_polygon(out, info, &parts)
    }
}

/// The relation type a scene relation becomes on a pl2pl edge, if the style keeps it.
pub fn relation_type(kind: RelationKind, with_boundaries: bool) -> Option<u8> {
    match kind {
        RelationKind::Predecessor => Some(REL_PRED),
        RelationKind::Successor => Some(REL_SUCC),
        RelationKind::LeftNeighbour => Some(REL_LEFT),
        RelationKind::RightNeighbour => Some(REL_RIGHT),
        RelationKind::LeftBoundaryOf => with_boundaries.then_some(REL_LEFT_BOUNDARY_OF),
        RelationKind::RightBoundaryOf => with_boundaries.then_some(REL_RIGHT_BOUNDARY_OF),
    }
}

/// Typed pl2pl edges from the map's relations. "`from` is the kind of `to`" becomes the edge
/// from → to (QCNet's direction: a lane's predecessor sends to the lane with type PRED). `polygon_of`
/// maps element ids to polygon indices; relations whose ends are not polygons are skipped, as are
/// lane relations that do not join two centerlines and boundary relations that do not join a
/// boundary to a centerline. Order, as the reference emits them: by destination polygon, then by type
/// (PRED, SUCC, LEFT, RIGHT, boundaries), then in the map's relation order.
pub fn typed_edges(
    map: &Map,
    polygon_of: &HashMap<u64, u32>,
    with_boundaries: bool,
    out: &mut SceneFeatures,
) {
    let mut edges: Vec<(u32, u8, u32)> = Vec::new();
    for r in &map.relations {
        let Some(kind) = relation_type(r.kind, with_boundaries) else {
            continue;
        };
        let (Some(&src), Some(&dst)) = (polygon_of.get(&r.from), polygon_of.get(&r.to)) else {
            continue;
        };
        let src_kind = out.polygon_kind[src as usize];
        let dst_kind = out.polygon_kind[dst as usize];
        let fits = match kind {
            REL_LEFT_BOUNDARY_OF | REL_RIGHT_BOUNDARY_OF => {
                src_kind == KIND_BOUNDARY && dst_kind == KIND_CENTERLINE
            }
            _ => src_kind == KIND_CENTERLINE && dst_kind == KIND_CENTERLINE,
        };
        if fits {
            edges.push((dst, kind, src));
        }
    }
    // Stable: equal (dst, type) keep the relation order.
    edges.sort_by_key(|&(dst, kind, _)| (dst, kind));
    for (dst, kind, src) in edges {
        out.pl2pl_edges.push([src, dst]);
        out.pl2pl_type.push(kind);
    }
}

/// Boundary lookups from the `LeftBoundaryOf` / `RightBoundaryOf` relations: lane id → (left, right)
/// boundary elements (the first relation of each side wins).
pub fn lane_boundaries(map: &Map) -> HashMap<u64, (Option<&MapElement>, Option<&MapElement>)> {
    let by_id: HashMap<u64, &MapElement> = map.elements.iter().map(|e| (e.id, e)).collect();
    let mut out: HashMap<u64, (Option<&MapElement>, Option<&MapElement>)> = HashMap::new();
    for r in &map.relations {
        let slot = match r.kind {
            RelationKind::LeftBoundaryOf => 0,
            RelationKind::RightBoundaryOf => 1,
            _ => continue,
        };
        let Some(&b) = by_id.get(&r.from) else {
            continue;
        };
        let entry = out.entry(r.to).or_default();
        let side = if slot == 0 {
            &mut entry.0
        } else {
            &mut entry.1
        };
        if side.is_none() {
            *side = Some(b);
        }
    }
    out
}
