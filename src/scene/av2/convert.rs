//! [`LogMap`] ⇄ [`Map`]: the AV2 map archive as LANet map elements (MODEL.md §10) and back.
//!
//! **Elements**, in this order:
//! 1. one `LaneCenterline` per lane segment, by lane id; id = the lane id. The centerline is the file's,
//!    or — sensor-log maps have none — derived from the boundaries ([`derive_centerline`]).
//! 2. one `LaneBoundary` per distinct (mark type, polyline), in order of first use walking the lanes by
//!    id, left side before right side. A polyline shared by several lanes (same points in the same or the
//!    reverse order, same mark type) is one element, oriented like the lane that first uses it.
//! 3. the `RoadEdge` pieces of each drivable area, areas by id, pieces in ring order ([`cut_ring`]).
//! 4. one `Crosswalk` per pedestrian crossing, by id; id = the crossing id.
//!
//! **Ids** of boundaries and road edges: `base + i`, `i` counting boundaries then road edges in the
//! order above, where `base` is the smallest power of ten above every id the archive mentions (lanes,
//! crossings, areas, and the predecessor/successor/neighbour ids, which may name lanes outside the
//! local map): e.g. 1 000 000 000 for an archive whose largest id is 453 396 058. Such ids never
//! collide with an AV2 id (so a dangling reference never lands on a boundary), read as ours at a
//! glance, and do not change when validation drops the dangling references (their ids have the same
//! number of digits as the local ones), so a scene written and read back keeps its element ids.
//!
//! **Relations**, lane by lane (by id): its predecessors (`pred → lane`, file order), successors
//! (`succ → lane`), left neighbour, right neighbour (`neighbour → lane`), then its left and right
//! boundaries (`boundary → lane`). Ids outside the map are kept; [`Scene::validate`] drops them.
//!
//! [`LogMap::from_map`] inverts all of this. For any archive whose lanes have centerlines (and whose
//! boundaries run along their lane, as AV2's do), `from_map(to_map(m)) == m`, ring starts included —
//! checked on every sample archive; `to_map(from_map(map)) == map` for any `map` built by `to_map`.
//!
//! [`Scene::validate`]: crate::scene::Scene::validate

use std::collections::{BTreeMap, HashMap};

use super::geometry::{cut_ring, derive_centerline, uncut_ring};
use super::map::{DrivableArea, LaneSegment, LogMap, PedestrianCrossing};
use super::Av2Error;
use crate::scene::{
    ElementKind, LaneType, Map, MapElement, MarkType, Point, Relation, RelationKind,
};

/// A boundary's identity for de-duplication: its mark type and its points in a canonical direction.
type BoundaryKey = (MarkType, Vec<[u64; 3]>);

fn boundary_key(mark: MarkType, points: &[Point]) -> BoundaryKey {
    let forward: Vec<[u64; 3]> = points
        .iter()
        .map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()])
        .collect();
    let mut backward = forward.clone();
    backward.reverse();
    (mark, forward.min(backward))
}

impl LogMap {
    /// The smallest power of ten greater than every id the archive mentions (see the module docs).
    fn id_base(&self) -> u64 {
        let lanes = self.lane_segments.values().flat_map(|l| {
            [l.id]
                .into_iter()
                .chain(l.predecessors.iter().copied())
                .chain(l.successors.iter().copied())
                .chain(l.left_neighbor_id)
                .chain(l.right_neighbor_id)
        });
        let max = lanes
            .chain(self.pedestrian_crossings.values().map(|c| c.id))
            .chain(self.drivable_areas.values().map(|a| a.id))
            .max()
            .unwrap_or(0);
        let mut base: u64 = 1;
        while base <= max {
            match base.checked_mul(10) {
                Some(next) => base = next,
                // Ids beyond 10¹⁹: no power of ten fits, count on from the largest id instead.
                None => return max.saturating_add(1),
            }
        }
        base
    }

