//! The agent half of QCNet's preprocessing (MODEL.md §1.1) and the choice of the scene origin.

use crate::scene::{Agent, AgentCategory, Scene, State, CURRENT_STEP, HISTORY_STEPS, TOTAL_STEPS};

use super::geometry::wrap_angle_f64;
use super::SceneFeatures;

/// The point every feature is measured from, in the global frame (f64): the first point of the first
/// map element; for a scene without a map, the focal agent's current position, else the mean of the
/// current positions, else of every observed history state, else (0, 0).
///
/// The map comes first so that the map's features — and so its encoding — depend on the map alone: a
/// map encoding cached on one tick is then bit-identical to a fresh one on the next, although the
/// agents have moved (DESIGN invariant 5). Maps are local (a few hundred metres), so features relative to any
/// of their points keep sub-millimetre precision in f32. No rule here depends on agent
/// order (a mean's rounding would), so reordering agents leaves every feature bit-identical.
pub fn scene_origin(scene: &Scene) -> [f64; 2] {
    if let Some(p) = scene.map.elements.first().and_then(|e| e.points.first()) {
        return [p.x, p.y];
    }
    if let Some(s) = scene.focal().and_then(|a| a.current()) {
        return [s.x, s.y];
    }
    let current = scene.agents.iter().filter_map(|a| a.current());
    if let Some(m) = mean(current.map(|s| [s.x, s.y])) {
        return m;
    }
    let history = scene
        .agents
        .iter()
        .flat_map(|a| a.history.iter().filter(|s| s.observed));
    mean(history.map(|s| [s.x, s.y])).unwrap_or([0.0, 0.0])
}

fn mean(points: impl Iterator<Item = [f64; 2]>) -> Option<[f64; 2]> {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for [x, y] in points {
        sx += x;
        sy += y;
        n += 1;
    }
    (n > 0).then(|| [sx / n as f64, sy / n as f64])
}

/// Fills the agent arrays of `out` (whose `origin` is set). Agents are the scene's agents observed at
/// least once in the history, in scene order (the AV2 reader keeps file order, which is QCNet's
/// "order of first appearance").
/// Whether `agent` gets a feature row: the agents observed at least once do, in scene order.
pub fn has_features(agent: &Agent) -> bool {
    agent.history.iter().any(|s| s.observed)
}

pub fn fill_agents(scene: &Scene, out: &mut SceneFeatures) {
    let [ox, oy] = out.origin;
    // Without any future the scene is a test-split (or serving) scene: QCNet then predicts the whole
    // future of every current-valid, scored or focal agent.
    let test_split = !scene.has_future();
    let unobserved = State::default();
    for agent in scene.agents.iter().filter(|a| has_features(a)) {
        out.agent_ids.push(agent.id.clone());
        out.agent_type.push(agent.agent_type.index() as u8);
        out.agent_category.push(agent.category.index() as u8);
        let base = out.agent_observed.len();
        for t in 0..TOTAL_STEPS {
            let state = if t < HISTORY_STEPS {
                agent.history.get(t)
            } else {
                agent.future.as_ref().and_then(|f| f.get(t - HISTORY_STEPS))
            }
            .unwrap_or(&unobserved);
            let observed = state.observed;
            out.agent_observed.push(observed);
            if observed {
                out.agent_position.push([state.x - ox, state.y - oy]);
                out.agent_heading.push(state.heading);
                out.agent_velocity.push([state.vx as f32, state.vy as f32]);
            } else {
                out.agent_position.push([0.0, 0.0]);
                out.agent_heading.push(0.0);
                out.agent_velocity.push([0.0, 0.0]);
            }
        }
        let observed = &out.agent_observed[base..];
        let current_valid = observed[CURRENT_STEP];
        let predict_all = test_split
            && (current_valid
                || agent.category == AgentCategory::Scored
                || agent.category == AgentCategory::Focal);
        for t in 0..TOTAL_STEPS {
            // QCNet's vector rule: a history step is a valid node iff it and the step before it are
            // observed (a motion vector exists); future steps keep the raw flag.
            let valid = if t == 0 {
                false
            } else if t < HISTORY_STEPS {
                observed[t] && observed[t - 1]
            } else {
                observed[t]
            };
            let predict = t >= HISTORY_STEPS && (predict_all || (current_valid && observed[t]));
            out.agent_valid.push(valid);
            out.agent_predict.push(predict);
        }
    }
}

