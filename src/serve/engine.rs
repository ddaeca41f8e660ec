//! The engine: model workers, each on its own OS thread, that pop batches from the queue, run the
//! backend on them and route each result back to its request. The model never runs on a tokio
//! worker.
//!
//! The workers share one copy of the weights (each holds a [`Backend::replica`]) and the map-encoding
//! cache. By default there is one worker per core, each single-threaded: the shipped model's forward
//! gains almost nothing from a second thread inside its ops, while two scenes on two workers run side
//! by side. Each worker runs its forwards inside its own rayon pool of `threads_per_worker` threads,
//! so that ops that use rayon stay on the worker's threads.
//!
//! A batch formed while every other worker is idle and nothing else is queued (a lone scene at low
//! load) runs on a shared pool of `lone_threads` threads instead, so that the idle cores shorten it.
//!
//! Batching and compute share a worker's thread on purpose: a batch is formed at the moment a worker
//! becomes free, from everything that queued meanwhile (from all clients), so batches grow exactly
//! while the workers are busy; its size is bounded by the batcher's limit (single scenes unless a
//! larger limit measurably pays, [`Batcher`]) and by the free workers sharing the queue.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use anyhow::Context;
use metrics::Gauge;

use super::admission::{Admission, Ticket};
use super::backend::{Backend, BatchOutput, Work};
use super::batcher::{beside_its_limit, Batcher};
use super::error::ServeError;
use super::idle::{release_free_pages, IDLE};
use super::lru::Lru;
use super::queue::{BatchPolicy, Done, Entry, Popped, Queue, Reply};
use super::telemetry::Telemetry;

/// How many workers run the model, and how.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EngineConfig {
    /// Model workers (at least 1; a backend without replicas gets one).
    pub workers: usize,
    /// Threads of each worker's forward (its rayon pool).
    pub threads_per_worker: usize,
    /// Threads of a lone batch: one a worker forms while every other worker is idle and nothing
    /// else is queued runs on a shared pool of this many threads, so that a single scene at low
    /// load uses the idle cores too. At most `threads_per_worker`: off.
    pub lone_threads: usize,
    pub policy: BatchPolicy,
    /// Map encodings kept, shared by the workers.
    pub cache_capacity: usize,
}

pub struct Engine<B: Backend> {
    backend: B,
    queue: Arc<Queue<B::Input>>,
    admission: Arc<Admission>,
    config: EngineConfig,
    telemetry: Arc<Telemetry>,
}

/// What the workers of one engine share.
struct Shared<B: Backend> {
    queue: Arc<Queue<B::Input>>,
    /// Learns the model's cost from every batch (for admission's estimates), and says how long a
    /// batch takes (a scene that would miss its deadline by then is not computed).
    admission: Arc<Admission>,
    policy: BatchPolicy,
    /// Shared with admission, whose estimates follow its plan.
    batcher: Arc<Mutex<Batcher>>,
    /// Map encodings by map content hash.
    cache: Mutex<Lru<String, B::MapEncoding>>,
    telemetry: Arc<Telemetry>,
    next_batch: AtomicU64,
    /// Workers running the model now.
    busy: AtomicUsize,
    /// The limit of the batch each worker is running (0: none), so that the batcher learns a
    /// limit's cost only from forwards that ran beside batches of that limit.
    running: Vec<AtomicUsize>,
    /// The pool of lone batches ([`EngineConfig::lone_threads`]); `None` when off.
    lone: Option<rayon::ThreadPool>,
    /// Whether the pool of lone batches ran one since its threads last returned their memory.
    lone_ran: AtomicBool,
}

// Every change under these locks is one call that leaves the value consistent, so a poisoned lock
// is used as it is.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// One model worker.
struct Worker<B: Backend> {
    id: usize,
    backend: B,
    shared: Arc<Shared<B>>,
    /// Seconds this worker spent running the model (only grows).
    busy_seconds: Gauge,
    /// Whether this worker ran a batch since it last returned its memory.
    ran: bool,
}

