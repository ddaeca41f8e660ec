//! Import of an official QCNet checkpoint (the PyTorch Lightning checkpoint its training script
//! saves, e.g. the authors' published `QCNet_AV2.ckpt`) into a model folder: the model
//! configuration comes from the checkpoint's `hyper_parameters` (QCNet's constructor arguments), the
//! weights from its `state_dict`, whose names are the ones this crate's model reads.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use serde_json::{Map, Value};
use sha2::{Digest, Sha256};

use super::provenance::{Provenance, Source, PROVENANCE_FILE};
use super::torch::{to_json, Checkpoint};
use crate::graph::MapStyle;
use crate::model::{weights, Config};

/// QCNet constructor arguments that only matter for training, evaluation output or data loading
/// (the training script passes its data and trainer options through `**kwargs`, which Lightning
/// saves with the rest). Kept in the provenance, not needed by the model.
const NOT_ARCHITECTURE: &[&str] = &[
    "lr",
    "weight_decay",
    "T_max",
    "submission_dir",
    "submission_file_name",
    "root",
    "train_batch_size",
    "val_batch_size",
    "test_batch_size",
    "shuffle",
    "num_workers",
    "pin_memory",
    "persistent_workers",
    "train_raw_dir",
    "val_raw_dir",
    "test_raw_dir",
    "train_processed_dir",
    "val_processed_dir",
    "test_processed_dir",
    "train_transform",
    "val_transform",
    "test_transform",
    "accelerator",
    "devices",
    "max_epochs",
];

/// The reference caps every radius graph at 300 neighbours per query (not a constructor argument).
const REFERENCE_MAX_NEIGHBOURS: usize = 300;

