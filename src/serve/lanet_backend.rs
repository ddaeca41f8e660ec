//! The real backend: [`LaNet`] on the CPU. Preparation builds the scene's graph inputs
//! ([`SceneFeatures::from_scene`] + [`SceneInputs::build`]); a batch is [`Batch::collate`]d, its
//! cached map encodings are concatenated (a cached map skips the map encoder), and the global-frame
//! forecasts are split back per scene.

use std::path::Path;
use std::sync::{Arc, Mutex, PoisonError};

use anyhow::Context;
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use super::backend::{Backend, BatchOutput, ModelInfo, Prepare, SceneOutput, Work};
use super::lru::Lru;
use crate::forecast::Forecast;
use crate::graph::{has_features, Batch, MapGraph, SceneFeatures, SceneInputs, Targets};
use crate::import::provenance::Provenance;
use crate::model::dir::caip_thresholds;
use crate::model::{weights, Config, LaNet, MapEncoding, ModelDir, Overrides};
use crate::scene::Scene;

/// A prepared scene: its graph inputs, and for each requested target (in request order) its index in
/// the features (the features skip agents never observed, and the decoder orders targets by index).
pub struct LanetInput {
    pub inputs: SceneInputs,
    /// `(scene agent index, feature agent index)` per requested target.
    pub targets: Vec<(usize, u32)>,
}

/// Builds graph inputs with the model's graph settings, keeping the map's share of the graph
/// ([`MapGraph`]) of recently served maps: a map sent again or named by `map_id` is not rebuilt.
#[derive(Clone)]
pub struct LanetPrepare {
    cfg: Config,
    /// Map graphs by map content hash, shared by the prepare threads.
    maps: Arc<Mutex<Lru<String, Arc<MapGraph>>>>,
}

/// Map graphs kept by default, and the bytes they may hold together.
pub const MAP_GRAPHS: usize = 64;
pub const MAP_GRAPH_BYTES: usize = 256 << 20;

impl LanetPrepare {
    pub fn new(cfg: &Config) -> Self {
        LanetPrepare {
            cfg: cfg.clone(),
            maps: Arc::new(Mutex::new(Lru::with_max_bytes(MAP_GRAPHS, MAP_GRAPH_BYTES))),
        }
    }

    /// Keeping at most `capacity` map graphs (0: none, every scene builds its map's graph).
    pub fn with_map_graphs(self, capacity: usize) -> Self {
        LanetPrepare {
            maps: Arc::new(Mutex::new(Lru::with_max_bytes(capacity, MAP_GRAPH_BYTES))),
            ..self
        }
    }

    /// Map graphs held now.
    pub fn map_graphs(&self) -> usize {
        self.lock_maps().len()
    }

    // Every change under this lock is one call that leaves the store consistent.
    fn lock_maps(&self) -> std::sync::MutexGuard<'_, Lru<String, Arc<MapGraph>>> {
        self.maps.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The graph of `scene`'s map, from the store or built now (and kept).
    fn map_graph(&self, scene: &Scene, map_id: &str) -> Option<Arc<MapGraph>> {
        let key = map_id.to_string();
        if let Some(graph) = self.lock_maps().get(&key) {
            return Some(graph.clone());
        }
        let cfg = self.cfg.graph_config(Targets::CurrentObserved);
        let graph = Arc::new(MapGraph::new(&scene.map, self.cfg.map_style, &cfg)?);
        let bytes = graph.heap_bytes();
        self.lock_maps().insert_sized(key, graph.clone(), bytes);
        Some(graph)
    }

