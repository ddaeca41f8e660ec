//! Service configuration: flags of `lanet serve`, each also read from a `LANET_*` environment
//! variable (a flag wins over the variable), with defaults that serve a single machine sensibly.
//! Listen addresses are `host:port` (TLS comes from `--tls-cert`, not from a scheme); durations
//! carry their unit (`30s`, `1ms`: `crate::duration`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::scene::Limits;

use super::admission::AdmissionLimits;
use super::auth::Token;
use super::queue::BatchPolicy;

#[derive(Clone, Debug, clap::Args)]
pub struct ServeConfig {
    /// gRPC listen address, `host:port` (the variable the client commands read too). Loopback
    /// unless told otherwise: a container or a host that serves others sets `0.0.0.0:50051` (the
    /// image does).
    #[arg(long, env = "LANET_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,
    /// Prometheus `/metrics` listen address (plain HTTP, no authentication): loopback unless told
    /// otherwise, so that only a scraper that is meant to reach it can.
    #[arg(long, env = "LANET_METRICS_ADDR", default_value = "127.0.0.1:9090")]
    pub metrics_addr: SocketAddr,
    /// Also serve `grpc.health.v1` alone, in plaintext and without authentication, on this address
    /// (for probes that can do neither TLS nor tokens, such as the kubelet's gRPC probes).
    #[arg(long, env = "LANET_PROBE_ADDR")]
    pub probe_addr: Option<SocketAddr>,
    /// Certificate chain (PEM) of the server: serve gRPC over TLS (with `--tls-key`).
    #[arg(long, env = "LANET_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Private key (PEM) of `--tls-cert`.
    #[arg(long, env = "LANET_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s) (PEM): clients must present a certificate it issued (mutual TLS).
    #[arg(long, env = "LANET_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// File of bearer tokens, one per line (blank and `#` lines skipped): every call must carry
    /// `authorization: Bearer <one of them>`, or it is answered UNAUTHENTICATED.
    #[arg(long, env = "LANET_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Bearer tokens, comma-separated, accepted besides those of `--auth-token-file` (prefer the
    /// file or `LANET_AUTH_TOKENS`: a flag shows in the process list).
    #[arg(
        long,
        env = "LANET_AUTH_TOKENS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub auth_tokens: Vec<Token>,
    /// With tokens configured, still let `grpc.health.v1` calls through without one (probes send
    /// none). Reflection and the Predictor need a token either way.
    #[arg(long, env = "LANET_AUTH_EXEMPT_HEALTH", default_value_t = true, action = clap::ArgAction::Set)]
    pub auth_exempt_health: bool,
    /// Open client connections at most; one more is accepted and closed at once (counted in
    /// `lanet_connections_refused_total`). Lowered at start to what the open-file limit allows.
    #[arg(long, env = "LANET_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_connections: u32,
    /// How long a connection may stay silent with no call open before it is closed.
    #[arg(long, env = "LANET_IDLE_TIMEOUT", value_name = "DURATION", default_value = "120s", value_parser = crate::duration::parse)]
    pub idle_timeout: Duration,
    /// Model workers: each runs whole batches on its own threads, all sharing one copy of the
    /// weights. 0: one per core divided by `--threads`.
    #[arg(long, env = "LANET_WORKERS", default_value_t = 0)]
    pub workers: u32,
    /// Compute threads of each forward (candle's ops, the matmuls), as `--threads` of `lanet
    /// train` / `eval` / `bench`, here per model worker. The shipped model gains little from a
    /// second thread inside one forward, much from a second worker.
    #[arg(long = "threads", value_name = "N", alias = "threads-per-worker", env = "LANET_THREADS", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub threads_per_worker: u32,
    /// Threads of a lone batch: one formed while every other worker is idle and nothing else is
    /// queued (a single scene at low load) runs on a shared pool of this many threads instead of
    /// its worker's `--threads`. 0: every core; at most `--threads`: off.
    #[arg(long, env = "LANET_LONE_THREADS", default_value_t = 0)]
    pub lone_threads: u32,
    /// Most scenes in one model batch. A batched forward is not linear in its size on CPU: with
    /// `small` weights 2–4 scenes cost less per scene than one alone and 8 twice as much per scene,
    /// hence 4 (re-measure when the model changes: 1 turns cross-client batching off).
    #[arg(long, env = "LANET_MAX_BATCH_SCENES", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_batch_scenes: u32,
    /// Most agents in one model batch (a single larger scene still runs, alone).
    #[arg(long, env = "LANET_MAX_BATCH_AGENTS", default_value_t = 512, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_batch_agents: u32,
    /// How long a scene may wait for a fuller batch while the model is idle (`0s`: not at all;
    /// batches still grow while the model is busy).
    #[arg(long, env = "LANET_MAX_WAIT", value_name = "DURATION", default_value = "1ms", value_parser = crate::duration::parse)]
    pub max_wait: Duration,
    /// Scenes the server holds at once, arrival to answer (waiting to prepare, preparing, queued, in
    /// the model); a scene arriving beyond it is refused at once with RESOURCE_EXHAUSTED.
    #[arg(long, env = "LANET_QUEUE_CAPACITY", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..))]
    pub queue_capacity: u32,
    /// MiB the held scenes may take (encoded request until prepared, then the prepared input); a
    /// scene that would pass it is refused with RESOURCE_EXHAUSTED (one scene alone never is).
    #[arg(long, env = "LANET_QUEUE_MAX_MIB", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub queue_max_mib: u32,
    /// Scenes decoded and prepared (graph building) at once, on their own threads; the rest wait
    /// in arrival order. 0: one per CPU core.
    #[arg(long, env = "LANET_PREPARE_WORKERS", default_value_t = 0)]
    pub prepare_workers: u32,
    /// Maps kept for `map_id` references (least recently used forgotten first).
    #[arg(long, env = "LANET_MAP_STORE_CAPACITY", default_value_t = 256)]
    pub map_store_capacity: u32,
    /// MiB the stored maps may hold together (least recently used forgotten first; a `PutMap` of a
    /// map larger than this alone is refused with RESOURCE_EXHAUSTED). A map at the default point
    /// limit holds ~5 MiB.
    #[arg(long, env = "LANET_MAP_STORE_MIB", default_value_t = 256)]
    pub map_store_mib: u32,
    /// Maps whose encoding (model workers) and graph (prepare pool) are kept: a scene on a cached
    /// map skips the map encoder and the map's share of graph building.
    #[arg(long, env = "LANET_MAP_CACHE_CAPACITY", default_value_t = 64)]
    pub map_cache_capacity: u32,
    /// RPC calls handled at once over all connections; beyond it calls are shed with
    /// RESOURCE_EXHAUSTED (a stream counts while its call is being set up).
    #[arg(long, env = "LANET_MAX_CONCURRENT_REQUESTS", default_value_t = 512, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_concurrent_requests: u32,
    /// Scenes of one `Predict` stream in flight at once; the stream is read no further until one
    /// is answered (backpressure through HTTP/2 flow control).
    #[arg(long, env = "LANET_STREAM_IN_FLIGHT", default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..))]
    pub stream_in_flight: u32,
    /// Longest unary call (a shorter grpc-timeout from the client wins).
    #[arg(long, env = "LANET_REQUEST_TIMEOUT", value_name = "DURATION", default_value = "30s", value_parser = crate::duration::parse)]
    pub request_timeout: Duration,
    /// On SIGTERM: how long health reports NOT_SERVING while the server still serves as usual, so
    /// that load balancers stop sending before the listener closes (Ctrl-C skips it).
    #[arg(long, env = "LANET_DRAIN_GRACE", value_name = "DURATION", default_value = "5s", value_parser = crate::duration::parse)]
    pub drain_grace: Duration,
    /// After the grace: how long to wait for open calls and queued scenes before exiting anyway
    /// (the server exits as soon as they are done).
    #[arg(long, env = "LANET_DRAIN_TIMEOUT", value_name = "DURATION", default_value = "30s", value_parser = crate::duration::parse)]
    pub drain_timeout: Duration,
    /// Largest accepted request message, MiB.
    #[arg(long, env = "LANET_MAX_MESSAGE_MIB", default_value_t = 64)]
    pub max_message_mib: u32,
    /// Most agents in one scene.
    #[arg(long, env = "LANET_MAX_AGENTS", default_value_t = Limits::default().max_agents)]
    pub max_agents: usize,
    /// Most map elements in one scene.
    #[arg(long, env = "LANET_MAX_MAP_ELEMENTS", default_value_t = Limits::default().max_elements)]
    pub max_map_elements: usize,
    /// Most map points in one scene.
    #[arg(long, env = "LANET_MAX_MAP_POINTS", default_value_t = Limits::default().max_points)]
    pub max_map_points: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        let limits = Limits::default();
        ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_addr: SocketAddr::from(([127, 0, 0, 1], 9090)),
            probe_addr: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            auth_token_file: None,
            auth_tokens: Vec::new(),
            auth_exempt_health: true,
            max_connections: 1024,
            idle_timeout: Duration::from_secs(120),
            workers: 0,
            threads_per_worker: 1,
            lone_threads: 0,
            max_batch_scenes: 4,
            max_batch_agents: 512,
            max_wait: Duration::from_millis(1),
            queue_capacity: 256,
            queue_max_mib: 1024,
            prepare_workers: 0,
            map_store_capacity: 256,
            map_store_mib: 256,
            map_cache_capacity: 64,
            max_concurrent_requests: 512,
            stream_in_flight: 32,
            request_timeout: Duration::from_secs(30),
            drain_grace: Duration::from_secs(5),
            drain_timeout: Duration::from_secs(30),
            max_message_mib: 64,
            max_agents: limits.max_agents,
            max_map_elements: limits.max_elements,
            max_map_points: limits.max_points,
        }
    }
}

