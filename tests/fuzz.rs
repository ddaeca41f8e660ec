//! Randomised mutation fuzzing on stable Rust, bounded in time: seeded mutations of recorded requests
//! into decode → validate → graph building → the shipped model, and of the AV2 fixtures' parquet and
//! map JSON into the readers (then validate → graph building). The invariant everywhere: an error
//! (a request's naming a field, with INVALID_ARGUMENT), or success with finite forecasts; never a
//! panic, never a failure after validation accepted the input.
//!
//! `LANET_FUZZ_SECONDS` is each target's budget (default 8 s; three targets), `LANET_FUZZ_SEED` the
//! seed (default fixed, so a run repeats the same mutations in the same order). Inputs that break
//! the invariant are written to `target/tmp/fuzz-findings/` to be replayed.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lanet::scene::{av2, Limits, Scene};
use lanet::serve::lanet_backend::{LanetBackend, LanetPrepare, LoadedModel};
use lanet::serve::pb::{self, map_element::Kind, scene_request::MapSource};
use lanet::serve::{convert, Backend, Prepare, Work};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tonic::Code;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

fn budget() -> Duration {
    let seconds = std::env::var("LANET_FUZZ_SECONDS")
        .ok()
        .map(|s| s.parse::<f64>().expect("LANET_FUZZ_SECONDS: a number"))
        .unwrap_or(8.0);
    Duration::from_secs_f64(seconds)
}

fn rng(target: u64) -> ChaCha8Rng {
    let seed = std::env::var("LANET_FUZZ_SEED")
        .ok()
        .map(|s| s.parse::<u64>().expect("LANET_FUZZ_SEED: an integer"))
        .unwrap_or(20_261_217);
    eprintln!("seed {seed}");
    ChaCha8Rng::seed_from_u64(seed ^ target.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// What broke the invariant, with the inputs that did it (kept to be replayed).
#[derive(Default)]
struct Findings {
    target: &'static str,
    found: Vec<String>,
}

impl Findings {
    fn new(target: &'static str) -> Self {
        Findings {
            target,
            found: Vec::new(),
        }
    }

    fn add(&mut self, what: String, input: &[u8]) {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-findings");
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join(format!("{}-{}.bin", self.target, self.found.len()));
        std::fs::write(&file, input).unwrap();
        eprintln!(
            "FINDING {}: {what} (input: {})",
            self.target,
            file.display()
        );
        self.found.push(what);
    }

    fn assert_none(self, iterations: usize) {
        eprintln!(
            "{}: {iterations} inputs, {} findings",
            self.target,
            self.found.len()
        );
        assert!(
            self.found.is_empty(),
            "{}:\n{}",
            self.target,
            self.found.join("\n")
        );
    }
}

/// Runs `f`, turning a panic into its message.
fn no_panic<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic".to_string())
    })
}

/// The shipped model: real weights, as `lanet serve` loads them.
fn shipped() -> (LanetPrepare, LanetBackend) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small");
    let (prepare, backend, _) = LoadedModel::load(&dir, "lanet-small", "small")
        .unwrap()
        .into_parts();
    (prepare, backend)
}

// ---------------------------------------------------------------- mutations

const FLOATS: &[f64] = &[
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    5e-324,
    -0.0,
    0.0,
    1e30,
    3.5e38,
    -3.5e38,
    1e6,
    -1e6,
    1e6 + 1.0,
    999_999.9,
    100.0,
    -100.0,
    100.000_001,
    std::f64::consts::TAU,
    -std::f64::consts::TAU,
    std::f64::consts::TAU + 1e-5,
    std::f64::consts::PI,
    1e-300,
    12_345.678,
];

const INTS: &[i32] = &[-1, 0, 1, 2, 3, 4, 5, 15, 16, 99, i32::MIN, i32::MAX];

fn float(rng: &mut ChaCha8Rng) -> f64 {
    if rng.random_bool(0.7) {
        FLOATS[rng.random_range(0..FLOATS.len())]
    } else {
        f64::from_bits(rng.random::<u64>())
    }
}