    fn build(
        &self,
        scene: &Scene,
        targets: &[usize],
        map: Option<&MapGraph>,
    ) -> anyhow::Result<LanetInput> {
        let features = match map {
            // Only the agents' ids are read below; the map graph fills the rest.
            Some(_) => None,
            None => Some(SceneFeatures::from_scene(scene, self.cfg.map_style)),
        };
        let agent_index = |id: &str| match &features {
            Some(f) => f.agent_index(id),
            None => observed_agent_index(scene, id),
        };
        let mut mapped = Vec::with_capacity(targets.len());
        for &t in targets {
            let id = &scene.agents.get(t).context("target out of range")?.id;
            let f = agent_index(id)
                .with_context(|| format!("target {} has no features", crate::scene::quoted(id)))?;
            mapped.push((t, f));
        }
        let list = mapped.iter().map(|&(_, f)| f).collect();
        let cfg = self.cfg.graph_config(Targets::Agents(list));
        let inputs = match (map, features) {
            (Some(graph), _) => graph.scene_inputs(scene, self.cfg.map_style, &cfg),
            (None, features) => SceneInputs::build(
                features.unwrap_or_else(|| SceneFeatures::from_scene(scene, self.cfg.map_style)),
                &cfg,
            ),
        };
        if inputs.targets.len() != mapped.len() {
            anyhow::bail!(
                "graph building decodes {} agents for {} targets",
                inputs.targets.len(),
                mapped.len()
            );
        }
        Ok(LanetInput {
            inputs,
            targets: mapped,
        })
    }
}

/// The feature row of agent `id`, as [`SceneFeatures::agent_index`] finds it, without building the
/// features.
fn observed_agent_index(scene: &Scene, id: &str) -> Option<u32> {
    scene
        .agents
        .iter()
        .filter(|a| has_features(a))
        .position(|a| a.id == id)
        .and_then(|i| u32::try_from(i).ok())
}

impl Prepare for LanetPrepare {
    type Input = LanetInput;

    fn prepare(&self, scene: &Scene, targets: &[usize]) -> anyhow::Result<LanetInput> {
        self.build(scene, targets, None)
    }

    fn prepare_on_map(
        &self,
        scene: &Scene,
        map_id: &str,
        targets: &[usize],
    ) -> anyhow::Result<LanetInput> {
        let graph = self.map_graph(scene, map_id);
        self.build(scene, targets, graph.as_deref())
    }

    fn input_bytes(&self, input: &LanetInput) -> usize {
        input.inputs.heap_bytes() + size_of_val(&input.targets[..])
    }
}

/// The model behind an `Arc`: the engine's workers share one copy of the weights.
pub struct LanetBackend {
    model: Arc<LaNet>,
}

impl LanetBackend {
    pub fn new(model: LaNet) -> Self {
        LanetBackend {
            model: Arc::new(model),
        }
    }
}

/// A model ready to serve: weights, what they are, and how their inputs are built.
pub struct LoadedModel {
    pub model: LaNet,
    pub info: ModelInfo,
}

impl LoadedModel {
    /// `dir/config.json` and `dir/model.safetensors` (and `dir/provenance.json` when the weights
    /// were imported).
    pub fn load(dir: &Path, name: &str, preset: &str) -> anyhow::Result<LoadedModel> {
        Self::load_with(dir, name, preset, None)
    }

    /// [`LoadedModel::load`], with every learned CAIP threshold replaced by `caip_theta` when given
    /// (measuring what pruning buys; the model id then names the threshold).
    pub fn load_with(
        dir: &Path,
        name: &str,
        preset: &str,
        caip_theta: Option<f32>,
    ) -> anyhow::Result<LoadedModel> {
        Self::from_dir(
            ModelDir::open(dir, &Overrides { caip_theta })?,
            name,
            preset,
        )
    }

    /// A model folder ([`ModelDir::open`]) under the folder's own name and its preset's.
    pub fn open(dir: &Path, overrides: &Overrides) -> anyhow::Result<LoadedModel> {
        let opened = ModelDir::open(dir, overrides)?;
        let (name, preset) = (opened.name.clone(), opened.config.preset_name());
        Self::from_dir(opened, &name, preset)
    }

    fn from_dir(opened: ModelDir, name: &str, preset: &str) -> anyhow::Result<LoadedModel> {
        let caip_theta = opened.overrides.caip_theta;
        let mut model_id = format!("{name}@{}", opened.digest);
        if let Some(theta) = caip_theta {
            model_id.push_str(&format!("+theta{theta}"));
        }
        let mut info = model_info(&opened.config, model_id, name, preset, opened.parameters);
        info.caip_thresholds = opened.caip_thresholds;
        info.source_sha256 = Provenance::load_from_dir(&opened.dir)?.map(|p| p.source.sha256);
        if let Some(theta) = caip_theta {
            info.caip_theta = theta.to_string().parse().ok();
        }
        Ok(LoadedModel {
            model: opened.model,
            info,
        })
    }

