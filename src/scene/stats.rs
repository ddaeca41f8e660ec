//! Realism statistics of a set of scenes (`lanet inspect --stats`): the distributions that tell a
//! synthetic world from real AV2 scenes — motion (speed, acceleration, yaw rate), how far reported
//! headings are from the direction of motion and from the lane, map geometry and vocabulary, track
//! fragmentation, and what the focal agent does in its future.
//!
//! Velocities and headings are taken as reported (they are what a model sees); the focal agent's
//! behaviour is judged from positions only, since reported headings can be wrong.

use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::fmt;

use serde::Serialize;

use super::{
    AgentCategory, AgentType, ElementClass, ElementKind, MapElement, MarkType, Point, RelationKind,
    Scene, State, CURRENT_STEP, SAMPLE_HZ,
};

/// A state is "moving" above this speed (m/s); heading disagreement is measured on moving states only.
pub const MOVING_SPEED: f64 = 1.0;
/// A heading counts as wrong when it is more than this far (degrees) from the direction of motion.
pub const WRONG_HEADING_DEG: f64 = 45.0;
/// Heading-vs-lane is measured against the nearest vehicle lane centerline within this distance (m).
const LANE_SEARCH_M: f64 = 3.0;

/// Percentiles of one quantity.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Distribution {
    pub n: usize,
    pub mean: f64,
    pub p10: f64,
    pub p50: f64,
    pub p90: f64,
    pub max: f64,
}

impl Distribution {
    /// Nearest-rank percentiles of `values` (NaN-free). Empty: all zero with `n = 0`.
    pub fn of(mut values: Vec<f64>) -> Self {
        values.retain(|v| v.is_finite());
        if values.is_empty() {
            return Distribution::default();
        }
        values.sort_by(f64::total_cmp);
        let n = values.len();
        let at = |q: f64| values[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
        Distribution {
            n,
            mean: values.iter().sum::<f64>() / n as f64,
            p10: at(0.1),
            p50: at(0.5),
            p90: at(0.9),
            max: values[n - 1],
        }
    }
}

/// What the focal agents do in their futures (judged from positions).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FocalBehaviour {
    /// Focal agents with a complete 110-step track.
    pub agents: usize,
    /// Speed at the current step (from positions, m/s).
    pub speed_now: Distribution,
    /// Distance travelled in the 6 s future (m).
    pub travelled: Distribution,
    /// Constant-velocity endpoint error after 6 s (m), velocity from the last two positions.
    pub cv_endpoint_error: Distribution,
    /// Came to a stop (< 0.5 m/s) in the future.
    pub stops: usize,
    /// Direction of motion turned by more than 30° between the current step and the end (left /
    /// right: counter-clockwise / clockwise).
    pub turns_left: usize,
    pub turns_right: usize,
    /// Ended on a lane that is a left or right neighbour of the lane it started on.
    pub lane_changes: usize,
}

/// The statistics of a set of scenes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RealismStats {
    pub scenes: usize,
    pub agents_per_scene: Distribution,
    pub agents_by_type: BTreeMap<AgentType, usize>,
    pub agents_by_category: BTreeMap<AgentCategory, usize>,
    /// Reported speed of observed vehicle states (vehicle, bus, motorcyclist), m/s.
    pub vehicle_speed: Distribution,
    /// Reported speed of observed pedestrian states, m/s.
    pub pedestrian_speed: Distribution,
    /// |Δ reported velocity| / Δt between consecutive observed vehicle states, m/s².
    pub vehicle_acceleration: Distribution,
    /// |Δ reported heading| / Δt between consecutive observed vehicle states, rad/s.
    pub vehicle_yaw_rate: Distribution,
    /// Angle between the reported heading and the reported velocity of moving states (all agents
    /// but the ego), degrees.
    pub heading_vs_velocity_deg: Distribution,
    /// Share of those states with more than [`WRONG_HEADING_DEG`].
    pub wrong_heading_share: f64,
    /// Scenes whose share of wrong headings is above 5 %.
    pub scenes_with_wrong_headings: usize,
    /// Angle between the reported heading of moving vehicle states and the nearest vehicle lane
    /// (within 3 m), folded to 0…90° (a lane may be driven either way by the data), degrees.
    pub heading_vs_lane_deg: Distribution,
    /// Lane width at each vehicle lane's midpoint (distance to its left + right boundary), m.
    pub lane_width: Distribution,
    pub lane_segments_per_scene: Distribution,
    pub polygons_per_scene: Distribution,
    pub points_per_scene: Distribution,
    pub crosswalks_per_scene: Distribution,
    /// Lane boundary elements by mark type.
    pub boundary_marks: BTreeMap<MarkType, usize>,
    /// Observed steps per track.
    pub track_length: Distribution,
    /// Share of tracks with at least one unobserved step between their first and last observed one.
    pub tracks_with_gaps_share: f64,
    /// Lengths of those gaps, steps.
    pub gap_length: Distribution,
    pub focal: FocalBehaviour,
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

