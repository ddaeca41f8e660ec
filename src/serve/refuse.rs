//! Refusing `PredictOne` calls under overload before their message is read, as a tower layer.
//!
//! Under overload most calls are refused, and a refusal that first reads and decodes a request of a
//! few hundred kilobytes takes cores from the model: with clients that retry at once, the refusals
//! alone can slow the forward severalfold. This layer asks admission ([`Admission::precheck`]) with
//! nothing but the call's deadline (`grpc-timeout`, as the call-counting layer noted it on arrival)
//! and answers a call that would be refused at once, with the same status admission would give;
//! the message is never read. A call that passes still goes through admission proper (which knows
//! its size).

use std::sync::Arc;
use std::task::{Context, Poll};

use futures_util::future::{self, Either, Ready};
use tonic::codegen::http;
use tower::{Layer, Service};

use super::admission::Admission;
use super::calls::CallDeadline;
use super::pb;
use super::telemetry::Telemetry;

/// The path of the unary call whose refusal the layer takes on (a stream's scenes are admitted one
/// by one as they are read).
fn is_predict_one(path: &str) -> bool {
    let service = <pb::predictor_server::PredictorServer<()> as tonic::server::NamedService>::NAME;
    path.strip_prefix('/')
        .and_then(|p| p.strip_prefix(service))
        .is_some_and(|m| m == "/PredictOne")
}

/// The layer; see the module documentation.
#[derive(Clone)]
pub struct RefuseLayer {
    admission: Arc<Admission>,
    telemetry: Arc<Telemetry>,
}

impl RefuseLayer {
    pub fn new(admission: Arc<Admission>, telemetry: Arc<Telemetry>) -> Self {
        RefuseLayer {
            admission,
            telemetry,
        }
    }
}

impl<S> Layer<S> for RefuseLayer {
    type Service = Refuse<S>;
    fn layer(&self, inner: S) -> Refuse<S> {
        Refuse {
            inner,
            layer: self.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Refuse<S> {
    inner: S,
    layer: RefuseLayer,
}

impl<S, B> Service<http::Request<B>> for Refuse<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Either<S::Future, Ready<Result<S::Response, S::Error>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        if is_predict_one(request.uri().path()) {
            let deadline = request.extensions().get::<CallDeadline>().and_then(|d| d.0);
            if let Err((why, error)) = self.layer.admission.precheck(deadline) {
                // Counted as the handler counts a scene it answers (the call itself is counted
                // by the call-counting layer outside).
                let telemetry = &self.layer.telemetry;
                telemetry.refused(why).increment(1);
                telemetry.scenes("PredictOne", error.code()).increment(1);
                telemetry.request_seconds("PredictOne").record(0.0);
                return Either::Right(future::ready(Ok(error.to_status().into_http())));
            }
        }
        Either::Left(self.inner.call(request))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::admission::AdmissionLimits;
    use crate::serve::backend::ModelInfo;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A server that holds its one allowed scene refuses the next `PredictOne` without calling the
    /// service behind the layer (which would read and decode the message), and counts the refusal;
    /// other calls and a server with room go through.
    #[tokio::test]
    async fn a_call_that_admission_would_refuse_never_reaches_the_service() {
        let admission = Admission::new(
            AdmissionLimits {
                max_scenes: 1,
                max_bytes: usize::MAX,
                prepare_workers: 1,
            },
            metrics::Gauge::noop(),
            metrics::Gauge::noop(),
        );
        let info = ModelInfo {
            model_id: "m@0".into(),
            name: "m".into(),
            preset: "small".into(),
            parameter_count: 1,
            num_modes: 6,
            horizon_steps: 60,
            caip_theta: None,
            caip_thresholds: Vec::new(),
            has_scales: true,
            source_sha256: None,
        };
        let telemetry = Telemetry::new(&info).unwrap();
        let reached = Arc::new(AtomicUsize::new(0));
        let inner = {
            let reached = reached.clone();
            tower::service_fn(move |_: http::Request<()>| {
                reached.fetch_add(1, Ordering::SeqCst);
                future::ready(Ok::<_, std::convert::Infallible>(http::Response::new(
                    tonic::body::Body::empty(),
                )))
            })
        };
        let mut service = RefuseLayer::new(admission.clone(), telemetry.clone()).layer(inner);
        let call = |path: &str| {
            let mut r = http::Request::new(());
            *r.uri_mut() = path.parse().unwrap();
            r.extensions_mut().insert(CallDeadline(None));
            r
        };
        let predict_one = "/lanet.v1.Predictor/PredictOne";
        service.call(call(predict_one)).await.unwrap();
        assert_eq!(reached.load(Ordering::SeqCst), 1);

        let held = admission.admit(0, None).unwrap();
        let refused = service.call(call(predict_one)).await.unwrap();
        let status = tonic::Status::from_header_map(refused.headers()).unwrap();
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert!(status.message().contains("--queue-capacity"), "{status:?}");
        assert_eq!(
            reached.load(Ordering::SeqCst),
            1,
            "the refused call reached the service"
        );
        let text = telemetry.render();
        assert!(
            text.contains("lanet_admission_refused_total{reason=\"scenes\"} 1")
                && text.contains(
                    "lanet_scenes_total{rpc=\"PredictOne\",code=\"RESOURCE_EXHAUSTED\"} 1"
                ),
            "{text}"
        );
        // Streams are admitted scene by scene, further in.
        service
            .call(call("/lanet.v1.Predictor/Predict"))
            .await
            .unwrap();
        assert_eq!(reached.load(Ordering::SeqCst), 2);
        drop(held);
        service.call(call(predict_one)).await.unwrap();
        assert_eq!(reached.load(Ordering::SeqCst), 3);
    }

    #[test]
    fn only_predict_one_is_refused_early() {
        assert!(is_predict_one("/lanet.v1.Predictor/PredictOne"));
        assert!(!is_predict_one("/lanet.v1.Predictor/Predict"));
        assert!(!is_predict_one("/lanet.v1.Predictor/PredictOneMore"));
        assert!(!is_predict_one("/grpc.health.v1.Health/Check"));
    }
}