/// Byte-level: flips, interesting bytes, deletions, insertions, duplicated chunks, truncation.
fn mutate_bytes(rng: &mut ChaCha8Rng, bytes: &mut Vec<u8>) {
    if bytes.is_empty() {
        bytes.push(rng.random());
        return;
    }
    let n = bytes.len();
    match rng.random_range(0..6) {
        0 => {
            for _ in 0..rng.random_range(1..=4) {
                let i = rng.random_range(0..n);
                bytes[i] ^= 1 << rng.random_range(0..8);
            }
        }
        1 => {
            let i = rng.random_range(0..n);
            bytes[i] = [0x00, 0xff, 0x7f, 0x80, 0x01, 0xfe][rng.random_range(0..6)];
        }
        2 => {
            let i = rng.random_range(0..n);
            let len = rng.random_range(1..=16).min(n - i);
            bytes.drain(i..i + len);
        }
        3 => {
            let i = rng.random_range(0..=n);
            let extra: Vec<u8> = (0..rng.random_range(1..=8)).map(|_| rng.random()).collect();
            bytes.splice(i..i, extra);
        }
        4 => {
            let i = rng.random_range(0..n);
            let len = rng.random_range(1..=64).min(n - i);
            let chunk = bytes[i..i + len].to_vec();
            let at = rng.random_range(0..=n);
            bytes.splice(at..at, chunk);
        }
        _ => bytes.truncate(rng.random_range(0..n)),
    }
}

fn pick<'a, T>(rng: &mut ChaCha8Rng, items: &'a mut [T]) -> Option<&'a mut T> {
    if items.is_empty() {
        return None;
    }
    let i = rng.random_range(0..items.len());
    items.get_mut(i)
}

