//! The rules of the road the synthetic world promises, checked geometrically against an AV2 map:
//! a vehicle leaves a lane only across a boundary whose mark is crossable from that lane's side
//! ([`MarkType::crossable_from`]), and never leaves the drivable area. Works on any [`LogMap`] and any
//! track (real AV2 scenes included), so it is the test oracle for the generator.

use std::collections::HashMap;

use super::geom::{segments_cross, V2};
use crate::scene::av2::LogMap;
pub use crate::scene::types::Side;
use crate::scene::{AgentType, MarkType, Scene, State};

/// Grid cell size of the boundary index, m.
const CELL: f64 = 4.0;

/// One broken rule.
#[derive(Clone, Debug, PartialEq)]
pub enum Violation {
    /// Left lane `lane_id` across its `side` boundary, whose `mark` is not crossable from there.
    CrossedBoundary {
        agent_id: String,
        step: usize,
        lane_id: u64,
        side: Side,
        mark: MarkType,
    },
    /// Observed outside every drivable area.
    OffRoad { agent_id: String, step: usize },
}

struct Segment {
    a: V2,
    b: V2,
    lane_id: u64,
    side: Side,
    mark: MarkType,
}

/// Boundary segments that must not be crossed, indexed on a grid, and the drivable rings.
pub struct RuleChecker {
    segments: Vec<Segment>,
    grid: HashMap<(i64, i64), Vec<usize>>,
    rings: Vec<Ring>,
}

/// A drivable-area ring with its edges bucketed by horizontal band, so that a point-in-polygon test
/// looks only at the edges that span the point's y.
struct Ring {
    pts: Vec<V2>,
    bands: HashMap<i64, Vec<usize>>,
}

impl Ring {
    fn new(pts: Vec<V2>) -> Self {
        let mut bands: HashMap<i64, Vec<usize>> = HashMap::new();
        let n = pts.len();
        for i in 0..n {
            let (a, b) = (pts[i], pts[(i + 1) % n]);
            let lo = (a.y.min(b.y) / CELL).floor() as i64;
            let hi = (a.y.max(b.y) / CELL).floor() as i64;
            for band in lo..=hi {
                bands.entry(band).or_default().push(i);
            }
        }
        Ring { pts, bands }
    }

    /// Even-odd test over the edges of the point's band (the plain even-odd rule).
    fn contains(&self, p: V2) -> bool {
        let Some(edges) = self.bands.get(&((p.y / CELL).floor() as i64)) else {
            return false;
        };
        let n = self.pts.len();
        let mut inside = false;
        for &i in edges {
            let (a, b) = (self.pts[i], self.pts[(i + 1) % n]);
            if (a.y > p.y) != (b.y > p.y) {
                let x = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
                if p.x < x {
                    inside = !inside;
                }
            }
        }
        inside
    }
}

fn cell(p: V2) -> (i64, i64) {
    ((p.x / CELL).floor() as i64, (p.y / CELL).floor() as i64)
}

/// Agent types the rules apply to: everything that drives on lanes.
pub fn follows_lane_rules(ty: AgentType) -> bool {
    matches!(
        ty,
        AgentType::Vehicle | AgentType::Bus | AgentType::Motorcyclist | AgentType::Cyclist
    )
}

impl RuleChecker {
    pub fn new(map: &LogMap) -> Self {
        let mut segments = vec![];
        for lane in map.lane_segments.values() {
            for (side, mark, line) in [
                (
                    Side::Left,
                    lane.left_lane_mark_type,
                    &lane.left_lane_boundary,
                ),
                (
                    Side::Right,
                    lane.right_lane_mark_type,
                    &lane.right_lane_boundary,
                ),
            ] {
                if mark.crossable_from(side) {
                    continue;
                }
                for w in line.windows(2) {
                    segments.push(Segment {
                        a: V2::of(&w[0]),
                        b: V2::of(&w[1]),
                        lane_id: lane.id,
                        side,
                        mark,
                    });
                }
            }
        }
        let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for (i, s) in segments.iter().enumerate() {
            let (x0, y0) = cell(V2::new(s.a.x.min(s.b.x), s.a.y.min(s.b.y)));
            let (x1, y1) = cell(V2::new(s.a.x.max(s.b.x), s.a.y.max(s.b.y)));
            for x in x0..=x1 {
                for y in y0..=y1 {
                    grid.entry((x, y)).or_default().push(i);
                }
            }
        }
        let rings = map
            .drivable_areas
            .values()
            .map(|a| Ring::new(a.area_boundary.iter().map(V2::of).collect()))
            .collect();
        RuleChecker {
            segments,
            grid,
            rings,
        }
    }

    fn on_road(&self, p: V2) -> bool {
        self.rings.iter().any(|r| r.contains(p))
    }

    /// The non-crossable boundary (lane id, side, mark) that the move `p → q` leaves a lane across.
    fn crossing(&self, p: V2, q: V2) -> Option<(u64, Side, MarkType)> {
        let (x0, y0) = cell(V2::new(p.x.min(q.x), p.y.min(q.y)));
        let (x1, y1) = cell(V2::new(p.x.max(q.x), p.y.max(q.y)));
        for x in x0..=x1 {
            for y in y0..=y1 {
                for &i in self.grid.get(&(x, y)).into_iter().flatten() {
                    let s = &self.segments[i];
                    if !segments_cross(p, q, s.a, s.b) {
                        continue;
                    }
                    // Boundaries run along their lane: the lane lies right of its left boundary and
                    // left of its right boundary. Only moves out of the lane count here; moves into it
                    // are judged by the lane on the other side, if there is one.
                    let d = s.b - s.a;
                    let from = d.cross(p - s.a);
                    let to = d.cross(q - s.a);
                    let leaves = match s.side {
                        Side::Left => from < 0.0 && to >= 0.0,
                        Side::Right => from > 0.0 && to <= 0.0,
                    };
                    if leaves {
                        return Some((s.lane_id, s.side, s.mark));
                    }
                }
            }
        }
        None
    }