/// Reads QCNet hyper-parameters (`hyper_parameters` of a checkpoint) into a model configuration,
/// refusing what this port does not implement with the key and value. Returns the configuration and
/// the keys it did not recognise (neither architecture nor known training options), which the
/// caller reports; the state dict's shapes are the check that they do not change the model.
pub fn config_from_hyper_parameters(
    hp: &Map<String, Value>,
) -> anyhow::Result<(Config, Vec<String>)> {
    let get = |key: &str| {
        hp.get(key).with_context(|| {
            format!("hyper_parameters has no `{key}` (a QCNet constructor argument)")
        })
    };
    let refuse = |key: &str, v: &Value, why: &str| -> anyhow::Error {
        anyhow::anyhow!("hyper-parameter {key} = {v} is not supported: {why}")
    };
    let uint = |key: &str| -> anyhow::Result<usize> {
        let v = get(key)?;
        v.as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| refuse(key, v, "expected a non-negative integer"))
    };
    let positive = |key: &str| -> anyhow::Result<usize> {
        let n = uint(key)?;
        if n == 0 {
            return Err(refuse(key, &Value::from(0), "must be positive"));
        }
        Ok(n)
    };
    let optional_steps = |key: &str, default: usize| -> anyhow::Result<usize> {
        match get(key)? {
            Value::Null => Ok(default),
            _ => positive(key),
        }
    };
    let radius = |key: &str| -> anyhow::Result<f32> {
        let v = get(key)?;
        match v.as_f64() {
            Some(r) if r.is_finite() && r > 0.0 => Ok(r as f32),
            _ => Err(refuse(key, v, "expected a positive number of metres")),
        }
    };
    let dataset = get("dataset")?;
    if dataset.as_str() != Some("argoverse_v2") {
        return Err(refuse(
            "dataset",
            dataset,
            "only argoverse_v2 (the Argoverse 2 preprocessing this crate implements)",
        ));
    }
    for key in ["input_dim", "output_dim"] {
        let v = get(key)?;
        if v.as_u64() != Some(2) {
            return Err(refuse(key, v, "only 2-D geometry (2) is implemented"));
        }
    }
    for (key, want) in [
        ("num_historical_steps", crate::scene::HISTORY_STEPS),
        ("num_future_steps", crate::scene::FUTURE_STEPS),
    ] {
        let v = get(key)?;
        if v.as_u64() != Some(want as u64) {
            return Err(refuse(
                key,
                v,
                &format!("Argoverse 2 scenes have {want} (the only supported value)"),
            ));
        }
    }
    let output_head = match get("output_head")? {
        Value::Bool(b) => *b,
        v => return Err(refuse("output_head", v, "expected true or false")),
    };
    let dropout = match get("dropout")?.as_f64() {
        Some(p) if (0.0..1.0).contains(&p) => p as f32,
        _ => {
            return Err(refuse(
                "dropout",
                get("dropout")?,
                "expected a value in [0, 1)",
            ))
        }
    };
    let num_historical_steps = uint("num_historical_steps")?;
    let num_future_steps = uint("num_future_steps")?;
    let num_recurrent_steps = positive("num_recurrent_steps")?;
    if num_future_steps % num_recurrent_steps != 0 {
        return Err(refuse(
            "num_recurrent_steps",
            get("num_recurrent_steps")?,
            "must divide num_future_steps",
        ));
    }
    let num_t2m_steps = optional_steps("num_t2m_steps", num_historical_steps)?;
    if num_t2m_steps > num_historical_steps {
        return Err(refuse(
            "num_t2m_steps",
            get("num_t2m_steps")?,
            "must not exceed num_historical_steps",
        ));
    }
    let cfg = Config {
        map_style: MapStyle::Qcnet,
        input_dim: 2,
        output_dim: 2,
        hidden_dim: positive("hidden_dim")?,
        num_freq_bands: positive("num_freq_bands")?,
        num_heads: positive("num_heads")?,
        head_dim: positive("head_dim")?,
        dropout,
        num_map_layers: uint("num_map_layers")?,
        num_agent_layers: uint("num_agent_layers")?,
        num_dec_layers: uint("num_dec_layers")?,
        num_recurrent_steps,
        num_modes: positive("num_modes")?,
        num_historical_steps,
        num_future_steps,
        pl2pl_radius: radius("pl2pl_radius")?,
        // The reference's `None` means "every earlier step".
        time_span: optional_steps("time_span", num_historical_steps)?,
        pl2a_radius: radius("pl2a_radius")?,
        a2a_radius: radius("a2a_radius")?,
        num_t2m_steps,
        pl2m_radius: radius("pl2m_radius")?,
        a2m_radius: radius("a2m_radius")?,
        max_neighbors: REFERENCE_MAX_NEIGHBOURS,
        pt2pt: None,
        caip: None,
        output_head,
        // QCNet trusts the reported headings; an imported model computes exactly what it computes.
        heading_repair: None,
    };
    cfg.validate()?;
    let architecture = [
        "dataset",
        "input_dim",
        "hidden_dim",
        "output_dim",
        "output_head",
        "num_historical_steps",
        "num_future_steps",
        "num_modes",
        "num_recurrent_steps",
        "num_freq_bands",
        "num_map_layers",
        "num_agent_layers",
        "num_dec_layers",
        "num_heads",
        "head_dim",
        "dropout",
        "pl2pl_radius",
        "time_span",
        "pl2a_radius",
        "a2a_radius",
        "num_t2m_steps",
        "pl2m_radius",
        "a2m_radius",
    ];
    let mut unknown: Vec<String> = hp
        .keys()
        .filter(|k| !architecture.contains(&k.as_str()) && !NOT_ARCHITECTURE.contains(&k.as_str()))
        .cloned()
        .collect();
    unknown.sort();
    Ok((cfg, unknown))
}

/// The sizes a configuration was read as, for errors about tensors that do not fit them.
fn sizes(cfg: &Config) -> String {
    format!(
        "hidden_dim {}, num_freq_bands {}, num_heads {} × head_dim {}, layers map {} / agent {} / \
         decoder {}, num_modes {}, num_recurrent_steps {}, output_head {}",
        cfg.hidden_dim,
        cfg.num_freq_bands,
        cfg.num_heads,
        cfg.head_dim,
        cfg.num_map_layers,
        cfg.num_agent_layers,
        cfg.num_dec_layers,
        cfg.num_modes,
        cfg.num_recurrent_steps,
        cfg.output_head
    )
}

