//! Transport security and connection handling of the server, end to end on loopback: TLS and
//! mutual TLS with certificates generated here, bearer tokens, the loopback defaults, the connection
//! limit and the idle timeout. Every wait is bounded; nothing leaves 127.0.0.1.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lanet::client::connect::{Client, ClientSecurity};
use lanet::scene::{synth, Limits};
use lanet::serve::lanet_backend::LoadedModel;
use lanet::serve::pb;
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::{listener, ServeConfig, Server};
use tokio::io::AsyncReadExt;
use tokio::net::TcpStream;
use tonic::Code;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

mod common;
use common::serving::{bounded, get_metrics, loopback, start_with, tiny, tiny_random, LIMIT};

const TOKEN: &str = "the-right-token-0123456789";

fn config() -> ServeConfig {
    ServeConfig {
        drain_timeout: Duration::from_secs(10),
        ..loopback()
    }
}

async fn start(config: &ServeConfig) -> Server {
    start_with(config, tiny_random(), |b| b).await
}

async fn connect(addr: SocketAddr, security: &ClientSecurity) -> anyhow::Result<Client> {
    let channel = bounded(security.endpoint(&addr.to_string())?.connect()).await?;
    Ok(PredictorClient::with_interceptor(
        channel,
        security.bearer()?,
    ))
}

async fn model_info(addr: SocketAddr, security: &ClientSecurity) -> Result<(), Code> {
    let mut client = connect(addr, security)
        .await
        .map_err(|_| Code::Unavailable)?;
    bounded(client.get_model_info(pb::GetModelInfoRequest {}))
        .await
        .map(|_| ())
        .map_err(|s| s.code())
}

async fn health(addr: SocketAddr, security: &ClientSecurity) -> Result<(), Code> {
    let channel = bounded(security.endpoint(&addr.to_string()).unwrap().connect())
        .await
        .map_err(|_| Code::Unavailable)?;
    let mut client = HealthClient::with_interceptor(channel, security.bearer().unwrap());
    let request = HealthCheckRequest {
        service: String::new(),
    };
    bounded(client.check(request))
        .await
        .map(|_| ())
        .map_err(|s| s.code())
}

fn scene() -> pb::SceneRequest {
    let scene = synth::generate(0, &synth::SynthConfig::default());
    lanet::client::encode::record_scene(&scene, "synth-0", &Limits::default()).unwrap()
}

/// The value of an unlabelled series.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} not in /metrics:\n{text}"))
}

