//! What the load test sends: scenes loaded from files or generated, each as one map and a sequence of
//! ticks (agent sets) over it.
//!
//! A scene that knows its future (AV2 train/val scenarios, synthetic scenes) gives 61 ticks: 50-step
//! history windows sliding over its 110 steps, as a simulator sees the same traffic advance at
//! 10 Hz. A recorded request (`lanet record`, no future) gives one tick, resent as it is.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use prost::Message;

use crate::client::encode::{map_to_proto, request_from_scene};
use crate::scene::synth::{self, SynthConfig};
use crate::scene::{av2, Agent, Limits, Map, Scene, State, HISTORY_STEPS, TOTAL_STEPS};
use crate::serve::pb;

/// One request's agents and the forecasts a correct answer holds.
#[derive(Clone, Debug)]
pub struct Tick {
    pub agents: Vec<pb::Agent>,
    /// The agent ids the response must forecast, in order: the request's targets, or by default
    /// every agent observed at the current step.
    pub expected: Arc<[String]>,
}

/// One scene to replay: its map and its ticks.
#[derive(Clone, Debug)]
pub struct Source {
    /// Where it came from (file stem, scenario id or `synth-<seed>`), for messages.
    pub name: String,
    pub map: pb::Map,
    /// The request's other fields (targets, timeout, scales), kept from a recorded request.
    pub template: pb::SceneRequest,
    /// At least one.
    pub ticks: Vec<Tick>,
}

impl Source {
    /// A recorded request. Its map must be inline: the load test sends it itself.
    pub fn from_request(name: &str, request: pb::SceneRequest) -> anyhow::Result<Source> {
        let mut template = request;
        let map = match template.map_source.take() {
            Some(pb::scene_request::MapSource::Map(map)) => map,
            Some(pb::scene_request::MapSource::MapId(_)) => anyhow::bail!(
                "{name}: refers to its map by map_id; the load test needs requests with the map inline"
            ),
            None => anyhow::bail!("{name}: holds neither map nor map_id"),
        };
        let agents = std::mem::take(&mut template.agents);
        if agents.is_empty() {
            anyhow::bail!("{name}: the request has no agents");
        }
        let tick = tick(agents, &template.target_agent_ids);
        Ok(Source {
            name: name.to_string(),
            map,
            template,
            ticks: vec![tick],
        })
    }

    /// A scene: validated as `lanet record` validates it, then cut into its history windows.
    pub fn from_scene(name: &str, scene: &Scene) -> anyhow::Result<Source> {
        let mut scene = scene.clone();
        scene
            .validate(&Limits::default())
            .with_context(|| format!("{name}: invalid scene"))?;
        // Without a future there is nothing to advance to: the recorded history is the only tick.
        let windows = if scene.has_future() {
            TOTAL_STEPS - HISTORY_STEPS + 1
        } else {
            1
        };
        let ticks: Vec<Tick> = (0..windows)
            .filter_map(|start| {
                let agents = window(&scene, start);
                let t = tick(agents, &[]);
                // A window where nobody is observed now has nothing to forecast.
                (!t.expected.is_empty()).then_some(t)
            })
            .collect();
        if ticks.is_empty() {
            anyhow::bail!("{name}: no agent is observed at the current step");
        }
        Ok(Source {
            name: name.to_string(),
            map: map_to_proto(&scene.map),
            template: pb::SceneRequest::default(),
            ticks,
        })
    }

    /// The request of tick `i` (modulo the tick count), with its map inline or by id.
    pub fn request(&self, i: usize, map_id: Option<&str>, request_id: String) -> pb::SceneRequest {
        let tick = &self.ticks[i % self.ticks.len()];
        pb::SceneRequest {
            request_id,
            agents: tick.agents.clone(),
            map_source: Some(match map_id {
                Some(id) => pb::scene_request::MapSource::MapId(id.to_string()),
                None => pb::scene_request::MapSource::Map(self.map.clone()),
            }),
            ..self.template.clone()
        }
    }
}

fn tick(agents: Vec<pb::Agent>, targets: &[String]) -> Tick {
    let expected: Vec<String> = if targets.is_empty() {
        agents
            .iter()
            .filter(|a| a.history.last().is_some_and(|s| !s.missing))
            .map(|a| a.id.clone())
            .collect()
    } else {
        targets.to_vec()
    };
    Tick {
        agents,
        expected: expected.into(),
    }
}