    /// The archive as LANet map elements and relations; see the module docs for the rules.
    pub fn to_map(&self) -> Map {
        let base = self.id_base();
        let mut lanes: Vec<&LaneSegment> = self.lane_segments.values().collect();
        lanes.sort_by_key(|l| l.id);
        let mut areas: Vec<&DrivableArea> = self.drivable_areas.values().collect();
        areas.sort_by_key(|a| a.id);
        let mut crossings: Vec<&PedestrianCrossing> = self.pedestrian_crossings.values().collect();
        crossings.sort_by_key(|c| c.id);

        let mut elements: Vec<MapElement> = lanes
            .iter()
            .map(|lane| MapElement {
                id: lane.id,
                kind: ElementKind::LaneCenterline {
                    lane_type: lane.lane_type,
                    is_intersection: lane.is_intersection,
                },
                points: lane.centerline.clone().unwrap_or_else(|| {
                    derive_centerline(&lane.left_lane_boundary, &lane.right_lane_boundary)
                }),
            })
            .collect();

        let mut boundaries: Vec<MapElement> = Vec::new();
        let mut boundary_ids: HashMap<BoundaryKey, u64> = HashMap::new();
        let mut boundary_of = |mark: MarkType, points: &[Point]| -> u64 {
            *boundary_ids
                .entry(boundary_key(mark, points))
                .or_insert_with(|| {
                    let id = base.saturating_add(boundaries.len() as u64);
                    boundaries.push(MapElement {
                        id,
                        kind: ElementKind::LaneBoundary { mark_type: mark },
                        points: points.to_vec(),
                    });
                    id
                })
        };

        let mut relations = Vec::new();
        let relation = |from: u64, to: u64, kind: RelationKind| Relation { from, to, kind };
        for lane in &lanes {
            let left = boundary_of(lane.left_lane_mark_type, &lane.left_lane_boundary);
            let right = boundary_of(lane.right_lane_mark_type, &lane.right_lane_boundary);
            let to = lane.id;
            relations.extend(
                lane.predecessors
                    .iter()
                    .map(|&p| relation(p, to, RelationKind::Predecessor)),
            );
            relations.extend(
                lane.successors
                    .iter()
                    .map(|&s| relation(s, to, RelationKind::Successor)),
            );
            relations.extend(
                lane.left_neighbor_id
                    .map(|n| relation(n, to, RelationKind::LeftNeighbour)),
            );
            relations.extend(
                lane.right_neighbor_id
                    .map(|n| relation(n, to, RelationKind::RightNeighbour)),
            );
            relations.push(relation(left, to, RelationKind::LeftBoundaryOf));
            relations.push(relation(right, to, RelationKind::RightBoundaryOf));
        }

        let mut next_id = base.saturating_add(boundaries.len() as u64);
        elements.append(&mut boundaries);
        for area in &areas {
            for piece in cut_ring(&area.area_boundary) {
                elements.push(MapElement {
                    id: next_id,
                    kind: ElementKind::RoadEdge { area_id: area.id },
                    points: piece,
                });
                next_id = next_id.saturating_add(1);
            }
        }
        elements.extend(crossings.iter().map(|c| MapElement {
            id: c.id,
            kind: ElementKind::Crosswalk {
                edge2: c.edge2.clone(),
            },
            points: c.edge1.clone(),
        }));
        Map {
            elements,
            relations,
        }
    }

    /// The inverse of [`to_map`](Self::to_map): lanes from their centerline and their boundary
    /// relations (each boundary oriented along its lane's centerline), rings from the road-edge pieces,
    /// crossings from their elements. Relations whose target is not in the map are ignored (AV2 stores a
    /// relation with the lane it points to); those whose source is not are kept, as AV2 does.
    ///
    /// Fails when AV2 cannot express the map: a lane without a left or right boundary, two boundaries or
    /// neighbours on one side, or a lane relation that points at something other than a lane.
    pub fn from_map(map: &Map) -> Result<LogMap, Av2Error> {
        let by_id: HashMap<u64, &MapElement> = map.elements.iter().map(|e| (e.id, e)).collect();
        let mut lanes: BTreeMap<u64, LaneDraft> = BTreeMap::new();
        let mut crossings = BTreeMap::new();
        let mut rings: BTreeMap<u64, Vec<&[Point]>> = BTreeMap::new();
        for e in &map.elements {
            match &e.kind {
                ElementKind::LaneCenterline {
                    lane_type,
                    is_intersection,
                } => {
                    lanes.insert(e.id, LaneDraft::new(e, *lane_type, *is_intersection));
                }
                ElementKind::Crosswalk { edge2 } => {
                    let crossing = PedestrianCrossing {
                        id: e.id,
                        edge1: e.points.clone(),
                        edge2: edge2.clone(),
                    };
                    crossings.insert(e.id.to_string(), crossing);
                }
                ElementKind::RoadEdge { area_id } => {
                    rings.entry(*area_id).or_default().push(&e.points);
                }
                ElementKind::LaneBoundary { .. } => {}
            }
        }

        for r in &map.relations {
            let Some(target) = by_id.get(&r.to) else {
                continue;
            };
            let lane = lanes.get_mut(&r.to).ok_or_else(|| {
                Av2Error::unwritable(format!(
                    "relation {} {} → {}: element {} is a {}, not a lane",
                    r.kind,
                    r.from,
                    r.to,
                    r.to,
                    target.kind.class().as_str()
                ))
            })?;
            match r.kind {
                RelationKind::Predecessor => lane.predecessors.push(r.from),
                RelationKind::Successor => lane.successors.push(r.from),
                RelationKind::LeftNeighbour => set_once(&mut lane.left_neighbour, r)?,
                RelationKind::RightNeighbour => set_once(&mut lane.right_neighbour, r)?,
                RelationKind::LeftBoundaryOf => set_once(&mut lane.left_boundary, r)?,
                RelationKind::RightBoundaryOf => set_once(&mut lane.right_boundary, r)?,
            }
        }

        let mut lane_segments = BTreeMap::new();
        for (id, draft) in lanes {
            let segment = draft.finish(&by_id)?;
            lane_segments.insert(id.to_string(), segment);
        }
        let drivable_areas = rings
            .into_iter()
            .map(|(id, pieces)| {
                let area = DrivableArea {
                    id,
                    area_boundary: uncut_ring(pieces),
                };
                (id.to_string(), area)
            })
            .collect();
        Ok(LogMap {
            lane_segments,
            pedestrian_crossings: crossings,
            drivable_areas,
        })
    }
}