/// Structure-aware: a field of a decoded request set to an interesting value, or the structure cut,
/// duplicated or moved.
fn mutate_request(rng: &mut ChaCha8Rng, req: &mut pb::SceneRequest) {
    let map = match &mut req.map_source {
        Some(MapSource::Map(m)) => Some(m),
        _ => None,
    };
    match rng.random_range(0..14) {
        0 => {
            let v = float(rng);
            let field = rng.random_range(0..5);
            if let Some(a) = pick(rng, &mut req.agents) {
                if let Some(s) = pick(rng, &mut a.history) {
                    *[&mut s.x, &mut s.y, &mut s.heading, &mut s.vx, &mut s.vy][field] = v;
                }
            }
        }
        1 => {
            let v = float(rng);
            let field = rng.random_range(0..3);
            if let Some(e) = map.and_then(|m| pick(rng, &mut m.elements)) {
                if let Some(p) = pick(rng, &mut e.points) {
                    *[&mut p.x, &mut p.y, &mut p.z][field] = v;
                }
            }
        }
        2 => {
            let v = INTS[rng.random_range(0..INTS.len())];
            if let Some(a) = pick(rng, &mut req.agents) {
                if rng.random_bool(0.5) {
                    a.r#type = v;
                } else {
                    a.category = v;
                }
            }
        }
        3 => {
            let v = INTS[rng.random_range(0..INTS.len())];
            if let Some(m) = map {
                if rng.random_bool(0.5) {
                    if let Some(r) = pick(rng, &mut m.relations) {
                        r.kind = v;
                    }
                } else if let Some(e) = pick(rng, &mut m.elements) {
                    match &mut e.kind {
                        Some(Kind::LaneCenterline(c)) => c.lane_type = v,
                        Some(Kind::LaneBoundary(b)) => b.mark_type = v,
                        _ => e.kind = None,
                    }
                }
            }
        }
        4 => {
            // Histories cut or emptied, states marked missing.
            if let Some(a) = pick(rng, &mut req.agents) {
                let keep = rng.random_range(0..=a.history.len());
                a.history.drain(..a.history.len() - keep);
                for s in &mut a.history {
                    s.missing = rng.random_bool(0.3);
                }
            }
        }
        5 => {
            // Agents dropped or duplicated (ids kept: duplicates).
            if !req.agents.is_empty() {
                let i = rng.random_range(0..req.agents.len());
                if rng.random_bool(0.5) {
                    req.agents.remove(i);
                } else {
                    let a = req.agents[i].clone();
                    req.agents.push(a);
                }
            }
        }
        6 => {
            if let Some(m) = map {
                if !m.elements.is_empty() {
                    let i = rng.random_range(0..m.elements.len());
                    match rng.random_range(0..3) {
                        0 => drop(m.elements.remove(i)),
                        1 => m.elements[i].points.truncate(rng.random_range(0..3)),
                        _ => {
                            let e = m.elements[i].clone();
                            m.elements.push(e);
                        }
                    }
                }
            }
        }
        7 => {
            // Degenerate geometry: a polyline collapsed onto one point.
            if let Some(e) = map.and_then(|m| pick(rng, &mut m.elements)) {
                if let Some(first) = e.points.first().cloned() {
                    for p in &mut e.points {
                        *p = first;
                    }
                }
            }
        }
        8 => {
            // Everyone in one place, standing still or not.
            let (x, y) = (float(rng) % 1e5, float(rng) % 1e5);
            for a in &mut req.agents {
                for s in &mut a.history {
                    s.x = x;
                    s.y = y;
                }
            }
        }
        9 => {
            // The whole scene moved near the coordinate limit.
            let dx = rng.random_range(-1e6..1e6);
            for a in &mut req.agents {
                for s in &mut a.history {
                    s.x += dx;
                }
            }
            if let Some(m) = map {
                for e in &mut m.elements {
                    for p in &mut e.points {
                        p.x += dx;
                    }
                }
            }
        }
        10 => {
            // Targets: unknown, repeated, or random.
            let ids: Vec<String> = req.agents.iter().map(|a| a.id.clone()).collect();
            req.target_agent_ids = (0..rng.random_range(0..4))
                .map(|_| match (rng.random_bool(0.7), ids.is_empty()) {
                    (true, false) => ids[rng.random_range(0..ids.len())].clone(),
                    _ => format!("t{}", rng.random::<u8>()),
                })
                .collect();
        }
        11 => {
            // Relations to anything, ids clashing.
            if let Some(m) = map {
                let ids: Vec<u64> = m.elements.iter().map(|e| e.id).collect();
                let any = |rng: &mut ChaCha8Rng| match ids.is_empty() || rng.random_bool(0.2) {
                    true => rng.random(),
                    false => ids[rng.random_range(0..ids.len())],
                };
                for _ in 0..rng.random_range(1..8) {
                    let (from_id, to_id) = (any(rng), any(rng));
                    m.relations.push(pb::Relation {
                        from_id,
                        to_id,
                        kind: rng.random_range(1..=5),
                    });
                }
                if rng.random_bool(0.3) && m.elements.len() > 1 {
                    m.elements[1].id = m.elements[0].id;
                }
            }
        }
        12 => {
            // Velocities and headings anywhere in their accepted ranges.
            for a in &mut req.agents {
                for s in &mut a.history {
                    s.vx = rng.random_range(-100.0..=100.0);
                    s.vy = rng.random_range(-100.0..=100.0);
                    s.heading = rng.random_range(-std::f64::consts::TAU..=std::f64::consts::TAU);
                }
            }
        }
        _ => {
            // A crosswalk with an odd second edge.
            if let Some(e) = map.and_then(|m| pick(rng, &mut m.elements)) {
                let n = rng.random_range(0..4);
                let p = e.points.first().cloned().unwrap_or_default();
                e.kind = Some(Kind::Crosswalk(pb::Crosswalk { edge2: vec![p; n] }));
            }
        }
    }
}

// ---------------------------------------------------------------- requests → forecasts

/// A recorded scene cut to at most 8 agents observed now near its first one and 40 map elements
/// near them (so that each forward takes milliseconds).
fn cropped(req: &pb::SceneRequest) -> pb::SceneRequest {
    let now = |a: &pb::Agent| a.history.last().filter(|s| !s.missing).map(|s| (s.x, s.y));
    let (cx, cy) = req.agents.iter().find_map(now).unwrap();
    let near = |x: f64, y: f64, r: f64| (x - cx).hypot(y - cy) < r;
    let mut out = req.clone();
    out.agents = req
        .agents
        .iter()
        .filter(|a| a.history.iter().any(|s| !s.missing && near(s.x, s.y, 40.0)))
        .take(8)
        .cloned()
        .collect();
    if let Some(MapSource::Map(m)) = &mut out.map_source {
        m.elements
            .retain(|e| e.points.iter().any(|p| near(p.x, p.y, 40.0)));
        m.elements.truncate(40);
    }
    out
}

