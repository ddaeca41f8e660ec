//! The prepare pool's threads: a fixed set of OS threads that decode, validate and build graph
//! inputs (CPU work that must neither run on a tokio worker nor wait for the model).
//!
//! Fixed rather than tokio's blocking threads, which come and go (a blocking thread idle for 10 s
//! exits, a new one starts under the next burst): every new thread gets a fresh allocator heap, and
//! the pages an exited thread's heap kept are reused only slowly, so a server whose load varies
//! grew in resident memory (BENCHMARKS.md, soak). How many scenes prepare at once is bounded
//! before this pool, by the service's permits (one per thread).
//!
//! Each job runs inside a rayon pool of as many threads (`lanet-graph-{i}`), so that graph building
//! splits its edge sets across the pool (`graph::build`): a scene prepared while the other threads
//! have nothing to do (one client, or a lull) takes them too and is ready sooner, while under load
//! every thread runs its own scene's blocks in sequence, at no extra cost. The dispatching thread
//! waits meanwhile; it is kept for the idle release, which rayon has no hook for.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex, PoisonError};

use tokio::sync::oneshot;

use super::idle::{release_free_pages, IDLE};

type Job = Box<dyn FnOnce() + Send>;

/// The threads and the channel that feeds them; they stop once the pool is dropped and the jobs
/// sent before are done.
pub struct PreparePool {
    jobs: Sender<Job>,
    threads: usize,
}

/// Why a job gave no result.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum JobError {
    #[error("it panicked")]
    Panicked,
    #[error("the prepare pool has stopped")]
    Stopped,
}

impl PreparePool {
    /// Starts `threads` threads (at least 1), named `lanet-prepare-{i}`, and the rayon pool their
    /// jobs run in.
    pub fn new(threads: usize) -> anyhow::Result<PreparePool> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let threads = threads.max(1);
        let graph = Arc::new(Graph {
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("lanet-graph-{i}"))
                .build()?,
            ran: AtomicBool::new(false),
        });
        for i in 0..threads {
            let (rx, graph) = (rx.clone(), graph.clone());
            std::thread::Builder::new()
                .name(format!("lanet-prepare-{i}"))
                .spawn(move || run(&rx, &graph))?;
        }
        Ok(PreparePool { jobs: tx, threads })
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f` on one of the threads and waits (asynchronously) for its result; a panic in `f`
    /// fails this job alone.
    pub async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, JobError> {
        let (tx, rx) = oneshot::channel();
        let job: Job = Box::new(move || {
            let _ = tx.send(catch_unwind(AssertUnwindSafe(f)));
        });
        // `Sender` is `Sync`: the handlers send without a lock of their own.
        if self.jobs.send(job).is_err() {
            return Err(JobError::Stopped);
        }
        match rx.await {
            Ok(Ok(value)) => Ok(value),
            Ok(Err(_)) => Err(JobError::Panicked),
            Err(_) => Err(JobError::Stopped),
        }
    }
}

/// The rayon pool the jobs run in.
struct Graph {
    pool: rayon::ThreadPool,
    /// Whether a job ran since the pool's threads last returned their memory.
    ran: AtomicBool,
}

/// One thread's loop: the next job, run in the graph pool, until the pool is dropped; after
/// [`IDLE`] without one, the thread returns its heap's free pages (`super::idle`), and has the graph
/// pool's threads return theirs if a job ran there since they last did.
fn run(jobs: &Mutex<Receiver<Job>>, graph: &Graph) {
    let mut ran = false;
    loop {
        let next = jobs
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .recv_timeout(IDLE);
        match next {
            // A job catches its own panics (`PreparePool::run`): the thread survives them.
            Ok(job) => {
                graph.ran.store(true, Ordering::Relaxed);
                graph.pool.install(job);
                ran = true;
            }
            Err(RecvTimeoutError::Timeout) => {
                if std::mem::take(&mut ran) {
                    release_free_pages();
                    if graph.ran.swap(false, Ordering::Relaxed) {
                        // Queued behind any job still running there; this thread goes on at once.
                        graph.pool.spawn_broadcast(|_| release_free_pages());
                    }
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn jobs_run_on_the_same_few_threads_and_a_panic_fails_its_job_alone() {
        let pool = PreparePool::new(2).unwrap();
        let mut names = std::collections::BTreeSet::new();
        for i in 0..20 {
            let name = pool
                .run(move || (i, std::thread::current().name().map(str::to_string)))
                .await
                .unwrap();
            assert_eq!(name.0, i);
            names.insert(name.1.unwrap());
        }
        assert!(
            names.iter().all(|n| n.starts_with("lanet-graph-")) && names.len() <= 2,
            "{names:?}"
        );
        let failed = pool.run(|| -> u32 { panic!("a bad scene") }).await;
        assert_eq!(failed, Err(JobError::Panicked));
        // Both threads still serve.
        let (a, b) = tokio::join!(pool.run(|| 1), pool.run(|| 2));
        assert_eq!((a, b), (Ok(1), Ok(2)));
    }
}