fn set_once(slot: &mut Option<u64>, r: &Relation) -> Result<(), Av2Error> {
    if let Some(previous) = slot {
        return Err(Av2Error::unwritable(format!(
            "lane {} has two {} relations (from {previous} and from {})",
            r.to, r.kind, r.from
        )));
    }
    *slot = Some(r.from);
    Ok(())
}

/// A lane segment being gathered from its element and its relations.
struct LaneDraft<'a> {
    element: &'a MapElement,
    lane_type: LaneType,
    is_intersection: bool,
    predecessors: Vec<u64>,
    successors: Vec<u64>,
    left_neighbour: Option<u64>,
    right_neighbour: Option<u64>,
    left_boundary: Option<u64>,
    right_boundary: Option<u64>,
}

impl<'a> LaneDraft<'a> {
    fn new(element: &'a MapElement, lane_type: LaneType, is_intersection: bool) -> Self {
        LaneDraft {
            element,
            lane_type,
            is_intersection,
            predecessors: Vec::new(),
            successors: Vec::new(),
            left_neighbour: None,
            right_neighbour: None,
            left_boundary: None,
            right_boundary: None,
        }
    }

    fn finish(self, by_id: &HashMap<u64, &MapElement>) -> Result<LaneSegment, Av2Error> {
        let lane = self.element.id;
        let centerline = &self.element.points;
        let boundary =
            |slot: Option<u64>, side: &str| -> Result<(Vec<Point>, MarkType), Av2Error> {
                let id = slot.ok_or_else(|| {
                    Av2Error::unwritable(format!("lane {lane} has no {side} boundary"))
                })?;
                match by_id.get(&id).map(|e| (&e.kind, &e.points)) {
                    Some((ElementKind::LaneBoundary { mark_type }, points)) => {
                        Ok((along(points, centerline), *mark_type))
                    }
                    Some((kind, _)) => Err(Av2Error::unwritable(format!(
                        "the {side} boundary {id} of lane {lane} is a {}, not a lane boundary",
                        kind.class().as_str()
                    ))),
                    None => Err(Av2Error::unwritable(format!(
                        "the {side} boundary {id} of lane {lane} is not in the map"
                    ))),
                }
            };
        let (left_lane_boundary, left_lane_mark_type) = boundary(self.left_boundary, "left")?;
        let (right_lane_boundary, right_lane_mark_type) = boundary(self.right_boundary, "right")?;
        Ok(LaneSegment {
            id: lane,
            is_intersection: self.is_intersection,
            lane_type: self.lane_type,
            centerline: Some(centerline.clone()),
            left_lane_boundary,
            right_lane_boundary,
            left_lane_mark_type,
            right_lane_mark_type,
            left_neighbor_id: self.left_neighbour,
            right_neighbor_id: self.right_neighbour,
            predecessors: self.predecessors,
            successors: self.successors,
        })
    }
}