fn recorded() -> Vec<pb::SceneRequest> {
    let dir = data().join("recorded");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "pb"))
        .collect();
    files.sort();
    assert!(files.len() >= 5, "{}: recordings missing", dir.display());
    files
        .iter()
        .map(|p| cropped(&pb::SceneRequest::decode(std::fs::read(p).unwrap().as_slice()).unwrap()))
        .collect()
}

/// The service's path for one request message, without gRPC. `Ok(true)` when the model ran.
fn serve(
    bytes: &[u8],
    prepare: &LanetPrepare,
    backend: &mut LanetBackend,
    limits: &Limits,
) -> Result<bool, String> {
    let Ok(req) = pb::SceneRequest::decode(bytes) else {
        return Ok(false); // INVALID_ARGUMENT from the wire layer
    };
    let Some(MapSource::Map(map)) = &req.map_source else {
        return Ok(false); // map_id / nothing: answered before any decoding
    };
    let decoded = match convert::map_from_proto(map, "map")
        .and_then(|m| convert::scene_from_request(&req, m, convert::MapSource::Inline, limits))
    {
        Ok(d) => d,
        Err(e) if e.code() == Code::InvalidArgument && !e.field.is_empty() => return Ok(false),
        Err(e) => return Err(format!("refused without naming a field: {e:?}")),
    };
    let input = prepare
        .prepare(&decoded.scene, &decoded.targets)
        .map_err(|e| format!("graph building failed on a valid scene: {e:#}"))?;
    let out = backend
        .forecast(&[Work {
            input,
            cached_map: None,
        }])
        .map_err(|e| format!("the model failed on a valid scene: {e:#}"))?;
    let agents = &out.scenes[0].agents;
    if agents.len() != decoded.targets.len() {
        return Err(format!(
            "{} forecasts for {} targets",
            agents.len(),
            decoded.targets.len()
        ));
    }
    for a in agents {
        for m in &a.modes {
            let finite = m.probability.is_finite()
                && m.positions.iter().flatten().all(|v| v.is_finite())
                && m.headings.iter().flatten().all(|v| v.is_finite())
                && m.scales.iter().flatten().flatten().all(|v| v.is_finite());
            if !finite {
                return Err(format!("non-finite forecast for agent {}", a.agent_id));
            }
        }
    }
    Ok(true)
}

#[test]
fn mutated_requests_are_refused_naming_a_field_or_forecast_finitely() {
    let seeds: Vec<Vec<u8>> = recorded().iter().map(|r| r.encode_to_vec()).collect();
    let (prepare, mut backend) = shipped();
    let limits = Limits::default();
    let mut rng = rng(1);
    let mut findings = Findings::new("request");
    let (mut iterations, mut forwards) = (0, 0);
    let started = Instant::now();
    while started.elapsed() < budget() {
        let mut bytes = seeds[rng.random_range(0..seeds.len())].clone();
        for _ in 0..rng.random_range(1..=3) {
            if rng.random_bool(0.3) {
                mutate_bytes(&mut rng, &mut bytes);
            } else if let Ok(mut req) = pb::SceneRequest::decode(bytes.as_slice()) {
                mutate_request(&mut rng, &mut req);
                bytes = req.encode_to_vec();
            }
        }
        iterations += 1;
        match no_panic(|| serve(&bytes, &prepare, &mut backend, &limits)) {
            Ok(Ok(ran)) => forwards += usize::from(ran),
            Ok(Err(what)) => findings.add(what, &bytes),
            Err(panic) => findings.add(format!("panic: {panic}"), &bytes),
        }
    }
    eprintln!("{forwards} of {iterations} mutated requests reached the model");
    assert!(forwards > 0, "no mutated request reached the model");
    findings.assert_none(iterations);
}

// ---------------------------------------------------------------- AV2 files → scenes

fn scenario_dirs() -> Vec<PathBuf> {
    let dir = data().join("av2/scenarios");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert!(dirs.len() >= 5, "{}: fixtures missing", dir.display());
    dirs
}

/// A read scene through validation and graph building: after validation accepts it, graph building
/// must not fail.
fn validate_and_build(mut scene: Scene, prepare: &LanetPrepare) -> Result<(), String> {
    if scene.validate(&Limits::default()).is_err() {
        return Ok(());
    }
    let targets: Vec<usize> = (0..scene.agents.len())
        .filter(|&i| scene.agents[i].current().is_some())
        .collect();
    if targets.is_empty() {
        return Ok(());
    }
    prepare
        .prepare(&scene, &targets)
        .map(drop)
        .map_err(|e| format!("graph building failed on a valid scene: {e:#}"))
}