/// Polls `/metrics` until `name` satisfies `ok` (bounded).
async fn wait_for_metric(server: &Server, name: &str, ok: impl Fn(f64) -> bool) -> f64 {
    let started = Instant::now();
    loop {
        let value = metric(&get_metrics(server.metrics_addr()).await, name);
        if ok(value) {
            return value;
        }
        assert!(
            started.elapsed() < LIMIT,
            "{name} stayed at {value} for {LIMIT:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Whether the peer closes `stream` within `within` (end of file or reset).
async fn closed_within(stream: &mut TcpStream, within: Duration) -> bool {
    let mut buf = [0u8; 64];
    loop {
        match tokio::time::timeout(within, stream.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            // The server's HTTP/2 preface (SETTINGS): keep reading.
            Ok(Ok(_)) => continue,
        }
    }
}

// ---------------------------------------------------------------- certificates

struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    /// A CA, a server certificate for `localhost` and 127.0.0.1, and a client certificate, all
    /// issued by the CA; and a second CA that issued nothing the server trusts.
    fn generate() -> Pki {
        use rcgen::{BasicConstraints, CertificateParams, IsCa, KeyPair};
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: String| std::fs::write(dir.path().join(name), text).unwrap();
        let ca = |name: &str| {
            let key = KeyPair::generate().unwrap();
            let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
            params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            let cert = params.self_signed(&key).unwrap();
            write(&format!("{name}.pem"), cert.pem());
            (cert, key)
        };
        let (ca_cert, ca_key) = ca("ca");
        let _ = ca("other-ca");
        for (name, sans) in [
            (
                "server",
                vec!["localhost".to_string(), "127.0.0.1".to_string()],
            ),
            ("client", vec!["lanet-test-client".to_string()]),
        ] {
            let key = KeyPair::generate().unwrap();
            let cert = CertificateParams::new(sans)
                .unwrap()
                .signed_by(&key, &ca_cert, &ca_key)
                .unwrap();
            write(&format!("{name}.pem"), cert.pem());
            write(&format!("{name}.key"), key.serialize_pem());
        }
        Pki { dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn server_config(&self, mutual: bool) -> ServeConfig {
        ServeConfig {
            tls_cert: Some(self.path("server.pem")),
            tls_key: Some(self.path("server.key")),
            tls_client_ca: mutual.then(|| self.path("ca.pem")),
            ..config()
        }
    }

    fn client(&self, ca: &str, with_cert: bool) -> ClientSecurity {
        ClientSecurity {
            tls_ca: Some(self.path(ca)),
            tls_client_cert: with_cert.then(|| self.path("client.pem")),
            tls_client_key: with_cert.then(|| self.path("client.key")),
            ..ClientSecurity::default()
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_round_trip_and_plaintext_or_untrusted_clients_fail() {
    let pki = Pki::generate();
    let server = start(&pki.server_config(false)).await;
    let addr = server.addr();

    let tls = pki.client("ca.pem", false);
    let mut client = connect(addr, &tls).await.unwrap();
    let mut request = scene();
    request.request_id = "over-tls".into();
    let response = bounded(client.predict_one(request))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(response.request_id, "over-tls");
    assert!(!response.agents.is_empty() && response.error.is_none());
    assert_eq!(health(addr, &tls).await, Ok(()));

    // A plaintext client, and one that trusts another CA, get nothing.
    assert!(model_info(addr, &ClientSecurity::default()).await.is_err());
    assert!(model_info(addr, &pki.client("other-ca.pem", false))
        .await
        .is_err());
    // The server goes on serving TLS clients.
    assert_eq!(model_info(addr, &tls).await, Ok(()));
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_refuses_a_client_without_a_certificate() {
    let pki = Pki::generate();
    let server = start(&pki.server_config(true)).await;
    let addr = server.addr();
    assert!(model_info(addr, &pki.client("ca.pem", false))
        .await
        .is_err());
    assert_eq!(model_info(addr, &pki.client("ca.pem", true)).await, Ok(()));
    bounded(server.shutdown()).await.unwrap();
}

#[test]
fn a_server_with_a_missing_or_bad_certificate_does_not_start() {
    let pki = Pki::generate();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let start_with = |config: ServeConfig| {
        let (prepare, backend, info) = LoadedModel::random(&tiny(), "tiny", 7)
            .unwrap()
            .into_parts();
        runtime
            .block_on(Server::start(&config, prepare, backend, info))
            .err()
            .map(|e| format!("{e:#}"))
    };
    let missing = pki.path("nothing.pem");
    let e = start_with(ServeConfig {
        tls_cert: Some(missing.clone()),
        ..pki.server_config(false)
    })
    .expect("started without a certificate");
    assert!(e.contains(&missing.display().to_string()), "{e}");
    let e = start_with(ServeConfig {
        tls_key: Some(pki.path("server.pem")),
        ..pki.server_config(false)
    })
    .expect("started with a certificate as its key");
    assert!(e.contains("TLS"), "{e}");
}

// ---------------------------------------------------------------- bearer tokens

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_need_a_valid_bearer_token_and_health_is_exempt_by_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, format!("# the test's token\n{TOKEN}\n")).unwrap();
    let server = start(&ServeConfig {
        auth_token_file: Some(tokens.clone()),
        ..config()
    })
    .await;
    let addr = server.addr();
    let none = ClientSecurity::default();
    let wrong = ClientSecurity {
        token: Some("the-wrong-token-0123456789".parse().unwrap()),
        ..ClientSecurity::default()
    };
    let right = ClientSecurity {
        token_file: Some(tokens.clone()),
        ..ClientSecurity::default()
    };
    assert_eq!(model_info(addr, &none).await, Err(Code::Unauthenticated));
    assert_eq!(model_info(addr, &wrong).await, Err(Code::Unauthenticated));
    assert_eq!(model_info(addr, &right).await, Ok(()));
    // A scene with the right token is served.
    let mut client = connect(addr, &right).await.unwrap();
    assert!(bounded(client.predict_one(scene())).await.is_ok());
    // Health needs no token (the default), reflection does.
    assert_eq!(health(addr, &none).await, Ok(()));
    {
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        let channel = bounded(none.endpoint(&addr.to_string()).unwrap().connect())
            .await
            .unwrap();
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let answer = bounded(
            ServerReflectionClient::new(channel)
                .server_reflection_info(tokio_stream::iter(vec![request])),
        )
        .await;
        assert_eq!(answer.unwrap_err().code(), Code::Unauthenticated);
    }
    let refused = metric(
        &get_metrics(server.metrics_addr()).await,
        "lanet_unauthenticated_total",
    );
    assert_eq!(refused, 3.0);
    bounded(server.shutdown()).await.unwrap();

    // Not exempt: health needs the token too.
    let server = start(&ServeConfig {
        auth_tokens: vec![TOKEN.parse().unwrap()],
        auth_exempt_health: false,
        ..config()
    })
    .await;
    let token = ClientSecurity {
        token: Some(TOKEN.parse().unwrap()),
        ..ClientSecurity::default()
    };
    assert_eq!(
        health(server.addr(), &none).await,
        Err(Code::Unauthenticated)
    );
    assert_eq!(health(server.addr(), &token).await, Ok(()));
    bounded(server.shutdown()).await.unwrap();
}

// ---------------------------------------------------------------- listeners and connections

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listeners_default_to_loopback_and_the_probe_listener_answers_health_alone() {
    let default = ServeConfig::default();
    assert!(default.addr.ip().is_loopback(), "{}", default.addr);
    assert!(
        default.metrics_addr.ip().is_loopback(),
        "{}",
        default.metrics_addr
    );
    // The default metrics address, with a free port: it binds loopback.
    let server = start(&ServeConfig {
        metrics_addr: SocketAddr::new(default.metrics_addr.ip(), 0),
        probe_addr: Some("127.0.0.1:0".parse().unwrap()),
        auth_tokens: vec![TOKEN.parse().unwrap()],
        auth_exempt_health: false,
        ..config()
    })
    .await;
    assert!(server.metrics_addr().ip().is_loopback());
    let probe = server.probe_addr().unwrap();
    let none = ClientSecurity::default();
    assert_eq!(health(probe, &none).await, Ok(()));
    assert_eq!(
        health(server.addr(), &none).await,
        Err(Code::Unauthenticated)
    );
    // The probe listener serves nothing but health.
    assert_eq!(model_info(probe, &none).await, Err(Code::Unimplemented));
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_limit_are_closed_and_counted_and_the_server_recovers() {
    let server = start(&ServeConfig {
        max_connections: 3,
        ..config()
    })
    .await;
    let addr = server.addr();
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(bounded(TcpStream::connect(addr)).await.unwrap());
    }
    wait_for_metric(&server, "lanet_connections_open", |n| n == 3.0).await;
    // One more: accepted and closed at once, and counted.
    let mut extra = bounded(TcpStream::connect(addr)).await.unwrap();
    assert!(closed_within(&mut extra, Duration::from_secs(5)).await);
    assert!(model_info(addr, &ClientSecurity::default()).await.is_err());
    let refused = wait_for_metric(&server, "lanet_connections_refused_total", |n| n >= 2.0).await;
    assert!(refused >= 2.0);
    // The held connections were not disturbed.
    for stream in &mut held {
        assert!(!closed_within(stream, Duration::from_millis(50)).await);
    }
    // Two closed: the server serves again.
    held.truncate(1);
    wait_for_metric(&server, "lanet_connections_open", |n| n <= 1.0).await;
    assert_eq!(model_info(addr, &ClientSecurity::default()).await, Ok(()));
    drop(held);
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_are_closed_and_connections_with_open_calls_are_not() {
    let idle = Duration::from_millis(400);
    let server = start(&ServeConfig {
        idle_timeout: idle,
        ..config()
    })
    .await;
    let addr = server.addr();
    let started = Instant::now();
    let mut silent = bounded(TcpStream::connect(addr)).await.unwrap();
    assert!(closed_within(&mut silent, Duration::from_secs(10)).await);
    assert!(started.elapsed() >= idle, "{:?}", started.elapsed());
    wait_for_metric(&server, "lanet_connections_idle_closed_total", |n| n >= 1.0).await;

    // A stream open and quiet for several idle timeouts is kept, and answers afterwards.
    let mut client = connect(addr, &ClientSecurity::default()).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut responses = bounded(client.predict(tokio_stream::wrappers::ReceiverStream::new(rx)))
        .await
        .unwrap()
        .into_inner();
    tokio::time::sleep(idle * 4).await;
    tx.send(scene()).await.unwrap();
    let response = bounded(responses.message()).await.unwrap().unwrap();
    assert!(response.error.is_none(), "{:?}", response.error);
    drop(tx);
    assert!(bounded(responses.message()).await.unwrap().is_none());
    bounded(server.shutdown()).await.unwrap();
}

#[test]
fn the_open_file_limit_is_raised_and_the_connection_limit_fits_in_it() {
    let soft = listener::raise_fd_limit().unwrap();
    let (now, hard) = rlimit_now();
    assert_eq!((soft, now), (hard, hard));
    let fits = listener::fitting_connection_limit(usize::MAX) as u64;
    assert_eq!(fits, hard.saturating_sub(listener::FD_RESERVE).max(1));
    assert_eq!(listener::fitting_connection_limit(3), 3);
}

/// `(soft, hard)` RLIMIT_NOFILE, read from /proc (independent of the code under test).
fn rlimit_now() -> (u64, u64) {
    let limits = std::fs::read_to_string(Path::new("/proc/self/limits")).unwrap();
    let line = limits
        .lines()
        .find(|l| l.starts_with("Max open files"))
        .unwrap();
    let fields: Vec<&str> = line.split_whitespace().collect();
    let parse = |s: &str| {
        if s == "unlimited" {
            u64::MAX
        } else {
            s.parse().unwrap()
        }
    };
    (parse(fields[3]), parse(fields[4]))
}
