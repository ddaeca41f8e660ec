//! Starting and stopping a server: the engine's model workers, the gRPC server with its listener, TLS and
//! tower layers, health, reflection, `/metrics` and the optional plaintext health listener; graceful
//! shutdown.
//!
//! Shutdown (SIGTERM, or [`Server::shutdown`]): health reports NOT_SERVING at once while everything
//! else serves on for the grace (`--drain-grace`), so that load balancers stop sending; then the
//! drain: the listener closes, new scenes are answered UNAVAILABLE, `Predict` streams answer what they
//! have read and end UNAVAILABLE, health `Watch` streams end, queued scenes run; the process exits as
//! soon as that is done (at the latest after `--drain-timeout`).

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch, Semaphore};
use tokio::task::JoinHandle;
use tonic::server::NamedService;
use tonic_health::pb::health_server::HealthServer;
use tonic_health::server::{HealthReporter, HealthService};
use tonic_health::ServingStatus;

use super::admission::Admission;
use super::auth::{self, AuthLayer};
use super::backend::{Backend, ModelInfo, Prepare};
use super::calls::CountCallsLayer;
use super::config::ServeConfig;
use super::engine::{Engine, EngineConfig};
use super::health::DrainingHealth;
use super::listener::{self, CallsLayer, ConnLimits};
use super::lru::Lru;
use super::pb;
use super::prepare_pool::PreparePool;
use super::queue::Queue;
use super::refuse::RefuseLayer;
use super::service::{PredictorService, Shared};
use super::telemetry::{serve_metrics, Telemetry};
use super::tls;

/// The health service names this server reports: the whole server, and the Predictor service.
const HEALTH_NAMES: [&str; 2] = [
    "",
    <pb::predictor_server::PredictorServer<()> as NamedService>::NAME,
];

/// Connections of the plaintext health listener: probes open a few and close them.
const PROBE_LIMITS: ConnLimits = ConnLimits {
    max_connections: 64,
    idle_timeout: Duration::from_secs(30),
};

/// A running server. Dropping it does not stop it: call [`Server::shutdown`].
pub struct Server {
    addr: SocketAddr,
    metrics_addr: SocketAddr,
    probe_addr: Option<SocketAddr>,
    telemetry: Arc<Telemetry>,
    /// Sends the grace to serve on for before the drain.
    stop: Option<oneshot::Sender<Duration>>,
    grace: Duration,
    done: JoinHandle<anyhow::Result<()>>,
}

async fn set_health(reporter: &HealthReporter, status: ServingStatus) {
    for name in HEALTH_NAMES {
        reporter.set_service_status(name, status).await;
    }
}

impl Server {
    /// Binds both listeners, starts the engine's workers with `backend` and serves until
    /// [`Server::shutdown`]. Health is NOT_SERVING until the engine runs, then SERVING.
    pub async fn start<P, B>(
        config: &ServeConfig,
        prepare: P,
        backend: B,
        info: ModelInfo,
    ) -> anyhow::Result<Server>
    where
        P: Prepare,
        B: Backend<Input = P::Input>,
    {
        config.check()?;
        let telemetry = Telemetry::new(&info)?;
        let listener = TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("cannot listen for gRPC on {}", config.addr))?;
        let metrics_listener = TcpListener::bind(config.metrics_addr)
            .await
            .with_context(|| format!("cannot listen for /metrics on {}", config.metrics_addr))?;
        let probe_listener = match config.probe_addr {
            Some(a) => Some(
                TcpListener::bind(a)
                    .await
                    .with_context(|| format!("cannot listen for health probes on {a}"))?,
            ),
            None => None,
        };
        let addr = listener.local_addr()?;
        let metrics_addr = metrics_listener.local_addr()?;
        let probe_addr = match &probe_listener {
            Some(l) => Some(l.local_addr()?),
            None => None,
        };
        let Transport {
            builder,
            auth,
            limits,
            tokens,
        } = transport(config, &telemetry)?;

        let reporter = HealthReporter::new();
        set_health(&reporter, ServingStatus::NotServing).await;
        let (draining, drained) = watch::channel(false);
        let health = HealthServer::new(DrainingHealth::new(
            HealthService::from_health_reporter(reporter.clone()),
            drained,
        ));

