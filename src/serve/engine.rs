//! The engine: one dedicated OS thread that pops batches from the queue, runs the backend on them and
//! routes each result back to its request. The model never runs on a tokio worker.
//!
//! Batching and compute share the thread on purpose: the next batch is formed at the moment the model
//! becomes free, from everything that queued meanwhile (from all clients), so batches grow exactly
//! while the model is busy. A batch formed earlier (prefetched) would be frozen smaller.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Instant;

use tonic::Code;

use super::admission::{Admission, Ticket};
use super::backend::{Backend, BatchOutput, Work};
use super::error::ServeError;
use super::lru::Lru;
use super::queue::{BatchPolicy, Done, Entry, Popped, Queue, Reply};
use super::telemetry::Telemetry;

pub struct Engine<B: Backend> {
    backend: B,
    queue: Arc<Queue<B::Input>>,
    /// Learns the model's cost from every batch (for admission's estimates), and says how long a
    /// batch takes (a scene that would miss its deadline by then is not computed).
    admission: Arc<Admission>,
    policy: BatchPolicy,
    /// Map encodings by map content hash.
    cache: Lru<String, B::MapEncoding>,
    telemetry: Arc<Telemetry>,
    next_batch: u64,
}

impl<B: Backend> Engine<B> {
    pub fn new(
        backend: B,
        queue: Arc<Queue<B::Input>>,
        admission: Arc<Admission>,
        policy: BatchPolicy,
        cache_capacity: usize,
        telemetry: Arc<Telemetry>,
    ) -> Self {
        Engine {
            backend,
            queue,
            admission,
            policy,
            cache: Lru::new(cache_capacity),
            telemetry,
            next_batch: 0,
        }
    }

    /// Runs until the queue is closed and drained.
    pub fn run(mut self) {
        while let Some(popped) = self
            .queue
            .pop(&self.policy, self.admission.batch_estimate())
        {
            self.telemetry.queue_depth.set(self.queue.len() as f64);
            let Popped {
                batch,
                expired,
                cancelled,
            } = popped;
            self.telemetry.dropped_cancelled.increment(cancelled as u64);
            self.telemetry
                .dropped_deadline
                .increment(expired.len() as u64);
            for entry in expired {
                let waited = entry.enqueued.elapsed().as_secs_f64();
                let _ = entry.reply.send(Err(ServeError::new(
                    Code::DeadlineExceeded,
                    format!(
                        "after {waited:.3} s in the queue the deadline had passed, or would pass \
                         before a batch could finish: not computed"
                    ),
                )));
            }
            if !batch.is_empty() {
                self.run_batch(batch);
            }
        }
        tracing::info!("engine stopped: queue closed and drained");
    }

    fn run_batch(&mut self, batch: Vec<Entry<B::Input>>) {
        let id = self.next_batch;
        self.next_batch += 1;
        let scenes = batch.len();
        let agents: usize = batch.iter().map(|e| e.agents).sum();
        let span = tracing::info_span!("batch", batch_id = id, scenes, agents);
        let _entered = span.enter();
        let started = Instant::now();
        for e in &batch {
            self.telemetry
                .queue_seconds
                .record(started.duration_since(e.enqueued).as_secs_f64());
        }
        let mut work = Vec::with_capacity(scenes);
        let mut waiting = Vec::with_capacity(scenes);
        let scene_agents: Vec<usize> = batch.iter().map(|e| e.agents).collect();
        for e in batch {
            let cached_map = self.cache.get(&e.map_id).cloned();
            waiting.push(Waiting {
                map_id: e.map_id,
                enqueued: e.enqueued,
                reply: e.reply,
                cache_hit: cached_map.is_some(),
                _ticket: e.ticket,
            });
            work.push(Work {
                input: e.input,
                cached_map,
            });
        }
        let hits = waiting.iter().filter(|w| w.cache_hit).count();
        self.telemetry.map_cache_hits.increment(hits as u64);
        self.telemetry
            .map_cache_misses
            .increment((scenes - hits) as u64);
        match self.forward(&work, agents) {
            Ok((output, model_seconds)) => {
                tracing::debug!(model_seconds, hits, "batch done");
                self.deliver(output, waiting, started, model_seconds, agents);
            }
            // One scene can fail a whole batch (an input the model cannot handle): rerun each scene
            // alone, so that only the scene at fault gets the error.
            Err(failure) if scenes > 1 => {
                tracing::warn!(
                    problem = %failure.problem,
                    scenes,
                    "batch failed: running its scenes one by one"
                );
                for ((w, one), agents) in waiting.into_iter().zip(&work).zip(scene_agents) {
                    if w.reply.is_closed() {
                        continue;
                    }
                    let started = Instant::now();
                    match self.forward(std::slice::from_ref(one), agents) {
                        Ok((output, seconds)) => {
                            self.deliver(output, vec![w], started, seconds, agents)
                        }
                        Err(failure) => failure.fail(vec![w]),
                    }
                }
            }
            Err(failure) => failure.fail(waiting),
        }
    }

