//! `provenance.json` of an imported model folder: where its weights came from (file name and
//! SHA-256 of the checkpoint), the checkpoint's hyper-parameters and training counters.

use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};

pub const PROVENANCE_FILE: &str = "provenance.json";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Source {
    /// What kind of file it was (`qcnet-lightning-checkpoint`).
    pub format: String,
    /// File name, as given to `lanet import`.
    pub file: String,
    /// SHA-256 of the whole file, lowercase hex.
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub source: Source,
    /// The program that imported it (`lanet <version>`).
    pub imported_by: String,
    /// Training epoch and step at which the checkpoint was saved, when it says.
    pub epoch: Option<i64>,
    pub global_step: Option<i64>,
    /// `pytorch-lightning_version` of the checkpoint, when present.
    pub lightning_version: Option<String>,
    /// The checkpoint's top-level keys (a full training checkpoint also holds `optimizer_states`,
    /// `lr_schedulers`, `callbacks`, `loops`).
    pub checkpoint_keys: Vec<String>,
    /// The checkpoint's `hyper_parameters`, as saved.
    pub hyper_parameters: serde_json::Map<String, serde_json::Value>,
}

impl Provenance {
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
    }

    /// `dir/provenance.json` when the folder has one (an imported model); a folder without it (a
    /// model trained here) is `None`, a damaged one an error naming the file.
    pub fn load_from_dir(dir: &Path) -> anyhow::Result<Option<Provenance>> {
        let path = dir.join(PROVENANCE_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        let p = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a provenance record", path.display()))?;
        Ok(Some(p))
    }
}
