//! Scores the model and the two baselines on the same scenes with the same code
//! ([`super::metrics`]): K = 6 and K = 1, on the focal agent (AV2's single-agent protocol) and on all
//! scored agents (focal + scored, AV2's multi-agent set).

use std::collections::HashMap;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use super::baselines::{constant_velocity, lane_following};
use super::metrics::{Accumulator, Summary, Truth};
use crate::forecast::Forecast;
use crate::graph::{Batch, SceneFeatures, SceneInputs, Targets};
use crate::model::{CaipCounts, LaNet, ModelDir, Overrides};
use crate::scene::{AgentCategory, Scene};

/// The forecasters compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Model,
    ConstantVelocity,
    LaneFollowing,
}

impl Method {
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Model => "model",
            Method::ConstantVelocity => "constant_velocity",
            Method::LaneFollowing => "lane_following",
        }
    }
}

/// Which agents a row scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scope {
    /// The focal agent of each scene.
    Focal,
    /// Every agent of category focal or scored.
    Scored,
}

/// One method on one scope, for K = 6 and K = 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub method: Method,
    pub scope: Scope,
    pub k6: Summary,
    pub k1: Summary,
}

/// The result of an evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub scenes: usize,
    pub rows: Vec<Row>,
    /// Scored agents the model could not decode (not observed at the current step): they are scored
    /// with the constant-velocity forecast in the model's rows, so every method sees the same agents.
    pub model_fallbacks: usize,
    /// Fraction of the decoder's agent–map (pl2m) edges CAIP kept, when the model prunes.
    pub caip_kept_fraction: Option<f64>,
    /// Mean model forward time per scene, in milliseconds.
    pub model_ms_per_scene: Option<f64>,
}

impl Report {
    pub fn row(&self, method: Method, scope: Scope) -> Option<&Row> {
        self.rows
            .iter()
            .find(|r| r.method == method && r.scope == scope)
    }

    /// A fixed-width table: one line per method and scope.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<18} {:<7} {:>6} {:>8} {:>8} {:>6} {:>9} {:>8} {:>8} {:>6}\n",
            "method",
            "agents",
            "n",
            "minADE6",
            "minFDE6",
            "MR6",
            "b-minFDE6",
            "minADE1",
            "minFDE1",
            "MR1"
        );
        for r in &self.rows {
            let scope = match r.scope {
                Scope::Focal => "focal",
                Scope::Scored => "scored",
            };
            s.push_str(&format!(
                "{:<18} {:<7} {:>6} {:>8.3} {:>8.3} {:>6.3} {:>9.3} {:>8.3} {:>8.3} {:>6.3}\n",
                r.method.as_str(),
                scope,
                r.k6.agents,
                r.k6.min_ade,
                r.k6.min_fde,
                r.k6.miss_rate,
                r.k6.brier_min_fde,
                r.k1.min_ade,
                r.k1.min_fde,
                r.k1.miss_rate
            ));
        }
        s
    }
}

/// The model's forecasts of one scene, by track id, in the global frame.
pub type SceneForecasts = HashMap<String, Forecast>;

/// The forecasts of `model` for the scored agents of `scene` (one scene alone in its forward), with
/// the CAIP counts of the forward.
pub fn model_forecasts(
    model: &LaNet,
    scene: &Scene,
) -> anyhow::Result<(SceneForecasts, Option<CaipCounts>)> {
    let (mut forecasts, caip) = model_forecasts_batch(model, std::slice::from_ref(scene))?;
    Ok((forecasts.pop().unwrap_or_default(), caip))
}

