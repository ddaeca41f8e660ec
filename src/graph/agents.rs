//! The agent half of QCNet's preprocessing (MODEL.md §1.1) and the choice of the scene origin.

use crate::scene::{AgentCategory, Scene, State, CURRENT_STEP, HISTORY_STEPS, TOTAL_STEPS};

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
pub fn fill_agents(scene: &Scene, out: &mut SceneFeatures) {
    let [ox, oy] = out.origin;
    // Without any future the scene is a test-split (or serving) scene: QCNet then predicts the whole
    // future of every current-valid, scored or focal agent.
    let test_split = !scene.has_future();
    let unobserved = State::default();
    for agent in &scene.agents {
        if !agent.history.iter().any(|s| s.observed) {
            continue;
        }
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
