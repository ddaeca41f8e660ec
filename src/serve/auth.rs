//! Bearer-token authentication: a tower layer in front of every gRPC service. A call without
//! `authorization: Bearer <token>` naming one of the configured tokens is answered UNAUTHENTICATED
//! before it reaches a limit, a queue or a service; the health service can be exempted (probes of
//! orchestrators send no token).
//!
//! Tokens are compared as SHA-256 digests with a constant-time equality, against every configured
//! token, so the time an answer takes says nothing about how much of a guess was right or which
//! token came close.

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::task::{Context, Poll};

use anyhow::Context as _;
use futures_util::future::{self, Either, Ready};
use metrics::Counter;
use sha2::{Digest, Sha256};
use subtle::{Choice, ConstantTimeEq};
use tonic::codegen::http;

/// Shortest token accepted: shorter ones can be guessed.
pub const MIN_TOKEN_LEN: usize = 16;
/// Paths of the health service, exempt from authentication when so configured.
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// A bearer token. Its `Debug` form hides the value, so configurations can be logged.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(String);

impl Token {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Token(<{} characters>)", self.0.len())
    }
}

impl FromStr for Token {
    type Err = String;

    /// At least [`MIN_TOKEN_LEN`] visible ASCII characters (what an HTTP/2 header value carries
    /// unchanged); surrounding whitespace is dropped.
    fn from_str(text: &str) -> Result<Token, String> {
        let text = text.trim();
        if text.len() < MIN_TOKEN_LEN {
            return Err(format!(
                "a token of {} characters is too short (at least {MIN_TOKEN_LEN})",
                text.len()
            ));
        }
        if let Some(c) = text.chars().find(|c| !c.is_ascii_graphic()) {
            return Err(format!(
                "a token may hold only visible ASCII characters, not {c:?}"
            ));
        }
        Ok(Token(text.to_string()))
    }
}

/// Reads tokens from a file: one per line; blank lines and lines starting with `#` are skipped.
pub fn read_token_file(path: &Path) -> anyhow::Result<Vec<Token>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the token file", path.display()))?;
    let mut tokens = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let token = line
            .parse()
            .map_err(|e| anyhow::anyhow!("{}: line {}: {e}", path.display(), i + 1))?;
        tokens.push(token);
    }
    if tokens.is_empty() {
        anyhow::bail!("{}: the token file holds no token", path.display());
    }
    Ok(tokens)
}

/// The accepted tokens, kept as digests.
pub struct Tokens {
    digests: Vec<[u8; 32]>,
}

impl Tokens {
    pub fn new(tokens: &[Token]) -> Tokens {
        Tokens {
            digests: tokens.iter().map(|t| digest(t.0.as_bytes())).collect(),
        }
    }

    /// Whether `presented` is one of the tokens; every token is compared, in constant time each.
    pub fn accepts(&self, presented: &[u8]) -> bool {
        let presented = digest(presented);
        let found = self
            .digests
            .iter()
            .fold(Choice::from(0), |found, d| found | d.ct_eq(&presented));
        found.into()
    }
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// What the layer enforces.
pub struct Policy {
    pub tokens: Tokens,
    /// Let `grpc.health.v1.Health` calls through without a token.
    pub exempt_health: bool,
    /// Counts refused calls.
    pub refused: Counter,
}

impl Policy {
    fn admits<B>(&self, request: &http::Request<B>) -> bool {
        if self.exempt_health && request.uri().path().starts_with(HEALTH_PREFIX) {
            return true;
        }
        let Some(value) = request.headers().get(http::header::AUTHORIZATION) else {
            return false;
        };
        let value = value.as_bytes();
        // The scheme is case-insensitive (RFC 9110); the token is not.
        match value.get(..7) {
            Some(scheme) if scheme.eq_ignore_ascii_case(b"bearer ") => {
                self.tokens.accepts(&value[7..])
            }
            _ => false,
        }
    }
}

/// The tower layer: `None` lets every call through (authentication off).
#[derive(Clone)]
pub struct AuthLayer(Option<Arc<Policy>>);

impl AuthLayer {
    pub fn new(policy: Option<Policy>) -> AuthLayer {
        AuthLayer(policy.map(Arc::new))
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            policy: self.0.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Auth<S> {
    inner: S,
    policy: Option<Arc<Policy>>,
}

impl<S, B> tower::Service<http::Request<B>> for Auth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Either<S::Future, Ready<Result<S::Response, S::Error>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        match &self.policy {
            Some(policy) if !policy.admits(&request) => {
                policy.refused.increment(1);
                let status = tonic::Status::unauthenticated(
                    "missing or unknown bearer token: send `authorization: Bearer <token>`",
                );
                Either::Right(future::ready(Ok(status.into_http())))
            }
            _ => Either::Left(self.inner.call(request)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn token(s: &str) -> Token {
        s.parse().unwrap()
    }

    #[test]
    fn only_configured_tokens_are_accepted() {
        let tokens = Tokens::new(&[
            token("first-token-0123456789"),
            token("second-token-abcdefgh"),
        ]);
        assert!(tokens.accepts(b"first-token-0123456789"));
        assert!(tokens.accepts(b"second-token-abcdefgh"));
        assert!(!tokens.accepts(b"first-token-012345678"));
        assert!(!tokens.accepts(b"first-token-01234567890"));
        assert!(!tokens.accepts(b""));
    }

    #[test]
    fn short_or_odd_tokens_are_refused_and_debug_hides_them() {
        assert!("short".parse::<Token>().unwrap_err().contains("too short"));
        assert!("has a space in the middle"
            .parse::<Token>()
            .unwrap_err()
            .contains("visible ASCII"));
        let t = token("  padded-token-0123456789\n");
        assert_eq!(t.as_str(), "padded-token-0123456789");
        assert!(!format!("{t:?}").contains("padded"));
    }

    #[test]
    fn token_files_skip_comments_and_name_the_bad_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens");
        std::fs::write(
            &path,
            "# ops\n\nfirst-token-0123456789\nsecond-token-abcdefgh\n",
        )
        .unwrap();
        assert_eq!(read_token_file(&path).unwrap().len(), 2);
        std::fs::write(&path, "first-token-0123456789\nbad\n").unwrap();
        let e = read_token_file(&path).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("tokens"), "{e}");
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(read_token_file(&path)
            .unwrap_err()
            .to_string()
            .contains("no token"));
    }

    #[test]
    fn the_policy_reads_the_bearer_header_and_exempts_health_when_asked() {
        let policy = |exempt_health| Policy {
            tokens: Tokens::new(&[token("the-right-token-0123")]),
            exempt_health,
            refused: Counter::noop(),
        };
        let request = |path: &str, auth: Option<&str>| {
            let mut b = http::Request::builder().uri(path);
            if let Some(a) = auth {
                b = b.header("authorization", a);
            }
            b.body(()).unwrap()
        };
        let p = policy(true);
        let predict = "/lanet.v1.Predictor/PredictOne";
        assert!(p.admits(&request(predict, Some("Bearer the-right-token-0123"))));
        assert!(p.admits(&request(predict, Some("bearer the-right-token-0123"))));
        assert!(!p.admits(&request(predict, Some("Bearer the-wrong-token-0123"))));
        assert!(!p.admits(&request(predict, Some("the-right-token-0123"))));
        assert!(!p.admits(&request(predict, None)));
        let health = "/grpc.health.v1.Health/Check";
        assert!(p.admits(&request(health, None)));
        assert!(!policy(false).admits(&request(health, None)));
        let reflection = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo";
        assert!(!p.admits(&request(reflection, None)));
    }
}
