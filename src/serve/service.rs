//! The `lanet.v1.Predictor` gRPC service: requests in, scenes through admission → decode → validate →
//! prepare (on the bounded prepare pool) → queue → engine, forecasts out.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use futures_util::stream::{FuturesOrdered, StreamExt};
use prost::Message;
use tokio::sync::{mpsc, oneshot, watch, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::Instrument;

use super::admission::{Admission, Refusal};
use super::backend::{ModelInfo, Prepare};
use super::calls::CallDeadline;
use super::convert::{self, MapSource};
use super::error::{ErrorKind, ServeError};
use super::lru::Lru;
use super::pb;
use super::prepare_pool::PreparePool;
use super::queue::{Closed, Done, Entry, Queue};
use super::telemetry::Telemetry;
use super::wire::client_status;
use crate::scene::{quoted, ElementKind, Limits, Map};

/// State shared by every call.
pub struct Shared<P: Prepare> {
    pub prepare: P,
    pub queue: Arc<Queue<P::Input>>,
    /// Bounds what the server holds and refuses what cannot meet its deadline.
    pub admission: Arc<Admission>,
    /// The prepare pool: a permit per scene being decoded and prepared (or map being decoded), so
    /// that CPU work and the threads doing it stay bounded under any load.
    pub prepare_pool: Arc<Semaphore>,
    /// The threads the permits run on.
    pub prepare_threads: PreparePool,
    /// Accepted (validated) maps by content hash, for `map_id` references.
    pub maps: Mutex<Lru<String, Arc<Map>>>,
    pub limits: Limits,
    pub info: ModelInfo,
    pub telemetry: Arc<Telemetry>,
    /// Set when the drain begins (after the grace): new scenes are answered UNAVAILABLE, streams
    /// answer what they have read and end, queued scenes still run.
    pub draining: watch::Sender<bool>,
    pub stream_in_flight: usize,
}

/// A scene ready for the queue.
struct Prepared<I> {
    input: I,
    map_id: String,
    /// Ids of the targets, in the order the backend answers them.
    target_ids: Vec<String>,
    agents: usize,
}

impl<P: Prepare> Shared<P> {
    fn stored_map(&self, id: &str) -> Option<Arc<Map>> {
        let mut maps = self.maps.lock().unwrap_or_else(PoisonError::into_inner);
        maps.get(&id.to_string()).cloned()
    }

    /// Keeps `map` for `map_id` references; false when it is larger than the whole store.
    fn store_map(&self, id: String, map: Arc<Map>) -> bool {
        let bytes = map_bytes(&map);
        let mut maps = self.maps.lock().unwrap_or_else(PoisonError::into_inner);
        let stored = maps.insert_sized(id, map, bytes);
        self.telemetry.map_store_bytes.set(maps.bytes() as f64);
        self.telemetry.map_store_maps.set(maps.len() as f64);
        stored
    }

    fn is_draining(&self) -> bool {
        *self.draining.borrow()
    }

    /// Waits for a prepare worker, in arrival order; gives up when `deadline` passes first.
    async fn prepare_worker(
        &self,
        deadline: Option<Instant>,
    ) -> Result<OwnedSemaphorePermit, ServeError> {
        let acquire = self.prepare_pool.clone().acquire_owned();
        let permit = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), acquire)
                .await
                .map_err(|_| {
                    self.telemetry.dropped_deadline.increment(1);
                    ServeError::deadline(
                        "the deadline passed while the scene waited for a prepare worker",
                    )
                })?,
            None => acquire.await,
        };
        permit.map_err(|_| ServeError::internal("the prepare pool is closed"))
    }

    /// Counts a refusal at admission and passes its error on.
    fn refused(&self, (why, error): (Refusal, ServeError)) -> ServeError {
        self.telemetry.refused(why).increment(1);
        error
    }

    /// Decode, validate and build model input: CPU work, run on the prepare pool.
    fn prepare_scene(&self, req: &pb::SceneRequest) -> Result<Prepared<P::Input>, ServeError> {
        use pb::scene_request::MapSource as Source;
        let (map, map_id, source, stored) = match &req.map_source {
            None => {
                return Err(ServeError::invalid(
                    "map_source",
                    "neither map nor map_id is set",
                ))
            }
            Some(Source::Map(m)) => {
                let id = convert::map_id(m);
                match self.stored_map(&id) {
                    // The same content was accepted before: skip decoding it again.
                    Some(stored) => ((*stored).clone(), id, MapSource::Inline, true),
                    None => (
                        convert::map_from_proto(m, "map")?,
                        id,
                        MapSource::Inline,
                        false,
                    ),
                }
            }
            Some(Source::MapId(id)) if !is_map_id(id) => {
                return Err(ServeError::invalid(
                    "map_id",
                    format!(
                        "{} is not a map id (64 lowercase hex digits, as PutMap returns)",
                        quoted(id)
                    ),
                ))
            }
            Some(Source::MapId(id)) => match self.stored_map(id) {
                Some(stored) => ((*stored).clone(), id.clone(), MapSource::Reference, true),
                None => {
                    return Err(ServeError::at(
                        ErrorKind::NotFound,
                        "map_id",
                        format!(
                            "no map with id {id} is stored (never sent, or forgotten to make \
                             room): send the map inline or with PutMap"
                        ),
                    ))
                }
            },
        };
        let decoded = convert::scene_from_request(req, map, source, &self.limits)?;
        if !stored {
            // A map too large for the store still serves this scene; it just is not kept.
            self.store_map(map_id.clone(), Arc::new(decoded.scene.map.clone()));
        }
        let input = self
            .prepare
            .prepare_on_map(&decoded.scene, &map_id, &decoded.targets)
            .map_err(|e| ServeError::internal(format!("graph building failed: {e:#}")))?;
        Ok(Prepared {
            input,
            map_id,
            target_ids: decoded
                .targets
                .iter()
                .map(|&i| decoded.scene.agents[i].id.clone())
                .collect(),
            agents: decoded.scene.agents.len(),
        })
    }
}

