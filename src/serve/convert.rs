//! Requests → scenes: a `SceneRequest` becomes a validated [`Scene`] (decode, then the one gate
//! [`Scene::validate`]), with every error naming the *proto* field path. The other way (what
//! clients send) is [`crate::client::encode`].

use super::error::ServeError;
use super::pb;
pub use crate::client::encode::map_id;
use crate::scene::{
    quoted, Agent, AgentCategory, AgentType, ElementKind, LaneType, Limits, Map, MapElement,
    MarkType, Point, Relation, RelationKind, Scene, SceneError, State, HISTORY_STEPS,
};

/// A vocabulary value from its proto enum number: 0 is "unspecified", `i` (1-based) is `all[i - 1]`
/// (the proto enums list the values in the order of the Rust vocabularies).
fn vocabulary<T: Copy>(
    all: &[T],
    value: i32,
    field: impl FnOnce() -> String,
) -> Result<Option<T>, ServeError> {
    if value == 0 {
        return Ok(None);
    }
    usize::try_from(value)
        .ok()
        .and_then(|v| all.get(v - 1).copied())
        .map(Some)
        .ok_or_else(|| ServeError::invalid(field(), format!("unknown enum value {value}")))
}

fn required<T: Copy>(all: &[T], value: i32, field: impl Fn() -> String) -> Result<T, ServeError> {
    vocabulary(all, value, &field)?
        .ok_or_else(|| ServeError::invalid(field(), "is unspecified (set one of the enum values)"))
}

fn point(p: &pb::Point) -> Point {
    Point {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// Decodes a proto map; errors are named relative to `at` (`map`).
pub fn map_from_proto(map: &pb::Map, at: &str) -> Result<Map, ServeError> {
    let mut elements = Vec::with_capacity(map.elements.len());
    for (i, e) in map.elements.iter().enumerate() {
        let field = |f: &str| format!("{at}.elements[{i}].{f}");
        let kind = match &e.kind {
            None => {
                return Err(ServeError::invalid(
                    field("kind"),
                    "is not set (one of lane_centerline, lane_boundary, road_edge, crosswalk)",
                ))
            }
            Some(pb::map_element::Kind::LaneCenterline(c)) => ElementKind::LaneCenterline {
                lane_type: required(LaneType::ALL, c.lane_type, || {
                    field("lane_centerline.lane_type")
                })?,
                is_intersection: c.is_intersection,
            },
            Some(pb::map_element::Kind::LaneBoundary(b)) => ElementKind::LaneBoundary {
                mark_type: required(MarkType::ALL, b.mark_type, || {
                    field("lane_boundary.mark_type")
                })?,
            },
            Some(pb::map_element::Kind::RoadEdge(r)) => {
                ElementKind::RoadEdge { area_id: r.area_id }
            }
            Some(pb::map_element::Kind::Crosswalk(c)) => ElementKind::Crosswalk {
                edge2: c.edge2.iter().map(point).collect(),
            },
        };
        elements.push(MapElement {
            id: e.id,
            kind,
            points: e.points.iter().map(point).collect(),
        });
    }
    let mut relations = Vec::with_capacity(map.relations.len());
    for (i, r) in map.relations.iter().enumerate() {
        relations.push(Relation {
            from: r.from_id,
            to: r.to_id,
            kind: required(RelationKind::ALL, r.kind, || {
                format!("{at}.relations[{i}].kind")
            })?,
        });
    }
    Ok(Map {
        elements,
        relations,
    })
}

/// Where a map came from, so that validation errors name the right request field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MapSource {
    /// `SceneRequest.map` (or `PutMapRequest.map`): errors name `map.elements[i]…`.
    Inline,
    /// `SceneRequest.map_id`: the map was accepted before, so only limits can refuse it now; errors
    /// name `map_id`.
    Reference,
}

/// A decoded, validated scene with its decoder targets.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    pub scene: Scene,
    /// Indices into `scene.agents`, each observed at the current step.
    pub targets: Vec<usize>,
}

