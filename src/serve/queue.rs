//! The queue between the request handlers and the engine's workers, and the batching policy.
//!
//! Handlers push without waiting (what the server holds is bounded before the queue, by
//! [`admission`](super::admission): every entry carries its ticket); a worker pops a batch only when
//! it is free, so batches grow while the workers are busy (as in TEI) and the optional `max_wait`
//! lets a lone scene wait briefly for company (as Triton's queue delay) while no other worker is
//! free. With several workers, the queued scenes are shared among the free ones rather than batched
//! onto one of them.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::forecast::Forecast;

use super::admission::Ticket;
use super::error::ServeError;

/// How the engine forms batches.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchPolicy {
    /// Most scenes in one batch.
    pub max_scenes: usize,
    /// Most agents in one batch (a single larger scene still runs, alone).
    pub max_agents: usize,
    /// How long the oldest queued scene may wait for a fuller batch while the model is idle.
    pub max_wait: Duration,
}

/// What the engine reports back for one scene that ran.
#[derive(Clone, Debug, PartialEq)]
pub struct Done {
    pub agents: Vec<Forecast>,
    pub queue_seconds: f64,
    pub model_seconds: f64,
    pub batch_scenes: usize,
    pub batch_agents: usize,
    pub map_cache_hit: bool,
}

/// The reply channel of one scene.
pub type Reply = oneshot::Sender<Result<Done, ServeError>>;

/// One queued scene.
pub struct Entry<I> {
    pub input: I,
    /// Content hash of the scene's map (the map-encoding cache key).
    pub map_id: String,
    /// Agents in the scene (what `max_agents` counts).
    pub agents: usize,
    pub enqueued: Instant,
    /// Dropped with DEADLINE_EXCEEDED if its compute cannot end before this.
    pub deadline: Option<Instant>,
    pub reply: Reply,
    /// The scene's share of the admission bounds, released when the entry is dropped.
    pub ticket: Ticket,
}

impl<I> Entry<I> {
    fn expired(&self, now: Instant) -> bool {
        self.deadline.is_some_and(|d| d <= now)
    }
}

/// A push to a closed queue is refused (the entry is dropped; the pusher answers its caller).
#[derive(Debug, PartialEq, Eq)]
pub struct Closed;

/// A popped batch and the entries dropped on the way.
pub struct Popped<I> {
    pub batch: Vec<Entry<I>>,
    /// Entries whose deadline passed, or would pass before a batch could finish (to be answered
    /// DEADLINE_EXCEEDED).
    pub expired: Vec<Entry<I>>,
    /// Entries whose client went away (nobody to answer).
    pub cancelled: usize,
}

struct State<I> {
    entries: VecDeque<Entry<I>>,
    closed: bool,
    /// Consumers waiting in [`Queue::pop`] (free workers).
    waiting: usize,
}

/// A multi-producer, multi-consumer queue (the engine's workers consume).
pub struct Queue<I> {
    state: Mutex<State<I>>,
    changed: Condvar,
}

impl<I> Default for Queue<I> {
    fn default() -> Self {
        Queue {
            state: Mutex::new(State {
                entries: VecDeque::new(),
                closed: false,
                waiting: 0,
            }),
            changed: Condvar::new(),
        }
    }
}

impl<I> Queue<I> {
    // A panic while holding the lock cannot leave the queue inconsistent (every change is one
    // VecDeque call), so a poisoned lock is used as it is.
    fn lock(&self) -> MutexGuard<'_, State<I>> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Enqueues at once (refused only once closed): never waits.
    pub fn push(&self, entry: Entry<I>) -> Result<usize, Closed> {
        let mut state = self.lock();
        if state.closed {
            return Err(Closed);
        }
        state.entries.push_back(entry);
        let depth = state.entries.len();
        drop(state);
        self.changed.notify_one();
        Ok(depth)
    }

