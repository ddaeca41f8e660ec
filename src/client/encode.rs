//! Scenes → requests: what `lanet record`, `lanet predict` and `lanet loadtest` send, and the map id
//! clients and the server both compute. The server decodes these with `serve::convert`.

use prost::Message;
use sha2::{Digest, Sha256};

use crate::scene::{ElementKind, Limits, Map, Point, Scene, SceneError};
use crate::serve::pb;

/// The id of a map: SHA-256 (hex) of its protobuf encoding. prost encodes a decoded message
/// deterministically (fields in number order, unknown fields dropped), so the same content always
/// gets the same id whoever encoded it first.
pub fn map_id(map: &pb::Map) -> String {
    let digest = Sha256::digest(map.encode_to_vec());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The proto enum number of a vocabulary value (the server decodes it back, `serve::convert`).
pub(crate) fn number(index: usize) -> i32 {
    // Vocabularies have at most 15 values.
    i32::try_from(index + 1).unwrap_or(i32::MAX)
}

fn pb_point(p: &Point) -> pb::Point {
    pb::Point {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// The proto form of a map.
pub fn map_to_proto(map: &Map) -> pb::Map {
    use pb::map_element::Kind;
    let elements = map
        .elements
        .iter()
        .map(|e| pb::MapElement {
            id: e.id,
            points: e.points.iter().map(pb_point).collect(),
            kind: Some(match &e.kind {
                ElementKind::LaneCenterline {
                    lane_type,
                    is_intersection,
                } => Kind::LaneCenterline(pb::LaneCenterline {
                    lane_type: number(lane_type.index()),
                    is_intersection: *is_intersection,
                }),
                ElementKind::LaneBoundary { mark_type } => Kind::LaneBoundary(pb::LaneBoundary {
                    mark_type: number(mark_type.index()),
                }),
                ElementKind::RoadEdge { area_id } => {
                    Kind::RoadEdge(pb::RoadEdge { area_id: *area_id })
                }
                ElementKind::Crosswalk { edge2 } => Kind::Crosswalk(pb::Crosswalk {
                    edge2: edge2.iter().map(pb_point).collect(),
                }),
            }),
        })
        .collect();
    let relations = map
        .relations
        .iter()
        .map(|r| pb::Relation {
            from_id: r.from,
            to_id: r.to,
            kind: number(r.kind.index()),
        })
        .collect();
    pb::Map {
        elements,
        relations,
    }
}

/// What `lanet record` stores for a scene: the validated scene (dangling relations dropped) without
/// its future, as a request named `request_id`.
pub fn record_scene(
    scene: &Scene,
    request_id: &str,
    limits: &Limits,
) -> Result<pb::SceneRequest, SceneError> {
    let mut scene = scene.clone();
    scene.validate(limits)?;
    for agent in &mut scene.agents {
        agent.future = None;
    }
    Ok(request_from_scene(&scene, request_id))
}

/// A request for `scene` with its map inline: every agent with its 50 history states (unobserved ones
/// as `missing`), targets left to the server's default.
pub fn request_from_scene(scene: &Scene, request_id: impl Into<String>) -> pb::SceneRequest {
    let agents = scene
        .agents
        .iter()
        .map(|a| pb::Agent {
            id: a.id.clone(),
            r#type: number(a.agent_type.index()),
            category: number(a.category.index()),
            history: a
                .history
                .iter()
                .map(|s| pb::AgentState {
                    x: s.x,
                    y: s.y,
                    heading: s.heading,
                    vx: s.vx,
                    vy: s.vy,
                    missing: !s.observed,
                })
                .collect(),
        })
        .collect();
    pb::SceneRequest {
        request_id: request_id.into(),
        agents,
        map_source: Some(pb::scene_request::MapSource::Map(map_to_proto(&scene.map))),
        ..pb::SceneRequest::default()
    }
}