/// The running workers of an engine.
pub struct Running {
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Running {
    /// How many workers run.
    pub fn workers(&self) -> usize {
        self.threads.len()
    }

    /// Waits for every worker to stop (the queue closed and drained); an error names the workers
    /// that panicked.
    pub fn join(self) -> anyhow::Result<()> {
        let panicked: Vec<usize> = self
            .threads
            .into_iter()
            .enumerate()
            .filter_map(|(id, t)| t.join().is_err().then_some(id))
            .collect();
        if !panicked.is_empty() {
            anyhow::bail!("model workers {panicked:?} panicked");
        }
        Ok(())
    }
}

impl<B: Backend> Engine<B> {
    pub fn new(
        backend: B,
        queue: Arc<Queue<B::Input>>,
        admission: Arc<Admission>,
        config: EngineConfig,
        telemetry: Arc<Telemetry>,
    ) -> Self {
        Engine {
            backend,
            queue,
            admission,
            config,
            telemetry,
        }
    }

    /// Starts the workers; they run until the queue is closed and drained.
    pub fn start(self) -> anyhow::Result<Running> {
        let Engine {
            backend,
            queue,
            admission,
            config,
            telemetry,
        } = self;
        let mut backends = Vec::with_capacity(config.workers.max(1));
        for _ in 1..config.workers.max(1) {
            match backend.replica() {
                Some(b) => backends.push(b),
                None => {
                    tracing::warn!(
                        workers = config.workers,
                        "this backend has no replicas: serving with one worker"
                    );
                    backends.clear();
                    break;
                }
            }
        }
        backends.insert(0, backend);
        let threads_per_worker = config.threads_per_worker.max(1);
        telemetry.engine(backends.len(), threads_per_worker);
        let lone = if backends.len() > 1 && config.lone_threads > threads_per_worker {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(config.lone_threads)
                .thread_name(|j| format!("lanet-lone-{j}"))
                .build();
            match pool {
                Ok(pool) => Some(pool),
                Err(e) => {
                    tracing::warn!(error = %e, "cannot build the pool of lone batches: off");
                    None
                }
            }
        } else {
            None
        };
        let batcher = Arc::new(Mutex::new(Batcher::new(config.policy.max_scenes)));
        admission.follow(batcher.clone());
        let shared = Arc::new(Shared {
            queue,
            admission,
            policy: config.policy,
            batcher,
            cache: Mutex::new(Lru::new(config.cache_capacity)),
            telemetry: telemetry.clone(),
            next_batch: AtomicU64::new(0),
            busy: AtomicUsize::new(0),
            running: backends.iter().map(|_| AtomicUsize::new(0)).collect(),
            lone,
            lone_ran: AtomicBool::new(false),
        });
        let mut threads = Vec::with_capacity(backends.len());
        for (id, backend) in backends.into_iter().enumerate() {
            let worker = Worker {
                id,
                backend,
                shared: shared.clone(),
                busy_seconds: telemetry.worker_busy_seconds(id),
                ran: false,
            };
            let thread = std::thread::Builder::new()
                .name(format!("lanet-worker-{id}"))
                .spawn(move || worker.run(threads_per_worker))
                .with_context(|| format!("cannot start model worker {id}"));
            match thread {
                Ok(t) => threads.push(t),
                Err(e) => {
                    // The started workers stop once the queue closes, which the caller does on
                    // this error.
                    tracing::error!(error = %format!("{e:#}"), "engine start failed");
                    return Err(e);
                }
            }
        }
        tracing::info!(
            workers = threads.len(),
            threads_per_worker,
            "engine started"
        );
        Ok(Running { threads })
    }
}

impl<B: Backend> Worker<B> {
    /// Runs the worker's loop inside its own rayon pool, of which this thread is one thread.
    fn run(self, threads: usize) {
        let id = self.id;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .use_current_thread()
            .thread_name(move |j| format!("lanet-worker-{id}.{j}"))
            .build();
        match pool {
            Ok(pool) => pool.install(|| self.serve()),
            Err(e) => {
                // Still serve: the ops then use rayon's global pool.
                tracing::warn!(worker = id, error = %e, "cannot build the worker's thread pool");
                self.serve()
            }
        }
    }