/// The agents of the 50-step window starting at step `start` of the scene's history + future, as
/// `request_from_scene` converts them. Agents never observed in the window are left out (they would
/// be padding only).
fn window(scene: &Scene, start: usize) -> Vec<pb::Agent> {
    let unobserved = State::default();
    let agents = scene
        .agents
        .iter()
        .filter_map(|a| {
            let future = a.future.as_deref().unwrap_or(&[]);
            let state = |t: usize| {
                let s = if t < HISTORY_STEPS {
                    a.history.get(t)
                } else {
                    future.get(t - HISTORY_STEPS)
                };
                *s.unwrap_or(&unobserved)
            };
            let history: Vec<State> = (start..start + HISTORY_STEPS).map(state).collect();
            history.iter().any(|s| s.observed).then(|| Agent {
                history,
                future: None,
                ..a.clone()
            })
        })
        .collect();
    let windowed = Scene {
        scenario_id: scene.scenario_id.clone(),
        city: scene.city.clone(),
        start_timestamp_ns: scene.start_timestamp_ns,
        agents,
        map: Map::default(),
    };
    request_from_scene(&windowed, "").agents
}

/// How many synthetic scenes a load test sends when it is given no scenes at all.
pub const DEFAULT_SYNTHETIC: u64 = 8;

/// The scenes of a load test: those under `paths`, then `synthetic` synthetic ones from `seed`; with
/// neither, [`DEFAULT_SYNTHETIC`] synthetic ones (so that `lanet loadtest` alone runs).
pub fn select(paths: &[PathBuf], synthetic: u64, seed: u64) -> anyhow::Result<Vec<Source>> {
    let mut sources = Vec::new();
    for path in paths {
        sources.extend(load(path)?);
    }
    let synthetic = if paths.is_empty() && synthetic == 0 {
        DEFAULT_SYNTHETIC
    } else {
        synthetic
    };
    sources.extend(self::synthetic(synthetic, seed)?);
    if sources.is_empty() {
        anyhow::bail!("nothing to send: the --scenes paths hold no scenes");
    }
    Ok(sources)
}

/// `count` synthetic scenes from seeds `seed`, `seed + 1`, ….
pub fn synthetic(count: u64, seed: u64) -> anyhow::Result<Vec<Source>> {
    (0..count)
        .map(|i| {
            let s = seed.wrapping_add(i);
            let scene = synth::generate(s, &SynthConfig::default());
            Source::from_scene(&format!("synth-{s}"), &scene)
        })
        .collect()
}

/// Scenes from `path`: a request file (`*.pb`, from `lanet record`), a `scenario_<id>.parquet` (its
/// map beside it), an AV2 scenario folder, or a folder of any of these (sorted by name).
pub fn load(path: &Path) -> anyhow::Result<Vec<Source>> {
    if path.is_file() {
        return load_file(path).map(|s| vec![s]);
    }
    if !path.is_dir() {
        anyhow::bail!("{}: no such file or folder", path.display());
    }
    if av2::scenario_files(path).is_ok() {
        return load_scenario_dir(path).map(|s| vec![s]);
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("{}: cannot list", path.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: cannot list", path.display()))?;
    entries.sort();
    let mut sources = Vec::new();
    for entry in entries {
        if entry.is_dir() && av2::scenario_files(&entry).is_ok() {
            sources.push(load_scenario_dir(&entry)?);
        } else if entry.is_file() && entry.extension().is_some_and(|e| e == "pb") {
            sources.push(load_file(&entry)?);
        }
    }
    if sources.is_empty() {
        anyhow::bail!(
            "{}: holds no request files (*.pb) and no AV2 scenario folders",
            path.display()
        );
    }
    Ok(sources)
}

fn load_scenario_dir(dir: &Path) -> anyhow::Result<Source> {
    let scene = av2::read_scenario_dir(dir)?;
    Source::from_scene(&scene.scenario_id.clone(), &scene)
}

fn load_file(path: &Path) -> anyhow::Result<Source> {
    let name = path.file_stem().map_or_else(
        || path.display().to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    match path.extension().and_then(|e| e.to_str()) {
        Some("parquet") => {
            let dir = path.parent().unwrap_or(Path::new("."));
            let (_, map) = av2::scenario_files(dir)?;
            let scene = av2::read_scenario(path, &map)?;
            Source::from_scene(&scene.scenario_id.clone(), &scene)
        }
        _ => {
            let bytes =
                std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
            let request = pb::SceneRequest::decode(bytes.as_slice())
                .with_context(|| format!("{}: not a lanet.v1.SceneRequest file", path.display()))?;
            Source::from_request(&name, request)
        }
    }
}
