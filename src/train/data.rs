//! Training data: scenes from the synthetic world (generated on the fly) or from an AV2 split on disk,
//! turned into collated graph batches by a background thread while the model trains.
//!
//! The batch of step `s` is a pure function of the data source, its seed, the batch size and `s`
//! (synthetic: seeds `seed + s·B …`; AV2: a seeded permutation per epoch), so a resumed run sees
//! exactly the batches the uninterrupted run would have seen, and no data RNG state needs saving.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;

use anyhow::Context;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::graph::{Batch, SceneFeatures, SceneInputs, Targets};
use crate::model::Config;
use crate::scene::synth::{self, SynthConfig};
use crate::scene::{av2, Limits, Scene};

/// Where training scenes come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DataSource {
    /// The synthetic world; step `s` uses seeds `seed + s·B .. seed + (s+1)·B`.
    Synthetic { seed: u64 },
    /// The scenario folders of one AV2 split (`<root>/<split>`).
    Av2 { split_dir: PathBuf },
}

impl DataSource {
    /// Parses `synthetic`, `synthetic:SEED` or `av2:<root>/<split>`.
    pub fn parse(text: &str) -> anyhow::Result<DataSource> {
        if text == "synthetic" {
            return Ok(DataSource::Synthetic { seed: 0 });
        }
        if let Some(seed) = text.strip_prefix("synthetic:") {
            let seed = seed
                .parse()
                .with_context(|| format!("--data {text:?}: the seed must be an integer"))?;
            return Ok(DataSource::Synthetic { seed });
        }
        if let Some(dir) = text.strip_prefix("av2:") {
            if dir.is_empty() {
                anyhow::bail!("--data {text:?}: give the split folder, e.g. av2:/data/av2/train");
            }
            return Ok(DataSource::Av2 {
                split_dir: PathBuf::from(dir),
            });
        }
        anyhow::bail!(
            "--data {text:?}: expected `synthetic`, `synthetic:SEED` or `av2:<root>/<split>`"
        )
    }
}

/// Validates a scene and builds its model inputs (every agent with a predict-mask step is a target,
/// QCNet's multi-agent training). `None` when the scene has nothing to predict — including test-split
/// scenes, which carry no future (their predict mask covers every step, with nothing to regress on).
pub fn scene_inputs(scene: &mut Scene, cfg: &Config) -> anyhow::Result<Option<SceneInputs>> {
    scene
        .validate(&Limits::default())
        .with_context(|| format!("scene {} is invalid", scene.scenario_id))?;
    if !scene.has_future() {
        return Ok(None);
    }
    let features = SceneFeatures::from_scene(scene, cfg.map_style);
    let inputs = SceneInputs::build(features, &cfg.graph_config(Targets::PredictMask));
    Ok((!inputs.targets.is_empty()).then_some(inputs))
}

/// A fixed held-out synthetic set: seeds `seed .. seed + count`.
pub fn synthetic_set(seed: u64, count: usize) -> Vec<Scene> {
    synth::generate_batch(seed, count, &SynthConfig::default()).collect()
}

/// One training batch.
pub struct TrainBatch {
    pub step: usize,
    pub batch: Batch,
    /// Scenes skipped while building it (unreadable or invalid AV2 scenes, nothing to predict).
    pub skipped: usize,
}

/// Builds the batch of any step.
pub struct BatchMaker {
    source: DataSource,
    cfg: Config,
    batch_size: usize,
    /// AV2 scenario folders (empty for synthetic data).
    dirs: Vec<PathBuf>,
}