/// `boundary` in the direction of `centerline`: reversed when its ends lie closer to the centerline's
/// opposite ends (a boundary shared with an oncoming lane is stored in that lane's direction).
fn along(boundary: &[Point], centerline: &[Point]) -> Vec<Point> {
    let d = |a: &Point, b: &Point| (b.x - a.x).hypot(b.y - a.y);
    let mut points = boundary.to_vec();
    if let (Some(b0), Some(b1), Some(c0), Some(c1)) = (
        boundary.first(),
        boundary.last(),
        centerline.first(),
        centerline.last(),
    ) {
        if d(b1, c0) + d(b0, c1) < d(b0, c0) + d(b1, c1) {
            points.reverse();
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::ElementClass;

    fn p(x: f64, y: f64) -> Point {
        Point::new(x, y)
    }

    fn lane(id: u64, y_right: f64, forward: bool) -> LaneSegment {
        // A 30 m lane between y_right and y_right + 3.5, along +x (forward) or −x.
        let (r, l) = (y_right, y_right + 3.5);
        let (mut right, mut left, mut center) = (
            vec![p(0.0, r), p(30.0, r)],
            vec![p(0.0, l), p(30.0, l)],
            vec![
                p(0.0, (r + l) / 2.0),
                p(15.0, (r + l) / 2.0),
                p(30.0, (r + l) / 2.0),
            ],
        );
        if !forward {
            // Driving towards −x, the lane's left is the −y side.
            std::mem::swap(&mut left, &mut right);
            left.reverse();
            right.reverse();
            center.reverse();
        }
        LaneSegment {
            id,
            is_intersection: false,
            lane_type: LaneType::Vehicle,
            centerline: Some(center),
            left_lane_boundary: left,
            right_lane_boundary: right,
            left_lane_mark_type: MarkType::DashedWhite,
            right_lane_mark_type: MarkType::SolidWhite,
            left_neighbor_id: None,
            right_neighbor_id: None,
            predecessors: vec![],
            successors: vec![],
        }
    }

    fn archive(lanes: Vec<LaneSegment>) -> LogMap {
        LogMap {
            lane_segments: lanes.into_iter().map(|l| (l.id.to_string(), l)).collect(),
            ..LogMap::default()
        }
    }

    fn boundary_relations(map: &Map, boundary: u64) -> Vec<(u64, RelationKind)> {
        map.relations
            .iter()
            .filter(|r| r.from == boundary)
            .map(|r| (r.to, r.kind))
            .collect()
    }

    #[test]
    fn a_boundary_shared_by_neighbours_is_one_element_related_to_both() {
        // Lane 2 is the left neighbour of lane 1: lane 1's left boundary is lane 2's right boundary.
        let mut right_lane = lane(1, 0.0, true);
        let mut left_lane = lane(2, 3.5, true);
        right_lane.left_neighbor_id = Some(2);
        left_lane.right_neighbor_id = Some(1);
        left_lane.right_lane_mark_type = MarkType::DashedWhite;
        let m = archive(vec![right_lane, left_lane]);
        let map = m.to_map();
        assert_eq!(map.count(ElementClass::LaneBoundary), 3);
        let shared = map
            .relations
            .iter()
            .find(|r| r.to == 1 && r.kind == RelationKind::LeftBoundaryOf)
            .unwrap()
            .from;
        assert_eq!(
            boundary_relations(&map, shared),
            vec![
                (1, RelationKind::LeftBoundaryOf),
                (2, RelationKind::RightBoundaryOf)
            ]
        );
        assert_eq!(LogMap::from_map(&map).unwrap(), m);

        // A different mark type on one side: two elements with the same points.
        let mut m = m;
        m.lane_segments.get_mut("2").unwrap().right_lane_mark_type = MarkType::SolidWhite;
        assert_eq!(m.to_map().count(ElementClass::LaneBoundary), 4);
    }

    #[test]
    fn a_reversed_shared_boundary_is_one_element_and_is_oriented_back_per_lane() {
        // Lane 7 drives +x on y ∈ [0, 3.5]; lane 5 drives −x on y ∈ [3.5, 7]: their left boundaries are
        // the same polyline (y = 3.5) in opposite directions, with the same mark.
        let mut a = lane(7, 0.0, true);
        let mut b = lane(5, 3.5, false);
        a.left_lane_mark_type = MarkType::DoubleSolidYellow;
        b.left_lane_mark_type = MarkType::DoubleSolidYellow;
        assert_eq!(b.left_lane_boundary, vec![p(30.0, 3.5), p(0.0, 3.5)]);
        let m = archive(vec![a, b]);
        let map = m.to_map();
        assert_eq!(map.count(ElementClass::LaneBoundary), 3);
        // Lane 5 comes first (by id), so the element runs in its direction.
        let shared = &map.elements[2];
        assert_eq!(shared.points, vec![p(30.0, 3.5), p(0.0, 3.5)]);
        assert_eq!(
            boundary_relations(&map, shared.id),
            vec![
                (5, RelationKind::LeftBoundaryOf),
                (7, RelationKind::LeftBoundaryOf)
            ]
        );
        let back = LogMap::from_map(&map).unwrap();
        assert_eq!(
            back.lane_segments["7"].left_lane_boundary,
            vec![p(0.0, 3.5), p(30.0, 3.5)]
        );
        assert_eq!(back, m);
    }

    #[test]
    fn ids_order_and_relations_follow_the_documented_scheme() {
        let mut a = lane(40, 0.0, true);
        a.predecessors = vec![977, 12];
        a.successors = vec![41];
        let mut m = archive(vec![a, lane(12, 10.0, true)]);
        m.drivable_areas.insert(
            "3".into(),
            DrivableArea {
                id: 3,
                area_boundary: vec![p(0.0, -5.0), p(30.0, -5.0), p(30.0, 20.0), p(0.0, 20.0)],
            },
        );
        m.pedestrian_crossings.insert(
            "8".into(),
            PedestrianCrossing {
                id: 8,
                edge1: vec![p(31.0, 0.0), p(31.0, 14.0)],
                edge2: vec![p(34.0, 0.0), p(34.0, 14.0)],
            },
        );
        let map = m.to_map();
        // The dangling predecessor 977 is the largest id: base 1000.
        let ids: Vec<u64> = map.elements.iter().map(|e| e.id).collect();
        let classes: Vec<ElementClass> = map.elements.iter().map(|e| e.kind.class()).collect();
        let edges = map.count(ElementClass::RoadEdge);
        assert!(edges >= 6, "110 m ring in ≤ 20 m pieces");
        let mut want_ids = vec![12, 40, 1000, 1001, 1002, 1003];
        want_ids.extend((0..edges as u64).map(|i| 1004 + i));
        want_ids.push(8);
        assert_eq!(ids, want_ids);
        assert_eq!(classes[..2], [ElementClass::LaneCenterline; 2]);
        assert_eq!(classes[2..6], [ElementClass::LaneBoundary; 4]);
        assert_eq!(*classes.last().unwrap(), ElementClass::Crosswalk);
        let rel = |from, to, kind| Relation { from, to, kind };
        use RelationKind::*;
        assert_eq!(
            map.relations,
            vec![
                rel(1000, 12, LeftBoundaryOf),
                rel(1001, 12, RightBoundaryOf),
                rel(977, 40, Predecessor),
                rel(12, 40, Predecessor),
                rel(41, 40, Successor),
                rel(1002, 40, LeftBoundaryOf),
                rel(1003, 40, RightBoundaryOf),
            ]
        );
        assert_eq!(LogMap::from_map(&map).unwrap(), m);
        assert_eq!(LogMap::from_map(&map).unwrap().to_map(), map);
    }

    #[test]
    fn maps_without_centerlines_get_the_derived_one_and_convert_back_stably() {
        let mut l = lane(1, 0.0, true);
        l.centerline = None;
        let map = archive(vec![l]).to_map();
        let center = &map.elements[0].points;
        assert_eq!(center.len(), 10);
        assert!(center.iter().all(|q| (q.y - 1.75).abs() < 1e-12));
        let back = LogMap::from_map(&map).unwrap();
        assert_eq!(back.lane_segments["1"].centerline.as_ref(), Some(center));
        assert_eq!(back.to_map(), map);
    }

    #[test]
    fn maps_that_av2_cannot_express_are_refused_with_the_reason() {
        let map = archive(vec![lane(1, 0.0, true)]).to_map();
        let mut no_left = map.clone();
        no_left
            .relations
            .retain(|r| r.kind != RelationKind::LeftBoundaryOf);
        let e = LogMap::from_map(&no_left).unwrap_err().to_string();
        assert!(e.contains("lane 1 has no left boundary"), "{e}");

        let mut twice = map.clone();
        twice.relations.push(Relation {
            from: 10,
            to: 1,
            kind: RelationKind::LeftBoundaryOf,
        });
        let e = LogMap::from_map(&twice).unwrap_err().to_string();
        assert!(e.contains("two left_boundary_of"), "{e}");

        let mut to_boundary = map;
        to_boundary.relations.push(Relation {
            from: 1,
            to: 10,
            kind: RelationKind::Successor,
        });
        let e = LogMap::from_map(&to_boundary).unwrap_err().to_string();
        assert!(e.contains("lane_boundary, not a lane"), "{e}");
    }
}
