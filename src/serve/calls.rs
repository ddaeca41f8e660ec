//! Counts every call of the Predictor service in `lanet_requests_total{rpc, code}` by the status the
//! client gets, as a tower layer around the whole service: calls that never reach a handler (shed at
//! the concurrency limit, undecodable, timed out by tonic) and calls whose client went away count too,
//! and a handler cannot forget one.
//!
//! The code is the `grpc-status` of the response headers (a trailers-only error answer) or trailers (a
//! completed call). A call dropped before its status was sent counts DEADLINE_EXCEEDED when its
//! deadline (`grpc-timeout`) had passed, CANCELLED otherwise (the client went away).

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use futures_util::future::BoxFuture;
use http_body::{Body, Frame, SizeHint};
use tonic::{Code, Status};
use tower::{Layer, Service};

use super::pb;
use super::service::grpc_deadline;
use super::telemetry::{Telemetry, RPCS};

/// The deadline of a call (from `grpc-timeout`), counted from its arrival: before its message was
/// read and decoded, as tonic's own timeout counts it. Put in the request's extensions.
#[derive(Clone, Copy, Debug)]
pub struct CallDeadline(pub Option<Instant>);

/// The layer; see the module documentation.
#[derive(Clone)]
pub struct CountCallsLayer {
    telemetry: Arc<Telemetry>,
}

impl CountCallsLayer {
    pub fn new(telemetry: Arc<Telemetry>) -> Self {
        CountCallsLayer { telemetry }
    }
}

impl<S> Layer<S> for CountCallsLayer {
    type Service = CountCalls<S>;
    fn layer(&self, inner: S) -> CountCalls<S> {
        CountCalls {
            inner,
            telemetry: self.telemetry.clone(),
        }
    }
}

#[derive(Clone)]
pub struct CountCalls<S> {
    inner: S,
    telemetry: Arc<Telemetry>,
}

/// The Predictor method a request path names, if it names one that is counted.
fn rpc_of(path: &str) -> Option<&'static str> {
    let service = <pb::predictor_server::PredictorServer<()> as tonic::server::NamedService>::NAME;
    let method = path
        .strip_prefix('/')?
        .strip_prefix(service)?
        .strip_prefix('/')?;
    RPCS.into_iter().find(|&rpc| rpc == method)
}

/// Counts one call exactly once: when its status is seen, or when it is dropped without one.
struct Tally {
    telemetry: Arc<Telemetry>,
    rpc: Option<&'static str>,
    deadline: Option<Instant>,
}

impl Tally {
    fn count(&mut self, code: Code) {
        if let Some(rpc) = self.rpc.take() {
            self.telemetry.requests(rpc, code).increment(1);
        }
    }
}

impl Drop for Tally {
    fn drop(&mut self) {
        let late = self.deadline.is_some_and(|d| d <= Instant::now());
        self.count(if late {
            Code::DeadlineExceeded
        } else {
            Code::Cancelled
        });
    }
}

/// A response body that counts its call when the trailers go by.
pub struct CountedBody<B> {
    body: B,
    tally: Tally,
}

impl<B: Body + Unpin> Body for CountedBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            if let Some(trailers) = frame.trailers_ref() {
                let code = Status::from_header_map(trailers).map_or(Code::Unknown, |s| s.code());
                self.tally.count(code);
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for CountCalls<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
    S::Future: Send + 'static,
    ResBody: Default + Send + 'static,
{
    type Response = http::Response<CountedBody<ResBody>>;
    type Error = S::Error;
    type Future = BoxFuture<'static, Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<ReqBody>) -> Self::Future {
        let rpc = rpc_of(request.uri().path());
        let deadline = rpc.and_then(|_| {
            grpc_deadline(&tonic::metadata::MetadataMap::from_headers(
                request.headers().clone(),
            ))
        });
        request.extensions_mut().insert(CallDeadline(deadline));
        let mut tally = Tally {
            telemetry: self.telemetry.clone(),
            rpc,
            deadline,
        };
        let answer = self.inner.call(request);
        Box::pin(async move {
            let response = match answer.await {
                Ok(response) => response,
                // Refusals of the layers inside (the load shedder) become their status here, so
                // that they are counted as the client sees them.
                Err(e) => Status::from_error(e.into()).into_http(),
            };
            // A trailers-only answer (an error) carries its status in the headers.
            if let Some(status) = Status::from_header_map(response.headers()) {
                tally.count(status.code());
            }
            Ok(response.map(|body| CountedBody { body, tally }))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_predictor_methods_are_named() {
        assert_eq!(rpc_of("/lanet.v1.Predictor/PredictOne"), Some("PredictOne"));
        assert_eq!(rpc_of("/lanet.v1.Predictor/Predict"), Some("Predict"));
        assert_eq!(rpc_of("/lanet.v1.Predictor/Nope"), None);
        assert_eq!(rpc_of("/grpc.health.v1.Health/Check"), None);
        assert_eq!(rpc_of("lanet.v1.Predictor/PutMap"), None);
    }
}
