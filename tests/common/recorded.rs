//! The recorded requests of `tests/data/recorded/` (what `lanet record` writes) and a crop that makes
//! one quick to run.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use lanet::serve::pb::{self, scene_request::MapSource};
use prost::Message;

/// Every recording as (file stem, request), sorted by name; panics naming the folder when it is
/// missing or empty.
pub fn recorded() -> Vec<(String, pb::SceneRequest)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/recorded");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "pb"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{}: no recordings", dir.display());
    files
        .into_iter()
        .map(|p| {
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            let bytes = std::fs::read(&p).unwrap();
            (name, pb::SceneRequest::decode(bytes.as_slice()).unwrap())
        })
        .collect()
}

/// The recording named `name` (its file stem).
pub fn recording(name: &str) -> pb::SceneRequest {
    recorded()
        .into_iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no recording {name}"))
        .1
}

/// The map a recording carries inline.
pub fn inline_map(req: &pb::SceneRequest) -> &pb::Map {
    match &req.map_source {
        Some(MapSource::Map(m)) => m,
        _ => panic!("recordings carry their map inline"),
    }
}

/// `req` cut down to a neighbourhood of its first current agent: at most `agents` agents observed now
/// within 30 m, and the map elements with a point within 40 m with the relations between them (for
/// tests that run many scenes).
pub fn crop(req: &pb::SceneRequest, agents: usize) -> pb::SceneRequest {
    let now = |a: &pb::Agent| a.history.last().filter(|s| !s.missing).map(|s| (s.x, s.y));
    let (cx, cy) = req.agents.iter().find_map(now).unwrap();
    let near = |x: f64, y: f64, r: f64| (x - cx).hypot(y - cy) < r;
    let mut out = req.clone();
    out.agents = req
        .agents
        .iter()
        .filter(|a| now(a).is_some_and(|(x, y)| near(x, y, 30.0)))
        .take(agents)
        .cloned()
        .collect();
    let mut map = inline_map(req).clone();
    map.elements
        .retain(|e| e.points.iter().any(|p| near(p.x, p.y, 40.0)));
    keep_relations_within(&mut map);
    out.map_source = Some(MapSource::Map(map));
    out
}

/// Drops the relations that point at an element the map no longer holds.
pub fn keep_relations_within(map: &mut pb::Map) {
    let ids: HashSet<u64> = map.elements.iter().map(|e| e.id).collect();
    map.relations
        .retain(|r| ids.contains(&r.from_id) && ids.contains(&r.to_id));
}
