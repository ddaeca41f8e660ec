//! How the client commands (`lanet health`, `lanet predict`, `lanet loadtest`) reach a server: its
//! address, TLS (optionally mutual) and the bearer token sent with every call.

use std::path::PathBuf;

use anyhow::Context;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use crate::serve::auth::{self, Token};
use crate::serve::pb::predictor_client::PredictorClient;
use crate::serve::tls;

/// The server a client command talks to: `--addr` (or `LANET_ADDR`, the variable `lanet serve` listens
/// on) and how to connect to it.
#[derive(Clone, Debug, clap::Args)]
pub struct Connect {
    /// The server's gRPC address: `host:port` (`https://` with `--tls-ca`, else `http://`), or
    /// `http://host:port` / `https://host:port`.
    #[arg(long, env = "LANET_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: String,
    #[command(flatten)]
    pub security: ClientSecurity,
}

/// How a client connects: flags of the client commands, each also read from a `LANET_*` variable.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ClientSecurity {
    /// CA certificate (PEM) that issued the server's certificate: connect over TLS (a bare
    /// `host:port` becomes `https://host:port`).
    #[arg(long, env = "LANET_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for a server that asks for mutual TLS (with `--tls-client-key`).
    #[arg(long, env = "LANET_TLS_CLIENT_CERT", requires = "tls_client_key")]
    pub tls_client_cert: Option<PathBuf>,
    /// Key (PEM) of the client certificate.
    #[arg(long, env = "LANET_TLS_CLIENT_KEY", requires = "tls_client_cert")]
    pub tls_client_key: Option<PathBuf>,
    /// Name the server's certificate must carry (default: the host of the address).
    #[arg(long, env = "LANET_TLS_DOMAIN")]
    pub tls_domain: Option<String>,
    /// File whose first token line (blank and `#` lines skipped) is the bearer token to send.
    #[arg(long, env = "LANET_TOKEN_FILE", conflicts_with = "token")]
    pub token_file: Option<PathBuf>,
    /// Bearer token to send. Prefer `LANET_TOKEN` or `--token-file`: a flag shows in the process list.
    #[arg(long, env = "LANET_TOKEN", hide_env_values = true)]
    pub token: Option<Token>,
}

/// Adds `authorization: Bearer <token>` to every call (nothing when no token is configured).
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// A channel that sends the token.
pub type AuthChannel = InterceptedService<Channel, BearerToken>;
/// A `lanet.v1.Predictor` client over such a channel.
pub type Client = PredictorClient<AuthChannel>;

impl ClientSecurity {
    /// The address as a URI: a bare `host:port` gets `https://` with TLS, `http://` without.
    pub fn uri(&self, addr: &str) -> anyhow::Result<String> {
        let tls = self.tls_ca.is_some();
        match addr.split_once("://") {
            None if tls => Ok(format!("https://{addr}")),
            None => Ok(format!("http://{addr}")),
            Some(("http", _)) if tls => {
                anyhow::bail!(
                    "{addr}: an http:// address with --tls-ca (use https:// or host:port)"
                )
            }
            Some(("https", _)) if !tls => anyhow::bail!(
                "{addr}: an https:// address needs --tls-ca (the CA that issued the server's \
                 certificate)"
            ),
            Some(_) => Ok(addr.to_string()),
        }
    }

    /// An endpoint for `addr` with TLS configured when asked for.
    pub fn endpoint(&self, addr: &str) -> anyhow::Result<Endpoint> {
        let uri = self.uri(addr)?;
        let endpoint = Endpoint::from_shared(uri.clone())
            .with_context(|| format!("--addr {addr:?} is not a valid address"))?;
        let Some(ca) = &self.tls_ca else {
            if self.tls_client_cert.is_some() {
                anyhow::bail!("--tls-client-cert needs --tls-ca");
            }
            return Ok(endpoint);
        };
        let identity = self
            .tls_client_cert
            .as_deref()
            .zip(self.tls_client_key.as_deref());
        let config = tls::client_config(ca, identity, self.tls_domain.as_deref())?;
        endpoint
            .tls_config(config)
            .with_context(|| format!("{uri}: cannot configure TLS"))
    }

    /// The interceptor that sends the configured token.
    pub fn bearer(&self) -> anyhow::Result<BearerToken> {
        let token = match (&self.token, &self.token_file) {
            (Some(token), _) => token.clone(),
            (None, Some(path)) => auth::read_token_file(path)?.swap_remove(0),
            (None, None) => return Ok(BearerToken(None)),
        };
        let value = format!("Bearer {}", token.as_str())
            .parse()
            .context("the token is not a valid header value")?;
        Ok(BearerToken(Some(value)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_get_the_scheme_tls_asks_for() {
        let plain = ClientSecurity::default();
        let tls = ClientSecurity {
            tls_ca: Some("ca.pem".into()),
            ..ClientSecurity::default()
        };
        assert_eq!(
            plain.uri("127.0.0.1:50051").unwrap(),
            "http://127.0.0.1:50051"
        );
        assert_eq!(tls.uri("lanet:50051").unwrap(), "https://lanet:50051");
        assert_eq!(
            tls.uri("https://lanet:50051").unwrap(),
            "https://lanet:50051"
        );
        assert!(tls.uri("http://lanet:50051").is_err());
        assert!(plain
            .uri("https://lanet:50051")
            .unwrap_err()
            .to_string()
            .contains("--tls-ca"));
    }
}
