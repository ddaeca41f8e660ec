//! `grpc.health.v1.Health` whose `Watch` streams end when the server drains (tonic-health's own never
//! end, so one watching client would hold the shutdown for the whole drain timeout). `Check` and the
//! statuses are tonic-health's.

use std::pin::Pin;

use futures_util::stream::{self, Stream, StreamExt};
use tokio::sync::watch;
use tonic::{Request, Response, Status};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_server::Health;
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};
use tonic_health::server::HealthService;

pub struct DrainingHealth {
    inner: HealthService,
    draining: watch::Receiver<bool>,
}

impl DrainingHealth {
    pub fn new(inner: HealthService, draining: watch::Receiver<bool>) -> Self {
        DrainingHealth { inner, draining }
    }
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<HealthCheckResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Health for DrainingHealth {
    async fn check(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<HealthCheckResponse>, Status> {
        self.inner.check(request).await
    }

    type WatchStream = WatchStream;

    /// tonic-health's stream of statuses until the drain begins, then NOT_SERVING (again, in case
    /// the drain cut the last change off) and the end: UNAVAILABLE, the server is going away.
    async fn watch(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<WatchStream>, Status> {
        let statuses = self.inner.watch(request).await?.into_inner();
        let mut draining = self.draining.clone();
        let drained = async move {
            // An error means the server is gone: end too.
            let _ = draining.wait_for(|d| *d).await;
        };
        let last = [
            Ok(HealthCheckResponse {
                status: ServingStatus::NotServing as i32,
            }),
            Err(Status::unavailable(
                "the server is shutting down: watch another one",
            )),
        ];
        let stream = statuses.take_until(drained).chain(stream::iter(last));
        Ok(Response::new(Box::pin(stream)))
    }
}
