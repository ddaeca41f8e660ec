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
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::graph::{Batch, SceneFeatures, SceneInputs, Targets};
use crate::model::Config;
use crate::scene::synth::{self, SynthConfig};
use crate::scene::{av2, Limits, Scene, State, HISTORY_STEPS, TOTAL_STEPS};

/// Where training scenes come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DataSource {
    /// The synthetic world; step `s` uses seeds `seed + s·B .. seed + (s+1)·B`.
    Synthetic {
        seed: u64,
        /// Seen through a faulty tracker ([`synth::faults`]): wrong, stale or zero headings, noisy
        /// velocities, gaps. Off in run folders written before the option existed.
        #[serde(default)]
        tracker_faults: bool,
        /// Multiplies every fault's share of the tracks ([`synth::faults::TrackerFaults::scaled`]).
        #[serde(default = "unit")]
        fault_scale: f64,
    },
    /// The scenario folders of one AV2 split (`<root>/<split>`).
    Av2 {
        split_dir: PathBuf,
        /// Each sample is a time-shifted window of its 110-step scenario ([`shifted_window`]) rather
        /// than the scenario as recorded.
        #[serde(default)]
        windows: bool,
    },
    /// Several sources; each scene of a batch comes from one of them, drawn with these weights.
    Mix(Vec<Weighted>),
}

fn unit() -> f64 {
    1.0
}

/// One source of a [`DataSource::Mix`] and its relative weight (> 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weighted {
    pub source: DataSource,
    pub weight: f64,
}

/// The earliest and latest shift of a time-shifted window: the current step moves from
/// `CURRENT_STEP − 20` (20 fewer history steps, padded as unobserved) to `CURRENT_STEP + 40` (the last
/// 40 future steps run past the scenario and are masked; 20 remain to regress on).
pub const WINDOW_SHIFTS: std::ops::RangeInclusive<i64> = -20..=40;

impl DataSource {
    /// Parses one `--data` value: `synthetic`, `synthetic:SEED` or `av2:<root>/<split>`, each
    /// optionally followed by `@WEIGHT` (the source's share in a mix). Synthetic scenes go through
    /// the faulty tracker and AV2 scenes are cut into time-shifted windows unless `plain` is set.
    /// Returns the source and its weight (1 without `@`).
    pub fn parse_weighted(text: &str, plain: bool) -> anyhow::Result<(DataSource, f64)> {
        let (body, weight) = match text.rsplit_once('@') {
            Some((body, w)) => {
                let weight: f64 = w.parse().with_context(|| {
                    format!("--data {text:?}: the weight after @ must be a number")
                })?;
                if !(weight.is_finite() && weight > 0.0) {
                    anyhow::bail!("--data {text:?}: the weight must be positive");
                }
                (body, weight)
            }
            None => (text, 1.0),
        };
        let synthetic = |seed| DataSource::Synthetic {
            seed,
            tracker_faults: !plain,
            fault_scale: 1.0,
        };
        if body == "synthetic" {
            return Ok((synthetic(0), weight));
        }
        if let Some(seed) = body.strip_prefix("synthetic:") {
            let seed = seed
                .parse()
                .with_context(|| format!("--data {text:?}: the seed must be an integer"))?;
            return Ok((synthetic(seed), weight));
        }
        if let Some(dir) = body.strip_prefix("av2:") {
            if dir.is_empty() {
                anyhow::bail!("--data {text:?}: give the split folder, e.g. av2:/data/av2/train");
            }
            return Ok((
                DataSource::Av2 {
                    split_dir: PathBuf::from(dir),
                    windows: !plain,
                },
                weight,
            ));
        }
        anyhow::bail!(
            "--data {text:?}: expected `synthetic`, `synthetic:SEED` or `av2:<root>/<split>`, \
             optionally followed by @WEIGHT"
        )
    }

    /// Parses one `--data` value without a weight, as recorded scenes: the clean synthetic world,
    /// AV2 scenarios as recorded.
    pub fn parse(text: &str) -> anyhow::Result<DataSource> {
        let (source, weight) = Self::parse_weighted(text, true)?;
        if text.contains('@') && weight != 1.0 {
            anyhow::bail!("--data {text:?}: a weight only means something in a mix");
        }
        Ok(source)
    }

    /// Sets the fault scale of every synthetic source (one or in a mix).
    pub fn with_fault_scale(self, scale: f64) -> DataSource {
        match self {
            DataSource::Synthetic {
                seed,
                tracker_faults,
                ..
            } => DataSource::Synthetic {
                seed,
                tracker_faults,
                fault_scale: scale,
            },
            DataSource::Mix(parts) => DataSource::Mix(
                parts
                    .into_iter()
                    .map(|p| Weighted {
                        source: p.source.with_fault_scale(scale),
                        weight: p.weight,
                    })
                    .collect(),
            ),
            other => other,
        }
    }

