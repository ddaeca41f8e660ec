//! `lanet health`: a `grpc.health.v1` client for a running `lanet serve`, used by the Docker
//! HEALTHCHECK (the runtime image carries no separate probe binary). Exit 0 only when SERVING.

use std::time::Duration;

use anyhow::Context;
use lanet::client::connect::Connect;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Health service name to ask about ("" is the whole server; `lanet.v1.Predictor` also works).
    #[arg(long, default_value = "")]
    service: String,
    /// How long to wait for the connection and for the answer, each.
    #[arg(long, value_name = "DURATION", default_value = "5s", value_parser = lanet::duration::parse)]
    timeout: Duration,
    #[command(flatten)]
    connect: Connect,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let timeout = args.timeout;
    if timeout.is_zero() {
        anyhow::bail!("--timeout: 0s leaves no time to answer");
    }
    // A bare `host:port` (the form a HEALTHCHECK line or a probe usually carries) gets `http://`,
    // or `https://` with `--tls-ca`.
    let Connect { addr, security } = &args.connect;
    let uri = security.uri(addr)?;
    let endpoint = security.endpoint(addr)?;
    let bearer = security.bearer()?;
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