    /// Randomly initialised weights of `cfg`, for trying the service without trained weights. Not
    /// reproducible (candle's CPU generator cannot be seeded; `seed` only fixes the GRU's orthogonal
    /// blocks), so the model id carries a digest of the weights actually drawn.
    pub fn random(cfg: &Config, preset: &str, seed: u64) -> anyhow::Result<LoadedModel> {
        let varmap = candle_nn::VarMap::new();
        weights::init(cfg, &varmap, &Device::Cpu, seed)?;
        // Detached, as loaded weights are: training variables would take the composed (slower)
        // path instead of the inference kernels.
        let model = weights::detached(cfg, &varmap, &Device::Cpu)?;
        let parameters = weights::count_parameters(&varmap, "") as u64;
        let mut hasher = Sha256::new();
        let thresholds = {
            let names = varmap
                .data()
                .lock()
                .map_err(|_| anyhow::anyhow!("weights lock poisoned"))?;
            let mut sorted: Vec<(&String, &candle_core::Var)> = names.iter().collect();
            sorted.sort_by(|a, b| a.0.cmp(b.0));
            for (name, var) in sorted {
                hasher.update(name.as_bytes());
                for v in var.flatten_all()?.to_vec1::<f32>()? {
                    hasher.update(v.to_le_bytes());
                }
            }
            caip_thresholds(names.iter().map(|(n, v)| (n, v.as_tensor())))?
        };
        let digest: String = hasher
            .finalize()
            .iter()
            .take(6)
            .map(|b| format!("{b:02x}"))
            .collect();
        let name = format!("lanet-{preset}-random");
        let mut info = model_info(cfg, format!("{name}@{digest}"), &name, preset, parameters);
        info.caip_thresholds = thresholds;
        Ok(LoadedModel { model, info })
    }

    /// The three parts the server takes.
    pub fn into_parts(self) -> (LanetPrepare, LanetBackend, ModelInfo) {
        let prepare = LanetPrepare::new(self.model.config());
        (prepare, LanetBackend::new(self.model), self.info)
    }
}

fn model_info(
    cfg: &Config,
    model_id: String,
    name: &str,
    preset: &str,
    parameters: u64,
) -> ModelInfo {
    ModelInfo {
        model_id,
        name: name.to_string(),
        preset: preset.to_string(),
        parameter_count: parameters,
        num_modes: cfg.num_modes,
        horizon_steps: cfg.num_future_steps,
        // Through the shortest decimal form, so that θ = 0.7 (f32) reads 0.7, not 0.699999988.
        caip_theta: cfg
            .caip
            .as_ref()
            .and_then(|c| c.theta.to_string().parse().ok()),
        caip_thresholds: Vec::new(),
        has_scales: true,
        source_sha256: None,
    }
}

/// One scene's forecasts ([`crate::model::ModelOutput::per_scene`]) for its requested targets, in
/// request order. `input` is the scene's prepared input (its features name the agents).
pub fn scene_forecasts(
    forecasts: &[Forecast],
    input: &LanetInput,
) -> anyhow::Result<Vec<Forecast>> {
    let ids = &input.inputs.features.agent_ids;
    let mut out = Vec::with_capacity(input.targets.len());
    for &(scene_index, feature_index) in &input.targets {
        let f = ids
            .get(feature_index as usize)
            .and_then(|id| forecasts.iter().find(|f| &f.agent_id == id))
            .with_context(|| format!("no forecast for agent {scene_index}"))?;
        out.push(f.clone());
    }
    Ok(out)
}

impl Backend for LanetBackend {
    type Input = LanetInput;
    type MapEncoding = MapEncoding;

