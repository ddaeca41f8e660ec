//! Admission: what the server holds at once is bounded, and a scene that cannot be answered before its
//! deadline is refused when it arrives instead of taking prepare and model time that helps nobody
//! (Triton's and TEI's queue policy).
//!
//! A scene is *held* from admission to its answer: waiting for a prepare worker, being prepared,
//! queued, in the model. Held scenes are bounded in number and in bytes (the request's encoded size
//! until it is prepared, then the size of its prepared input). The estimate of when a new scene would
//! be answered comes from measured costs, each a moving average: prepare seconds per scene, model
//! seconds per scene (batch time over batch size, so batching's saving is in it), model seconds
//! per batch, and the estimate's own error on the scenes answered (what the model leaves out: thread
//! scheduling on a busy machine, building and sending the answer); a scene is admitted when that
//! estimate plus a margin for its spread ([`SPREADS`]) meets its deadline. Once the batcher has
//! measured the limits it will hand out next, the model's part follows its plan instead of the
//! averages ([`Batcher::schedule`]): a phase of a smaller limit passes fewer scenes a second than
//! the average, and scenes admitted by the average miss their deadlines in it.

use std::sync::{Arc, Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use super::batcher::{Batcher, Planned};
use super::error::ServeError;
use metrics::Gauge;

/// Weight of the newest sample in each moving average: about the last ten samples count.
const WEIGHT: f64 = 0.2;

/// A scene is admitted only if its estimate, plus this many times the estimate's recent spread
/// (the mean absolute deviation of its error), meets the deadline. The estimate is an average: a
/// scene admitted right at its deadline misses it about half the time, and under overload that
/// is where the queue's last scenes are. Three deviations cover about 99 % of a normal error.
const SPREADS: f64 = 3.0;

/// What admission bounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AdmissionLimits {
    /// Most scenes held at once.
    pub max_scenes: usize,
    /// Most bytes held at once (one scene alone may exceed it: it is never refused for its size).
    pub max_bytes: usize,
    /// Scenes prepared at once (the prepare pool's size).
    pub prepare_workers: usize,
}

/// An exponentially weighted moving average; `None` before the first sample.
#[derive(Clone, Copy, Debug, Default)]
struct Ewma(Option<f64>);

impl Ewma {
    fn record(&mut self, sample: f64) {
        if !sample.is_finite() || sample < 0.0 {
            return;
        }
        self.0 = Some(match self.0 {
            None => sample,
            Some(mean) => mean + WEIGHT * (sample - mean),
        });
    }

    /// The average, or 0 before any sample: until something was measured, nothing is refused for
    /// time.
    fn get(self) -> f64 {
        self.0.unwrap_or(0.0)
    }
}

#[derive(Debug)]
struct State {
    scenes: usize,
    bytes: usize,
    /// Held scenes not prepared yet (waiting for a worker or being prepared).
    preparing: usize,
    prepare_seconds: Ewma,
    scene_seconds: Ewma,
    batch_seconds: Ewma,
    /// Model seconds of lone batches (one worker, nothing else running or queued: what a scene
    /// costs a server that holds nothing, on the pool of lone batches).
    alone_seconds: Ewma,
    /// Answered minus estimated seconds, over the scenes answered.
    error_seconds: SignedEwma,
    /// How far from `error_seconds` those samples lie (the mean absolute deviation).
    error_spread: Ewma,
    /// The batch each model worker is running, one entry a worker (so its length is how many run
    /// batches side by side, at least 1).
    in_model: Vec<Option<InModel>>,
}

/// A batch in the model: its scenes are held but no longer wait for a batch, and its worker is
/// free again when it ends.
#[derive(Clone, Copy, Debug)]
struct InModel {
    scenes: usize,
    ends: Instant,
}

/// A moving average of samples of either sign; 0 before the first.
#[derive(Clone, Copy, Debug, Default)]
struct SignedEwma(Option<f64>);

impl SignedEwma {
    fn record(&mut self, sample: f64) {
        if sample.is_finite() {
            self.0 = Some(match self.0 {
                None => sample,
                Some(mean) => mean + WEIGHT * (sample - mean),
            });
        }
    }