        // Everything that can fail comes before the engine's workers start (they run until the
        // queue closes).
        // Both reflection versions: grpcurl speaks v1, while Python's grpcio-reflection and several
        // GUI clients speak only v1alpha.
        let reflection = || {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection_v1 = reflection()
            .build_v1()
            .context("cannot build the reflection service (v1)")?;
        let reflection_v1alpha = reflection()
            .build_v1alpha()
            .context("cannot build the reflection service (v1alpha)")?;
        let queue = Arc::new(Queue::default());
        let admission_limits = config.admission();
        let admission = Admission::new(
            admission_limits,
            telemetry.held_scenes.clone(),
            telemetry.held_bytes.clone(),
        );
        let engine = Engine::new(
            backend,
            queue.clone(),
            admission.clone(),
            EngineConfig {
                workers: config.workers(),
                threads_per_worker: config.threads_per_worker as usize,
                lone_threads: config.lone_threads(),
                policy: config.policy(),
                cache_capacity: config.map_cache_capacity as usize,
            },
            telemetry.clone(),
        );
        let engine = match engine.start() {
            Ok(engine) => engine,
            Err(e) => {
                // Stops the workers that did start.
                queue.close();
                return Err(e);
            }
        };
        admission.set_workers(engine.workers());
        let prepare_threads = match PreparePool::new(admission_limits.prepare_workers) {
            Ok(pool) => pool,
            Err(e) => {
                // Stops the workers.
                queue.close();
                return Err(e.context("cannot start the prepare threads"));
            }
        };

        let shared = Arc::new(Shared {
            prepare,
            queue: queue.clone(),
            admission,
            prepare_pool: Arc::new(Semaphore::new(prepare_threads.threads())),
            prepare_threads,
            maps: Mutex::new(Lru::with_max_bytes(
                config.map_store_capacity as usize,
                config.map_store_bytes(),
            )),
            limits: config.limits(),
            info: info.clone(),
            telemetry: telemetry.clone(),
            draining,
            stream_in_flight: config.stream_in_flight as usize,
        });
        let max_message = (config.max_message_mib as usize).saturating_mul(1 << 20);
        let predictor =
            pb::predictor_server::PredictorServer::new(PredictorService::new(shared.clone()))
                .max_decoding_message_size(max_message)
                .max_encoding_message_size(max_message);

        // Layers are built once and cloned per connection, so the limit is global. Load shedding sits
        // outside the limit: a call over the limit is refused at once (RESOURCE_EXHAUSTED), not queued.
        // Every call is counted outside all of them, by the status its client gets; authentication
        // comes before shedding and the limit, so that refused calls spend no capacity.
        let layers = tower::ServiceBuilder::new()
            .layer(CountCallsLayer::new(telemetry.clone()))
            .layer(CallsLayer)
            .layer(auth)
            // Overload: refused before the message is read, so that refusals cost next to nothing.
            .layer(RefuseLayer::new(
                shared.admission.clone(),
                telemetry.clone(),
            ))
            .load_shed()
            .concurrency_limit(config.max_concurrent_requests as usize)
            // Undecodable or over-size request messages: the client's fault, said so.
            .map_response(super::wire::client_response);
        let (tonic_stop, tonic_stopped) = oneshot::channel::<()>();
        // Health alone, plaintext and open: it tells nothing but whether the server is serving. It
        // answers through the drain (NOT_SERVING) and stops with the server. Its few connections
        // are bounded too, so that it cannot be used to exhaust descriptors.
        let probe = probe_listener.map(|l| {
            let incoming = listener::incoming(l, PROBE_LIMITS, telemetry.clone());
            let health = tonic::transport::Server::builder()
                .layer(CallsLayer)
                .add_service(health.clone());
            tokio::spawn(health.serve_with_incoming(incoming))
        });
        let router = builder
            .timeout(config.request_timeout)
            .trace_fn(|request| tracing::info_span!("grpc", path = %request.uri().path()))
            .layer(layers)
            .add_service(health)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(predictor);
        let incoming = listener::incoming(listener, limits, telemetry.clone());
        let mut grpc = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async {
            let _ = tonic_stopped.await;
        }));
        let metrics = tokio::spawn(serve_metrics(metrics_listener, telemetry.clone()));
        set_health(&reporter, ServingStatus::Serving).await;
        tracing::info!(
            %addr,
            %metrics_addr,
            ?probe_addr,
            tls = config.tls_cert.is_some(),
            mutual_tls = config.tls_client_ca.is_some(),
            tokens,
            max_connections = limits.max_connections,
            model = %info.model_id,
            "serving"
        );

        let (stop, stopped) = oneshot::channel::<Duration>();
        let drain = config.drain_timeout;
        let done = tokio::spawn(async move {
            // Shutdown: report NOT_SERVING and serve on for the grace; then refuse new scenes, end
            // the streams, stop accepting calls and let open ones finish (bounded by the drain
            // timeout), then let the engine finish what is queued.
            let grace = stopped.await.unwrap_or(Duration::ZERO);
            set_health(&reporter, ServingStatus::NotServing).await;
            tracing::info!(
                ?grace,
                "shutting down: NOT_SERVING, serving on for the grace"
            );
            tokio::time::sleep(grace).await;
            tracing::info!("draining");
            shared.draining.send_replace(true);
            let _ = tonic_stop.send(());
            let served = match tokio::time::timeout(drain, &mut grpc).await {
                Ok(joined) => joined
                    .context("the gRPC server task failed")?
                    .context("the gRPC server failed"),
                Err(_) => {
                    tracing::warn!(
                        ?drain,
                        "calls still open after the drain timeout: closing them"
                    );
                    grpc.abort();
                    Ok(())
                }
            };
            queue.close();
            tokio::task::spawn_blocking(move || engine.join())
                .await
                .context("cannot join the engine's workers")??;
            metrics.abort();
            if let Some(probe) = probe {
                probe.abort();
            }
            tracing::info!("stopped");
            served
        });
        Ok(Server {
            addr,
            metrics_addr,
            probe_addr,
            telemetry,
            stop: Some(stop),
            grace: config.drain_grace,
            done,
        })
    }

    /// The bound gRPC address (the real port when the config asked for port 0).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The bound `/metrics` address.
    pub fn metrics_addr(&self) -> SocketAddr {
        self.metrics_addr
    }

    /// The bound address of the plaintext health listener, when configured.
    pub fn probe_addr(&self) -> Option<SocketAddr> {
        self.probe_addr
    }

    /// The server's metrics, rendered as `/metrics` serves them.
    pub fn render_metrics(&self) -> String {
        self.telemetry.run_upkeep();
        self.telemetry.render()
    }

    /// Graceful shutdown (what SIGTERM does): NOT_SERVING for the grace, then drain and stop.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let grace = self.grace;
        self.stop_after(grace).await
    }

    async fn stop_after(mut self, grace: Duration) -> anyhow::Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(grace);
        }
        self.done.await.context("the shutdown task failed")?
    }

    /// Serves until SIGTERM or Ctrl-C, then shuts down gracefully (Ctrl-C, someone at a terminal,
    /// without the grace).
    pub async fn run_until_signal(self) -> anyhow::Result<()> {
        let grace = match shutdown_signal().await {
            Signal::Terminate => self.grace,
            Signal::Interrupt => Duration::ZERO,
        };
        self.stop_after(grace).await
    }
}