    pub fn len(&self) -> usize {
        self.lock().entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Refuses further pushes; [`Queue::pop`] still drains what is queued, then returns `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    /// Waits for the next batch. Dead entries (client gone, or a deadline that passes within
    /// `margin`, the time a batch takes) are removed first and reported, never computed. With
    /// `idle`, an empty batch (nothing dropped either) comes back once nothing was queued for that
    /// long, so that the worker can return its memory (`super::idle`). Returns `None` once the
    /// queue is closed and empty.
    pub fn pop(
        &self,
        policy: &BatchPolicy,
        margin: Duration,
        idle: Option<Duration>,
    ) -> Option<Popped<I>> {
        let mut state = self.lock();
        let mut popped = Popped {
            batch: Vec::new(),
            expired: Vec::new(),
            cancelled: 0,
        };
        loop {
            Self::remove_dead(&mut state, &mut popped, margin);
            if let Some(oldest) = state.entries.front() {
                // Wait for company only while the queue is open, the batch is not full yet and
                // no other worker is free: company that arrives while another worker waits goes to
                // that worker (the share below), so waiting would only delay this scene.
                let until = oldest.enqueued + policy.max_wait;
                let now = Instant::now();
                if state.closed
                    || now >= until
                    || state.waiting > 0
                    || Self::full(&state.entries, policy)
                {
                    break;
                }
                state.waiting += 1;
                state = self
                    .changed
                    .wait_timeout(state, until - now)
                    .unwrap_or_else(PoisonError::into_inner)
                    .0;
                state.waiting -= 1;
                continue;
            }
            if state.closed {
                return (!popped.expired.is_empty() || popped.cancelled > 0).then_some(popped);
            }
            if !popped.expired.is_empty() || popped.cancelled > 0 {
                // Report the drops now rather than holding them until the next scene arrives.
                return Some(popped);
            }
            state.waiting += 1;
            let timed_out = match idle {
                None => {
                    state = self
                        .changed
                        .wait(state)
                        .unwrap_or_else(PoisonError::into_inner);
                    false
                }
                Some(idle) => {
                    let (s, timeout) = self
                        .changed
                        .wait_timeout(state, idle)
                        .unwrap_or_else(PoisonError::into_inner);
                    state = s;
                    timeout.timed_out()
                }
            };
            state.waiting -= 1;
            if timed_out && state.entries.is_empty() && !state.closed {
                return Some(popped);
            }
        }
        // Free workers share what is queued: a batch on one worker while another idles would run
        // its scenes one after the other instead of side by side.
        let share = state.entries.len().div_ceil(1 + state.waiting);
        let max_scenes = policy.max_scenes.min(share).max(1);
        let mut agents = 0;
        while let Some(next) = state.entries.front() {
            let fits = popped.batch.is_empty()
                || (popped.batch.len() < max_scenes && agents + next.agents <= policy.max_agents);
            if !fits {
                break;
            }
            agents += next.agents;
            if let Some(entry) = state.entries.pop_front() {
                popped.batch.push(entry);
            }
        }
        let more = !state.entries.is_empty();
        drop(state);
        if more {
            // What is left is another free worker's.
            self.changed.notify_one();
        }
        Some(popped)
    }

    fn full(entries: &VecDeque<Entry<I>>, policy: &BatchPolicy) -> bool {
        let mut agents = 0;
        for (n, e) in entries.iter().enumerate() {
            agents += e.agents;
            if n + 1 >= policy.max_scenes || agents >= policy.max_agents {
                return true;
            }
        }
        false
    }

    fn remove_dead(state: &mut State<I>, popped: &mut Popped<I>, margin: Duration) {
        let now = Instant::now() + margin;
        let mut kept = VecDeque::with_capacity(state.entries.len());
        for entry in state.entries.drain(..) {
            if entry.reply.is_closed() {
                popped.cancelled += 1;
            } else if entry.expired(now) {
                popped.expired.push(entry);
            } else {
                kept.push_back(entry);
            }
        }
        state.entries = kept;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::admission::{Admission, AdmissionLimits};

    type Rx = oneshot::Receiver<Result<Done, ServeError>>;

    fn entry(id: u32, agents: usize) -> (Entry<u32>, Rx) {
        let (tx, rx) = oneshot::channel();
        let admission = Admission::new(
            AdmissionLimits {
                max_scenes: 1,
                max_bytes: 0,
                prepare_workers: 1,
            },
            metrics::Gauge::noop(),
            metrics::Gauge::noop(),
        );
        let e = Entry {
            input: id,
            map_id: String::new(),
            agents,
            enqueued: Instant::now(),
            deadline: None,
            reply: tx,
            ticket: admission.admit(0, None).unwrap(),
        };
        (e, rx)
    }

    fn policy(max_scenes: usize, max_agents: usize) -> BatchPolicy {
        BatchPolicy {
            max_scenes,
            max_agents,
            max_wait: Duration::ZERO,
        }
    }

    fn ids(p: &Popped<u32>) -> Vec<u32> {
        p.batch.iter().map(|e| e.input).collect()
    }

    #[test]
    fn a_closed_queue_refuses_pushes_and_drains_then_ends() {
        let q = Queue::default();
        let mut keep = Vec::new();
        for i in 0..2 {
            let (e, rx) = entry(i, 1);
            assert!(q.push(e).is_ok());
            keep.push(rx);
        }
        q.close();
        let (e, _rx) = entry(10, 1);
        assert_eq!(q.push(e).err(), Some(Closed));
        let p = q.pop(&policy(8, 100), Duration::ZERO, None).unwrap();
        assert_eq!(ids(&p), vec![0, 1]);
        assert!(q.pop(&policy(8, 100), Duration::ZERO, None).is_none());
    }

    #[test]
    fn batches_respect_max_scenes_and_max_agents_in_arrival_order() {
        let q = Queue::default();
        let mut keep = Vec::new();
        for (i, agents) in [3, 3, 3, 10, 1].into_iter().enumerate() {
            let (e, rx) = entry(i as u32, agents);
            assert!(q.push(e).is_ok());
            keep.push(rx);
        }
        let p = policy(2, 7);
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![0, 1]); // max_scenes
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![2]); // 3 + 10 > 7
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![3]); // alone over the limit still runs
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![4]);
        assert!(q.is_empty());
    }

    #[test]
    fn expired_and_cancelled_entries_are_dropped_before_compute() {
        let q = Queue::default();
        let (mut late, _late_rx) = entry(0, 1);
        late.deadline = Some(Instant::now() - Duration::from_millis(1));
        let (gone, gone_rx) = entry(1, 1);
        drop(gone_rx);
        let (live, _live_rx) = entry(2, 1);
        for e in [late, gone, live] {
            assert!(q.push(e).is_ok());
        }
        let p = q.pop(&policy(8, 100), Duration::ZERO, None).unwrap();
        assert_eq!(ids(&p), vec![2]);
        assert_eq!(
            p.expired.iter().map(|e| e.input).collect::<Vec<_>>(),
            vec![0]
        );
        assert_eq!(p.cancelled, 1);
    }

    #[test]
    fn a_pop_with_an_idle_time_comes_back_empty_once_nothing_was_queued_that_long() {
        let q = std::sync::Arc::new(Queue::default());
        let idle = Duration::from_millis(50);
        let started = Instant::now();
        let p = q.pop(&policy(8, 100), Duration::ZERO, Some(idle)).unwrap();
        assert!(p.batch.is_empty() && p.expired.is_empty() && p.cancelled == 0);
        assert!(started.elapsed() >= idle);
        // A scene pushed within the idle time is popped as usual.
        let pusher = {
            let q = q.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(10));
                let (e, rx) = entry(7, 1);
                assert!(q.push(e).is_ok());
                rx
            })
        };
        let p = q
            .pop(
                &policy(8, 100),
                Duration::ZERO,
                Some(Duration::from_secs(10)),
            )
            .unwrap();
        assert_eq!(ids(&p), vec![7]);
        drop(pusher.join().unwrap());
        // Closed and empty: `None`, not an idle batch.
        q.close();
        assert!(q.pop(&policy(8, 100), Duration::ZERO, Some(idle)).is_none());
    }

    #[test]
    fn an_entry_whose_deadline_falls_within_a_batch_time_is_not_computed() {
        let q = Queue::default();
        let (mut tight, _tight_rx) = entry(0, 1);
        tight.deadline = Some(Instant::now() + Duration::from_millis(200));
        let (mut loose, _loose_rx) = entry(1, 1);
        loose.deadline = Some(Instant::now() + Duration::from_secs(60));
        for e in [tight, loose] {
            assert!(q.push(e).is_ok());
        }
        let p = q
            .pop(&policy(8, 100), Duration::from_secs(1), None)
            .unwrap();
        assert_eq!(ids(&p), vec![1]);
        assert_eq!(p.expired.len(), 1);
        assert_eq!(p.expired[0].input, 0);
    }

    #[test]
    fn max_wait_holds_a_lone_scene_for_company_but_not_longer() {
        let q = std::sync::Arc::new(Queue::default());
        let p = BatchPolicy {
            max_scenes: 2,
            max_agents: 100,
            max_wait: Duration::from_millis(300),
        };
        let (e, _rx0) = entry(0, 1);
        assert!(q.push(e).is_ok());
        let pusher = {
            let q = q.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(30));
                let (e, rx) = entry(1, 1);
                assert!(q.push(e).is_ok());
                rx
            })
        };
        let started = Instant::now();
        let popped = q.pop(&p, Duration::ZERO, None).unwrap();
        let _rx1 = pusher.join().unwrap();
        // The second scene joined, and the full batch left without waiting out max_wait.
        assert_eq!(ids(&popped), vec![0, 1]);
        assert!(
            started.elapsed() < Duration::from_millis(250),
            "{:?}",
            started.elapsed()
        );

        let (e, _rx2) = entry(2, 1);
        assert!(q.push(e).is_ok());
        let started = Instant::now();
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![2]);
        assert!(
            started.elapsed() >= Duration::from_millis(250),
            "{:?}",
            started.elapsed()
        );
    }

    #[test]
    fn a_lone_scene_waits_for_no_company_while_another_worker_is_free() {
        let q = std::sync::Arc::new(Queue::default());
        let p = BatchPolicy {
            max_scenes: 2,
            max_agents: 100,
            max_wait: Duration::from_millis(300),
        };
        // One free worker waits for work (it gets the second scene below).
        let other = {
            let q = q.clone();
            std::thread::spawn(move || ids(&q.pop(&p, Duration::ZERO, None).unwrap()))
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        while q.lock().waiting < 1 {
            assert!(Instant::now() < deadline, "the other worker never waited");
            std::thread::sleep(Duration::from_millis(1));
        }
        let (e, _rx0) = entry(0, 1);
        let started = Instant::now();
        {
            // Queued without a wake-up, so that this thread's pop sees it first.
            q.lock().entries.push_back(e);
        }
        assert_eq!(ids(&q.pop(&p, Duration::ZERO, None).unwrap()), vec![0]);
        assert!(
            started.elapsed() < Duration::from_millis(150),
            "{:?}",
            started.elapsed()
        );
        let (e, _rx1) = entry(1, 1);
        assert!(q.push(e).is_ok());
        assert_eq!(other.join().unwrap(), vec![1]);
    }

    #[test]
    fn free_workers_share_the_queue_instead_of_batching_it_onto_one() {
        let q = std::sync::Arc::new(Queue::default());
        let p = policy(4, 100);
        // Two free consumers wait for work when four scenes arrive at once.
        let consumers: Vec<_> = (0..2)
            .map(|_| {
                let q = q.clone();
                std::thread::spawn(move || ids(&q.pop(&p, Duration::ZERO, None).unwrap()))
            })
            .collect();
        let deadline = Instant::now() + Duration::from_secs(10);
        while q.lock().waiting < 2 {
            assert!(Instant::now() < deadline, "the consumers never waited");
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut keep = Vec::new();
        {
            let mut state = q.lock();
            for i in 0..4 {
                let (e, rx) = entry(i, 1);
                state.entries.push_back(e);
                keep.push(rx);
            }
        }
        q.changed.notify_all();
        let got: Vec<Vec<u32>> = consumers.into_iter().map(|c| c.join().unwrap()).collect();
        // The first to wake took its half (the other was free), the other took the rest.
        assert_eq!(
            got.iter().map(Vec::len).collect::<Vec<_>>(),
            [2, 2],
            "{got:?}"
        );
        // Alone, a consumer batches up to the policy's size.
        for i in 4..9 {
            let (e, rx) = entry(i, 1);
            assert!(q.push(e).is_ok());
            keep.push(rx);
        }
        assert_eq!(
            ids(&q.pop(&p, Duration::ZERO, None).unwrap()),
            vec![4, 5, 6, 7]
        );
    }
}
