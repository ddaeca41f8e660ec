//! What a correct answer looks like: every check the load test makes on a response it receives.

use crate::serve::pb;

/// The shape every forecast must have (from the server's `GetModelInfo`).
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub modes: usize,
    pub horizon: usize,
}

/// Mode probabilities must sum to 1 within this (they travel as f32 softmax outputs widened to f64).
const PROBABILITY_TOLERANCE: f64 = 1e-3;

/// Checks a successful response to request `request_id`, which asked for `expected` (in order).
/// Returns the number of agents forecast, or what is wrong with it.
pub fn response(
    r: &pb::SceneResponse,
    request_id: &str,
    expected: &[String],
    shape: Shape,
) -> Result<usize, String> {
    if r.request_id != request_id {
        return Err(format!(
            "request_id {:?} answers request {request_id:?}",
            r.request_id
        ));
    }
    if r.agents.len() != expected.len() {
        return Err(format!(
            "{} forecasts for {} requested agents",
            r.agents.len(),
            expected.len()
        ));
    }
    for (i, (forecast, id)) in r.agents.iter().zip(expected).enumerate() {
        if &forecast.agent_id != id {
            return Err(format!(
                "agents[{i}] is agent {:?}, expected {id:?}",
                forecast.agent_id
            ));
        }
        trajectories(forecast, shape).map_err(|e| format!("agents[{i}] ({id}): {e}"))?;
    }
    Ok(r.agents.len())
}

fn trajectories(forecast: &pb::AgentForecast, shape: Shape) -> Result<(), String> {
    if forecast.trajectories.len() != shape.modes {
        return Err(format!(
            "{} trajectories, expected K = {}",
            forecast.trajectories.len(),
            shape.modes
        ));
    }
    let mut total = 0.0;
    for (k, m) in forecast.trajectories.iter().enumerate() {
        let at = |field: &str| format!("trajectories[{k}].{field}");
        if !(m.probability.is_finite()
            && (0.0..=1.0 + PROBABILITY_TOLERANCE).contains(&m.probability))
        {
            return Err(format!(
                "{}: {} is not a probability",
                at("probability"),
                m.probability
            ));
        }
        total += m.probability;
        for (name, values) in [("x", &m.x), ("y", &m.y), ("heading", &m.heading)] {
            if values.len() != shape.horizon {
                return Err(format!(
                    "{}: {} steps, expected {}",
                    at(name),
                    values.len(),
                    shape.horizon
                ));
            }
            finite(values).map_err(|e| format!("{}{e}", at(name)))?;
        }
        // Scales are optional (`include_scales`), but when sent they cover every step.
        for (name, values) in [
            ("scale_forward", &m.scale_forward),
            ("scale_left", &m.scale_left),
        ] {
            if !values.is_empty() && values.len() != shape.horizon {
                return Err(format!(
                    "{}: {} steps, expected 0 or {}",
                    at(name),
                    values.len(),
                    shape.horizon
                ));
            }
            finite(values).map_err(|e| format!("{}{e}", at(name)))?;
        }
    }
    if (total - 1.0).abs() > PROBABILITY_TOLERANCE {
        return Err(format!("mode probabilities sum to {total}, not 1"));
    }
    Ok(())
}

fn finite(values: &[f64]) -> Result<(), String> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(format!("[{i}]: {} is not finite", values[i])),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: Shape = Shape {
        modes: 2,
        horizon: 3,
    };

    fn good() -> pb::SceneResponse {
        let mode = |p: f64| pb::Trajectory {
            probability: p,
            x: vec![1.0, 2.0, 3.0],
            y: vec![0.0; 3],
            heading: vec![0.0; 3],
            ..pb::Trajectory::default()
        };
        pb::SceneResponse {
            request_id: "r1".into(),
            agents: vec![pb::AgentForecast {
                agent_id: "a".into(),
                trajectories: vec![mode(0.7), mode(0.3)],
            }],
            ..pb::SceneResponse::default()
        }
    }

    fn check(r: &pb::SceneResponse) -> Result<usize, String> {
        response(r, "r1", &["a".to_string()], SHAPE)
    }

    #[test]
    fn a_well_formed_response_passes_and_every_defect_is_named() {
        assert_eq!(check(&good()), Ok(1));
        type Breaks = fn(&mut pb::SceneResponse);
        let broken: [(&str, Breaks); 8] = [
            ("answers request", |r| r.request_id = "r2".into()),
            ("0 forecasts for 1", |r| r.agents.clear()),
            ("is agent \"b\"", |r| r.agents[0].agent_id = "b".into()),
            ("1 trajectories, expected K = 2", |r| {
                r.agents[0].trajectories.pop();
            }),
            ("x: 2 steps", |r| {
                r.agents[0].trajectories[1].x.pop();
            }),
            ("y[1]: NaN is not finite", |r| {
                r.agents[0].trajectories[0].y[1] = f64::NAN
            }),
            ("sum to 1.2", |r| {
                r.agents[0].trajectories[1].probability = 0.5
            }),
            ("scale_left: 1 steps", |r| {
                r.agents[0].trajectories[0].scale_left = vec![1.0]
            }),
        ];
        for (expected, breaks) in broken {
            let mut r = good();
            breaks(&mut r);
            let e = check(&r).expect_err(expected);
            assert!(e.contains(expected), "{e:?} does not say {expected:?}");
        }
    }
}