    /// Runs the backend on `work` (`agents` in all), counting the run; the output has one entry per
    /// scene, and the time it took.
    fn forward(
        &mut self,
        work: &[Work<B::Input, B::MapEncoding>],
        agents: usize,
    ) -> Result<(BatchOutput<B::MapEncoding>, f64), Failure> {
        let scenes = work.len();
        let started = Instant::now();
        // A panicking model must fail its batch, not the thread every later request needs.
        let result = catch_unwind(AssertUnwindSafe(|| self.backend.forecast(work)));
        let model_seconds = started.elapsed().as_secs_f64();
        self.admission.record_batch(scenes, model_seconds);
        self.telemetry.model_seconds.record(model_seconds);
        self.telemetry.batches.increment(1);
        self.telemetry.batch_scenes.record(scenes as f64);
        self.telemetry.batch_agents.record(agents as f64);
        match result {
            Ok(Ok(output)) if output.scenes.len() == scenes => Ok((output, model_seconds)),
            Ok(Ok(output)) => Err(Failure {
                problem: format!(
                    "the model answered {} scenes for a batch of {scenes}",
                    output.scenes.len()
                ),
                detail: None,
            }),
            Ok(Err(e)) => {
                // candle appends a backtrace to its errors when RUST_BACKTRACE is set: that goes
                // to the log, the client gets the message line alone.
                let full = format!("{e:#}");
                let line = full.lines().next().unwrap_or("unknown error");
                Err(Failure {
                    problem: format!("the model failed: {line}"),
                    detail: Some(full),
                })
            }
            Err(_) => Err(Failure {
                problem: "the model panicked".to_string(),
                detail: None,
            }),
        }
    }

    /// Routes each scene's output to its request and keeps fresh map encodings.
    fn deliver(
        &mut self,
        output: BatchOutput<B::MapEncoding>,
        waiting: Vec<Waiting>,
        started: Instant,
        model_seconds: f64,
        agents: usize,
    ) {
        let scenes = waiting.len();
        let BatchOutput {
            scenes: outputs,
            caip_kept,
            caip_pruned,
        } = output;
        self.telemetry.caip_kept.increment(caip_kept);
        self.telemetry.caip_pruned.increment(caip_pruned);
        for (w, out) in waiting.into_iter().zip(outputs) {
            if let Some(encoding) = out.map_encoding {
                self.cache.insert(w.map_id, encoding);
            }
            let done = Done {
                agents: out.agents,
                queue_seconds: started.duration_since(w.enqueued).as_secs_f64(),
                model_seconds,
                batch_scenes: scenes,
                batch_agents: agents,
                map_cache_hit: w.cache_hit,
            };
            // The client may have gone meanwhile; nothing to do then.
            let _ = w.reply.send(Ok(done));
        }
    }
}

/// Why a model run gave no forecasts: the client's one-line `problem`, and the full error for the
/// log when there is more to it.
struct Failure {
    problem: String,
    detail: Option<String>,
}

impl Failure {
    fn fail(self, batch: Vec<Waiting>) {
        fail(batch, self.problem, self.detail.as_deref());
    }
}

/// What the engine keeps of a scene while its input is with the backend.
struct Waiting {
    map_id: String,
    enqueued: Instant,
    reply: Reply,
    cache_hit: bool,
    /// Released with the scene's answer.
    _ticket: Ticket,
}

/// Answers every scene of a failed run with the same INTERNAL error (a batch's only after its scenes
/// failed alone too), logged once: with `detail` (the full error, backtrace included) when there is more to it than the
/// client's one-line `problem`.
fn fail(batch: Vec<Waiting>, problem: String, detail: Option<&str>) {
    match detail {
        Some(detail) => tracing::error!(%problem, detail, scenes = batch.len(), "batch failed"),
        None => tracing::error!(%problem, scenes = batch.len(), "batch failed"),
    }
    let error = ServeError::new(Code::Internal, problem);
    for w in batch {
        let _ = w.reply.send(Err(error.clone()));
    }
}
