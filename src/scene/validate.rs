//! `Scene::validate`: the one gate for bad input. Every reader (AV2 files, the synthetic world, gRPC
//! requests) passes its scene through here, so an error always names the offending field and value.

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use super::{ElementKind, Map, Point, Scene, State, FUTURE_STEPS, HISTORY_STEPS};

/// Size limits a scene must respect (the service exposes them as flags).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub max_agents: usize,
    pub max_elements: usize,
    pub max_points: usize,
    /// Largest accepted |x|, |y| (and map |z|) in metres. AV2 city frames stay below ~10⁴ m; anything
    /// near this bound is a unit or frame mistake, and f32 compute would lose centimetres out there
    /// anyway.
    pub max_abs_coordinate: f64,
    /// Largest accepted |vx| or |vy| in m/s. The fastest road users move at ~70 m/s; a larger value is
    /// a unit mistake or a tracker glitch, and far beyond it (≥ 3.4e38) f32 features overflow.
    pub max_abs_velocity: f64,
    /// Largest accepted |heading| in radians: 2π admits both (−π, π] and [0, 2π) conventions, while
    /// degrees (or an unwrapped yaw that spun many turns) are refused rather than silently wrapped.
    pub max_abs_heading: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_agents: 1024,
            max_elements: 8192,
            max_points: 200_000,
            max_abs_coordinate: 1.0e6,
            max_abs_velocity: 100.0,
            // f32-rounded angles near 2π may land a few ulps above it.
            max_abs_heading: std::f64::consts::TAU + 1e-6,
        }
    }
}

/// Why a scene was refused: the field (a path such as `agents[3].history[12].x`) and the problem.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct SceneError {
    pub field: String,
    pub problem: String,
}

impl SceneError {
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        SceneError {
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// What validation changed in an accepted scene.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ValidationReport {
    /// Relations whose `from` or `to` is not an element of the map (AV2 maps reference lanes outside
    /// the local archive); they are dropped, not refused.
    pub dropped_relations: usize,
}

impl Scene {
    /// Checks the scene against `limits` and drops dangling relations. On error the scene is unchanged.
    pub fn validate(&mut self, limits: &Limits) -> Result<ValidationReport, SceneError> {
        self.check(limits)?;
        Ok(self.map.drop_dangling_relations())
    }

    fn check(&self, limits: &Limits) -> Result<(), SceneError> {
        if self.agents.is_empty() {
            return Err(SceneError::new("agents", "the scene has no agents"));
        }
        over_limit("agents", self.agents.len(), limits.max_agents)?;
        self.map.check_size(limits)?;

        let mut agent_ids = HashSet::new();
        for (i, agent) in self.agents.iter().enumerate() {
            let at = |field: &str| format!("agents[{i}].{field}");
            if agent.id.is_empty() {
                return Err(SceneError::new(at("id"), "is empty"));
            }
            if !agent_ids.insert(agent.id.as_str()) {
                return Err(SceneError::new(
                    at("id"),
                    format!("duplicate agent id {}", quoted(&agent.id)),
                ));
            }
            if agent.history.len() != HISTORY_STEPS {
                return Err(SceneError::new(
                    at("history"),
                    format!(
                        "has {} states, expected {HISTORY_STEPS}",
                        agent.history.len()
                    ),
                ));
            }
            for (t, s) in agent.history.iter().enumerate() {
                check_state(s, || at(&format!("history[{t}]")), limits)?;
            }
            if let Some(future) = &agent.future {
                if future.len() != FUTURE_STEPS {
                    return Err(SceneError::new(
                        at("future"),
                        format!("has {} states, expected {FUTURE_STEPS}", future.len()),
                    ));
                }
                for (t, s) in future.iter().enumerate() {
                    check_state(s, || at(&format!("future[{t}]")), limits)?;
                }
            }
        }

        self.map.check_elements(limits)
    }
}

impl Map {
    /// Checks a map on its own (a map stored for later scenes) against `limits`, as
    /// [`Scene::validate`] checks a scene's map, and drops dangling relations. On error the map is
    /// unchanged.
    pub fn validate(&mut self, limits: &Limits) -> Result<ValidationReport, SceneError> {
        self.check_size(limits)?;
        self.check_elements(limits)?;
        Ok(self.drop_dangling_relations())
    }

