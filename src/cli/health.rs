//! `lanet health`: a `grpc.health.v1` client for a running `lanet serve`, used by the Docker
//! HEALTHCHECK (the runtime image carries no separate probe binary). Exit 0 only when SERVING.

use std::time::Duration;

use anyhow::Context;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Server address, `host:port` or `http://host:port`.
    #[arg(long, env = "LANET_HEALTH_ADDR", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Health service name to ask about ("" is the whole server; `lanet.v1.Predictor` also works).
    #[arg(long, default_value = "")]
    service: String,
    /// Seconds to wait for the connection and for the answer, each.
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
}

/// A bare `host:port` (the form a HEALTHCHECK line or a probe usually carries) gets `http://`:
/// the server speaks plaintext HTTP/2.
fn endpoint_uri(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0 && args.timeout_s < 1.0e6) {
        anyhow::bail!(
            "--timeout-s: {} is not a positive number of seconds below 1e6",
            args.timeout_s
        );
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let uri = endpoint_uri(&args.addr);
    // One short call: a current-thread runtime is all it needs.
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = runtime.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(uri.clone())
            .with_context(|| format!("--addr {:?} is not a valid address", args.addr))?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .with_context(|| format!("cannot connect to {uri}"))?;
        let response = HealthClient::new(channel)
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

#[cfg(test)]
mod tests {
    use super::endpoint_uri;

    #[test]
    fn a_bare_address_gets_the_http_scheme_and_a_full_uri_is_kept() {
        assert_eq!(endpoint_uri("127.0.0.1:50051"), "http://127.0.0.1:50051");
        assert_eq!(endpoint_uri("http://lanet:50051"), "http://lanet:50051");
    }
}