#[test]
fn mutated_parquet_is_read_or_refused_naming_the_file() {
    let dirs = scenario_dirs();
    let mut seeds = Vec::new();
    for d in &dirs {
        let (parquet, map) = av2::scenario_files(d).unwrap();
        let map = av2::read_log_map(&map).unwrap().to_map();
        seeds.push((std::fs::read(&parquet).unwrap(), map));
    }
    let (prepare, _) = shipped();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("scenario_fuzz.parquet");
    let mut rng = rng(2);
    let mut findings = Findings::new("parquet");
    let (mut iterations, mut read) = (0, 0);
    let started = Instant::now();
    while started.elapsed() < budget() {
        let (seed, map) = &seeds[rng.random_range(0..seeds.len())];
        let mut bytes = seed.clone();
        for _ in 0..rng.random_range(1..=4) {
            mutate_bytes(&mut rng, &mut bytes);
        }
        std::fs::write(&path, &bytes).unwrap();
        iterations += 1;
        let outcome = no_panic(|| match av2::read_tracks(&path) {
            Err(e) if e.to_string().contains("scenario_fuzz.parquet") => Ok(false),
            Err(e) => Err(format!("an error that does not name the file: {e}")),
            Ok(tracks) => {
                let scene = Scene {
                    scenario_id: tracks.scenario_id.clone(),
                    city: tracks.city.clone(),
                    start_timestamp_ns: tracks.start_timestamp_ns,
                    agents: tracks.into_agents(),
                    map: map.clone(),
                };
                validate_and_build(scene, &prepare).map(|()| true)
            }
        });
        match outcome {
            Ok(Ok(ok)) => read += usize::from(ok),
            Ok(Err(what)) => findings.add(what, &bytes),
            Err(panic) => findings.add(format!("panic: {panic}"), &bytes),
        }
    }
    eprintln!("{read} of {iterations} mutated parquet files read");
    findings.assert_none(iterations);
}

/// JSON-aware mutation: a random node of the document replaced, emptied, dropped or duplicated.
fn mutate_json(rng: &mut ChaCha8Rng, node: &mut serde_json::Value) {
    use serde_json::Value;
    // Walk down a random path, then mutate there.
    let children = match &*node {
        Value::Array(a) => a.len(),
        Value::Object(o) => o.len(),
        _ => 0,
    };
    if children > 0 && rng.random_bool(0.8) {
        let i = rng.random_range(0..children);
        let child = match node {
            Value::Array(a) => a.get_mut(i),
            Value::Object(o) => o.values_mut().nth(i),
            _ => None,
        };
        if let Some(child) = child {
            return mutate_json(rng, child);
        }
    }
    match rng.random_range(0..6) {
        0 => {
            let v = float(rng);
            *node = serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number);
        }
        1 => *node = Value::from(rng.random::<i64>()),
        2 => {
            let s = ["", "x", "-1", "1e400", "VEHICLE"][rng.random_range(0..5)];
            *node = Value::String(s.into());
        }
        3 => match node {
            Value::Array(a) => a.clear(),
            Value::Object(o) => o.clear(),
            _ => *node = Value::Null,
        },
        4 => match node {
            Value::Array(a) if !a.is_empty() => {
                let i = rng.random_range(0..a.len());
                let v = a[i].clone();
                a.push(v);
            }
            Value::Object(o) if !o.is_empty() => {
                let key = o.keys().nth(rng.random_range(0..o.len())).cloned();
                if let Some(k) = key {
                    o.remove(&k);
                }
            }
            _ => *node = Value::Array(Vec::new()),
        },
        _ => *node = Value::Bool(rng.random()),
    }
}

