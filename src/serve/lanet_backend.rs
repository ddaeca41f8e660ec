//! The real backend: [`LaNet`] on the CPU. Preparation builds the scene's graph inputs
//! ([`SceneFeatures::from_scene`] + [`SceneInputs::build`]); a batch is [`Batch::collate`]d, its
//! cached map encodings are concatenated (a cached map skips the map encoder), and the global-frame
//! forecasts are split back per scene.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use super::backend::{Backend, BatchOutput, ModelInfo, Prepare, SceneOutput, Work};
use crate::forecast::Forecast;
use crate::graph::{Batch, SceneFeatures, SceneInputs, Targets};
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

/// Builds graph inputs with the model's graph settings.
#[derive(Clone, Debug)]
pub struct LanetPrepare {
    cfg: Config,
}

impl LanetPrepare {
    pub fn new(cfg: &Config) -> Self {
        LanetPrepare { cfg: cfg.clone() }
    }
}

impl Prepare for LanetPrepare {
    type Input = LanetInput;

    fn prepare(&self, scene: &Scene, targets: &[usize]) -> anyhow::Result<LanetInput> {
        let features = SceneFeatures::from_scene(scene, self.cfg.map_style);
        let mut mapped = Vec::with_capacity(targets.len());
        for &t in targets {
            let id = &scene.agents.get(t).context("target out of range")?.id;
            let f = features
                .agent_index(id)
                .with_context(|| format!("target {} has no features", crate::scene::quoted(id)))?;
            mapped.push((t, f));
        }
        let list = mapped.iter().map(|&(_, f)| f).collect();
        let inputs = SceneInputs::build(features, &self.cfg.graph_config(Targets::Agents(list)));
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