    fn forecast(
        &mut self,
        batch: &[Work<LanetInput, MapEncoding>],
    ) -> anyhow::Result<BatchOutput<MapEncoding>> {
        let mut encodings = Vec::with_capacity(batch.len());
        let mut fresh = Vec::with_capacity(batch.len());
        for w in batch {
            let (encoding, computed) = match &w.cached_map {
                Some(m) => (m.clone(), false),
                None => (self.model.encode_map(&w.input.inputs)?, true),
            };
            fresh.push(computed.then(|| encoding.clone()));
            encodings.push(encoding);
        }
        let collated = Batch::collate(batch.iter().map(|w| &w.input.inputs));
        // Scenes are concatenated in order, so are their polygons and points.
        let map = MapEncoding {
            x_pl: Tensor::cat(&encodings.iter().map(|e| &e.x_pl).collect::<Vec<_>>(), 0)?,
            x_pt: Tensor::cat(&encodings.iter().map(|e| &e.x_pt).collect::<Vec<_>>(), 0)?,
        };
        let output = self.model.forward(&collated.inputs, Some(&map))?;
        let per_scene = output.per_scene(&collated)?;
        let mut scenes = Vec::with_capacity(per_scene.len());
        for ((forecasts, w), map_encoding) in per_scene.iter().zip(batch).zip(fresh) {
            scenes.push(SceneOutput {
                agents: scene_forecasts(forecasts, &w.input)?,
                map_encoding,
            });
        }
        let (mut kept, mut pruned) = (0u64, 0u64);
        for c in [output.caip.pl2a, output.caip.pl2m].into_iter().flatten() {
            kept += c.kept as u64;
            pruned += c.pruned as u64;
        }
        Ok(BatchOutput {
            scenes,
            caip_kept: kept,
            caip_pruned: pruned,
        })
    }

    fn replica(&self) -> Option<Self> {
        Some(LanetBackend {
            model: self.model.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scene prepared on a kept map graph is the scene prepared from scratch; graphs are kept per
    /// map id, and not at all with capacity 0.
    #[test]
    fn kept_map_graphs_prepare_what_a_fresh_build_prepares() {
        use crate::scene::synth::{self, SynthConfig};
        let cfg = Config::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small/config.json"),
        )
        .unwrap();
        let prepare = LanetPrepare::new(&cfg);
        let scenes: Vec<Scene> = (0..2)
            .map(|seed| synth::generate(seed, &SynthConfig::default()))
            .collect();
        let current = |s: &Scene| -> Vec<usize> {
            (0..s.agents.len())
                .filter(|&i| s.agents[i].current().is_some())
                .collect()
        };
        let ids = ["a".repeat(64), "b".repeat(64)];
        for round in 0..2 {
            for (s, id) in scenes.iter().zip(&ids) {
                let targets = current(s);
                // The last target first: request order is kept.
                let targets: Vec<usize> = targets.iter().rev().copied().collect();
                let fresh = prepare.prepare(s, &targets).unwrap();
                let kept = prepare.prepare_on_map(s, id, &targets).unwrap();
                assert!(kept.inputs == fresh.inputs, "round {round}");
                assert_eq!(kept.targets, fresh.targets);
                // Fewer agents on the same map (the second round reads the kept graph).
                let fewer = Scene {
                    agents: s.agents[..s.agents.len() / 2 + 1].to_vec(),
                    ..s.clone()
                };
                let targets = current(&fewer);
                let kept = prepare.prepare_on_map(&fewer, id, &targets).unwrap();
                assert!(kept.inputs == prepare.prepare(&fewer, &targets).unwrap().inputs);
            }
            assert_eq!(prepare.map_graphs(), 2);
        }
        let none = LanetPrepare::new(&cfg).with_map_graphs(0);
        let targets = current(&scenes[0]);
        let built = none.prepare_on_map(&scenes[0], &ids[0], &targets).unwrap();
        assert!(built.inputs == prepare.prepare(&scenes[0], &targets).unwrap().inputs);
        assert_eq!(none.map_graphs(), 0);
    }

    /// The shipped model's thresholds moved away from the configured 0.7 in training; model info
    /// reports what the weights hold.
    #[test]
    fn model_info_reports_the_learned_thresholds() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small");
        let loaded = LoadedModel::load(&dir, "lanet-small", "small").unwrap();
        assert_eq!(loaded.info.caip_theta, Some(0.7));
        let t = &loaded.info.caip_thresholds;
        assert_eq!(
            t.iter().map(|(s, _)| s.as_str()).collect::<Vec<_>>(),
            ["pl2a", "pl2m"]
        );
        for (set, theta) in t {
            assert!(
                (0.0..1.0).contains(theta) && (theta - 0.7).abs() > 1e-3,
                "{set}: {theta}"
            );
        }
        let over = LoadedModel::load_with(&dir, "lanet-small", "small", Some(2.0)).unwrap();
        assert!(over.info.caip_thresholds.iter().all(|(_, t)| *t == 2.0));
    }
}