/// How the gRPC server meets its clients: TLS, the token check, the connection limits.
struct Transport {
    builder: tonic::transport::Server,
    auth: AuthLayer,
    limits: ConnLimits,
    /// How many tokens are accepted (0: authentication off).
    tokens: usize,
}

fn transport(config: &ServeConfig, telemetry: &Telemetry) -> anyhow::Result<Transport> {
    let mut builder = tonic::transport::Server::builder();
    if let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) {
        let tls = tls::server_config(cert, key, config.tls_client_ca.as_deref())?;
        builder = builder
            .tls_config(tls)
            .context("cannot configure TLS from --tls-cert / --tls-key / --tls-client-ca")?;
    }
    let tokens = config.tokens()?;
    let auth = AuthLayer::new((!tokens.is_empty()).then(|| auth::Policy {
        tokens: auth::Tokens::new(&tokens),
        exempt_health: config.auth_exempt_health,
        refused: telemetry.unauthenticated.clone(),
    }));
    let max_connections = listener::fitting_connection_limit(config.max_connections as usize);
    if max_connections < config.max_connections as usize {
        tracing::warn!(
            wanted = config.max_connections,
            max_connections,
            "--max-connections lowered to fit the open-file limit"
        );
    }
    Ok(Transport {
        builder,
        auth,
        limits: ConnLimits {
            max_connections,
            idle_timeout: config.idle_timeout,
        },
        tokens: tokens.len(),
    })
}

enum Signal {
    Interrupt,
    Terminate,
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM.
async fn shutdown_signal() -> Signal {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {
            tracing::info!("Ctrl-C received");
            Signal::Interrupt
        }
        _ = term => {
            tracing::info!("SIGTERM received");
            Signal::Terminate
        }
    }
}