#[test]
fn mutated_map_json_is_read_or_refused_naming_the_file() {
    let mut seeds = Vec::new();
    for d in scenario_dirs() {
        let (parquet, map) = av2::scenario_files(&d).unwrap();
        let agents = av2::read_tracks(&parquet).unwrap().into_agents();
        seeds.push((std::fs::read(&map).unwrap(), agents));
    }
    let maps = data().join("av2/maps");
    let first_agents = seeds[0].1.clone();
    for entry in std::fs::read_dir(&maps).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|x| x == "json") {
            seeds.push((std::fs::read(&path).unwrap(), first_agents.clone()));
        }
    }
    let parsed: Vec<serde_json::Value> = seeds
        .iter()
        .map(|(bytes, _)| serde_json::from_slice(bytes).unwrap())
        .collect();
    let (prepare, _) = shipped();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("log_map_archive_fuzz.json");
    let mut rng = rng(3);
    let mut findings = Findings::new("map-json");
    let (mut iterations, mut read) = (0, 0);
    let started = Instant::now();
    while started.elapsed() < budget() {
        let k = rng.random_range(0..seeds.len());
        let bytes = if rng.random_bool(0.2) {
            let mut bytes = seeds[k].0.clone();
            mutate_bytes(&mut rng, &mut bytes);
            bytes
        } else {
            let mut value = parsed[k].clone();
            for _ in 0..rng.random_range(1..=4) {
                mutate_json(&mut rng, &mut value);
            }
            serde_json::to_vec(&value).unwrap()
        };
        std::fs::write(&path, &bytes).unwrap();
        iterations += 1;
        let agents = &seeds[k].1;
        let outcome = no_panic(|| match av2::read_log_map(&path) {
            Err(e) if e.to_string().contains("log_map_archive_fuzz.json") => Ok(false),
            Err(e) => Err(format!("an error that does not name the file: {e}")),
            Ok(map) => {
                let scene = Scene {
                    scenario_id: "fuzz".into(),
                    city: String::new(),
                    start_timestamp_ns: 0.0,
                    agents: agents.clone(),
                    map: map.to_map(),
                };
                validate_and_build(scene, &prepare).map(|()| true)
            }
        });
        match outcome {
            Ok(Ok(ok)) => read += usize::from(ok),
            Ok(Err(what)) => findings.add(what, &bytes),
            Err(panic) => findings.add(format!("panic: {panic}"), &bytes),
        }
    }
    eprintln!("{read} of {iterations} mutated map archives read");
    findings.assert_none(iterations);
}

// ---------------------------------------------------------------- what the fuzzers found

/// Found by the map fuzzer: a drivable area with a point far out made the reader densify its ring
/// into ~10²⁹⁸ points (an allocation abort). Such coordinates are refused, and so are rings within
/// bounds that would still give more road-edge points than a scene may hold.
#[test]
fn map_archives_with_far_or_endless_rings_are_refused_naming_the_file() {
    let (_, map) = av2::scenario_files(&scenario_dirs()[0]).unwrap();
    let original: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&map).unwrap()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("log_map_archive_far.json");
    let first_area = |v: &mut serde_json::Value| -> serde_json::Value {
        let areas = v["drivable_areas"].as_object_mut().unwrap();
        let (_, area) = areas.iter_mut().next().unwrap();
        area["area_boundary"].take()
    };

    let mut far = original.clone();
    let mut ring = first_area(&mut far);
    ring[0]["x"] = serde_json::json!(1e300);
    far["drivable_areas"]
        .as_object_mut()
        .unwrap()
        .values_mut()
        .next()
        .unwrap()["area_boundary"] = ring;
    std::fs::write(&path, serde_json::to_vec(&far).unwrap()).unwrap();
    let e = av2::read_log_map(&path).unwrap_err().to_string();
    assert!(
        e.contains("log_map_archive_far.json") && e.contains("area_boundary"),
        "{e}"
    );

    // Within ±10⁶ m, but 400 segments of ~1.4·10⁶ m: ~2.8·10⁷ road-edge points.
    let mut endless = original;
    let zigzag: Vec<serde_json::Value> = (0..400)
        .map(|i| serde_json::json!({"x": if i % 2 == 0 { -7e5 } else { 7e5 }, "y": i as f64, "z": 0.0}))
        .collect();
    endless["drivable_areas"]
        .as_object_mut()
        .unwrap()
        .values_mut()
        .next()
        .unwrap()["area_boundary"] = serde_json::Value::Array(zigzag);
    std::fs::write(&path, serde_json::to_vec(&endless).unwrap()).unwrap();
    let e = av2::read_log_map(&path).unwrap_err().to_string();
    assert!(e.contains("road-edge points"), "{e}");
}