    /// The source of several `--data` values: the one source itself, or a mix.
    pub fn from_args(values: &[String], plain: bool) -> anyhow::Result<DataSource> {
        let mut parts = values
            .iter()
            .map(|v| {
                DataSource::parse_weighted(v, plain)
                    .map(|(source, weight)| Weighted { source, weight })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        match parts.len() {
            0 => anyhow::bail!("give at least one --data source"),
            1 => Ok(parts.remove(0).source),
            _ => Ok(DataSource::Mix(parts)),
        }
    }

    /// The synthetic seed ranges `start .. start + count` used by `count` scenes (for the check that
    /// training and validation seeds are disjoint).
    pub fn synthetic_seeds(&self) -> Vec<u64> {
        match self {
            DataSource::Synthetic { seed, .. } => vec![*seed],
            DataSource::Av2 { .. } => vec![],
            DataSource::Mix(parts) => parts
                .iter()
                .flat_map(|p| p.source.synthetic_seeds())
                .collect(),
        }
    }
}

/// A time-shifted window of a recorded scenario: step `t` of the new scene is step `t + shift` of
/// `scene`; steps before the scenario's start (histories) and past its end (futures) are unobserved,
/// so those futures carry no regression target. Agents left with no observed history are dropped,
/// as readers drop tracks seen only in the future. `shift = 0` returns the scene as it is.
pub fn shifted_window(scene: &Scene, shift: i64) -> Scene {
    let mut out = scene.clone();
    if shift == 0 {
        return out;
    }
    out.agents.retain_mut(|agent| {
        let all: Vec<State> = agent
            .history
            .iter()
            .chain(agent.future.iter().flatten())
            .copied()
            .collect();
        let at = |t: usize| {
            let k = t as i64 + shift;
            if (0..all.len() as i64).contains(&k) {
                all[k as usize]
            } else {
                State::default()
            }
        };
        agent.history = (0..HISTORY_STEPS).map(at).collect();
        if agent.future.is_some() {
            agent.future = Some((HISTORY_STEPS..TOTAL_STEPS).map(at).collect());
        }
        agent.history.iter().any(|s| s.observed)
    });
    out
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

/// The scenes of an AV2 split that carry a future (what validation can score), in folder order.
pub fn av2_set(split_dir: &Path) -> anyhow::Result<Vec<Scene>> {
    let (root, split) = split_parts(split_dir)?;
    let mut out = Vec::new();
    for scene in av2::Dataset::open(root, split)?.iter() {
        let scene = scene?;
        if scene.has_future() {
            out.push(scene);
        }
    }
    if out.is_empty() {
        anyhow::bail!(
            "{}: no scenario with a future to validate on",
            split_dir.display()
        );
    }
    Ok(out)
}

/// One training batch.
pub struct TrainBatch {
    pub step: usize,
    pub batch: Batch,
    /// Scenes skipped while building it (unreadable or invalid AV2 scenes, nothing to predict).
    pub skipped: usize,
    /// Scenes of the batch that are recorded (AV2) rather than synthetic.
    pub real: usize,
}

/// One source as the batch maker uses it.
struct Part {
    source: DataSource,
    weight: f64,
    /// AV2 scenario folders (empty for synthetic data).
    dirs: Vec<PathBuf>,
}

/// Salts of the per-scene random draws, so that the mix draw and the window shift are independent.
const MIX_SALT: u64 = 0x6d69_785f_6472_6177;
const SHIFT_SALT: u64 = 0x7368_6966_745f_7374;

/// Builds the batch of any step.
pub struct BatchMaker {
    parts: Vec<Part>,
    mixed: bool,
    cfg: Config,
    batch_size: usize,
}

impl BatchMaker {
    pub fn new(source: &DataSource, cfg: &Config, batch_size: usize) -> anyhow::Result<Self> {
        if batch_size == 0 {
            anyhow::bail!("batch size must be positive");
        }
        let (sources, mixed) = match source {
            DataSource::Mix(parts) => {
                if parts.is_empty() {
                    anyhow::bail!("a data mix needs at least one source");
                }
                (parts.clone(), true)
            }
            one => (
                vec![Weighted {
                    source: one.clone(),
                    weight: 1.0,
                }],
                false,
            ),
        };
        let mut parts = Vec::with_capacity(sources.len());
        for Weighted { source, weight } in sources {
            if !(weight.is_finite() && weight > 0.0) {
                anyhow::bail!("data mix: every weight must be positive (got {weight})");
            }
            let dirs = match &source {
                DataSource::Synthetic { .. } => Vec::new(),
                DataSource::Av2 { split_dir, .. } => {
                    let (root, split) = split_parts(split_dir)?;
                    let ds = av2::Dataset::open(root, split)?;
                    if ds.is_empty() {
                        anyhow::bail!("{}: no scenario folders", split_dir.display());
                    }
                    ds.dirs().to_vec()
                }
                DataSource::Mix(_) => anyhow::bail!("a data mix cannot hold another mix"),
            };
            parts.push(Part {
                source,
                weight,
                dirs,
            });
        }
        Ok(Self {
            parts,
            mixed,
            cfg: cfg.clone(),
            batch_size,
        })
    }

    /// The `j`-th scene of step `step`, and which part it came from. Everything is a function of the
    /// global scene index `g`: the part (mix: a draw by weight), the synthetic seed (`seed + g`), the
    /// AV2 scenario (one source: an epoch-wise permutation seeded by the epoch; mix: a draw) and
    /// the window shift.
    fn scene(&self, step: usize, j: usize) -> anyhow::Result<(Scene, &Part)> {
        let g = step as u64 * self.batch_size as u64 + j as u64;
        let part = if self.mixed {
            let total: f64 = self.parts.iter().map(|p| p.weight).sum();
            let mut u = ChaCha8Rng::seed_from_u64(g ^ MIX_SALT).random_range(0.0..total);
            let mut pick = &self.parts[self.parts.len() - 1];
            for p in &self.parts {
                if u < p.weight {
                    pick = p;
                    break;
                }
                u -= p.weight;
            }
            pick
        } else {
            &self.parts[0]
        };
        let scene = match &part.source {
            DataSource::Synthetic {
                seed,
                tracker_faults,
                fault_scale,
            } => {
                let seed = seed.wrapping_add(g);
                let mut scene = synth::generate(seed, &SynthConfig::default());
                if *tracker_faults {
                    let faults = synth::faults::TrackerFaults::default().scaled(*fault_scale);
                    synth::faults::apply(&mut scene, seed, &faults);
                }
                scene
            }
            DataSource::Av2 { windows, .. } => {
                let n = part.dirs.len() as u64;
                let mut rng = ChaCha8Rng::seed_from_u64(g ^ SHIFT_SALT);
                let pos = if self.mixed {
                    rng.random_range(0..part.dirs.len())
                } else {
                    let (epoch, pos) = (g / n, (g % n) as usize);
                    let mut order: Vec<usize> = (0..part.dirs.len()).collect();
                    order.shuffle(&mut ChaCha8Rng::seed_from_u64(epoch));
                    order[pos]
                };
                let scene = av2::read_scenario_dir(&part.dirs[pos])?;
                if *windows && scene.has_future() {
                    shifted_window(&scene, rng.random_range(WINDOW_SHIFTS))
                } else {
                    scene
                }
            }
            DataSource::Mix(_) => anyhow::bail!("a data mix cannot hold another mix"),
        };
        Ok((scene, part))
    }

    /// The batch of `step`. Bad AV2 scenes are skipped and counted (a long run should not die on one
    /// corrupt file); a synthetic scene that fails validation is a generator bug and an error.
    pub fn make(&self, step: usize) -> anyhow::Result<TrainBatch> {
        let mut scenes = Vec::with_capacity(self.batch_size);
        let mut skipped = 0;
        let mut real = 0;
        for j in 0..self.batch_size {
            let (built, synthetic) = match self.scene(step, j) {
                Ok((mut s, part)) => (
                    scene_inputs(&mut s, &self.cfg),
                    matches!(part.source, DataSource::Synthetic { .. }),
                ),
                // Only AV2 reading can fail here.
                Err(e) => (Err(e), false),
            };
            match built {
                Ok(Some(inputs)) => {
                    real += usize::from(!synthetic);
                    scenes.push(inputs)
                }
                Ok(None) => skipped += 1,
                Err(e) if !synthetic => {
                    eprintln!("warning: skipping a training scene: {e:#}");
                    skipped += 1;
                }
                Err(e) => return Err(e),
            }
        }
        if scenes.is_empty() {
            anyhow::bail!("step {step}: no usable scene in the batch");
        }
        Ok(TrainBatch {
            step,
            batch: Batch::collate(&scenes),
            skipped,
            real,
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