/// What a map holds in memory (its point and relation arrays dominate).
fn map_bytes(map: &Map) -> usize {
    use std::mem::size_of;
    let points: usize = map
        .elements
        .iter()
        .map(|e| {
            e.points.len()
                + match &e.kind {
                    ElementKind::Crosswalk { edge2 } => edge2.len(),
                    _ => 0,
                }
        })
        .sum();
    size_of::<Map>()
        + map.elements.len() * size_of::<crate::scene::MapElement>()
        + points * size_of::<crate::scene::Point>()
        + map.relations.len() * size_of::<crate::scene::Relation>()
}

/// Whether `id` has the form of a map id ([`convert::map_id`]: SHA-256 in lowercase hex).
fn is_map_id(id: &str) -> bool {
    id.len() == 64 && id.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// Runs one scene end to end. `deadline` is the call's; the request's own `timeout_ms` may shorten it.
async fn forecast_scene<P: Prepare>(
    shared: Arc<Shared<P>>,
    req: pb::SceneRequest,
    call_deadline: Option<Instant>,
) -> Result<pb::SceneResponse, ServeError> {
    let arrival = Instant::now();
    if shared.is_draining() {
        return Err(ServeError::unavailable("the server is shutting down"));
    }
    let own =
        (req.timeout_ms > 0).then(|| arrival + Duration::from_millis(u64::from(req.timeout_ms)));
    let deadline = match (call_deadline, own) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    // Refused at once when the server holds its limit or the estimate says the answer would come
    // too late; the ticket then goes with the scene's data (to the prepare worker, into the queue).
    let ticket = shared
        .admission
        .admit(req.encoded_len(), deadline)
        .map_err(|r| shared.refused(r))?;
    let (admitted, estimate) = (ticket.admitted, ticket.estimate);
    let include_scales = req.include_scales;
    let request_id = req.request_id.clone();
    let permit = shared.prepare_worker(deadline).await?;
    let worker = shared.clone();
    let (prepared, mut ticket, seconds) = shared
        .prepare_threads
        .run(move || {
            let _permit = permit;
            let started = Instant::now();
            let prepared = worker.prepare_scene(&req).map(|p| {
                let bytes = worker.prepare.input_bytes(&p.input);
                (p, bytes)
            });
            (prepared, ticket, started.elapsed().as_secs_f64())
        })
        .await
        .map_err(|e| ServeError::internal(format!("scene preparation failed: {e}")))?;
    let (prepared, bytes) = prepared?;
    shared.telemetry.prepare_seconds.record(seconds);
    shared
        .admission
        .prepared(&mut ticket, bytes, seconds)
        .map_err(|r| shared.refused(r))?;
    let prepare_seconds = arrival.elapsed().as_secs_f64();
    let Prepared {
        input,
        map_id,
        target_ids,
        agents,
    } = prepared;
    if deadline.is_some_and(|d| d <= Instant::now()) {
        shared.telemetry.dropped_deadline.increment(1);
        return Err(ServeError::deadline(format!(
            "the deadline passed during preparation ({prepare_seconds:.3} s), before compute"
        )));
    }

    let (reply, answer) = oneshot::channel();
    let entry = Entry {
        input,
        map_id: map_id.clone(),
        agents,
        enqueued: Instant::now(),
        deadline,
        reply,
        ticket,
    };
    match shared.queue.push(entry) {
        Ok(depth) => shared.telemetry.queue_depth.set(depth as f64),
        Err(Closed) => return Err(ServeError::unavailable("the server is shutting down")),
    }
    let done = answer
        .await
        .map_err(|_| ServeError::internal("the engine stopped before answering"))??;
    shared.admission.answered(admitted, estimate);
    response(
        &shared.info,
        request_id,
        map_id,
        &target_ids,
        done,
        include_scales,
        prepare_seconds,
        arrival,
    )
}

#[allow(clippy::too_many_arguments)]
fn response(
    info: &ModelInfo,
    request_id: String,
    map_id: String,
    target_ids: &[String],
    done: Done,
    include_scales: bool,
    prepare_seconds: f64,
    arrival: Instant,
) -> Result<pb::SceneResponse, ServeError> {
    let answered: Vec<&str> = done.agents.iter().map(|a| a.agent_id.as_str()).collect();
    if answered != target_ids {
        return Err(ServeError::internal(format!(
            "the model answered agents {answered:?} for targets {target_ids:?}"
        )));
    }
    let agents = done
        .agents
        .iter()
        .zip(target_ids)
        .map(|(forecast, id)| pb::AgentForecast {
            agent_id: id.clone(),
            trajectories: forecast
                .modes
                .iter()
                .map(|m| {
                    let scales = m
                        .scales
                        .as_deref()
                        .filter(|_| include_scales)
                        .unwrap_or_default();
                    pb::Trajectory {
                        probability: m.probability,
                        x: m.positions.iter().map(|p| p[0]).collect(),
                        y: m.positions.iter().map(|p| p[1]).collect(),
                        heading: m.headings.clone().unwrap_or_default(),
                        scale_forward: scales.iter().map(|s| s[0]).collect(),
                        scale_left: scales.iter().map(|s| s[1]).collect(),
                    }
                })
                .collect(),
        })
        .collect();
    Ok(pb::SceneResponse {
        request_id,
        model_id: info.model_id.clone(),
        map_id,
        agents,
        timings: Some(pb::Timings {
            total_seconds: arrival.elapsed().as_secs_f64(),
            prepare_seconds,
            queue_seconds: done.queue_seconds,
            model_seconds: done.model_seconds,
            batch_scenes: u32::try_from(done.batch_scenes).unwrap_or(u32::MAX),
            batch_agents: u32::try_from(done.batch_agents).unwrap_or(u32::MAX),
            map_cache_hit: done.map_cache_hit,
        }),
        error: None,
    })
}

/// Counts one answered scene and its latency.
fn record_scene<P: Prepare>(
    shared: &Shared<P>,
    rpc: &'static str,
    started: Instant,
    result: &Result<pb::SceneResponse, ServeError>,
) {
    let code = match result {
        Ok(r) => {
            shared.telemetry.agents.increment(r.agents.len() as u64);
            Code::Ok
        }
        Err(e) => {
            tracing::info!(code = ?e.code(), error = %e, "scene refused");
            e.code()
        }
    };
    shared.telemetry.scenes(rpc, code).increment(1);
    shared
        .telemetry
        .request_seconds(rpc)
        .record(started.elapsed().as_secs_f64());
}

/// The deadline a client set with `grpc-timeout` (`<digits><H|M|S|m|u|n>`), if any.
pub fn grpc_deadline(metadata: &tonic::metadata::MetadataMap) -> Option<Instant> {
    let text = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = text.split_at(text.len().checked_sub(1)?);
    let value: u64 = digits.parse().ok()?;
    let timeout = match unit {
        "H" => Duration::from_secs(value.checked_mul(3600)?),
        "M" => Duration::from_secs(value.checked_mul(60)?),
        "S" => Duration::from_secs(value),
        "m" => Duration::from_millis(value),
        "u" => Duration::from_micros(value),
        "n" => Duration::from_nanos(value),
        _ => return None,
    };
    Instant::now().checked_add(timeout)
}

/// A call's deadline: as the call-counting layer noted it on arrival, else from `grpc-timeout` now.
fn call_deadline<T>(request: &Request<T>) -> Option<Instant> {
    match request.extensions().get::<CallDeadline>() {
        Some(deadline) => deadline.0,
        None => grpc_deadline(request.metadata()),
    }
}

pub struct PredictorService<P: Prepare> {
    shared: Arc<Shared<P>>,
}

impl<P: Prepare> PredictorService<P> {
    pub fn new(shared: Arc<Shared<P>>) -> Self {
        PredictorService { shared }
    }
}

/// The response stream of a `Predict` call.
pub type ResponseStream = ReceiverStream<Result<pb::SceneResponse, Status>>;

#[tonic::async_trait]
impl<P: Prepare> pb::predictor_server::Predictor for PredictorService<P> {
    type PredictStream = ResponseStream;

    async fn predict(
        &self,
        request: Request<Streaming<pb::SceneRequest>>,
    ) -> Result<Response<Self::PredictStream>, Status> {
        let deadline = call_deadline(&request);
        let shared = self.shared.clone();
        let in_flight = shared.stream_in_flight;
        let (tx, rx) = mpsc::channel(in_flight);
        let span = tracing::info_span!("stream", rpc = "Predict");
        tokio::spawn(pump(shared, request.into_inner(), deadline, tx, in_flight).instrument(span));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn predict_one(
        &self,
        request: Request<pb::SceneRequest>,
    ) -> Result<Response<pb::SceneResponse>, Status> {
        let started = Instant::now();
        let deadline = call_deadline(&request);
        let req = request.into_inner();
        let span =
            tracing::info_span!("scene", rpc = "PredictOne", request_id = %quoted(&req.request_id));
        let result = forecast_scene(self.shared.clone(), req, deadline)
            .instrument(span)
            .await;
        record_scene(&self.shared, "PredictOne", started, &result);
        result.map(Response::new).map_err(|e| e.to_status())
    }

    async fn put_map(
        &self,
        request: Request<pb::PutMapRequest>,
    ) -> Result<Response<pb::PutMapResponse>, Status> {
        let shared = self.shared.clone();
        let permit = shared
            .prepare_worker(call_deadline(&request))
            .await
            .map_err(|e| e.to_status())?;
        let worker = shared.clone();
        let result = shared
            .prepare_threads
            .run(move || {
                let shared = worker;
                let _permit = permit;
                let Some(map) = request.into_inner().map else {
                    return Err(ServeError::invalid("map", "is not set"));
                };
                let id = convert::map_id(&map);
                let decoded = convert::map_from_proto(&map, "map")?;
                let valid = convert::validate_map(decoded, &shared.limits)?;
                let bytes = map_bytes(&valid);
                if !shared.store_map(id.clone(), Arc::new(valid)) {
                    return Err(ServeError::at(
                        ErrorKind::TooLarge,
                        "map",
                        format!(
                            "the map holds {bytes} bytes, more than the whole map store \
                         (--map-store-mib)"
                        ),
                    ));
                }
                Ok::<_, ServeError>(id)
            })
            .await
            .unwrap_or_else(|e| Err(ServeError::internal(format!("map decoding failed: {e}"))));
        match result {
            Ok(map_id) => Ok(Response::new(pb::PutMapResponse { map_id })),
            Err(e) => Err(e.to_status()),
        }
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let info = &self.shared.info;
        let limits = &self.shared.limits;
        let clamp = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
        Ok(Response::new(pb::ModelInfo {
            model_id: info.model_id.clone(),
            name: info.name.clone(),
            preset: info.preset.clone(),
            parameter_count: info.parameter_count,
            num_modes: clamp(info.num_modes),
            horizon_steps: clamp(info.horizon_steps),
            caip_theta: info.caip_theta,
            caip_thresholds: info.caip_thresholds.iter().cloned().collect(),
            has_scales: info.has_scales,
            source_sha256: info.source_sha256.clone().unwrap_or_default(),
            max_agents: clamp(limits.max_agents),
            max_map_elements: clamp(limits.max_elements),
            max_map_points: clamp(limits.max_points),
        }))
    }
}

/// Reads a `Predict` stream and answers each scene in order, with at most `in_flight` scenes
/// outstanding. Ends when the client closes its side and every scene is answered, or when the client
/// goes away (dropping the outstanding scenes, which the engine then skips). A message that cannot be
/// read (undecodable, over-size, a broken frame) ends the reading: the scenes already accepted are
/// still answered, then the stream ends with that message's status. When the server drains, it reads
/// no further, answers every scene it has read and ends the stream UNAVAILABLE, saying so (the client
/// resends the scenes it got no answer for elsewhere).
async fn pump<P: Prepare>(
    shared: Arc<Shared<P>>,
    mut inbound: Streaming<pb::SceneRequest>,
    deadline: Option<Instant>,
    tx: mpsc::Sender<Result<pb::SceneResponse, Status>>,
    in_flight: usize,
) {
    let mut pending = FuturesOrdered::new();
    let mut inbound_open = true;
    // Why reading stopped early, sent as the stream's final status once `pending` is answered.
    let mut broken: Option<Status> = None;
    let mut draining = shared.draining.subscribe();
    let mut drained = false;
    let mut answered = 0u64;
    loop {
        if !inbound_open && pending.is_empty() {
            let last = match broken {
                Some(status) => Some(status),
                None if drained => Some(drained_status(answered)),
                None => None,
            };
            if let Some(status) = last {
                let _ = tx.send(Err(status)).await;
            }
            return;
        }
        tokio::select! {
            message = inbound.message(), if inbound_open && pending.len() < in_flight => match message {
                Ok(Some(req)) => {
                    let shared = shared.clone();
                    let span = tracing::info_span!("scene", rpc = "Predict", request_id = %quoted(&req.request_id));
                    pending.push_back(async move {
                        let started = Instant::now();
                        let request_id = req.request_id.clone();
                        let result = forecast_scene(shared.clone(), req, deadline).await;
                        record_scene(&shared, "Predict", started, &result);
                        result.unwrap_or_else(|e| pb::SceneResponse {
                            request_id,
                            model_id: shared.info.model_id.clone(),
                            error: Some(e.to_proto()),
                            ..pb::SceneResponse::default()
                        })
                    }.instrument(span));
                }
                Ok(None) => inbound_open = false,
                Err(status) => {
                    let status = client_status(status);
                    tracing::info!(%status, "stream message unreadable: answering the accepted scenes, then ending");
                    inbound_open = false;
                    broken = Some(status);
                }
            },
            Some(response) = pending.next(), if !pending.is_empty() => {
                if tx.send(Ok(response)).await.is_err() {
                    return;
                }
                answered += 1;
            }
            _ = drain_begins(&mut draining), if inbound_open => {
                inbound_open = false;
                drained = true;
            }
            _ = tx.closed() => return,
        }
    }
}

/// Resolves once the drain has begun (or the server is gone).
async fn drain_begins(draining: &mut watch::Receiver<bool>) {
    let _ = draining.wait_for(|d| *d).await;
}

/// How a stream ends when the server drains: UNAVAILABLE (retry elsewhere) and how many of its scenes
/// were answered, with gRPC's retry pushback (retry at once: another server can take it).
fn drained_status(answered: u64) -> Status {
    let mut status = Status::unavailable(format!(
        "the server is shutting down: this stream's {answered} scenes read so far are answered, \
         the rest were not read; send them to another server"
    ));
    status.metadata_mut().insert(
        "grpc-retry-pushback-ms",
        tonic::metadata::MetadataValue::from_static("0"),
    );
    status
}