/// What an import produced.
#[derive(Debug)]
pub struct Imported {
    pub config: Config,
    /// Tensors written (the checkpoint's, less the duplicate names of shared pre-norms).
    pub tensors: usize,
    /// Scalar parameters written.
    pub parameters: usize,
    /// Hyper-parameters that are neither architecture nor known training options.
    pub unknown_hyper_parameters: Vec<String>,
    pub provenance: Provenance,
}

/// A checkpoint read and checked against the model its hyper-parameters describe.
pub struct Checked {
    pub config: Config,
    /// The weights the model reads, by reference name.
    pub tensors: HashMap<String, Tensor>,
    pub unknown_hyper_parameters: Vec<String>,
    pub provenance: Provenance,
}

/// Reads `ckpt` and checks it completely (hyper-parameters supported, every tensor of the state
/// dict used by the model they describe, every model parameter present with its shape), without
/// writing anything.
pub fn check(ckpt: &Path) -> anyhow::Result<Checked> {
    let file = ckpt.display().to_string();
    let bytes = std::fs::read(ckpt).with_context(|| format!("{file}: cannot read"))?;
    let sha256: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let size = bytes.len() as u64;
    let mut checkpoint = Checkpoint::from_bytes(bytes, &file)?;
    let hp = match checkpoint.get("hyper_parameters").map(to_json) {
        Some(Value::Object(hp)) => hp,
        Some(_) => bail!("{file}: `hyper_parameters` is not a dict of named values"),
        None => bail!(
            "{file}: no `hyper_parameters` (the model sizes); top-level keys: {}",
            checkpoint.keys().join(", ")
        ),
    };
    let (config, unknown) =
        config_from_hyper_parameters(&hp).with_context(|| format!("{file}: hyper_parameters"))?;
    let all = checkpoint.tensors("state_dict")?;
    let (_, used) = weights::from_tensors_with_usage(&config, all.clone(), &file, &Device::Cpu)
        .map_err(|e| {
            anyhow::anyhow!(
                "{e}\n(the model built from the checkpoint's hyper_parameters: {})",
                sizes(&config)
            )
        })?;
    let tensors: HashMap<String, Tensor> =
        all.into_iter().filter(|(n, _)| used.contains(n)).collect();
    let int = |key: &str| checkpoint.get(key).and_then(|o| to_json(o).as_i64());
    let provenance = Provenance {
        source: Source {
            format: "qcnet-lightning-checkpoint".into(),
            file: ckpt
                .file_name()
                .map_or_else(|| file.clone(), |n| n.to_string_lossy().into_owned()),
            sha256,
            bytes: size,
        },
        imported_by: format!("lanet {}", env!("CARGO_PKG_VERSION")),
        epoch: int("epoch"),
        global_step: int("global_step"),
        lightning_version: checkpoint
            .get("pytorch-lightning_version")
            .and_then(|o| to_json(o).as_str().map(str::to_string)),
        checkpoint_keys: checkpoint.keys(),
        hyper_parameters: hp,
    };
    Ok(Checked {
        config,
        tensors,
        unknown_hyper_parameters: unknown,
        provenance,
    })
}

/// Imports `ckpt` into the model folder `out` (`config.json`, `model.safetensors`,
/// `provenance.json`), which `lanet serve/eval/bench` load. Refuses to overwrite a model folder
/// unless `overwrite`.
pub fn import(ckpt: &Path, out: &Path, overwrite: bool) -> anyhow::Result<Imported> {
    let checked = check(ckpt)?;
    let targets: Vec<PathBuf> = ["config.json", "model.safetensors", PROVENANCE_FILE]
        .iter()
        .map(|n| out.join(n))
        .collect();
    if !overwrite {
        if let Some(existing) = targets.iter().find(|p| p.exists()) {
            bail!(
                "{}: already exists (pass --force to overwrite the model folder)",
                existing.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    checked.config.save(&targets[0])?;
    candle_core::safetensors::save(&checked.tensors, &targets[1])
        .with_context(|| format!("{}: cannot write", targets[1].display()))?;
    checked.provenance.save(&targets[2])?;
    Ok(Imported {
        parameters: checked.tensors.values().map(Tensor::elem_count).sum(),
        tensors: checked.tensors.len(),
        config: checked.config,
        unknown_hyper_parameters: checked.unknown_hyper_parameters,
        provenance: checked.provenance,
    })
}