/// The forecasts of `model` for the scored agents of each of `scenes`, all in one forward: the path
/// serving takes (collate, forward, [`crate::model::ModelOutput::per_scene`]: each scene's
/// forecasts in its own global frame). The CAIP counts are the batch's.
pub fn model_forecasts_batch(
    model: &LaNet,
    scenes: &[Scene],
) -> anyhow::Result<(Vec<SceneForecasts>, Option<CaipCounts>)> {
    let cfg = model.config();
    // Scenes with no scored agent observed now stay out of the forward (nothing to decode).
    let mut inputs = Vec::with_capacity(scenes.len());
    let mut batched = Vec::with_capacity(scenes.len());
    for (i, scene) in scenes.iter().enumerate() {
        let features = SceneFeatures::from_scene(scene, cfg.map_style);
        let wanted: Vec<u32> = scene
            .agents
            .iter()
            .filter(|a| is_scored(a.category) && a.current().is_some())
            .filter_map(|a| features.agent_index(&a.id))
            .collect();
        if !wanted.is_empty() {
            inputs.push(SceneInputs::build(
                features,
                &cfg.graph_config(Targets::Agents(wanted)),
            ));
            batched.push(i);
        }
    }
    let mut out: Vec<SceneForecasts> = scenes.iter().map(|_| HashMap::new()).collect();
    if inputs.is_empty() {
        return Ok((out, None));
    }
    let ids = || {
        batched
            .iter()
            .map(|&i| scenes[i].scenario_id.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let batch = Batch::collate(&inputs);
    let output = model
        .forward(&batch.inputs, None)
        .with_context(|| format!("scenes {}: model forward failed", ids()))?;
    let per_scene = output
        .per_scene(&batch)
        .with_context(|| format!("scenes {}: cannot read the forecasts", ids()))?;
    for (&i, forecasts) in batched.iter().zip(per_scene) {
        out[i] = forecasts
            .into_iter()
            .map(|f| (f.agent_id.clone(), f))
            .collect();
    }
    Ok((out, output.caip.pl2m))
}

fn is_scored(c: AgentCategory) -> bool {
    matches!(c, AgentCategory::Focal | AgentCategory::Scored)
}

/// Accumulates every method × scope × K over scenes.
pub struct Evaluator {
    methods: Vec<Method>,
    acc: HashMap<(Method, Scope), [Accumulator; 2]>,
    scenes: usize,
    fallbacks: usize,
    caip: CaipCounts,
    caip_seen: bool,
    model_secs: f64,
    model_scenes: usize,
    num_modes: usize,
}

impl Evaluator {
    /// `methods` in the order the report lists them; `num_modes`: the K of the lane-following baseline
    /// (the model's K).
    pub fn new(methods: &[Method], num_modes: usize) -> Self {
        let mut acc = HashMap::new();
        for &m in methods {
            for s in [Scope::Focal, Scope::Scored] {
                acc.insert((m, s), [Accumulator::new(6), Accumulator::new(1)]);
            }
        }
        Evaluator {
            methods: methods.to_vec(),
            acc,
            scenes: 0,
            fallbacks: 0,
            caip: CaipCounts::default(),
            caip_seen: false,
            model_secs: 0.0,
            model_scenes: 0,
            num_modes,
        }
    }

    /// Records the CAIP counts and forward time of one model forward of one scene.
    pub fn record_model_run(&mut self, caip: Option<CaipCounts>, secs: f64) {
        self.record_model_batch(caip, secs, 1);
    }

    /// Records the CAIP counts and forward time of one model forward of `scenes` scenes.
    pub fn record_model_batch(&mut self, caip: Option<CaipCounts>, secs: f64, scenes: usize) {
        if let Some(c) = caip {
            self.caip.kept += c.kept;
            self.caip.pruned += c.pruned;
            self.caip_seen = true;
        }
        self.model_secs += secs;
        self.model_scenes += scenes;
    }

    /// Scores one scene; `model` holds the model's forecasts when the model is among the methods.
    pub fn add_scene(&mut self, scene: &Scene, model: Option<&SceneForecasts>) {
        self.scenes += 1;
        for agent in &scene.agents {
            if !is_scored(agent.category) {
                continue;
            }
            let Some(truth) = Truth::of(agent) else {
                continue;
            };
            let Some(cv) = constant_velocity(agent) else {
                continue;
            };
            for &m in &self.methods {
                let owned;
                let forecast = match m {
                    Method::ConstantVelocity => &cv,
                    Method::LaneFollowing => {
                        owned = lane_following(agent, &scene.map, self.num_modes)
                            .unwrap_or_else(|| cv.clone());
                        &owned
                    }
                    Method::Model => match model.and_then(|f| f.get(&agent.id)) {
                        Some(f) => f,
                        None => {
                            self.fallbacks += 1;
                            &cv
                        }
                    },
                };
                let mut scopes = vec![Scope::Scored];
                if agent.category == AgentCategory::Focal {
                    scopes.push(Scope::Focal);
                }
                for s in scopes {
                    if let Some(a) = self.acc.get_mut(&(m, s)) {
                        a[0].add(forecast, &truth);
                        a[1].add(forecast, &truth);
                    }
                }
            }
        }
    }

    pub fn report(&self) -> Report {
        let mut rows = Vec::new();
        for &m in &self.methods {
            for s in [Scope::Focal, Scope::Scored] {
                if let Some(a) = self.acc.get(&(m, s)) {
                    rows.push(Row {
                        method: m,
                        scope: s,
                        k6: a[0].summary(),
                        k1: a[1].summary(),
                    });
                }
            }
        }
        let total = self.caip.kept + self.caip.pruned;
        Report {
            scenes: self.scenes,
            rows,
            model_fallbacks: self.fallbacks,
            caip_kept_fraction: (self.caip_seen && total > 0)
                .then(|| self.caip.kept as f64 / total as f64),
            model_ms_per_scene: (self.model_scenes > 0)
                .then(|| 1e3 * self.model_secs / self.model_scenes as f64),
        }
    }
}

/// Evaluates `model` (if any, in evaluation mode) and both baselines on `scenes`, one scene per
/// forward; `on_scene` sees every scene with the model's forecasts (e.g. to collect a submission).
pub fn evaluate_with<I>(
    model: Option<&LaNet>,
    scenes: I,
    on_scene: impl FnMut(&Scene, &SceneForecasts) -> anyhow::Result<()>,
) -> anyhow::Result<Report>
where
    I: IntoIterator<Item = anyhow::Result<Scene>>,
{
    evaluate_batched(model, scenes, 1, on_scene)
}

/// [`evaluate_with`] with up to `batch` scenes in one model forward ([`model_forecasts_batch`]);
/// the metrics are those of one scene per forward (batched forecasts equal the scene alone).
pub fn evaluate_batched<I>(
    model: Option<&LaNet>,
    scenes: I,
    batch: usize,
    mut on_scene: impl FnMut(&Scene, &SceneForecasts) -> anyhow::Result<()>,
) -> anyhow::Result<Report>
where
    I: IntoIterator<Item = anyhow::Result<Scene>>,
{
    if batch == 0 {
        anyhow::bail!("evaluate: a batch of 0 scenes");
    }
    let mut methods = vec![Method::ConstantVelocity, Method::LaneFollowing];
    let k = model.map_or(6, |m| m.config().num_modes);
    if let Some(m) = model {
        if m.mode() == crate::model::Mode::Training {
            anyhow::bail!("evaluate: the model is in training mode (CAIP would not prune)");
        }
        methods.insert(0, Method::Model);
    }
    let mut ev = Evaluator::new(&methods, k);
    let empty = SceneForecasts::new();
    let mut pending: Vec<Scene> = Vec::with_capacity(batch);
    let mut scenes = scenes.into_iter().peekable();
    while let Some(scene) = scenes.next() {
        pending.push(scene?);
        if pending.len() < batch && scenes.peek().is_some() {
            continue;
        }
        match model {
            Some(m) => {
                let t0 = std::time::Instant::now();
                let (forecasts, caip) = model_forecasts_batch(m, &pending)?;
                ev.record_model_batch(caip, t0.elapsed().as_secs_f64(), pending.len());
                for (scene, f) in pending.iter().zip(&forecasts) {
                    ev.add_scene(scene, Some(f));
                    on_scene(scene, f)?;
                }
            }
            None => {
                for scene in &pending {
                    ev.add_scene(scene, None);
                    on_scene(scene, &empty)?;
                }
            }
        }
        pending.clear();
    }
    Ok(ev.report())
}

/// [`evaluate_with`] over scenes in memory.
pub fn evaluate(model: Option<&LaNet>, scenes: &[Scene]) -> anyhow::Result<Report> {
    evaluate_with(model, scenes.iter().cloned().map(Ok), |_, _| Ok(()))
}

/// Loads a model folder (`config.json` + `model.safetensors`, as `lanet train` writes) for
/// evaluation ([`ModelDir::open`]); `caip_theta` replaces every learned CAIP threshold θ, for
/// threshold sweeps on fixed weights (a model without CAIP is refused).
pub fn load_model(dir: &std::path::Path, caip_theta: Option<f32>) -> anyhow::Result<LaNet> {
    Ok(ModelDir::open(dir, &Overrides { caip_theta })?.model)
}