    fn get(self) -> f64 {
        self.0.unwrap_or(0.0)
    }
}

/// Why a scene was refused at admission (the label of `lanet_admission_refused_total`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    Scenes,
    Bytes,
    Deadline,
}

impl Refusal {
    pub const ALL: [Refusal; 3] = [Refusal::Scenes, Refusal::Bytes, Refusal::Deadline];

    pub fn label(self) -> &'static str {
        match self {
            Refusal::Scenes => "scenes",
            Refusal::Bytes => "bytes",
            Refusal::Deadline => "deadline",
        }
    }
}

/// The admission state of one server, shared by the handlers and the engine.
pub struct Admission {
    limits: AdmissionLimits,
    state: Mutex<State>,
    /// The engine's batcher, once it runs (its lock is taken under the state's, never the reverse).
    batcher: OnceLock<Arc<Mutex<Batcher>>>,
    /// Report the held scenes and bytes at every change.
    held_scenes: Gauge,
    held_bytes: Gauge,
}

/// The lock on the state; reports what is held when it is released.
struct Locked<'a> {
    state: MutexGuard<'a, State>,
    admission: &'a Admission,
}

impl std::ops::Deref for Locked<'_> {
    type Target = State;
    fn deref(&self) -> &State {
        &self.state
    }
}

impl std::ops::DerefMut for Locked<'_> {
    fn deref_mut(&mut self) -> &mut State {
        &mut self.state
    }
}

impl Drop for Locked<'_> {
    fn drop(&mut self) {
        self.admission.held_scenes.set(self.state.scenes as f64);
        self.admission.held_bytes.set(self.state.bytes as f64);
    }
}

/// One held scene. Dropping it releases the scene's share of the bounds, so it travels with the scene
/// (into the prepare worker, then the queue entry) and is dropped when nothing holds the scene's
/// data any more.
pub struct Ticket {
    admission: Arc<Admission>,
    bytes: usize,
    preparing: bool,
    /// When it was admitted, and when the estimate said it would be answered.
    pub admitted: Instant,
    pub estimate: Duration,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut s = self.admission.lock();
        s.scenes -= 1;
        s.bytes -= self.bytes;
        if self.preparing {
            s.preparing -= 1;
        }
    }
}

impl Admission {
    /// `held_scenes` and `held_bytes` are set to what is held at every change.
    pub fn new(limits: AdmissionLimits, held_scenes: Gauge, held_bytes: Gauge) -> Arc<Self> {
        Arc::new(Admission {
            limits: AdmissionLimits {
                prepare_workers: limits.prepare_workers.max(1),
                ..limits
            },
            state: Mutex::new(State {
                scenes: 0,
                bytes: 0,
                preparing: 0,
                prepare_seconds: Ewma::default(),
                scene_seconds: Ewma::default(),
                batch_seconds: Ewma::default(),
                alone_seconds: Ewma::default(),
                error_seconds: SignedEwma::default(),
                error_spread: Ewma::default(),
                in_model: vec![None],
            }),
            batcher: OnceLock::new(),
            held_scenes,
            held_bytes,
        })
    }

    /// Estimates follow `batcher`'s plan from now on (the engine says so once, when it starts).
    pub fn follow(&self, batcher: Arc<Mutex<Batcher>>) {
        // A second engine on one admission would be a wiring error; the first plan stays.
        let _ = self.batcher.set(batcher);
    }

    pub fn limits(&self) -> AdmissionLimits {
        self.limits
    }

    /// How many model workers run batches side by side (the engine says once it has started them).
    pub fn set_workers(&self, workers: usize) {
        self.lock().in_model = vec![None; workers.max(1)];
    }

