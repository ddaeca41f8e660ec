//! Helpers of the tests that start a real server in-process: the tiny model, loopback settings,
//! bounded awaits, a plaintext client, and a stand-in backend that holds batches at a gate.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

use candle_core::Device;
use lanet::model::{weights, Config};
use lanet::serve::backend::{Backend, BatchOutput, Work};
use lanet::serve::lanet_backend::{LanetBackend, LanetInput, LoadedModel};
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::{ServeConfig, Server};
use tonic::transport::Channel;

/// Every await on a server is bounded by this.
pub const LIMIT: Duration = Duration::from_secs(60);

/// The seed of the tiny model's weights.
pub const SEED: u64 = 7;

/// LANet `small` narrowed so that a forward takes milliseconds.
pub fn tiny() -> Config {
    Config {
        hidden_dim: 32,
        num_heads: 2,
        head_dim: 16,
        num_freq_bands: 8,
        num_agent_layers: 1,
        num_dec_layers: 1,
        ..Config::small()
    }
}

/// The tiny model's weights, drawn once per test process and saved as `lanet serve` loads them.
pub fn tiny_model_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("tiny-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let varmap = candle_nn::VarMap::new();
        weights::init(&tiny(), &varmap, &Device::Cpu, SEED).unwrap();
        varmap.save(dir.join("model.safetensors")).unwrap();
        tiny().save(&dir.join("config.json")).unwrap();
        dir
    })
}

/// The tiny model as `lanet serve --model` loads it from [`tiny_model_dir`].
pub fn tiny_loaded() -> LoadedModel {
    LoadedModel::load(tiny_model_dir(), "lanet-tiny", "tiny").unwrap()
}

/// The tiny model with random weights, never written to disk.
pub fn tiny_random() -> LoadedModel {
    LoadedModel::random(&tiny(), "tiny", SEED).unwrap()
}

/// Both listeners on ephemeral loopback ports, no drain grace, a drain of at most 20 s.
pub fn loopback() -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        metrics_addr: "127.0.0.1:0".parse().unwrap(),
        drain_grace: Duration::ZERO,
        drain_timeout: Duration::from_secs(20),
        ..ServeConfig::default()
    }
}

pub async fn bounded<F: std::future::Future>(f: F) -> F::Output {
    tokio::time::timeout(LIMIT, f)
        .await
        .expect("the server did not answer in time")
}

/// Starts a server of `model` whose backend `wrap` may wrap (`|b| b` for none).
pub async fn start_with<B>(
    config: &ServeConfig,
    model: LoadedModel,
    wrap: impl FnOnce(LanetBackend) -> B,
) -> Server
where
    B: Backend<Input = LanetInput>,
{
    let (prepare, backend, info) = model.into_parts();
    bounded(Server::start(config, prepare, wrap(backend), info))
        .await
        .unwrap()
}

/// A plaintext channel to `addr`.
pub async fn channel(addr: SocketAddr) -> Channel {
    bounded(
        Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect(),
    )
    .await
    .unwrap()
}

/// A Predictor client over [`channel`] that takes answers up to 64 MiB.
pub async fn client(addr: SocketAddr) -> PredictorClient<Channel> {
    PredictorClient::new(channel(addr).await).max_decoding_message_size(64 << 20)
}

/// The body of `GET /metrics` from the server's metrics listener at `addr` (which must answer 200).
pub async fn get_metrics(addr: SocketAddr) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    bounded(async {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n")
            .await
            .unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).await.unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 200"), "{head}");
        body.to_string()
    })
    .await
}

/// While closed, holds every batch at the door; counts the batches that arrived and the scenes that
/// went through.
#[derive(Clone, Default)]
pub struct Gate {
    state: Arc<(Mutex<(bool, usize)>, Condvar)>,
    scenes_run: Arc<AtomicUsize>,
}

impl Gate {
    pub fn closed() -> Gate {
        let g = Gate::default();
        g.state.0.lock().unwrap().0 = true;
        g
    }

    pub fn open(&self) {
        self.state.0.lock().unwrap().0 = false;
        self.state.1.notify_all();
    }

    /// Scenes that went through the gate to the model.
    pub fn scenes_run(&self) -> usize {
        self.scenes_run.load(Ordering::SeqCst)
    }

    /// Blocks until `n` batches are waiting at (or went through) the gate.
    pub fn wait_arrivals_blocking(&self, n: usize) {
        let deadline = Instant::now() + LIMIT;
        let mut s = self.state.0.lock().unwrap();
        while s.1 < n {
            assert!(Instant::now() < deadline, "no batch reached the model");
            s = self
                .state
                .1
                .wait_timeout(s, Duration::from_millis(20))
                .unwrap()
                .0;
        }
    }

    /// [`Gate::wait_arrivals_blocking`] off the async runtime's threads.
    pub async fn wait_arrivals(&self, n: usize) {
        let g = self.clone();
        bounded(tokio::task::spawn_blocking(move || {
            g.wait_arrivals_blocking(n)
        }))
        .await
        .unwrap();
    }

    /// `inner` behind this gate.
    pub fn guard<B>(&self, inner: B) -> Gated<B> {
        Gated {
            inner,
            gate: self.clone(),
        }
    }
}

/// A backend behind a [`Gate`].
pub struct Gated<B> {
    inner: B,
    gate: Gate,
}

impl<B: Backend> Backend for Gated<B> {
    type Input = B::Input;
    type MapEncoding = B::MapEncoding;
    fn forecast(
        &mut self,
        batch: &[Work<B::Input, B::MapEncoding>],
    ) -> anyhow::Result<BatchOutput<B::MapEncoding>> {
        let (lock, changed) = &*self.gate.state;
        let mut s = lock.lock().unwrap();
        s.1 += 1;
        changed.notify_all();
        while s.0 {
            s = changed.wait(s).unwrap();
        }
        drop(s);
        self.gate
            .scenes_run
            .fetch_add(batch.len(), Ordering::SeqCst);
        self.inner.forecast(batch)
    }
}