    /// Violations along one track (`states` indexed by step; unobserved steps break the path).
    pub fn check_track(&self, agent_id: &str, states: &[State]) -> Vec<Violation> {
        let mut out = vec![];
        let mut prev: Option<V2> = None;
        for (step, s) in states.iter().enumerate() {
            if !s.observed {
                prev = None;
                continue;
            }
            let q = V2::new(s.x, s.y);
            if !self.on_road(q) {
                out.push(Violation::OffRoad {
                    agent_id: agent_id.to_string(),
                    step,
                });
            }
            if let Some((lane_id, side, mark)) = prev.and_then(|p| self.crossing(p, q)) {
                out.push(Violation::CrossedBoundary {
                    agent_id: agent_id.to_string(),
                    step,
                    lane_id,
                    side,
                    mark,
                });
            }
            prev = Some(q);
        }
        out
    }

    /// Violations of every lane-bound agent of a scene over history and future.
    pub fn check_scene(&self, scene: &Scene) -> Vec<Violation> {
        let mut out = vec![];
        for a in scene
            .agents
            .iter()
            .filter(|a| follows_lane_rules(a.agent_type))
        {
            let mut states = a.history.clone();
            states.extend(a.future.iter().flatten().copied());
            out.extend(self.check_track(&a.id, &states));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::av2::{DrivableArea, LaneSegment};
    use crate::scene::{LaneType, Point};

    /// Two eastbound lanes (y ∈ [−3.5, 0] and [0, 3.5]) split by `mark`, on a 100 × 14 m road.
    fn map(mark: MarkType) -> LogMap {
        let line = |y: f64| {
            vec![
                Point::new(0.0, y),
                Point::new(50.0, y),
                Point::new(100.0, y),
            ]
        };
        let lane = |id: u64, y: f64, lm: MarkType, rm: MarkType| LaneSegment {
            id,
            is_intersection: false,
            lane_type: LaneType::Vehicle,
            centerline: Some(line(y)),
            left_lane_boundary: line(y + 1.75),
            right_lane_boundary: line(y - 1.75),
            left_lane_mark_type: lm,
            right_lane_mark_type: rm,
            left_neighbor_id: None,
            right_neighbor_id: None,
            predecessors: vec![],
            successors: vec![],
        };
        let mut m = LogMap::default();
        m.lane_segments
            .insert("1".into(), lane(1, -1.75, mark, MarkType::SolidWhite));
        m.lane_segments
            .insert("2".into(), lane(2, 1.75, MarkType::DoubleSolidYellow, mark));
        m.drivable_areas.insert(
            "9".into(),
            DrivableArea {
                id: 9,
                area_boundary: vec![
                    Point::new(0.0, -7.0),
                    Point::new(100.0, -7.0),
                    Point::new(100.0, 7.0),
                    Point::new(0.0, 7.0),
                ],
            },
        );
        m
    }

    /// Eastbound at 10 m/s from (10, y0), drifting to y1 over the 30 steps.
    fn track(y0: f64, y1: f64) -> Vec<State> {
        (0..30)
            .map(|k| State {
                x: 10.0 + k as f64,
                y: y0 + (y1 - y0) * k as f64 / 29.0,
                observed: true,
                ..State::default()
            })
            .collect()
    }

    #[test]
    fn lane_changes_are_judged_by_mark_and_side() {
        // From the right lane (1) to the left lane (2): lane 1's left boundary.
        let dashed = RuleChecker::new(&map(MarkType::DashedWhite));
        assert!(dashed.check_track("a", &track(-1.75, 1.75)).is_empty());
        let solid = RuleChecker::new(&map(MarkType::SolidWhite));
        let v = solid.check_track("a", &track(-1.75, 1.75));
        assert_eq!(v.len(), 1, "{v:?}");
        assert!(matches!(
            v[0],
            Violation::CrossedBoundary {
                lane_id: 1,
                side: Side::Left,
                mark: MarkType::SolidWhite,
                ..
            }
        ));
        // DASH_SOLID: dashed line on the left (lane 2's side), solid on the right (lane 1's side).
        let mixed = RuleChecker::new(&map(MarkType::DashSolidWhite));
        assert_eq!(mixed.check_track("a", &track(-1.75, 1.75)).len(), 1);
        assert!(mixed.check_track("a", &track(1.75, -1.75)).is_empty());
        // Staying in lane is fine; driving off the road is not; gaps break the path.
        assert!(solid.check_track("a", &track(-1.75, -1.0)).is_empty());
        let off = solid.check_track("a", &track(1.75, 9.0));
        assert!(off.iter().any(|v| matches!(v, Violation::OffRoad { .. })));
        // The banded point-in-polygon test agrees with the plain one.
        let ring = &solid.rings[0];
        for k in 0..400 {
            let p = V2::new(-10.0 + k as f64 * 0.3, -9.0 + (k % 37) as f64 * 0.5);
            assert_eq!(
                ring.contains(p),
                crate::scene::synth::geom::point_in_ring(p, &ring.pts)
            );
        }
        assert!(off.iter().any(|v| matches!(
            v,
            Violation::CrossedBoundary {
                lane_id: 2,
                side: Side::Left,
                ..
            }
        )));
        let mut gap = track(-1.75, 1.75);
        for s in &mut gap[10..20] {
            s.observed = false;
        }
        assert!(solid.check_track("a", &gap).is_empty());
    }
}