    /// Worker `worker` starts a batch of `scenes` formed under `limit`.
    pub fn batch_started(&self, worker: usize, scenes: usize, limit: usize) {
        let mut s = self.lock();
        let planned = self.batcher.get().and_then(|batcher| {
            let batcher = batcher.lock().unwrap_or_else(PoisonError::into_inner);
            batcher.expected_seconds(limit, scenes)
        });
        let seconds = planned.unwrap_or(s.batch_seconds.get());
        let ends = Instant::now() + Duration::try_from_secs_f64(seconds).unwrap_or_default();
        if let Some(slot) = s.in_model.get_mut(worker) {
            *slot = Some(InModel { scenes, ends });
        }
    }

    /// Worker `worker`'s batch has ended (answered, or failed).
    pub fn batch_ended(&self, worker: usize) {
        if let Some(slot) = self.lock().in_model.get_mut(worker) {
            *slot = None;
        }
    }

    // Every change under the lock is a few integer updates that cannot panic half-way, so a
    // poisoned lock is used as it is.
    fn lock(&self) -> Locked<'_> {
        Locked {
            state: self.state.lock().unwrap_or_else(PoisonError::into_inner),
            admission: self,
        }
    }

    /// Admits one scene whose request is `bytes` long and must be answered by `deadline`, or refuses
    /// it at once (RESOURCE_EXHAUSTED) when the server holds its limit, or when the estimate says
    /// the answer would come after the deadline (DEADLINE_EXCEEDED instead when nothing is ahead of
    /// it: the deadline is shorter than one scene takes).
    pub fn admit(
        self: &Arc<Self>,
        bytes: usize,
        deadline: Option<Instant>,
    ) -> Result<Ticket, (Refusal, ServeError)> {
        let now = Instant::now();
        let mut s = self.lock();
        if let Some(refused) = self.refusal(&s, bytes, deadline, now) {
            return Err(refused);
        }
        let estimate = self.estimate(&s);
        s.scenes += 1;
        s.bytes += bytes;
        s.preparing += 1;
        Ok(Ticket {
            admission: self.clone(),
            bytes,
            preparing: true,
            admitted: now,
            estimate,
        })
    }

    /// Refuses a call before its message is read (so before its size is known) when a scene
    /// arriving now would be refused: the server holds its limit of scenes, or the estimate passes
    /// the call's deadline. The same checks as [`Admission::admit`] with the same errors, at the
    /// cost of one lock: under overload most calls are refused, and a refusal must cost next to
    /// nothing so that the cores stay with the model.
    pub fn precheck(&self, deadline: Option<Instant>) -> Result<(), (Refusal, ServeError)> {
        let s = self.lock();
        match self.refusal(&s, 0, deadline, Instant::now()) {
            Some(refused) => Err(refused),
            None => Ok(()),
        }
    }

    /// Why a scene of `bytes` due by `deadline` is refused now, if it is.
    fn refusal(
        &self,
        s: &State,
        bytes: usize,
        deadline: Option<Instant>,
        now: Instant,
    ) -> Option<(Refusal, ServeError)> {
        if s.scenes >= self.limits.max_scenes {
            return Some((
                Refusal::Scenes,
                ServeError::overloaded(format!(
                    "the server holds {} scenes, its limit (--queue-capacity); retry later",
                    s.scenes
                )),
            ));
        }
        if s.scenes > 0 && s.bytes.saturating_add(bytes) > self.limits.max_bytes {
            return Some((
                Refusal::Bytes,
                ServeError::overloaded(format!(
                    "the server holds {:.1} MiB of scenes; this one ({:.1} MiB) would pass its \
                         limit of {:.1} MiB (--queue-max-mib); retry later",
                    mib(s.bytes),
                    mib(bytes),
                    mib(self.limits.max_bytes)
                )),
            ));
        }
        // What the refusal is judged by: the estimate with its margin. With nothing held, the cost
        // of the scene alone: the error and its spread are learnt only from answered scenes, so
        // after one answer far off (a stall) they would refuse every call with a short deadline,
        // and nothing answered would ever correct them. An idle server tries.
        let estimate = if s.scenes == 0 {
            self.estimate_alone(s)
        } else {
            let margin = SPREADS * s.error_spread.get();
            self.estimate(s) + Duration::try_from_secs_f64(margin).unwrap_or_default()
        };
        if let Some(deadline) = deadline {
            let left = deadline.saturating_duration_since(now);
            if estimate > left && s.scenes == 0 {
                // Nothing is ahead of it: the deadline is shorter than this server's own time for a
                // scene, which is no overload (retrying later would not help).
                return Some((
                    Refusal::Deadline,
                    ServeError::deadline(format!(
                        "an answer takes about {} ms here with nothing queued, more than the {} \
                             ms left to the deadline",
                        estimate.as_millis(),
                        left.as_millis()
                    )),
                ));
            }
            if estimate > left {
                return Some((
                    Refusal::Deadline,
                    ServeError::overloaded(format!(
                        "the server is overloaded: an answer would take about {} ms ({} scenes \
                             ahead), more than the {} ms left to the deadline; retry later or \
                             with a longer deadline",
                        estimate.as_millis(),
                        s.scenes,
                        left.as_millis()
                    )),
                ));
            }
        }
        None
    }

    /// When a scene admitted now would be answered: its prepare (after those ahead of it in the
    /// prepare pool) runs while the workers work through the scenes ahead of it side by side, then
    /// its batch runs, plus the estimate's learnt error.
    fn estimate(&self, s: &State) -> Duration {
        let error = s.error_seconds.get();
        let seconds = self.estimate_without_error(s).as_secs_f64() + error;
        seconds_to_duration(seconds)
    }

    /// What a scene costs a server that holds nothing: its prepare and a lone batch, as measured
    /// ([`Admission::record_alone`]), else [`Admission::estimate_without_error`].
    fn estimate_alone(&self, s: &State) -> Duration {
        let Some(alone) = s.alone_seconds.0 else {
            return self.estimate_without_error(s);
        };
        let seconds = s.prepare_seconds.get() + alone;
        seconds_to_duration(seconds)
    }

    /// [`Admission::estimate`] without the learnt error. The model's part is the batcher's plan
    /// where it has one, else the averages.
    fn estimate_without_error(&self, s: &State) -> Duration {
        let rounds = 1 + s.preparing / self.limits.prepare_workers;
        let prepared = s.prepare_seconds.get() * rounds as f64;
        let planned = self.batcher.get().and_then(|batcher| {
            // The batches in the model hold their workers until they end; the scenes in them
            // wait for no batch.
            let now = Instant::now();
            let in_model = s.in_model.iter().flatten();
            let running: usize = in_model.clone().map(|b| b.scenes).sum();
            let busy: Vec<f64> = (s.in_model.iter())
                .map(|b| b.map_or(0.0, |b| b.ends.saturating_duration_since(now).as_secs_f64()))
                .collect();
            let waiting = s.scenes.saturating_sub(running);
            let batcher = batcher.lock().unwrap_or_else(PoisonError::into_inner);
            batcher.schedule(waiting + 1, busy)
        });
        let Planned { start, end } = planned.unwrap_or_else(|| {
            let ahead = s.scene_seconds.get() * s.scenes as f64 / s.in_model.len() as f64;
            Planned {
                start: ahead,
                end: ahead + s.batch_seconds.get(),
            }
        });
        let seconds = prepared.max(start) + (end - start);
        seconds_to_duration(seconds)
    }

    /// Records that `ticket`'s scene was prepared in `seconds` and now holds `bytes` (its prepared
    /// input). Refuses it (RESOURCE_EXHAUSTED) if the larger size does not fit beside the other held
    /// scenes.
    pub fn prepared(
        &self,
        ticket: &mut Ticket,
        bytes: usize,
        seconds: f64,
    ) -> Result<(), (Refusal, ServeError)> {
        let mut s = self.lock();
        s.prepare_seconds.record(seconds);
        if ticket.preparing {
            ticket.preparing = false;
            s.preparing -= 1;
        }
        let others = s.bytes - ticket.bytes;
        if bytes > ticket.bytes
            && s.scenes > 1
            && others.saturating_add(bytes) > self.limits.max_bytes
        {
            return Err((
                Refusal::Bytes,
                ServeError::overloaded(format!(
                    "the prepared scene ({:.1} MiB) does not fit beside the {:.1} MiB the server \
                         holds (--queue-max-mib {:.1}); retry later",
                    mib(bytes),
                    mib(others),
                    mib(self.limits.max_bytes)
                )),
            ));
        }
        s.bytes = others + bytes;
        ticket.bytes = bytes;
        Ok(())
    }

    /// Records a model batch of `scenes` that took `seconds`.
    pub fn record_batch(&self, scenes: usize, seconds: f64) {
        if scenes == 0 {
            return;
        }
        let mut s = self.lock();
        s.batch_seconds.record(seconds);
        s.scene_seconds.record(seconds / scenes as f64);
    }

    /// Records a lone batch (nothing else running or queued) that took `seconds`.
    pub fn record_alone(&self, seconds: f64) {
        self.lock().alone_seconds.record(seconds);
    }

    /// Records that a scene admitted at `admitted` with `estimate` was answered now.
    pub fn answered(&self, admitted: Instant, estimate: Duration) {
        let error = admitted.elapsed().as_secs_f64() - estimate.as_secs_f64();
        let mut s = self.lock();
        let spread = (error - s.error_seconds.get()).abs();
        s.error_spread.record(spread);
        s.error_seconds.record(error);
    }

    /// The measured time of one model batch (0 before the first).
    pub fn batch_estimate(&self) -> Duration {
        Duration::try_from_secs_f64(self.lock().batch_seconds.get()).unwrap_or(Duration::ZERO)
    }

    /// Scenes and bytes held now.
    #[cfg(test)]
    fn held(&self) -> (usize, usize) {
        let s = self.lock();
        (s.scenes, s.bytes)
    }
}