    /// Pops and runs batches until the queue is closed and drained.
    fn serve(mut self) {
        // A limit is asked for per batch: an idle wait keeps it (it is not a batch of the phase).
        let mut limit = lock(&self.shared.batcher).limit();
        loop {
            let policy = BatchPolicy {
                max_scenes: limit,
                ..self.shared.policy
            };
            let margin = self.shared.admission.batch_estimate();
            let Some(popped) = self.shared.queue.pop(&policy, margin, Some(IDLE)) else {
                break;
            };
            self.shared
                .telemetry
                .queue_depth
                .set(self.shared.queue.len() as f64);
            let Popped {
                batch,
                expired,
                cancelled,
            } = popped;
            // Nothing queued for `IDLE`: an empty batch, nothing dropped.
            let idle = batch.is_empty() && expired.is_empty() && cancelled == 0;
            let telemetry = &self.shared.telemetry;
            telemetry.dropped_cancelled.increment(cancelled as u64);
            telemetry.dropped_deadline.increment(expired.len() as u64);
            for entry in expired {
                let waited = entry.enqueued.elapsed().as_secs_f64();
                let _ = entry.reply.send(Err(ServeError::deadline(format!(
                    "after {waited:.3} s in the queue the deadline had passed, or would pass \
                     before a batch could finish: not computed"
                ))));
            }
            if !batch.is_empty() {
                let started = Instant::now();
                self.run_batch(batch, limit);
                self.busy_seconds.increment(started.elapsed().as_secs_f64());
                self.ran = true;
                limit = lock(&self.shared.batcher).limit();
            } else if idle {
                self.rest();
            }
        }
        tracing::info!(worker = self.id, "worker stopped: queue closed and drained");
    }

    /// Returns the memory of this worker's heap, and of the lone pool's threads when no worker
    /// runs the model (the pool is then free): the server has gone idle (`super::idle`).
    fn rest(&mut self) {
        if std::mem::take(&mut self.ran) {
            release_free_pages();
        }
        if let Some(pool) = &self.shared.lone {
            if self.shared.busy.load(Ordering::Relaxed) == 0
                && self.shared.lone_ran.swap(false, Ordering::Relaxed)
            {
                pool.broadcast(|_| release_free_pages());
            }
        }
    }

    /// Runs a batch formed under the batcher's `limit`.
    fn run_batch(&mut self, batch: Vec<Entry<B::Input>>, limit: usize) {
        let id = self.shared.next_batch.fetch_add(1, Ordering::Relaxed);
        let scenes = batch.len();
        let agents: usize = batch.iter().map(|e| e.agents).sum();
        let span = tracing::info_span!("batch", batch_id = id, worker = self.id, scenes, agents);
        let _entered = span.enter();
        let started = Instant::now();
        let telemetry = self.shared.telemetry.clone();
        for e in &batch {
            telemetry
                .queue_seconds
                .record(started.duration_since(e.enqueued).as_secs_f64());
        }
        let mut work = Vec::with_capacity(scenes);
        let mut waiting = Vec::with_capacity(scenes);
        let scene_agents: Vec<usize> = batch.iter().map(|e| e.agents).collect();
        let mut cache = lock(&self.shared.cache);
        for e in batch {
            let cached_map = cache.get(&e.map_id).cloned();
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
        drop(cache);
        let hits = waiting.iter().filter(|w| w.cache_hit).count();
        self.shared.admission.batch_started(self.id, scenes, limit);
        telemetry.map_cache_hits.increment(hits as u64);
        telemetry.map_cache_misses.increment((scenes - hits) as u64);
        match self.forward(&work, agents, Some(limit)) {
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
                    // Not the limit's cost: these reruns are recorded for admission only.
                    match self.forward(std::slice::from_ref(one), agents, None) {
                        Ok((output, seconds)) => {
                            self.deliver(output, vec![w], started, seconds, agents)
                        }
                        Err(failure) => failure.fail(vec![w]),
                    }
                }
            }
            Err(failure) => failure.fail(waiting),
        }
        self.shared.admission.batch_ended(self.id);
    }

