//! `lanet health`: a `grpc.health.v1` client for a running `lanet serve`, used by the Docker
//! HEALTHCHECK (the runtime image carries no separate probe binary). Exit 0 only when SERVING.

use std::time::Duration;

use anyhow::Context;
use lanet::serve::client::ClientSecurity;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Server address, `host:port`, `http://host:port` or (TLS) `https://host:port`.
    #[arg(long, env = "LANET_HEALTH_ADDR", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Health service name to ask about ("" is the whole server; `lanet.v1.Predictor` also works).
    #[arg(long, default_value = "")]
    service: String,
    /// Seconds to wait for the connection and for the answer, each.
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
    #[command(flatten)]
    security: ClientSecurity,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0 && args.timeout_s < 1.0e6) {
        anyhow::bail!(
            "--timeout-s: {} is not a positive number of seconds below 1e6",
            args.timeout_s
        );
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    // A bare `host:port` (the form a HEALTHCHECK line or a probe usually carries) gets `http://`,
    // or `https://` with `--tls-ca`.
    let uri = args.security.uri(&args.addr)?;
    let endpoint = args.security.endpoint(&args.addr)?;
    let bearer = args.security.bearer()?;
    // One short call: a current-thread runtime is all it needs.
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = runtime.block_on(async {
        let channel = endpoint
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .with_context(|| format!("cannot connect to {uri}"))?;
        let response = HealthClient::with_interceptor(channel, bearer)
            .check(HealthCheckRequest {
                service: args.service.clone(),
            })
            .await
            .with_context(|| format!("health check of {uri} failed"))?;
        anyhow::Ok(response.into_inner().status())
    })?;
    let service = if args.service.is_empty() {
        "server"
    } else {
        args.service.as_str()
    };
    match status {
        ServingStatus::Serving => {
            println!("{uri}: {service} SERVING");
            Ok(())
        }
        other => anyhow::bail!("{uri}: {service} is {} (not SERVING)", other.as_str_name()),
    }
}
