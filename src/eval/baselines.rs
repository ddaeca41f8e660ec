//! Baselines computed by the same evaluation code as the model: constant velocity, and lane following
//! (follow the lane the agent is on, through every successor branch, at its current speed).

use std::collections::HashMap;

use crate::forecast::{Forecast, Mode};
use crate::scene::{Agent, ElementKind, Map, RelationKind, State, FUTURE_STEPS, SAMPLE_HZ};

/// The last observed history state (the current one when observed).
fn last_observed(agent: &Agent) -> Option<&State> {
    agent.history.iter().rev().find(|s| s.observed)
}

/// Straight on at the velocity of the last observed state, steps 1..=60 after the current step.
/// An agent never observed gets `None`.
pub fn constant_velocity(agent: &Agent) -> Option<Forecast> {
    let s = last_observed(agent)?;
    let dt = 1.0 / SAMPLE_HZ;
    let trajectory = (1..=FUTURE_STEPS)
        .map(|t| [s.x + s.vx * dt * t as f64, s.y + s.vy * dt * t as f64])
        .collect();
    Some(Forecast {
        agent_id: agent.id.clone(),
        modes: vec![Mode::new(1.0, trajectory)],
    })
}

/// How far from a centerline (m) and how far off its direction (rad) an agent may be to follow it.
const MAX_LANE_DISTANCE_M: f64 = 3.5;
const MAX_LANE_HEADING_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// Lane following with up to `k` modes: the agent is snapped to the nearest centerline that runs in its
/// direction; each mode follows one successor branch at the current speed (branches beyond `k` are cut,
/// and with fewer branches than `k` the extra modes repeat the branches at 0.7 × and 1.3 × the speed, so
/// braking and accelerating are covered). Modes are equally likely. Agents off every lane fall back to
/// constant velocity.
pub fn lane_following(agent: &Agent, map: &Map, k: usize) -> Option<Forecast> {
    let s = last_observed(agent)?;
    let lanes = LaneGraph::new(map);
    let Some((lane, offset)) = lanes.snap([s.x, s.y], s.heading) else {
        return constant_velocity(agent);
    };
    let speed = s.vx.hypot(s.vy);
    let horizon = speed * 1.3 * FUTURE_STEPS as f64 / SAMPLE_HZ + 1.0;
    let mut paths = Vec::new();
    lanes.branches(
        lane,
        horizon + offset,
        &mut vec![lane],
        &mut paths,
        k.max(1),
    );
    let speeds = [1.0, 0.7, 1.3];
    let mut trajectories = Vec::new();
    'fill: for factor in speeds {
        for path in &paths {
            if trajectories.len() == k.max(1) {
                break 'fill;
            }
            let polyline = lanes.concat(path);
            let dt = 1.0 / SAMPLE_HZ;
            trajectories.push(
                (1..=FUTURE_STEPS)
                    .map(|t| point_at(&polyline, offset + factor * speed * dt * t as f64))
                    .collect(),
            );
        }
    }
    let n = trajectories.len();
    Some(Forecast {
        agent_id: agent.id.clone(),
        modes: trajectories
            .into_iter()
            .map(|t| Mode::new(1.0 / n as f64, t))
            .collect(),
    })
}

/// The centerlines of a map and which lane follows which.
struct LaneGraph<'a> {
    centerlines: HashMap<u64, &'a [crate::scene::Point]>,
    successors: HashMap<u64, Vec<u64>>,
}

impl<'a> LaneGraph<'a> {
    fn new(map: &'a Map) -> Self {
        let centerlines: HashMap<u64, &[crate::scene::Point]> = map
            .elements
            .iter()
            .filter(|e| matches!(e.kind, ElementKind::LaneCenterline { .. }))
            .map(|e| (e.id, e.points.as_slice()))
            .collect();
        let mut successors: HashMap<u64, Vec<u64>> = HashMap::new();
        for r in &map.relations {
            // "from is the successor of to" and "from is the predecessor of to" both say which lane
            // follows which; AV2 archives list either or both.
            let (before, after) = match r.kind {
                RelationKind::Successor => (r.to, r.from),
                RelationKind::Predecessor => (r.from, r.to),
                _ => continue,
            };
            if centerlines.contains_key(&before) && centerlines.contains_key(&after) {
                let next = successors.entry(before).or_default();
                if !next.contains(&after) {
                    next.push(after);
                }
            }
        }
        for next in successors.values_mut() {
            next.sort_unstable();
        }
        LaneGraph {
            centerlines,
            successors,
        }
    }

    /// The lane nearest to `p` among those within reach and running along `heading`, with the arc
    /// length of the projection of `p` on it. Ties go to the smaller lane id (deterministic).
    fn snap(&self, p: [f64; 2], heading: f64) -> Option<(u64, f64)> {
        let mut best: Option<(f64, u64, f64)> = None;
        for (&id, points) in &self.centerlines {
            let mut along = 0.0;
            for w in points.windows(2) {
                let (a, b) = ([w[0].x, w[0].y], [w[1].x, w[1].y]);
                let d = [b[0] - a[0], b[1] - a[1]];
                let len = d[0].hypot(d[1]);
                if len < 1e-9 {
                    continue;
                }
                let u =
                    (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / (len * len)).clamp(0.0, 1.0);
                let q = [a[0] + u * d[0], a[1] + u * d[1]];
                let dist = (p[0] - q[0]).hypot(p[1] - q[1]);
                let dh = wrap(d[1].atan2(d[0]) - heading).abs();
                let better = best.is_none_or(|(bd, bid, _)| dist < bd || (dist == bd && id < bid));
                if dist <= MAX_LANE_DISTANCE_M && dh <= MAX_LANE_HEADING_RAD && better {
                    best = Some((dist, id, along + u * len));
                }
                along += len;
            }
        }
        best.map(|(_, id, s)| (id, s))
    }