    fn check_size(&self, limits: &Limits) -> Result<(), SceneError> {
        if self.elements.is_empty() {
            return Err(SceneError::new(
                "map.elements",
                "the map has no elements (the model forecasts along a road map)",
            ));
        }
        over_limit("map.elements", self.elements.len(), limits.max_elements)?;
        over_limit("map (points)", self.num_points(), limits.max_points)
    }

    fn check_elements(&self, limits: &Limits) -> Result<(), SceneError> {
        let mut element_ids = HashSet::new();
        for (i, element) in self.elements.iter().enumerate() {
            let at = |field: &str| format!("map.elements[{i}].{field}");
            if !element_ids.insert(element.id) {
                return Err(SceneError::new(
                    at("id"),
                    format!("duplicate element id {}", element.id),
                ));
            }
            check_polyline(&element.points, || at("points"), limits)?;
            if let ElementKind::Crosswalk { edge2 } = &element.kind {
                check_polyline(edge2, || at("edge2"), limits)?;
            }
        }
        Ok(())
    }

    /// Drops relations whose `from` or `to` is not an element of the map.
    fn drop_dangling_relations(&mut self) -> ValidationReport {
        let ids: HashSet<u64> = self.elements.iter().map(|e| e.id).collect();
        let before = self.relations.len();
        self.relations
            .retain(|r| ids.contains(&r.from) && ids.contains(&r.to));
        ValidationReport {
            dropped_relations: before - self.relations.len(),
        }
    }
}

fn over_limit(field: &str, count: usize, max: usize) -> Result<(), SceneError> {
    if count > max {
        return Err(SceneError::new(
            field,
            format!("{count} exceeds the limit of {max}"),
        ));
    }
    Ok(())
}

// The field paths below are built only for an error: formatting one per value was a fifth of a
// served scene's preparation.
fn check_coordinate(
    value: f64,
    field: impl FnOnce() -> String,
    limits: &Limits,
) -> Result<(), SceneError> {
    if !value.is_finite() {
        return Err(SceneError::new(field(), format!("is not finite ({value})")));
    }
    if value.abs() > limits.max_abs_coordinate {
        return Err(SceneError::new(
            field(),
            format!(
                "{} is beyond ±{} m (wrong units or frame?)",
                shown(value),
                limits.max_abs_coordinate
            ),
        ));
    }
    Ok(())
}

/// A finite value with |value| ≤ `max` (`what` says what the bound is, for the message).
fn check_bounded(
    value: f64,
    max: f64,
    what: &str,
    field: impl FnOnce() -> String,
) -> Result<(), SceneError> {
    if !value.is_finite() {
        return Err(SceneError::new(field(), format!("is not finite ({value})")));
    }
    if value.abs() > max {
        return Err(SceneError::new(
            field(),
            format!("{} is beyond ±{max} {what}", shown(value)),
        ));
    }
    Ok(())
}

fn check_state(s: &State, at: impl Fn() -> String, limits: &Limits) -> Result<(), SceneError> {
    check_coordinate(s.x, || format!("{}.x", at()), limits)?;
    check_coordinate(s.y, || format!("{}.y", at()), limits)?;
    check_bounded(
        s.heading,
        limits.max_abs_heading,
        "rad (radians, within one turn either way)",
        || format!("{}.heading", at()),
    )?;
    let speed = "m/s (wrong units?)";
    check_bounded(s.vx, limits.max_abs_velocity, speed, || {
        format!("{}.vx", at())
    })?;
    check_bounded(s.vy, limits.max_abs_velocity, speed, || {
        format!("{}.vy", at())
    })
}

/// A number as messages show it: plainly, or in exponent form when plain digits would run long.
fn shown(value: f64) -> String {
    if value.abs() < 1e9 {
        format!("{value}")
    } else {
        format!("{value:e}")
    }
}

/// A user-supplied string as error messages echo it: quoted, and cut to its first 64 characters
/// (with its length in bytes) when longer, so that an error about a huge id still fits the few KiB
/// of a gRPC status.
pub fn quoted(s: &str) -> String {
    const SHOWN: usize = 64;
    match s.char_indices().nth(SHOWN) {
        None => format!("{s:?}"),
        Some((cut, _)) => format!("{:?}… ({} bytes)", &s[..cut], s.len()),
    }
}

fn check_polyline(
    points: &[Point],
    at: impl Fn() -> String,
    limits: &Limits,
) -> Result<(), SceneError> {
    if points.len() < 2 {
        return Err(SceneError::new(
            at(),
            format!("has {} points, a polyline needs at least 2", points.len()),
        ));
    }
    for (j, p) in points.iter().enumerate() {
        check_coordinate(p.x, || format!("{}[{j}].x", at()), limits)?;
        check_coordinate(p.y, || format!("{}[{j}].y", at()), limits)?;
        check_coordinate(p.z, || format!("{}[{j}].z", at()), limits)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{
        Agent, AgentCategory, AgentType, LaneType, Map, MapElement, MarkType, Relation,
        RelationKind,
    };

    fn scene() -> Scene {
        let state = State {
            x: 1.0,
            y: 2.0,
            observed: true,
            ..State::default()
        };
        let lane = |id| MapElement {
            id,
            kind: ElementKind::LaneCenterline {
                lane_type: LaneType::Vehicle,
                is_intersection: false,
            },
            points: vec![Point::new(0.0, 0.0), Point::new(10.0, 0.0)],
        };
        Scene {
            scenario_id: "s".into(),
            city: "synthetic".into(),
            start_timestamp_ns: 0.0,
            agents: vec![Agent {
                id: "a".into(),
                agent_type: AgentType::Vehicle,
                category: AgentCategory::Focal,
                history: vec![state; HISTORY_STEPS],
                future: Some(vec![state; FUTURE_STEPS]),
            }],
            map: Map {
                elements: vec![
                    lane(1),
                    lane(2),
                    MapElement {
                        id: 3,
                        kind: ElementKind::LaneBoundary {
                            mark_type: MarkType::SolidWhite,
                        },
                        points: vec![Point::new(0.0, 1.0), Point::new(10.0, 1.0)],
                    },
                ],
                relations: vec![
                    Relation {
                        from: 1,
                        to: 2,
                        kind: RelationKind::Predecessor,
                    },
                    Relation {
                        from: 99,
                        to: 2,
                        kind: RelationKind::Predecessor,
                    },
                ],
            },
        }
    }

    fn refused(mut s: Scene) -> SceneError {
        s.validate(&Limits::default())
            .expect_err("scene should be refused")
    }

    #[test]
    fn a_good_scene_passes_and_dangling_relations_are_dropped() {
        let mut s = scene();
        let report = s.validate(&Limits::default()).unwrap();
        assert_eq!(report.dropped_relations, 1);
        assert_eq!(s.map.relations.len(), 1);
        assert_eq!(s.map.relations[0].from, 1);
    }

    #[test]
    fn errors_name_the_field_and_the_value() {
        let mut s = scene();
        s.agents[0].history[12].x = f64::NAN;
        let e = refused(s);
        assert_eq!(e.field, "agents[0].history[12].x");
        assert!(e.problem.contains("NaN"), "{e}");

        let mut s = scene();
        s.agents[0].future.as_mut().unwrap()[3].vy = f64::INFINITY;
        assert_eq!(refused(s).field, "agents[0].future[3].vy");

        let mut s = scene();
        s.map.elements[2].points[1].y = 5.0e7;
        let e = refused(s);
        assert_eq!(e.field, "map.elements[2].points[1].y");
        assert!(e.problem.contains("50000000"), "{e}");
    }

    #[test]
    fn wrong_lengths_duplicates_and_short_polylines_are_refused() {
        let mut s = scene();
        s.agents[0].history.pop();
        let e = refused(s);
        assert_eq!(e.field, "agents[0].history");
        assert!(e.problem.contains("49"), "{e}");

        let mut s = scene();
        s.agents[0].future.as_mut().unwrap().push(State::default());
        assert_eq!(refused(s).field, "agents[0].future");

        let mut s = scene();
        s.agents.push(s.agents[0].clone());
        let e = refused(s);
        assert_eq!(e.field, "agents[1].id");
        assert!(e.problem.contains("\"a\""), "{e}");

        let mut s = scene();
        s.map.elements[1].id = 1;
        assert_eq!(refused(s).field, "map.elements[1].id");

        let mut s = scene();
        s.map.elements[0].points.truncate(1);
        assert_eq!(refused(s).field, "map.elements[0].points");

        let mut s = scene();
        s.agents.clear();
        assert_eq!(refused(s).field, "agents");
    }

    #[test]
    fn values_the_model_cannot_represent_are_refused() {
        // Finite as f64 but not as f32: the features would overflow.
        let mut s = scene();
        s.agents[0].history[7].vx = 3.5e38;
        let e = refused(s);
        assert_eq!(e.field, "agents[0].history[7].vx");
        assert!(e.problem.contains("3.5e38"), "{e}");

        let mut s = scene();
        s.agents[0].history[0].vy = -100.5;
        assert_eq!(refused(s).field, "agents[0].history[0].vy");
        let mut s = scene();
        s.agents[0].history[0].vy = -100.0;
        assert!(s.validate(&Limits::default()).is_ok());

        let mut s = scene();
        s.agents[0].history[49].heading = 180.0; // degrees
        let e = refused(s);
        assert_eq!(e.field, "agents[0].history[49].heading");
        assert!(e.problem.contains("rad"), "{e}");
        for ok in [std::f64::consts::TAU, -std::f64::consts::TAU, 3.0] {
            let mut s = scene();
            s.agents[0].history[49].heading = ok;
            assert!(s.validate(&Limits::default()).is_ok(), "{ok}");
        }

        let mut s = scene();
        s.map.elements[0].points[0].z = 1e30;
        assert_eq!(refused(s).field, "map.elements[0].points[0].z");

        let mut s = scene();
        s.map.elements.clear();
        s.map.relations.clear();
        assert_eq!(refused(s).field, "map.elements");
    }

    #[test]
    fn echoed_strings_are_cut_to_64_characters() {
        assert_eq!(quoted("a"), "\"a\"");
        let long = "é".repeat(100);
        let q = quoted(&long);
        assert_eq!(q, format!("{:?}… (200 bytes)", "é".repeat(64)));
        let mut s = scene();
        let id = "x".repeat(1 << 20);
        s.agents[0].id = id.clone();
        s.agents.push(s.agents[0].clone());
        let e = refused(s);
        assert!(e.problem.len() < 200, "{}", e.problem.len());
        assert!(e.problem.contains("(1048576 bytes)"), "{e}");
    }

    #[test]
    fn limits_are_enforced() {
        let limits = Limits {
            max_elements: 2,
            ..Limits::default()
        };
        let e = scene().validate(&limits).unwrap_err();
        assert_eq!(e.field, "map.elements");
        assert!(e.problem.contains("3 exceeds the limit of 2"), "{e}");

        let limits = Limits {
            max_points: 5,
            ..Limits::default()
        };
        assert_eq!(scene().validate(&limits).unwrap_err().field, "map (points)");
    }
}