/// Headings a tracker got wrong, replaced by the direction of motion (MODEL.md §1.3).
///
/// Real trackers report headings that are stale or zero for a whole track while the agent drives
/// elsewhere (about 3 % of the moving states of real AV2 scenes are more than 45° off their
/// velocity, and some tracks all of them). Every feature and the agent's forecast frame are
/// measured from its heading, so a model that trusts such a heading forecasts along it. The
/// velocity of a moving state is the better witness: where the two disagree by more than
/// `max_angle_deg` at a speed of at least `min_speed`, the heading becomes the velocity's direction;
/// and once a track has been caught so, its slower states take the direction it last moved in
/// instead of the heading it reports. Depends only on each agent's own states, so it commutes with
/// rotating the scene and reordering agents.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadingRepair {
    /// Below this speed (m/s) a velocity's direction is noise, and a heading is kept.
    pub min_speed: f32,
    /// The largest disagreement between heading and velocity direction that is believed (degrees).
    pub max_angle_deg: f32,
}

impl Default for HeadingRepair {
    fn default() -> Self {
        HeadingRepair {
            min_speed: 1.0,
            max_angle_deg: 45.0,
        }
    }
}

impl HeadingRepair {
    /// Repairs `f`'s observed agent headings in place; returns how many states it changed.
    pub fn apply(&self, f: &mut SceneFeatures) -> usize {
        let max_angle = (self.max_angle_deg as f64).to_radians();
        let min_speed = self.min_speed as f64;
        let mut changed = 0;
        for a in 0..f.num_agents() {
            let mut caught = false;
            let mut last_motion: Option<f64> = None;
            for k in a * TOTAL_STEPS..(a + 1) * TOTAL_STEPS {
                if !f.agent_observed[k] {
                    continue;
                }
                let [vx, vy] = f.agent_velocity[k].map(f64::from);
                let heading = f.agent_heading[k];
                let repaired = if vx.hypot(vy) >= min_speed {
                    let motion = vy.atan2(vx);
                    let off = wrap_angle_f64(heading - motion).abs() > max_angle;
                    caught |= off;
                    last_motion = Some(if off { motion } else { heading });
                    off.then_some(motion)
                } else if caught {
                    last_motion
                } else {
                    None
                };
                if let Some(h) = repaired {
                    if h != heading {
                        f.agent_heading[k] = h;
                        changed += 1;
                    }
                }
            }
        }
        changed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One agent over every step: observed, heading `h`, velocity `v`, at the given steps.
    fn features(states: &[(usize, f64, [f32; 2])]) -> SceneFeatures {
        let mut f = SceneFeatures::default();
        f.agent_ids.push("a".into());
        f.agent_type.push(0);
        f.agent_category.push(0);
        f.agent_observed = vec![false; TOTAL_STEPS];
        f.agent_heading = vec![0.0; TOTAL_STEPS];
        f.agent_velocity = vec![[0.0; 2]; TOTAL_STEPS];
        f.agent_position = vec![[0.0; 2]; TOTAL_STEPS];
        for &(t, h, v) in states {
            f.agent_observed[t] = true;
            f.agent_heading[t] = h;
            f.agent_velocity[t] = v;
        }
        f
    }

    #[test]
    fn a_heading_against_the_motion_follows_the_motion() {
        let south_west = [-3.7f32, -4.4];
        let motion = (-4.4f64).atan2(-3.7);
        // Steps 10, 11: driving with a stale zero heading; 12: stopped; 13: a trustworthy state.
        let mut f = features(&[
            (10, 0.0, south_west),
            (11, 0.0, south_west),
            (12, 0.0, [0.1, 0.0]),
            (13, 1.0, [5.0 * 1f32.cos(), 5.0 * 1f32.sin()]),
        ]);
        let changed = HeadingRepair::default().apply(&mut f);
        assert_eq!(changed, 3);
        assert!((f.agent_heading[10] - motion).abs() < 1e-6);
        assert!((f.agent_heading[11] - motion).abs() < 1e-6);
        // Standing still, a caught track keeps the direction it last moved in.
        assert!((f.agent_heading[12] - motion).abs() < 1e-6);
        assert_eq!(f.agent_heading[13], 1.0);
    }

    #[test]
    fn headings_that_agree_or_stand_still_are_kept() {
        let mut f = features(&[
            // 40° off at speed: believed.
            (3, 40f64.to_radians(), [2.0, 0.0]),
            // 90° off but slower than min_speed: believed (velocity direction is noise there).
            (4, 1.5, [0.5, 0.0]),
            // Across the ±π cut: heading −179°, motion +179° are 2° apart.
            (5, -179f64.to_radians(), [-3.0, 0.05]),
        ]);
        let before = f.agent_heading.clone();
        assert_eq!(HeadingRepair::default().apply(&mut f), 0);
        assert_eq!(f.agent_heading, before);
        // Unobserved steps are never touched.
        let mut g = features(&[]);
        g.agent_velocity[7] = [5.0, 0.0];
        g.agent_heading[7] = 2.0;
        assert_eq!(HeadingRepair::default().apply(&mut g), 0);
    }
}
