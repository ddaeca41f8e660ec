//! TLS (rustls, through tonic) from PEM files: the server's identity and, for mutual TLS, the CA
//! its clients' certificates must chain to; and the client side of the same.

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Longest TLS handshake; a peer that connects and stays silent is dropped after it.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

fn read_pem(path: &Path, what: &str) -> anyhow::Result<Vec<u8>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{}: cannot read the {what}", path.display()))?;
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        anyhow::bail!(
            "{}: the {what} is not PEM (no `-----BEGIN`)",
            path.display()
        );
    }
    Ok(bytes)
}

/// The server's TLS: its certificate chain and key, and with `client_ca` every client must present
/// a certificate issued by that CA (mutual TLS).
pub fn server_config(
    cert: &Path,
    key: &Path,
    client_ca: Option<&Path>,
) -> anyhow::Result<ServerTlsConfig> {
    let identity = Identity::from_pem(
        read_pem(cert, "TLS certificate")?,
        read_pem(key, "TLS key")?,
    );
    let mut config = ServerTlsConfig::new()
        .identity(identity)
        .timeout(HANDSHAKE_TIMEOUT);
    if let Some(ca) = client_ca {
        config = config.client_ca_root(Certificate::from_pem(read_pem(ca, "client CA")?));
    }
    Ok(config)
}

/// A client's TLS: the CA that issued the server's certificate, optionally a client certificate and
/// key (mutual TLS), and the name to verify (default: the host of the address).
pub fn client_config(
    ca: &Path,
    identity: Option<(&Path, &Path)>,
    domain: Option<&str>,
) -> anyhow::Result<ClientTlsConfig> {
    let mut config =
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read_pem(ca, "CA")?));
    if let Some((cert, key)) = identity {
        config = config.identity(Identity::from_pem(
            read_pem(cert, "client certificate")?,
            read_pem(key, "client key")?,
        ));
    }
    if let Some(domain) = domain {
        config = config.domain_name(domain);
    }
    Ok(config)
}