fn is_vehicle(t: AgentType) -> bool {
    matches!(
        t,
        AgentType::Vehicle | AgentType::Bus | AgentType::Motorcyclist
    )
}

/// Distance from `p` to a polyline and the direction of its nearest segment.
fn nearest_on(points: &[Point], p: (f64, f64)) -> Option<(f64, f64)> {
    points
        .windows(2)
        .map(|w| {
            let (ax, ay, bx, by) = (w[0].x, w[0].y, w[1].x, w[1].y);
            let (dx, dy) = (bx - ax, by - ay);
            let len2 = dx * dx + dy * dy;
            let t = if len2 > 0.0 {
                (((p.0 - ax) * dx + (p.1 - ay) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (qx, qy) = (ax + t * dx, ay + t * dy);
            ((p.0 - qx).hypot(p.1 - qy), dy.atan2(dx))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// One scene's vehicle lanes with their boundaries.
struct Lanes<'a> {
    centerlines: Vec<&'a MapElement>,
}

impl<'a> Lanes<'a> {
    fn of(scene: &'a Scene) -> Self {
        let centerlines = scene
            .map
            .elements
            .iter()
            .filter(|e| {
                matches!(
                    e.kind,
                    ElementKind::LaneCenterline {
                        lane_type: super::LaneType::Vehicle,
                        ..
                    }
                )
            })
            .collect();
        Lanes { centerlines }
    }

    /// The nearest lane within `max` m: (lane id, distance, direction).
    fn nearest(&self, p: (f64, f64), max: f64) -> Option<(u64, f64, f64)> {
        self.centerlines
            .iter()
            .filter_map(|e| nearest_on(&e.points, p).map(|(d, dir)| (e.id, d, dir)))
            .filter(|&(_, d, _)| d <= max)
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// Collects the raw values scene by scene; [`StatsBuilder::finish`] turns them into distributions.
#[derive(Default)]
pub struct StatsBuilder {
    scenes: usize,
    agents_per_scene: Vec<f64>,
    agents_by_type: BTreeMap<AgentType, usize>,
    agents_by_category: BTreeMap<AgentCategory, usize>,
    vehicle_speed: Vec<f64>,
    pedestrian_speed: Vec<f64>,
    vehicle_acceleration: Vec<f64>,
    vehicle_yaw_rate: Vec<f64>,
    heading_vs_velocity: Vec<f64>,
    scenes_with_wrong_headings: usize,
    heading_vs_lane: Vec<f64>,
    lane_width: Vec<f64>,
    lane_segments: Vec<f64>,
    polygons: Vec<f64>,
    points: Vec<f64>,
    crosswalks: Vec<f64>,
    boundary_marks: BTreeMap<MarkType, usize>,
    track_length: Vec<f64>,
    tracks: usize,
    tracks_with_gaps: usize,
    gap_length: Vec<f64>,
    focal: FocalBehaviour,
    focal_speed: Vec<f64>,
    focal_travelled: Vec<f64>,
    focal_cv: Vec<f64>,
}

impl StatsBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn add(&mut self, scene: &Scene) {
        self.scenes += 1;
        self.agents_per_scene.push(scene.agents.len() as f64);
        let lanes = Lanes::of(scene);
        let mut wrong = (0usize, 0usize);
        for agent in &scene.agents {
            *self.agents_by_type.entry(agent.agent_type).or_insert(0) += 1;
            *self.agents_by_category.entry(agent.category).or_insert(0) += 1;
            let track: Vec<State> = agent
                .history
                .iter()
                .chain(agent.future.iter().flatten())
                .copied()
                .collect();
            self.add_track(&track);
            let vehicle = is_vehicle(agent.agent_type);
            for s in track.iter().filter(|s| s.observed) {
                let speed = s.vx.hypot(s.vy);
                if vehicle {
                    self.vehicle_speed.push(speed);
                } else if agent.agent_type == AgentType::Pedestrian {
                    self.pedestrian_speed.push(speed);
                }
                if agent.id != "AV" && speed > MOVING_SPEED {
                    let off = wrap(s.vy.atan2(s.vx) - s.heading).abs().to_degrees();
                    self.heading_vs_velocity.push(off);
                    wrong.1 += 1;
                    wrong.0 += usize::from(off > WRONG_HEADING_DEG);
                    if vehicle {
                        if let Some((_, _, dir)) = lanes.nearest((s.x, s.y), LANE_SEARCH_M) {
                            let d = wrap(s.heading - dir).abs().to_degrees();
                            self.heading_vs_lane.push(d.min(180.0 - d));
                        }
                    }
                }
            }
            // Rates from consecutive observed steps only (a gap is not a step).
            if vehicle {
                for w in track.windows(2).filter(|w| w[0].observed && w[1].observed) {
                    let (a, b) = (w[0], w[1]);
                    self.vehicle_acceleration
                        .push((b.vx - a.vx).hypot(b.vy - a.vy) * SAMPLE_HZ);
                    self.vehicle_yaw_rate
                        .push(wrap(b.heading - a.heading).abs() * SAMPLE_HZ);
                }
            }
            if agent.category == AgentCategory::Focal {
                self.add_focal(&track, &lanes, scene);
            }
        }
        if wrong.1 > 0 && wrong.0 as f64 > 0.05 * wrong.1 as f64 {
            self.scenes_with_wrong_headings += 1;
        }
        self.add_map(scene);
    }

    fn add_track(&mut self, track: &[State]) {
        let observed: Vec<usize> = (0..track.len()).filter(|&t| track[t].observed).collect();
        if observed.is_empty() {
            return;
        }
        self.tracks += 1;
        self.track_length.push(observed.len() as f64);
        let mut gaps = false;
        for w in observed.windows(2) {
            if w[1] > w[0] + 1 {
                gaps = true;
                self.gap_length.push((w[1] - w[0] - 1) as f64);
            }
        }
        self.tracks_with_gaps += usize::from(gaps);
    }

    fn add_focal(&mut self, track: &[State], lanes: &Lanes, scene: &Scene) {
        if track.len() <= CURRENT_STEP + 1 || !track.iter().all(|s| s.observed) {
            return;
        }
        self.focal.agents += 1;
        let p = |t: usize| (track[t].x, track[t].y);
        let dist = |a: (f64, f64), b: (f64, f64)| (b.0 - a.0).hypot(b.1 - a.1);
        let now = CURRENT_STEP;
        let end = track.len() - 1;
        let v_now = dist(p(now - 1), p(now)) * SAMPLE_HZ;
        self.focal_speed.push(v_now);
        let travelled: f64 = (now..end).map(|t| dist(p(t), p(t + 1))).sum();
        self.focal_travelled.push(travelled);
        let horizon = (end - now) as f64;
        let cv = (
            p(now).0 + (p(now).0 - p(now - 1).0) * horizon,
            p(now).1 + (p(now).1 - p(now - 1).1) * horizon,
        );
        self.focal_cv.push(dist(cv, p(end)));
        let min_speed = (now..end)
            .map(|t| dist(p(t), p(t + 1)) * SAMPLE_HZ)
            .fold(f64::INFINITY, f64::min);
        self.focal.stops += usize::from(min_speed < 0.5);
        // Direction of motion over 1 s windows, only where the agent moves enough to have one.
        let dir = |a: usize, b: usize| {
            let (pa, pb) = (p(a), p(b));
            (dist(pa, pb) > 1.0).then(|| (pb.1 - pa.1).atan2(pb.0 - pa.0))
        };
        if let (Some(d0), Some(d1)) = (dir(now - 10, now), dir(end - 10, end)) {
            let turn = wrap(d1 - d0);
            if turn > 30f64.to_radians() {
                self.focal.turns_left += 1;
            } else if turn < -30f64.to_radians() {
                self.focal.turns_right += 1;
            }
        }
        let (Some((l0, _, _)), Some((l1, _, _))) = (
            lanes.nearest(p(now), LANE_SEARCH_M),
            lanes.nearest(p(end), LANE_SEARCH_M),
        ) else {
            return;
        };
        // The start lane and its successors up to three hops; a change ends on a neighbour of one.
        let mut reach = vec![l0];
        for _ in 0..3 {
            let next: Vec<u64> = scene
                .map
                .relations
                .iter()
                .filter(|r| r.kind == RelationKind::Predecessor && reach.contains(&r.from))
                .map(|r| r.to)
                .filter(|id| !reach.contains(id))
                .collect();
            reach.extend(next);
        }
        let neighbour = scene.map.relations.iter().any(|r| {
            matches!(
                r.kind,
                RelationKind::LeftNeighbour | RelationKind::RightNeighbour
            ) && ((reach.contains(&r.from) && r.to == l1)
                || (reach.contains(&r.to) && r.from == l1))
        });
        self.focal.lane_changes += usize::from(neighbour && !reach.contains(&l1));
    }

    fn add_map(&mut self, scene: &Scene) {
        let map = &scene.map;
        self.lane_segments
            .push(map.count(ElementClass::LaneCenterline) as f64);
        self.polygons.push(map.elements.len() as f64);
        self.points.push(map.num_points() as f64);
        self.crosswalks
            .push(map.count(ElementClass::Crosswalk) as f64);
        for e in &map.elements {
            if let ElementKind::LaneBoundary { mark_type } = e.kind {
                *self.boundary_marks.entry(mark_type).or_insert(0) += 1;
            }
        }
        let lanes = Lanes::of(scene);
        for lane in &lanes.centerlines {
            let mid = lane.points[lane.points.len() / 2];
            let side = |kind: RelationKind| {
                map.relations
                    .iter()
                    .find(|r| r.kind == kind && r.to == lane.id)
                    .and_then(|r| map.element(r.from))
                    .and_then(|b| nearest_on(&b.points, (mid.x, mid.y)))
                    .map(|(d, _)| d)
            };
            if let (Some(l), Some(r)) = (
                side(RelationKind::LeftBoundaryOf),
                side(RelationKind::RightBoundaryOf),
            ) {
                self.lane_width.push(l + r);
            }
        }
    }

    pub fn finish(self) -> RealismStats {
        let share = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let wrong = self
            .heading_vs_velocity
            .iter()
            .filter(|&&d| d > WRONG_HEADING_DEG)
            .count();
        RealismStats {
            scenes: self.scenes,
            agents_per_scene: Distribution::of(self.agents_per_scene),
            agents_by_type: self.agents_by_type,
            agents_by_category: self.agents_by_category,
            vehicle_speed: Distribution::of(self.vehicle_speed),
            pedestrian_speed: Distribution::of(self.pedestrian_speed),
            vehicle_acceleration: Distribution::of(self.vehicle_acceleration),
            vehicle_yaw_rate: Distribution::of(self.vehicle_yaw_rate),
            wrong_heading_share: share(wrong, self.heading_vs_velocity.len()),
            heading_vs_velocity_deg: Distribution::of(self.heading_vs_velocity),
            scenes_with_wrong_headings: self.scenes_with_wrong_headings,
            heading_vs_lane_deg: Distribution::of(self.heading_vs_lane),
            lane_width: Distribution::of(self.lane_width),
            lane_segments_per_scene: Distribution::of(self.lane_segments),
            polygons_per_scene: Distribution::of(self.polygons),
            points_per_scene: Distribution::of(self.points),
            crosswalks_per_scene: Distribution::of(self.crosswalks),
            boundary_marks: self.boundary_marks,
            track_length: Distribution::of(self.track_length),
            tracks_with_gaps_share: share(self.tracks_with_gaps, self.tracks),
            gap_length: Distribution::of(self.gap_length),
            focal: FocalBehaviour {
                speed_now: Distribution::of(self.focal_speed),
                travelled: Distribution::of(self.focal_travelled),
                cv_endpoint_error: Distribution::of(self.focal_cv),
                ..self.focal
            },
        }
    }
}

impl RealismStats {
    pub fn of<'a>(scenes: impl IntoIterator<Item = &'a Scene>) -> Self {
        let mut b = StatsBuilder::new();
        for s in scenes {
            b.add(s);
        }
        b.finish()
    }
}

fn counts<K: fmt::Display>(map: &BTreeMap<K, usize>) -> String {
    let mut v: Vec<(&K, &usize)> = map.iter().collect();
    v.sort_by(|a, b| b.1.cmp(a.1));
    v.iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl fmt::Display for RealismStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} scenes", self.scenes)?;
        writeln!(
            f,
            "{:<34} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "quantity", "n", "mean", "p10", "p50", "p90", "max"
        )?;
        let rows: [(&str, &Distribution); 17] = [
            ("agents per scene", &self.agents_per_scene),
            ("vehicle speed (m/s)", &self.vehicle_speed),
            ("pedestrian speed (m/s)", &self.pedestrian_speed),
            ("vehicle acceleration (m/s²)", &self.vehicle_acceleration),
            ("vehicle yaw rate (rad/s)", &self.vehicle_yaw_rate),
            ("heading vs velocity (°)", &self.heading_vs_velocity_deg),
            ("heading vs lane (°)", &self.heading_vs_lane_deg),
            ("lane width (m)", &self.lane_width),
            ("lane segments per scene", &self.lane_segments_per_scene),
            ("polygons per scene", &self.polygons_per_scene),
            ("points per scene", &self.points_per_scene),
            ("crosswalks per scene", &self.crosswalks_per_scene),
            ("observed steps per track", &self.track_length),
            ("gap length (steps)", &self.gap_length),
            ("focal speed now (m/s)", &self.focal.speed_now),
            ("focal travelled in 6 s (m)", &self.focal.travelled),
            ("focal CV endpoint error (m)", &self.focal.cv_endpoint_error),
        ];
        for (name, d) in rows {
            writeln!(
                f,
                "{:<34} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                name, d.n, d.mean, d.p10, d.p50, d.p90, d.max
            )?;
        }
        writeln!(
            f,
            "moving states with heading > {WRONG_HEADING_DEG}° off velocity: {:.2} % ({} of {} scenes above 5 %)",
            100.0 * self.wrong_heading_share,
            self.scenes_with_wrong_headings,
            self.scenes
        )?;
        writeln!(
            f,
            "tracks with gaps: {:.2} %",
            100.0 * self.tracks_with_gaps_share
        )?;
        writeln!(f, "agent types: {}", counts(&self.agents_by_type))?;
        writeln!(f, "agent categories: {}", counts(&self.agents_by_category))?;
        writeln!(f, "boundary marks: {}", counts(&self.boundary_marks))?;
        let fb = &self.focal;
        write!(
            f,
            "focal agents: {} — stop {}, turn left {}, turn right {}, lane change {}",
            fb.agents, fb.stops, fb.turns_left, fb.turns_right, fb.lane_changes
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let d = Distribution::of((1..=10).map(f64::from).collect());
        assert_eq!((d.n, d.p10, d.p50, d.p90, d.max), (10, 1.0, 5.0, 9.0, 10.0));
        assert!((d.mean - 5.5).abs() < 1e-12);
        assert_eq!(Distribution::of(vec![]).n, 0);
    }
}