/// Decodes the agents of `req`, joins them with the (already decoded) `map`, validates the scene and
/// picks its targets.
pub fn scene_from_request(
    req: &pb::SceneRequest,
    map: Map,
    source: MapSource,
    limits: &Limits,
) -> Result<Decoded, ServeError> {
    if req.agents.len() > limits.max_agents {
        // Refuse before decoding (and allocating) the histories of a huge request.
        return Err(ServeError::invalid(
            "agents",
            format!(
                "{} exceeds the limit of {}",
                req.agents.len(),
                limits.max_agents
            ),
        ));
    }
    let mut agents = Vec::with_capacity(req.agents.len());
    let mut pads = Vec::with_capacity(req.agents.len());
    for (i, a) in req.agents.iter().enumerate() {
        let field = |f: &str| format!("agents[{i}].{f}");
        let n = a.history.len();
        if n == 0 {
            return Err(ServeError::invalid(
                field("history"),
                "has no states (the last one is the current step)",
            ));
        }
        if n > HISTORY_STEPS {
            return Err(ServeError::invalid(
                field("history"),
                format!("has {n} states, at most {HISTORY_STEPS} (5 s at 10 Hz) are used"),
            ));
        }
        // Shorter histories are padded at their start: the last state is always the current step.
        let pad = HISTORY_STEPS - n;
        let mut history = vec![State::default(); pad];
        history.extend(a.history.iter().map(|s| {
            if s.missing {
                State::default()
            } else {
                State {
                    x: s.x,
                    y: s.y,
                    heading: s.heading,
                    vx: s.vx,
                    vy: s.vy,
                    observed: true,
                }
            }
        }));
        agents.push(Agent {
            id: a.id.clone(),
            agent_type: required(AgentType::ALL, a.r#type, || field("type"))?,
            category: vocabulary(AgentCategory::ALL, a.category, || field("category"))?
                .unwrap_or(AgentCategory::Scored),
            history,
            future: None,
        });
        pads.push(pad);
    }
    let mut scene = Scene {
        scenario_id: req.request_id.clone(),
        city: String::new(),
        start_timestamp_ns: 0.0,
        agents,
        map,
    };
    scene
        .validate(limits)
        .map_err(|e| proto_field(e, &pads, source))?;
    let targets = targets(req, &scene)?;
    Ok(Decoded { scene, targets })
}

/// Validates a map on its own (`PutMap`) with [`Map::validate`], the same checks a scene's map
/// passes, so its errors name `map.elements[i]…`.
pub fn validate_map(mut map: Map, limits: &Limits) -> Result<Map, ServeError> {
    map.validate(limits)
        .map_err(|e| proto_field(e, &[], MapSource::Inline))?;
    Ok(map)
}

/// Rewrites a scene field path into the request's: history indices shift by the agent's padding, a
/// crosswalk's second edge lives under `crosswalk.edge2`, and a map given by reference is `map_id`.
fn proto_field(e: SceneError, pads: &[usize], source: MapSource) -> ServeError {
    let SceneError { field, problem } = e;
    if field.starts_with("map") {
        return match source {
            MapSource::Reference => {
                ServeError::invalid("map_id", format!("the stored map: {field}: {problem}"))
            }
            MapSource::Inline if field == "map (points)" => {
                ServeError::invalid("map", format!("points: {problem}"))
            }
            MapSource::Inline => {
                ServeError::invalid(field.replacen(".edge2", ".crosswalk.edge2", 1), problem)
            }
        };
    }
    ServeError::invalid(shift_history(&field, pads).unwrap_or(field), problem)
}

/// `agents[i].history[t]…` → `agents[i].history[t - pad_i]…`; `None` when the path has another shape.
fn shift_history(field: &str, pads: &[usize]) -> Option<String> {
    let rest = field.strip_prefix("agents[")?;
    let (i, rest) = rest.split_once(']')?;
    let rest = rest.strip_prefix(".history[")?;
    let (t, tail) = rest.split_once(']')?;
    let i: usize = i.parse().ok()?;
    let t: usize = t.parse().ok()?;
    let shifted = t.checked_sub(*pads.get(i)?)?;
    Some(format!("agents[{i}].history[{shifted}]{tail}"))
}

/// The requested targets, or every agent observed at the current step.
fn targets(req: &pb::SceneRequest, scene: &Scene) -> Result<Vec<usize>, ServeError> {
    if req.target_agent_ids.is_empty() {
        let all: Vec<usize> = (0..scene.agents.len())
            .filter(|&i| scene.agents[i].current().is_some())
            .collect();
        if all.is_empty() {
            return Err(ServeError::invalid(
                "agents",
                "no agent is observed at the current step (every last history state is missing)",
            ));
        }
        return Ok(all);
    }
    let mut targets = Vec::with_capacity(req.target_agent_ids.len());
    for (j, id) in req.target_agent_ids.iter().enumerate() {
        let field = format!("target_agent_ids[{j}]");
        let Some(i) = scene.agents.iter().position(|a| &a.id == id) else {
            return Err(ServeError::invalid(
                field,
                format!("no agent has id {}", quoted(id)),
            ));
        };
        if scene.agents[i].current().is_none() {
            return Err(ServeError::invalid(
                field,
                format!(
                    "agent {} is not observed at the current step (its last history state is missing)",
                    quoted(id)
                ),
            ));
        }
        if targets.contains(&i) {
            return Err(ServeError::invalid(
                field,
                format!("agent {} is listed twice", quoted(id)),
            ));
        }
        targets.push(i);
    }
    Ok(targets)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::client::encode::{map_to_proto, number, request_from_scene};
    use crate::scene::CURRENT_STEP;

    fn scene() -> Scene {
        // Unobserved states are zeros, as every reader stores them.
        let moving = |x0: f64| -> Vec<State> {
            (0..HISTORY_STEPS)
                .map(|t| match t >= 5 {
                    true => State {
                        x: x0 + t as f64,
                        y: 2.0,
                        heading: 0.1,
                        vx: 10.0,
                        vy: 0.0,
                        observed: true,
                    },
                    false => State::default(),
                })
                .collect()
        };
        let mut gone = moving(50.0);
        gone[CURRENT_STEP] = State::default();
        Scene {
            scenario_id: "r1".into(),
            city: String::new(),
            start_timestamp_ns: 0.0,
            agents: vec![
                Agent {
                    id: "a".into(),
                    agent_type: AgentType::Cyclist,
                    category: AgentCategory::Focal,
                    history: moving(0.0),
                    future: None,
                },
                Agent {
                    id: "b".into(),
                    agent_type: AgentType::Bus,
                    category: AgentCategory::Unscored,
                    history: gone,
                    future: None,
                },
            ],
            map: Map {
                elements: vec![
                    MapElement {
                        id: 7,
                        kind: ElementKind::LaneCenterline {
                            lane_type: LaneType::Bike,
                            is_intersection: true,
                        },
                        points: vec![Point::new(0.0, 0.0), Point::new(10.0, 0.0)],
                    },
                    MapElement {
                        id: 8,
                        kind: ElementKind::LaneBoundary {
                            mark_type: MarkType::SolidDashYellow,
                        },
                        points: vec![Point::new(0.0, 1.0), Point::new(10.0, 1.0)],
                    },
                    MapElement {
                        id: 9,
                        kind: ElementKind::Crosswalk {
                            edge2: vec![Point::new(5.0, 5.0), Point::new(6.0, 5.0)],
                        },
                        points: vec![Point::new(5.0, 3.0), Point::new(6.0, 3.0)],
                    },
                    MapElement {
                        id: 10,
                        kind: ElementKind::RoadEdge { area_id: 3 },
                        points: vec![Point::new(0.0, -3.0), Point::new(10.0, -3.0)],
                    },
                ],
                relations: vec![Relation {
                    from: 8,
                    to: 7,
                    kind: RelationKind::LeftBoundaryOf,
                }],
            },
        }
    }

    fn decode(req: &pb::SceneRequest) -> Result<Decoded, ServeError> {
        let Some(pb::scene_request::MapSource::Map(m)) = &req.map_source else {
            panic!("inline map expected")
        };
        let map = map_from_proto(m, "map")?;
        scene_from_request(req, map, MapSource::Inline, &Limits::default())
    }

    #[test]
    fn a_scene_round_trips_through_its_request() {
        let s = scene();
        let decoded = decode(&request_from_scene(&s, "r1")).unwrap();
        assert!(
            decoded.scene == s,
            "the scene changed on its way through a request"
        );
        // Default targets: agents observed at the current step ("b" is not).
        assert_eq!(decoded.targets, vec![0]);
    }

    #[test]
    fn proto_enums_name_the_same_values_in_the_same_order() {
        let upper = |s: &str| s.to_uppercase();
        for t in AgentType::ALL {
            let name = pb::AgentType::try_from(number(t.index()))
                .unwrap()
                .as_str_name();
            assert_eq!(name, format!("AGENT_TYPE_{}", upper(t.as_str())));
        }
        for c in AgentCategory::ALL {
            let name = pb::AgentCategory::try_from(number(c.index()))
                .unwrap()
                .as_str_name();
            assert_eq!(name, format!("AGENT_CATEGORY_{}", upper(c.as_str())));
        }
        for l in LaneType::ALL {
            let name = pb::LaneType::try_from(number(l.index()))
                .unwrap()
                .as_str_name();
            assert_eq!(name, format!("LANE_TYPE_{}", l.as_str()));
        }
        for m in MarkType::ALL {
            let name = pb::MarkType::try_from(number(m.index()))
                .unwrap()
                .as_str_name();
            assert_eq!(name, format!("MARK_TYPE_{}", m.as_str()));
        }
        for r in RelationKind::ALL {
            let name = pb::RelationKind::try_from(number(r.index()))
                .unwrap()
                .as_str_name();
            assert_eq!(name, format!("RELATION_KIND_{}", upper(r.as_str())));
        }
        assert!(pb::AgentType::try_from(number(AgentType::ALL.len())).is_err());
    }

    #[test]
    fn short_histories_are_padded_at_the_start_and_errors_name_the_sent_index() {
        let mut req = request_from_scene(&scene(), "r");
        req.agents[0].history.drain(..40); // 10 states left: the last is still the current step
        let decoded = decode(&req).unwrap();
        let h = &decoded.scene.agents[0].history;
        assert!(h[..40].iter().all(|s| !s.observed));
        assert_eq!(h[CURRENT_STEP].x, 49.0);

        req.agents[0].history[3].y = f64::NAN;
        let e = decode(&req).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert_eq!(e.field, "agents[0].history[3].y");

        let mut req = request_from_scene(&scene(), "r");
        req.agents[1].history.push(pb::AgentState::default());
        assert_eq!(decode(&req).unwrap_err().field, "agents[1].history");
        req.agents[1].history.clear();
        assert_eq!(decode(&req).unwrap_err().field, "agents[1].history");
    }

    #[test]
    fn map_errors_name_proto_paths() {
        let mut req = request_from_scene(&scene(), "r");
        let Some(pb::scene_request::MapSource::Map(m)) = &mut req.map_source else {
            unreachable!()
        };
        if let Some(pb::map_element::Kind::Crosswalk(c)) = &mut m.elements[2].kind {
            c.edge2[1].x = f64::INFINITY;
        }
        assert_eq!(
            decode(&req).unwrap_err().field,
            "map.elements[2].crosswalk.edge2[1].x"
        );

        let mut req = request_from_scene(&scene(), "r");
        let Some(pb::scene_request::MapSource::Map(m)) = &mut req.map_source else {
            unreachable!()
        };
        m.elements[1].kind = Some(pb::map_element::Kind::LaneBoundary(pb::LaneBoundary {
            mark_type: 0,
        }));
        m.relations[0].kind = 77;
        let e = decode(&req).unwrap_err();
        assert_eq!(e.field, "map.elements[1].lane_boundary.mark_type");
        assert!(e.problem.contains("unspecified"), "{e}");
        let Some(pb::scene_request::MapSource::Map(m)) = &mut req.map_source else {
            unreachable!()
        };
        m.elements[1].kind = None;
        assert_eq!(decode(&req).unwrap_err().field, "map.elements[1].kind");

        // A stored map is named by the reference that brought it.
        let map = scene().map;
        let limits = Limits {
            max_elements: 2,
            ..Limits::default()
        };
        let req = request_from_scene(&scene(), "r");
        let e = scene_from_request(&req, map, MapSource::Reference, &limits).unwrap_err();
        assert_eq!(e.field, "map_id");
        assert!(e.problem.contains("map.elements"), "{e}");
    }

    #[test]
    fn agent_fields_and_targets_are_checked() {
        let mut req = request_from_scene(&scene(), "r");
        req.agents[1].r#type = 0;
        assert_eq!(decode(&req).unwrap_err().field, "agents[1].type");
        req.agents[1].r#type = 99;
        assert!(decode(&req).unwrap_err().problem.contains("99"));

        let mut req = request_from_scene(&scene(), "r");
        req.agents[1].category = 0; // unspecified: scored
        assert_eq!(
            decode(&req).unwrap().scene.agents[1].category,
            AgentCategory::Scored
        );
        req.agents[1].id = "a".into();
        assert_eq!(decode(&req).unwrap_err().field, "agents[1].id");

        let mut req = request_from_scene(&scene(), "r");
        req.target_agent_ids = vec!["a".into(), "zz".into()];
        assert_eq!(decode(&req).unwrap_err().field, "target_agent_ids[1]");
        req.target_agent_ids = vec!["b".into()];
        let e = decode(&req).unwrap_err();
        assert_eq!(e.field, "target_agent_ids[0]");
        assert!(
            e.problem.contains("not observed at the current step"),
            "{e}"
        );
        req.target_agent_ids = vec!["a".into(), "a".into()];
        assert!(decode(&req).unwrap_err().problem.contains("twice"));

        let mut req = request_from_scene(&scene(), "r");
        req.agents.remove(0);
        assert_eq!(decode(&req).unwrap_err().field, "agents"); // nobody observed now
        req.agents.clear();
        assert_eq!(decode(&req).unwrap_err().field, "agents");

        let limits = Limits {
            max_agents: 1,
            ..Limits::default()
        };
        let req = request_from_scene(&scene(), "r");
        let e = scene_from_request(&req, scene().map, MapSource::Inline, &limits).unwrap_err();
        assert_eq!(e.field, "agents");
    }

    #[test]
    fn the_map_id_is_a_content_hash() {
        let a = map_to_proto(&scene().map);
        let mut b = a.clone();
        assert_eq!(map_id(&a), map_id(&b));
        assert_eq!(map_id(&a).len(), 64);
        b.elements[0].points[0].x += 1e-9;
        assert_ne!(map_id(&a), map_id(&b));
    }

    #[test]
    fn a_map_alone_is_validated_with_proto_paths() {
        let mut map = scene().map;
        assert!(validate_map(map.clone(), &Limits::default()).is_ok());
        map.elements[3].points.truncate(1);
        assert_eq!(
            validate_map(map, &Limits::default()).unwrap_err().field,
            "map.elements[3].points"
        );
    }
}