impl BatchMaker {
    pub fn new(source: &DataSource, cfg: &Config, batch_size: usize) -> anyhow::Result<Self> {
        if batch_size == 0 {
            anyhow::bail!("batch size must be positive");
        }
        let dirs = match source {
            DataSource::Synthetic { .. } => Vec::new(),
            DataSource::Av2 { split_dir } => {
                let (root, split) = split_parts(split_dir)?;
                let ds = av2::Dataset::open(root, split)?;
                if ds.is_empty() {
                    anyhow::bail!("{}: no scenario folders", split_dir.display());
                }
                ds.dirs().to_vec()
            }
        };
        Ok(Self {
            source: source.clone(),
            cfg: cfg.clone(),
            batch_size,
            dirs,
        })
    }

    /// The `j`-th scene of step `step` (AV2: epoch-wise permutation seeded by `seed + epoch`).
    fn scene(&self, step: usize, j: usize) -> anyhow::Result<Scene> {
        let g = step as u64 * self.batch_size as u64 + j as u64;
        match &self.source {
            DataSource::Synthetic { seed } => Ok(synth::generate(
                seed.wrapping_add(g),
                &SynthConfig::default(),
            )),
            DataSource::Av2 { .. } => {
                let n = self.dirs.len() as u64;
                let (epoch, pos) = (g / n, (g % n) as usize);
                let mut order: Vec<usize> = (0..self.dirs.len()).collect();
                order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(epoch));
                let dir = &self.dirs[order[pos]];
                Ok(av2::read_scenario_dir(dir)?)
            }
        }
    }

    /// The batch of `step`. Bad AV2 scenes are skipped and counted (a long run should not die on one
    /// corrupt file); a synthetic scene that fails validation is a generator bug and an error.
    pub fn make(&self, step: usize) -> anyhow::Result<TrainBatch> {
        let mut scenes = Vec::with_capacity(self.batch_size);
        let mut skipped = 0;
        for j in 0..self.batch_size {
            let built = self
                .scene(step, j)
                .and_then(|mut s| scene_inputs(&mut s, &self.cfg));
            match (built, &self.source) {
                (Ok(Some(inputs)), _) => scenes.push(inputs),
                (Ok(None), _) => skipped += 1,
                (Err(e), DataSource::Av2 { .. }) => {
                    eprintln!("warning: skipping a training scene: {e:#}");
                    skipped += 1;
                }
                (Err(e), DataSource::Synthetic { .. }) => return Err(e),
            }
        }
        if scenes.is_empty() {
            anyhow::bail!("step {step}: no usable scene in the batch");
        }
        Ok(TrainBatch {
            step,
            batch: Batch::collate(&scenes),
            skipped,
        })
    }
}

fn split_parts(dir: &Path) -> anyhow::Result<(&Path, &str)> {
    let split = dir
        .file_name()
        .and_then(|s| s.to_str())
        .with_context(|| format!("{}: not a split folder (<root>/<split>)", dir.display()))?;
    Ok((dir.parent().unwrap_or(Path::new(".")), split))
}

/// Batches of steps `start .. end`, built ahead by a background thread (at most `ahead` waiting).
pub struct Prefetch {
    rx: Receiver<anyhow::Result<TrainBatch>>,
    handle: Option<JoinHandle<()>>,
}

impl Prefetch {
    pub fn spawn(maker: BatchMaker, start: usize, end: usize, ahead: usize) -> Self {
        let (tx, rx) = sync_channel(ahead.max(1));
        let handle = std::thread::Builder::new()
            .name("lanet-data".into())
            .spawn(move || {
                for step in start..end {
                    let b = maker.make(step);
                    let failed = b.is_err();
                    // The receiver is gone when training stopped early: nothing left to do.
                    if tx.send(b).is_err() || failed {
                        return;
                    }
                }
            })
            .ok();
        Prefetch { rx, handle }
    }

    /// The next batch (an error when the data thread failed or could not start).
    pub fn next_batch(&self) -> anyhow::Result<TrainBatch> {
        match self.rx.recv() {
            Ok(b) => b,
            Err(_) => anyhow::bail!("the data thread stopped before the last step"),
        }
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        // Dropping the receiver first makes a blocked sender return, so the join cannot hang.
        let (_, rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.rx, rx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
