//! A model folder as `lanet train` and `lanet import` write it: `config.json` and
//! `model.safetensors`. Serving, evaluation, rendering and benchmarks open it here, so that they
//! load the same model and refuse the same mistakes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use sha2::{Digest, Sha256};

use super::{weights, Config, LaNet};

/// Changes to a model as it loads.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Overrides {
    /// Replaces every learned CAIP threshold θ (tensors named `*.theta`): to measure what pruning
    /// buys (a large value such as 2 keeps every edge). A model without CAIP is refused.
    pub caip_theta: Option<f32>,
}

/// An opened model folder: the model in [`super::Mode::Inference`] and what identifies it.
pub struct ModelDir {
    pub dir: PathBuf,
    /// The folder's own name (`models/lanet-small` → `lanet-small`), or `lanet`.
    pub name: String,
    pub config: Config,
    pub model: LaNet,
    /// The first 6 bytes of the weights file's SHA-256, in hex.
    pub digest: String,
    /// Scalar parameters in the weights file.
    pub parameters: u64,
    /// The CAIP thresholds the loaded weights hold (after the overrides), by edge set, sorted.
    pub caip_thresholds: Vec<(String, f64)>,
    pub overrides: Overrides,
}

impl ModelDir {
    /// Opens `dir/config.json` and `dir/model.safetensors` (strict: missing, extra and mis-shaped
    /// tensors are refused), applying `overrides`.
    pub fn open(dir: &Path, overrides: &Overrides) -> anyhow::Result<ModelDir> {
        let config = Config::load(&dir.join("config.json"))?;
        let weights_path = dir.join("model.safetensors");
        let bytes = std::fs::read(&weights_path)
            .with_context(|| format!("{}: cannot read", weights_path.display()))?;
        let digest: String = Sha256::digest(&bytes)
            .iter()
            .take(6)
            .map(|b| format!("{b:02x}"))
            .collect();
        let mut tensors: HashMap<String, Tensor> =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
                .with_context(|| format!("{}: not a safetensors file", weights_path.display()))?;
        let parameters = tensors.values().map(|t| t.elem_count() as u64).sum();
        if let Some(theta) = overrides.caip_theta {
            if weights::set_caip_theta(&mut tensors, theta)? == 0 {
                anyhow::bail!("--caip-theta {theta}: {} has no CAIP", dir.display());
            }
        }
        let caip_thresholds = caip_thresholds(&tensors)?;
        let file = weights_path.display().to_string();
        let model = weights::from_tensors(&config, tensors, &file, &Device::Cpu)?;
        let name = dir
            .canonicalize()
            .ok()
            .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "lanet".to_string());
        Ok(ModelDir {
            dir: dir.to_path_buf(),
            name,
            config,
            model,
            digest,
            parameters,
            caip_thresholds,
            overrides: *overrides,
        })
    }
}

/// The CAIP thresholds held by named weights (`….caip_pl2m.theta` → `pl2m`), sorted by edge set.
pub fn caip_thresholds<'a>(
    tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
) -> anyhow::Result<Vec<(String, f64)>> {
    let mut out = Vec::new();
    for (name, t) in tensors {
        let Some(stem) = name.strip_suffix(".theta") else {
            continue;
        };
        let set = stem.rsplit('.').next().unwrap_or(stem);
        let set = set.strip_prefix("caip_").unwrap_or(set).to_string();
        let theta = t
            .flatten_all()?
            .to_vec1::<f32>()?
            .first()
            .copied()
            .with_context(|| format!("{name}: empty threshold"))?;
        // Shortest decimal form, so that θ = 0.7 (f32) reads 0.7, not 0.699999988.
        out.push((set, theta.to_string().parse()?));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}