    /// Depth-first enumeration of successor paths until they are `remaining` metres long.
    fn branches(
        &self,
        lane: u64,
        remaining: f64,
        path: &mut Vec<u64>,
        out: &mut Vec<Vec<u64>>,
        k: usize,
    ) {
        if out.len() >= k {
            return;
        }
        let length = polyline_length(self.centerlines[&lane]);
        let next = self.successors.get(&lane).map(Vec::as_slice).unwrap_or(&[]);
        let next: Vec<u64> = next.iter().copied().filter(|n| !path.contains(n)).collect();
        if remaining <= length || next.is_empty() {
            out.push(path.clone());
            return;
        }
        for n in next {
            path.push(n);
            self.branches(n, remaining - length, path, out, k);
            path.pop();
        }
    }

    fn concat(&self, path: &[u64]) -> Vec<[f64; 2]> {
        let mut out: Vec<[f64; 2]> = Vec::new();
        for id in path {
            for p in self.centerlines[id] {
                let q = [p.x, p.y];
                if out
                    .last()
                    .is_none_or(|l| (l[0] - q[0]).hypot(l[1] - q[1]) > 1e-9)
                {
                    out.push(q);
                }
            }
        }
        out
    }
}

fn polyline_length(points: &[crate::scene::Point]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y))
        .sum()
}

fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// The point at arc length `s` along a polyline, extrapolated along the last segment beyond its end.
fn point_at(polyline: &[[f64; 2]], s: f64) -> [f64; 2] {
    let mut left = s.max(0.0);
    for w in polyline.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        if left <= len || len <= 0.0 {
            let u = if len > 0.0 { left / len } else { 0.0 };
            return [
                w[0][0] + u * (w[1][0] - w[0][0]),
                w[0][1] + u * (w[1][1] - w[0][1]),
            ];
        }
        left -= len;
    }
    match polyline {
        [.., a, b] => {
            let len = (b[0] - a[0]).hypot(b[1] - a[1]).max(1e-9);
            [
                b[0] + left * (b[0] - a[0]) / len,
                b[1] + left * (b[1] - a[1]) / len,
            ]
        }
        [a] => *a,
        [] => [0.0, 0.0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{
        AgentCategory, AgentType, LaneType, MapElement, Point, Relation, HISTORY_STEPS,
    };

    fn agent(x: f64, y: f64, heading: f64, speed: f64) -> Agent {
        let s = State {
            x,
            y,
            heading,
            vx: speed * heading.cos(),
            vy: speed * heading.sin(),
            observed: true,
        };
        Agent {
            id: "a".into(),
            agent_type: AgentType::Vehicle,
            category: AgentCategory::Focal,
            history: vec![s; HISTORY_STEPS],
            future: None,
        }
    }

    fn lane(id: u64, points: &[(f64, f64)]) -> MapElement {
        MapElement {
            id,
            kind: ElementKind::LaneCenterline {
                lane_type: LaneType::Vehicle,
                is_intersection: false,
            },
            points: points.iter().map(|&(x, y)| Point::new(x, y)).collect(),
        }
    }

    #[test]
    fn constant_velocity_moves_straight() {
        let f = constant_velocity(&agent(1.0, 2.0, 0.0, 10.0)).unwrap();
        assert_eq!(f.modes.len(), 1);
        let end = f.modes[0].positions[FUTURE_STEPS - 1];
        assert!((end[0] - 61.0).abs() < 1e-9 && (end[1] - 2.0).abs() < 1e-9);
    }

    #[test]
    fn lane_following_takes_every_branch() {
        // Lane 1 runs east to x = 20, then splits: lane 2 goes on east, lane 3 turns north.
        let map = Map {
            elements: vec![
                lane(1, &[(0.0, 0.0), (20.0, 0.0)]),
                lane(2, &[(20.0, 0.0), (100.0, 0.0)]),
                lane(3, &[(20.0, 0.0), (20.0, 80.0)]),
            ],
            relations: vec![
                Relation {
                    from: 2,
                    to: 1,
                    kind: RelationKind::Successor,
                },
                Relation {
                    from: 1,
                    to: 3,
                    kind: RelationKind::Predecessor,
                },
            ],
        };
        let f = lane_following(&agent(5.0, 0.5, 0.05, 5.0), &map, 6).unwrap();
        assert_eq!(f.modes.len(), 6);
        assert!((f.probabilities().sum::<f64>() - 1.0).abs() < 1e-12);
        // 6 s at 5 m/s from x = 5 along the lane: 35 m of arc, i.e. 15 m past the split.
        let ends: Vec<[f64; 2]> = f
            .modes
            .iter()
            .map(|m| m.positions[FUTURE_STEPS - 1])
            .collect();
        assert!(ends
            .iter()
            .any(|e| (e[0] - 35.0).abs() < 1e-6 && e[1].abs() < 1e-6));
        assert!(ends
            .iter()
            .any(|e| (e[0] - 20.0).abs() < 1e-6 && (e[1] - 15.0).abs() < 1e-6));
        // An agent heading the wrong way is off every lane: constant velocity.
        let f = lane_following(&agent(5.0, 0.5, 3.1, 5.0), &map, 6).unwrap();
        assert_eq!(f.modes.len(), 1);
    }
}