impl ServeConfig {
    pub fn policy(&self) -> BatchPolicy {
        BatchPolicy {
            max_scenes: self.max_batch_scenes as usize,
            max_agents: self.max_batch_agents as usize,
            max_wait: self.max_wait,
        }
    }

    /// Model workers: `--workers`, or one per core divided by `--threads`.
    pub fn workers(&self) -> usize {
        match self.workers {
            0 => (cores() / self.threads_per_worker.max(1) as usize).max(1),
            n => n as usize,
        }
    }

    /// Threads of a lone batch: `--lone-threads`, or every core.
    pub fn lone_threads(&self) -> usize {
        match self.lone_threads {
            0 => cores(),
            n => n as usize,
        }
    }

    /// The map store's byte budget.
    pub fn map_store_bytes(&self) -> usize {
        (self.map_store_mib as usize).saturating_mul(1 << 20)
    }

    pub fn admission(&self) -> AdmissionLimits {
        let cores = cores();
        AdmissionLimits {
            max_scenes: self.queue_capacity as usize,
            max_bytes: (self.queue_max_mib as usize).saturating_mul(1 << 20),
            prepare_workers: match self.prepare_workers {
                0 => cores,
                n => n as usize,
            },
        }
    }

    pub fn limits(&self) -> Limits {
        Limits {
            max_agents: self.max_agents,
            max_elements: self.max_map_elements,
            max_points: self.max_map_points,
            ..Limits::default()
        }
    }