    /// Runs the backend on `work` (`agents` in all), counting the run, and teaches the batcher its
    /// cost under `limit` (the batch's, `None` for a scene rerun alone); the output has one entry
    /// per scene, and the time it took.
    fn forward(
        &mut self,
        work: &[Work<B::Input, B::MapEncoding>],
        agents: usize,
        limit: Option<usize>,
    ) -> Result<(BatchOutput<B::MapEncoding>, f64), Failure> {
        let scenes = work.len();
        let shared = self.shared.clone();
        // Counted around the model alone, so that a worker still answering its scenes counts as
        // idle: the next scene of a lone client then finds the others idle.
        let busy = shared.busy.fetch_add(1, Ordering::Relaxed) + 1;
        shared.telemetry.workers_busy.set(busy as f64);
        let id = self.id;
        let others = || -> Vec<usize> {
            let running = shared.running.iter().enumerate().filter(|&(w, _)| w != id);
            running.map(|(_, r)| r.load(Ordering::Relaxed)).collect()
        };
        if let Some(mine) = shared.running.get(id) {
            mine.store(limit.unwrap_or(0), Ordering::Relaxed);
        }
        let before = others();
        let started = Instant::now();
        // A panicking model must fail its batch, not the thread every later request needs.
        let mut run = || catch_unwind(AssertUnwindSafe(|| self.backend.forecast(work)));
        // Exactly one worker sees the others idle (the count is one atomic step); a scene arriving
        // meanwhile runs beside it on its own worker's thread.
        let (result, lone) = match &shared.lone {
            Some(pool) if busy == 1 && shared.queue.is_empty() => {
                shared.telemetry.lone_batches.increment(1);
                shared.lone_ran.store(true, Ordering::Relaxed);
                (pool.install(run), true)
            }
            _ => (run(), false),
        };
        let model_seconds = started.elapsed().as_secs_f64();
        let after = others();
        if let Some(mine) = shared.running.get(id) {
            mine.store(0, Ordering::Relaxed);
        }
        let busy = shared.busy.fetch_sub(1, Ordering::Relaxed) - 1;
        shared.telemetry.workers_busy.set(busy as f64);
        // The costs that batch sizes and admission are chosen by are those of the workers' own
        // pools (what a batch costs under load); a lone batch is faster. A limit's cost is learnt
        // only beside batches of the same limit (what it costs when every worker runs under it).
        if lone {
            shared.admission.record_alone(model_seconds);
        } else {
            shared.admission.record_batch(scenes, model_seconds);
            if let Some(limit) = limit.filter(|&l| beside_its_limit(l, &before, &after)) {
                let mut batcher = lock(&shared.batcher);
                let cost = batcher.record(limit, scenes, agents, started.elapsed());
                // Every limit's ratio moves with the single-scene line, not only this one's.
                let ratios: Vec<(usize, f64)> = (2..=batcher.costs().len())
                    .filter_map(|l| batcher.vs_single(l).map(|r| (l, r)))
                    .collect();
                drop(batcher);
                if let Some(cost) = cost {
                    let gauge = shared.telemetry.batcher_seconds_per_agent(limit);
                    gauge.set(cost.per_agent());
                }
                for (l, ratio) in ratios {
                    shared.telemetry.batcher_cost_vs_single(l).set(ratio);
                }
            }
        }
        shared.telemetry.model_seconds.record(model_seconds);
        shared.telemetry.batches.increment(1);
        shared.telemetry.batch_scenes.record(scenes as f64);
        shared.telemetry.batch_agents.record(agents as f64);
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
        let telemetry = &self.shared.telemetry;
        telemetry.caip_kept.increment(caip_kept);
        telemetry.caip_pruned.increment(caip_pruned);
        for (w, out) in waiting.into_iter().zip(outputs) {
            if let Some(encoding) = out.map_encoding {
                lock(&self.shared.cache).insert(w.map_id, encoding);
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
    let error = ServeError::internal(problem);
    for w in batch {
        let _ = w.reply.send(Err(error.clone()));
    }
}