/// `seconds` as a duration (negative: zero; too long: the longest).
fn seconds_to_duration(seconds: f64) -> Duration {
    Duration::try_from_secs_f64(seconds.max(0.0)).unwrap_or(Duration::MAX)
}

fn mib(bytes: usize) -> f64 {
    bytes as f64 / (1 << 20) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    fn admission(max_scenes: usize, max_bytes: usize) -> Arc<Admission> {
        Admission::new(
            AdmissionLimits {
                max_scenes,
                max_bytes,
                prepare_workers: 2,
            },
            Gauge::noop(),
            Gauge::noop(),
        )
    }

    fn refusal<T>(r: Result<T, (Refusal, ServeError)>) -> (Refusal, ServeError) {
        match r {
            Ok(_) => panic!("must be refused"),
            Err(refused) => refused,
        }
    }

    #[test]
    fn scenes_and_bytes_are_bounded_and_released_with_their_tickets() {
        let a = admission(2, 100);
        let t1 = a.admit(60, None).unwrap();
        // Alone, a scene is never refused for its size.
        let (why, e) = refusal(a.admit(50, None));
        assert_eq!((why, e.code()), (Refusal::Bytes, Code::ResourceExhausted));
        assert!(e.problem.contains("--queue-max-mib"), "{e}");
        let t2 = a.admit(40, None).unwrap();
        let (why, e) = refusal(a.admit(0, None));
        assert_eq!((why, e.code()), (Refusal::Scenes, Code::ResourceExhausted));
        assert_eq!(a.held(), (2, 100));
        drop(t1);
        assert_eq!(a.held(), (1, 40));
        drop(t2);
        assert_eq!(a.held(), (0, 0));
        let alone = a.admit(1000, None).unwrap();
        assert_eq!(a.held(), (1, 1000));
        drop(alone);
    }

    #[test]
    fn a_prepared_scene_is_resized_and_refused_if_it_no_longer_fits() {
        let a = admission(8, 100);
        let mut t1 = a.admit(10, None).unwrap();
        a.prepared(&mut t1, 70, 0.01).unwrap();
        assert_eq!(a.held(), (1, 70));
        let mut t2 = a.admit(10, None).unwrap();
        let (why, _) = refusal(a.prepared(&mut t2, 40, 0.01));
        assert_eq!(why, Refusal::Bytes);
        drop(t2);
        assert_eq!(a.held(), (1, 70));
        drop(t1);
        assert_eq!(a.held(), (0, 0));
    }

    #[test]
    fn a_scene_that_cannot_make_its_deadline_is_refused_from_the_measured_costs() {
        let a = admission(64, usize::MAX);
        let soon = Some(Instant::now() + Duration::from_millis(100));
        // Nothing measured yet: admitted.
        let first = a.admit(1, soon).unwrap();
        // Batches of 4 scenes at 0.2 s: 50 ms per scene, 200 ms per batch.
        for _ in 0..20 {
            a.record_batch(4, 0.2);
        }
        assert_eq!(a.batch_estimate(), Duration::from_millis(200));
        let (why, e) = refusal(a.admit(1, soon));
        assert_eq!(
            (why, e.code()),
            (Refusal::Deadline, Code::ResourceExhausted)
        );
        assert!(e.problem.contains("overloaded"), "{e}");
        // With nothing held, the same deadline is simply too short: DEADLINE_EXCEEDED.
        drop(first);
        let (why, e) = refusal(a.admit(1, soon));
        assert_eq!((why, e.code()), (Refusal::Deadline, Code::DeadlineExceeded));
        let first = a.admit(1, None).unwrap();
        // One scene ahead (50 ms) and a batch (200 ms): 250 ms.
        let later = Instant::now() + Duration::from_millis(400);
        let second = a.admit(1, Some(later)).unwrap();
        // With six ahead: 300 ms + a batch = 500 ms.
        let held: Vec<Ticket> = (0..4).map(|_| a.admit(1, None).unwrap()).collect();
        let (why, _) = refusal(a.admit(1, Some(later)));
        assert_eq!(why, Refusal::Deadline);
        // Without a deadline only the bounds apply.
        assert!(a.admit(1, None).is_ok());
        drop((first, second, held));
        assert_eq!(a.held(), (0, 0));
    }

    #[test]
    fn the_estimate_learns_its_own_error() {
        let a = admission(64, usize::MAX);
        a.record_batch(1, 0.01);
        let t = a.admit(1, None).unwrap();
        assert_eq!(t.estimate, Duration::from_millis(10));
        // Answered 50 ms later than estimated.
        a.answered(
            Instant::now() - Duration::from_millis(60),
            Duration::from_millis(10),
        );
        drop(t);
        let t = a.admit(1, None).unwrap();
        let ms = t.estimate.as_secs_f64() * 1e3;
        assert!((59.0..70.0).contains(&ms), "{ms} ms");
    }

    #[test]
    fn admission_keeps_a_margin_for_the_spread_of_its_error() {
        let a = admission(64, usize::MAX);
        a.record_batch(1, 0.01);
        let due = || Some(Instant::now() + Duration::from_millis(50));
        assert!(a.admit(1, due()).is_ok());
        // Answers 20 ms early and 20 ms late in turn: right on average, 20 ms off each time.
        for i in 0..40 {
            let (ago, estimate) = if i % 2 == 0 { (30, 10) } else { (0, 20) };
            a.answered(
                Instant::now() - Duration::from_millis(ago),
                Duration::from_millis(estimate),
            );
        }
        // The estimate alone (about 10 ms, one scene ahead) meets a 50 ms deadline; with three
        // spreads it does not.
        let ahead = a.admit(1, None).unwrap();
        assert!(
            ahead.estimate < Duration::from_millis(20),
            "{:?}",
            ahead.estimate
        );
        let (why, _) = refusal(a.admit(1, due()));
        assert_eq!(why, Refusal::Deadline);
        // Steady answers again: the margin shrinks and the same deadline is met.
        for _ in 0..40 {
            a.answered(
                Instant::now() - Duration::from_millis(10),
                Duration::from_millis(10),
            );
        }
        assert!(a.admit(1, due()).is_ok());
        drop(ahead);
    }

    #[test]
    fn an_idle_server_tries_whatever_its_learnt_error_says() {
        let a = admission(64, usize::MAX);
        a.record_batch(1, 0.01);
        // One answer 2 s late (a stall): the learnt error and its spread are 2 s.
        a.answered(
            Instant::now() - Duration::from_millis(2010),
            Duration::from_millis(10),
        );
        let due = || Some(Instant::now() + Duration::from_millis(50));
        // Behind another scene, a 50-ms deadline is refused; alone it is tried (answered, it
        // corrects the error), else nothing would ever be answered to correct it.
        let ahead = a.admit(1, None).unwrap();
        let (why, _) = refusal(a.admit(1, due()));
        assert_eq!(why, Refusal::Deadline);
        drop(ahead);
        assert!(a.admit(1, due()).is_ok());
        // A deadline shorter than the scene's own cost alone is still refused.
        let (why, e) = refusal(a.admit(1, Some(Instant::now() + Duration::from_millis(5))));
        assert_eq!(
            (why, e.code()),
            (Refusal::Deadline, tonic::Code::DeadlineExceeded)
        );
        // Where lone batches ran (30 ms), that is what a scene costs alone.
        a.record_alone(0.03);
        let (why, _) = refusal(a.admit(1, Some(Instant::now() + Duration::from_millis(20))));
        assert_eq!(why, Refusal::Deadline);
        assert!(a
            .admit(1, Some(Instant::now() + Duration::from_millis(50)))
            .is_ok());
    }

    #[test]
    fn the_estimate_follows_the_batchers_plan_and_the_batches_in_the_model() {
        let a = admission(64, usize::MAX);
        let batcher = Arc::new(Mutex::new(
            super::super::batcher::tests::before_an_exploring_phase(),
        ));
        a.follow(batcher);
        // Twelve held, none in the model: this scene is the 13th, after four pairs and the four
        // single scenes of the exploring phase (batcher tests): 320 ms, and its own pair, 360 ms.
        let held: Vec<Ticket> = (0..12).map(|_| a.admit(1, None).unwrap()).collect();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        assert!((ms(a.estimate(&a.lock())) - 360.0).abs() < 1e-6);
        let (why, _) = refusal(a.admit(1, Some(Instant::now() + Duration::from_millis(300))));
        assert_eq!(why, Refusal::Deadline);
        // Two of them in a pair in the model (40 ms): ten wait, this scene is the 11th of the
        // plan, in the third single of the exploring phase, after the pair in the model.
        a.batch_started(0, 2, 2);
        let estimate = ms(a.estimate(&a.lock()));
        assert!((estimate - 320.0).abs() < 1.0, "{estimate} ms");
        a.batch_ended(0);
        drop(held);
    }

    #[test]
    fn the_prepare_backlog_counts_in_rounds_of_the_pool() {
        let a = admission(64, usize::MAX);
        let mut t = a.admit(1, None).unwrap();
        a.prepared(&mut t, 1, 0.1).unwrap();
        drop(t);
        // Three preparing, two workers: this scene's prepare starts in the second round.
        let held: Vec<Ticket> = (0..3).map(|_| a.admit(1, None).unwrap()).collect();
        let s = a.lock();
        let estimate = a.estimate(&s);
        drop(s);
        assert!((estimate.as_secs_f64() - 0.2).abs() < 1e-9, "{estimate:?}");
        drop(held);
    }

    #[test]
    fn the_scenes_ahead_are_shared_by_the_workers() {
        let a = admission(64, usize::MAX);
        // 40 ms per scene, batches of one.
        a.record_batch(1, 0.04);
        let held: Vec<Ticket> = (0..8).map(|_| a.admit(1, None).unwrap()).collect();
        let one = a.estimate(&a.lock());
        a.set_workers(4);
        let four = a.estimate(&a.lock());
        // 8 ahead: 320 ms on one worker, 80 ms on four; plus the scene's own batch.
        assert!((one.as_secs_f64() - 0.36).abs() < 1e-9, "{one:?}");
        assert!((four.as_secs_f64() - 0.12).abs() < 1e-9, "{four:?}");
        drop(held);
    }
}
