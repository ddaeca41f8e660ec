//! The narrow interface between the service and a forecasting model.
//!
//! Two halves, because they run on different threads: [`Prepare`] turns a validated scene into model
//! input on the bounded prepare pool (graph building is CPU work that must not wait for the model), and
//! [`Backend`] runs whole batches on the engine's model workers (OS threads of their own). The service never sees tensors: it
//! hands over prepared inputs and gets forecasts in the caller's frame back.

use crate::forecast::Forecast;
use crate::scene::Scene;

/// What a server says about its model (`GetModelInfo`, the `lanet_model_info` gauge, every response).
#[derive(Clone, Debug, PartialEq)]
pub struct ModelInfo {
    /// Name and a digest of the weights, e.g. `lanet-small@3f2a…`.
    pub model_id: String,
    pub name: String,
    pub preset: String,
    pub parameter_count: u64,
    /// Trajectories per agent (K).
    pub num_modes: usize,
    /// Future steps per trajectory.
    pub horizon_steps: usize,
    /// CAIP's configured threshold θ (its value when training started), or the `--caip-theta`
    /// override; `None` without CAIP.
    pub caip_theta: Option<f64>,
    /// The thresholds the weights hold, per pruned edge set (`pl2a`, `pl2m`), sorted by name: θ is
    /// learned, so these differ from `caip_theta` after training. Empty without CAIP.
    pub caip_thresholds: Vec<(String, f64)>,
    /// Whether trajectories carry Laplace scales.
    pub has_scales: bool,
    /// SHA-256 of the checkpoint the weights were imported from (`provenance.json` of an imported
    /// model folder); `None` for weights trained here.
    pub source_sha256: Option<String>,
}

/// Builds model input from a validated scene. Called concurrently from the prepare pool.
pub trait Prepare: Send + Sync + 'static {
    type Input: Send + 'static;
    /// `targets` are indices into `scene.agents`, each observed at the current step; the backend must
    /// answer them in this order.
    fn prepare(&self, scene: &Scene, targets: &[usize]) -> anyhow::Result<Self::Input>;
    /// [`Prepare::prepare`] for a scene whose map has content hash `map_id`: an implementation may
    /// keep what it built of that map for the next scene on it, and must then give exactly what
    /// `prepare` gives.
    fn prepare_on_map(
        &self,
        scene: &Scene,
        map_id: &str,
        targets: &[usize],
    ) -> anyhow::Result<Self::Input> {
        let _ = map_id;
        self.prepare(scene, targets)
    }
    /// Bytes an input holds (what the queue's byte bound counts for it).
    fn input_bytes(&self, input: &Self::Input) -> usize;
}

/// One scene of a batch: its input and, when the map-encoding cache holds its map, the encoding.
pub struct Work<I, M> {
    pub input: I,
    pub cached_map: Option<M>,
}

/// The answer for one scene of a batch.
pub struct SceneOutput<M> {
    /// One forecast per target, in the order of the targets given to [`Prepare::prepare`], each with
    /// its modes most probable first, in the caller's frame.
    pub agents: Vec<Forecast>,
    /// The map encoding computed for this scene, for the cache; `None` when a cached one was used.
    pub map_encoding: Option<M>,
}

/// The answer for a batch, plus what the batch did (for telemetry).
pub struct BatchOutput<M> {
    /// One entry per scene, in batch order.
    pub scenes: Vec<SceneOutput<M>>,
    /// Interaction edges CAIP kept and pruned over the batch (0 and 0 without CAIP).
    pub caip_kept: u64,
    pub caip_pruned: u64,
}

/// Runs the model on batches of prepared scenes; each engine worker owns one (a [`Backend::replica`]
/// of the first).
pub trait Backend: Send + 'static {
    /// Sync too: a lone batch runs on another thread pool than its worker's.
    type Input: Send + Sync + 'static;
    /// The map encoder's output for one scene's map, cached by map content hash: a scene whose map is
    /// cached skips the map encoder.
    type MapEncoding: Clone + Send + Sync + 'static;
    /// The batch is lent, not handed over: when it fails, the engine reruns its scenes one by one
    /// so that only a scene at fault gets the error.
    fn forecast(
        &mut self,
        batch: &[Work<Self::Input, Self::MapEncoding>],
    ) -> anyhow::Result<BatchOutput<Self::MapEncoding>>;

    /// Another backend on the same model, for one more engine worker: it shares the weights (one
    /// copy in memory) and gives the same forecasts. `None` (the default) when the backend cannot be
    /// replicated; the engine then runs one worker.
    fn replica(&self) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }
}