    /// Checks what clap's parsers cannot (durations in range, flags that need each other).
    pub fn check(&self) -> anyhow::Result<()> {
        // Deadlines are instants `now + duration`: bounded far below where that could overflow.
        let longest = Duration::from_secs(1_000_000);
        for (name, value, zero_allowed) in [
            ("--drain-grace", self.drain_grace, true),
            ("--max-wait", self.max_wait, true),
            ("--request-timeout", self.request_timeout, false),
            ("--drain-timeout", self.drain_timeout, false),
            ("--idle-timeout", self.idle_timeout, false),
        ] {
            if value >= longest || (value.is_zero() && !zero_allowed) {
                let range = if zero_allowed { "from 0s" } else { "above 0s" };
                anyhow::bail!("{name}: {value:?} is not a duration {range} and below 1000000s");
            }
        }
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => anyhow::bail!("--tls-cert needs --tls-key"),
            (None, Some(_)) => anyhow::bail!("--tls-key needs --tls-cert"),
            _ => {}
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            anyhow::bail!("--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS)");
        }
        Ok(())
    }

    /// The accepted bearer tokens (`--auth-tokens` and the token file); empty: authentication off.
    pub fn tokens(&self) -> anyhow::Result<Vec<Token>> {
        let mut tokens = self.auth_tokens.clone();
        if let Some(path) = &self.auth_token_file {
            tokens.extend(super::auth::read_token_file(path)?);
        }
        Ok(tokens)
    }
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        config: ServeConfig,
    }

    #[test]
    fn the_defaults_of_the_flags_and_of_default_agree() {
        let parsed = Cli::try_parse_from(["lanet"]).unwrap().config;
        let default = ServeConfig::default();
        assert_eq!(format!("{parsed:?}"), format!("{default:?}"));
        assert!(default.check().is_ok());
    }

    #[test]
    fn bad_values_are_refused_with_the_flag_name() {
        assert!(Cli::try_parse_from(["lanet", "--max-batch-scenes", "0"]).is_err());
        assert!(Cli::try_parse_from(["lanet", "--request-timeout", "30"]).is_err());
        let parsed =
            Cli::try_parse_from(["lanet", "--request-timeout", "1.5s", "--max-wait", "0s"])
                .unwrap()
                .config;
        assert_eq!(parsed.request_timeout, Duration::from_millis(1500));
        assert!(parsed.check().is_ok());
        let c = ServeConfig {
            drain_timeout: Duration::ZERO,
            ..ServeConfig::default()
        };
        assert!(c
            .check()
            .unwrap_err()
            .to_string()
            .contains("--drain-timeout"));
        let c = ServeConfig {
            tls_cert: Some("cert.pem".into()),
            ..ServeConfig::default()
        };
        assert!(c.check().unwrap_err().to_string().contains("--tls-key"));
        let c = ServeConfig {
            tls_client_ca: Some("ca.pem".into()),
            ..ServeConfig::default()
        };
        assert!(c.check().unwrap_err().to_string().contains("--tls-cert"));
    }

    #[test]
    fn both_listeners_default_to_loopback_and_tokens_come_from_flags_and_env() {
        let parsed = Cli::try_parse_from(["lanet"]).unwrap().config;
        assert!(parsed.addr.ip().is_loopback() && parsed.metrics_addr.ip().is_loopback());
        assert!(parsed.auth_exempt_health && parsed.tokens().unwrap().is_empty());
        let parsed = Cli::try_parse_from([
            "lanet",
            "--auth-tokens",
            "first-token-0123456789,second-token-abcdefgh",
            "--auth-exempt-health",
            "false",
        ])
        .unwrap()
        .config;
        assert_eq!(parsed.tokens().unwrap().len(), 2);
        assert!(!parsed.auth_exempt_health);
        assert!(Cli::try_parse_from(["lanet", "--auth-tokens", "short"]).is_err());
    }
}
