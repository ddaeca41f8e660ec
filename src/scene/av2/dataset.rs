//! A split of the AV2 motion-forecasting dataset on disk: `<root>/<split>/<scenario id>/…`, read one
//! scene at a time.

use std::path::{Path, PathBuf};

use super::scenario::read_scenario_dir;
use super::Av2Error;
use crate::scene::Scene;

/// The scenario folders of one split, sorted by name. Opening lists the folders only; scenes are read
/// when iterated.
#[derive(Clone, Debug)]
pub struct Dataset {
    dirs: Vec<PathBuf>,
}

impl Dataset {
    /// Lists the sub-folders of `<root>/<split>` (files next to them are ignored).
    pub fn open(root: &Path, split: &str) -> Result<Dataset, Av2Error> {
        let split_dir = root.join(split);
        let entries = std::fs::read_dir(&split_dir).map_err(|e| Av2Error::io(&split_dir, e))?;
        let mut dirs = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| Av2Error::io(&split_dir, e))?;
            let kind = entry
                .file_type()
                .map_err(|e| Av2Error::io(&entry.path(), e))?;
            // Follow symlinked folders too (datasets are often linked in from elsewhere).
            if kind.is_dir() || (kind.is_symlink() && entry.path().is_dir()) {
                dirs.push(entry.path());
            }
        }
        dirs.sort();
        Ok(Dataset { dirs })
    }

    /// The scenario folders, sorted.
    pub fn dirs(&self) -> &[PathBuf] {
        &self.dirs
    }

    pub fn len(&self) -> usize {
        self.dirs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dirs.is_empty()
    }

    /// The scenes in folder order, each read when the iterator reaches it; an unreadable scenario is an
    /// `Err` naming its file, and iteration can go on past it.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = Result<Scene, Av2Error>> + '_ {
        self.dirs.iter().map(|dir| read_scenario_dir(dir))
    }
}
