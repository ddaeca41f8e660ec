//! How many scenes a batch may hold, chosen from what the limits measurably cost.
//!
//! A batched forward is not linear in its size on a CPU: depending on the model and the machine a
//! batch of 4 can cost less than four single forwards (fixed per-forward costs shared) or more (a
//! larger working set out of cache, the other worker's batch beside it). The batcher hands out a
//! **limit** (the most scenes the next batch may hold) and keeps, for each limit, moving averages of
//! the forward time, scenes and agents of the batches formed under it, whatever size the queue let
//! them have. It forms batches only under a limit whose batches cost less, by a margin ([`PAYS`]),
//! than **their own scenes would have cost alone**: single forwards are fitted as a line in their
//! agents ([`SingleFit`]), and a limit is judged by its average batch against that line at the
//! batch's average scenes and agents. Otherwise, and wherever none pays, every batch is a single
//! scene, so the steady state is never worse than unbatched (the exploration below costs a few per
//! cent of the batches at most).
//!
//! Why the limit and not the size formed: the batcher controls the limit, so every limit can be
//! measured; a size is what the queue happens to hold. Judged by size, a size the queue never forms
//! (4 at 8 closed-loop clients on two workers: at most 6 scenes are queued, shared by the free
//! workers) stays unmeasured for good, and an unmeasured size was allowed "until measured", so
//! every batch took all the queue held (BENCHMARKS.md §2–7g: batches of 2.5 at 8 clients, 0.96 × the
//! throughput of batching off).
//!
//! Against the scenes' own cost alone, not per scene or per agent: a forward's time follows its
//! agents (7 to 104 in the recorded workload) plus a fixed part, so a single forward measured on a
//! large scene would make any batch of small ones look cheap per scene, and singles measured on
//! small scenes can make batches of large ones look cheap per agent (BENCHMARKS.md §2–7h). Limits are
//! handed out in phases of [`PHASE`] batches, the same limit to every worker, and a
//! forward counts only where the other workers ran batches of its limit too ([`beside_its_limit`]): a
//! single forward beside a batch of three is slowed by it, and measured there it would make batching
//! look cheap. The first batches take the largest limit; then, while a limit is unmeasured, every
//! second phase tries the smallest such limit; every
//! [`EXPLORE`]-th phase tries another limit than the best, in turn (a limit `f` times the best's in
//! one round out of `f`, so that each takes about the same share of the scenes), so that a limit
//! that stopped or started paying (load, scene mix) is noticed, and while batches form but pay by
//! less than
//! [`CLOSE`], single scenes (the reference) are tried every `EXPLORE / 2`-th phase too.

use std::time::Duration;

/// Limits are handed out in phases of this many batches: every worker asking within one phase gets
/// the same limit, so that a limit is measured while the other workers run under it too (a single
/// forward beside a batch of three shares the caches with the batch and is slower than beside
/// another single: measured that way, batching would look cheaper than it is).
pub const PHASE: u64 = 4;

/// Every this many phases, one phase tries another limit than the best, in turn.
pub const EXPLORE: u64 = 16;

/// A limit pays when its batches cost less than this share of what their scenes cost alone.
pub const PAYS: f64 = 0.9;

/// While the best limit's batches cost more than this share of their scenes alone (it pays, but not
/// by much), single scenes are re-measured every `EXPLORE / 2`-th phase: a change of the load since
/// they were measured could flip the choice. Below it batches pay too clearly for that, and phases
/// of single scenes would only cost throughput (a backend whose batches cost what one scene does
/// runs such a phase at a quarter of its rate, and the scenes admitted meanwhile miss deadlines).
pub const CLOSE: f64 = 0.7;

/// Weight of the newest forward of a limit: about the last ten count.
const WEIGHT: f64 = 0.2;

/// Moving averages over the forwards of one limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cost {
    /// Forward seconds.
    pub seconds: f64,
    /// Scenes in the batch.
    pub scenes: f64,
    /// Agents in the batch.
    pub agents: f64,
}

impl Cost {
    /// Forward seconds per agent (the ratio of the averages, so that a batch counts by its agents).
    pub fn per_agent(&self) -> f64 {
        self.seconds / self.agents.max(1.0)
    }

    /// The expected forward of a batch of `scenes` under this limit: the average batch's, scaled up
    /// for a fuller one. Never less: a batch's fixed costs do not shrink with it, and an estimate
    /// too low admits scenes that then miss their deadlines.
    fn batch_seconds(&self, scenes: usize) -> f64 {
        self.seconds * (scenes as f64 / self.scenes.max(1.0)).max(1.0)
    }
}

/// When a scene's batch is expected to start and to end, in seconds from now.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Planned {
    pub start: f64,
    pub end: f64,
}

/// Weight of the newest single forward in the single-scene line: about the last forty count, four
/// times as many as a limit's averages, so that the reference every batch is judged by is the
/// steadiest number the batcher has.
const FIT_WEIGHT: f64 = 0.05;

/// Single forwards' seconds as a line in their agents, `fixed + per_agent · agents`, fitted by
/// exponentially weighted least squares.
///
/// Why a line and not the singles' cost per agent: a forward has a fixed part, so a small scene
/// costs more per agent than a large one (7 to 104 agents in the recorded workload), and the
/// singles measured in a few short phases are a different mix from the batches judged against
/// them. Measured per agent, the reference read 15–30 % dearer than single scenes in steady state
/// and batches that paid nothing looked as if they did (BENCHMARKS.md §2–7h; the mix was the
/// likeliest cause). The line says what *the batch's own scenes* would have cost alone.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct SingleFit {
    /// Decayed sums of 1, agents, seconds, agents² and agents · seconds.
    w: f64,
    x: f64,
    y: f64,
    xx: f64,
    xy: f64,
}

impl SingleFit {
    fn record(&mut self, agents: f64, seconds: f64) {
        if !(seconds.is_finite() && seconds >= 0.0) {
            return;
        }
        let keep = 1.0 - FIT_WEIGHT;
        self.w = keep * self.w + 1.0;
        self.x = keep * self.x + agents;
        self.y = keep * self.y + seconds;
        self.xx = keep * self.xx + agents * agents;
        self.xy = keep * self.xy + agents * seconds;
    }

    /// What `scenes` scenes of `agents` agents in all cost run one by one (`None` before the first
    /// single). Where the singles do not determine a line with a positive slope and a non-negative
    /// fixed part (all of one size, or noise), the cost is taken as proportional to the agents.
    fn seconds(&self, scenes: f64, agents: f64) -> Option<f64> {
        if self.w <= 0.0 {
            return None;
        }
        let (mx, my) = (self.x / self.w, self.y / self.w);
        let var = self.xx / self.w - mx * mx;
        if var > 1e-6 * mx * mx {
            let slope = (self.xy / self.w - mx * my) / var;
            let fixed = my - slope * mx;
            if slope > 0.0 && fixed >= 0.0 {
                return Some(scenes * fixed + slope * agents);
            }
        }
        Some(my / mx.max(1.0) * agents)
    }
}

/// The best limit and whether it pays by less than [`CLOSE`], judged from the costs measured now.
struct Judged {
    best: usize,
    close: bool,
}

impl Judged {
    fn of(batcher: &Batcher) -> Self {
        let best = batcher.best();
        Judged {
            best,
            close: batcher.close(best),
        }
    }
}

/// The batch-limit chooser of one engine (shared by its workers).
#[derive(Debug)]
pub struct Batcher {
    /// The forwards of the batches formed under a limit of `i + 1` scenes, when measured.
    costs: Vec<Option<Cost>>,
    /// Single forwards' seconds as a line in their agents: the reference batches are judged by.
    singles: SingleFit,
    /// Limits handed out so far (what the phases count).
    asked: u64,
}

impl Batcher {
    /// Batches of at most `max_scenes` (at least 1).
    pub fn new(max_scenes: usize) -> Self {
        Batcher {
            costs: vec![None; max_scenes.max(1)],
            singles: SingleFit::default(),
            asked: 0,
        }
    }

    /// The most scenes the next batch may hold; the forward of the batch formed under it is
    /// [`record`](Batcher::record)ed under this limit.
    pub fn limit(&mut self) -> usize {
        let limit = self.limit_at(self.asked);
        self.asked += 1;
        limit
    }

    /// The limit handed out as the `asked`-th (from 0), with the costs measured now.
    fn limit_at(&self, asked: u64) -> usize {
        self.limit_given(asked, &Judged::of(self))
    }

    /// As [`limit_at`](Batcher::limit_at), with the judgement of the costs made once (a plan asks
    /// for many limits under the same costs).
    fn limit_given(&self, asked: u64, judged: &Judged) -> usize {
        let phase = asked / PHASE + 1;
        let max = self.costs.len();
        if phase == 1 || self.costs.iter().all(Option::is_none) {
            // The first phase measures the largest limit (a burst at start-up is batched).
            return max;
        }
        if phase % 2 == 0 {
            if let Some(limit) = (1..=max).find(|&limit| self.costs[limit - 1].is_none()) {
                return limit;
            }
        }
        let best = judged.best;
        if max > 1 && phase % EXPLORE == 0 {
            // The limits other than the best, in turn; a limit `f` times the best's is tried in
            // one round of turns out of `f`. A phase is a number of batches, and a phase of
            // batches four times larger holds four times the scenes: tried as often as the others,
            // a larger limit that does not pay took a fifth of the scenes at 32 clients, and the
            // engine ran 3–4 % behind batching off (BENCHMARKS.md §2–7i).
            let round = (phase / EXPLORE - 1) as usize;
            let limit = (1..=max)
                .filter(|&l| l != best)
                .nth(round % (max - 1))
                .unwrap_or(best);
            let share = limit.div_ceil(best);
            return if (round / (max - 1)) % share == 0 {
                limit
            } else {
                best
            };
        }
        if phase % (EXPLORE / 2) == 0 && judged.close {
            // Single scenes, the reference every batch is judged against, are measured twice as
            // often: measured under a load that has passed, they would keep the batches forming.
            return 1;
        }
        best
    }

    /// The limit to form batches under now: 1 (single scenes) unless a measured larger limit costs
    /// at least [`PAYS`] less than its scenes would alone ([`vs_single`](Batcher::vs_single): the
    /// moving averages are noisy on a busy machine); among those, the one that saves the most.
    /// Nothing unmeasured is assumed to pay: [`limit`](Batcher::limit) measures it.
    pub fn best(&self) -> usize {
        let mut best = (1, 1.0);
        for limit in 2..=self.costs.len() {
            let Some(ratio) = self.vs_single(limit) else {
                continue;
            };
            if ratio < PAYS && ratio < best.1 {
                best = (limit, ratio);
            }
        }
        best.0
    }

    /// What the batches formed under `limit` cost against the same scenes run one by one: their
    /// average forward over what the single-scene line ([`SingleFit`]) says their average scenes
    /// and agents would cost alone (the line is linear, so this is also the ratio of the sums).
    /// `None` until both are measured.
    pub fn vs_single(&self, limit: usize) -> Option<f64> {
        let cost = self.cost(limit)?;
        let alone = self.singles.seconds(cost.scenes, cost.agents)?;
        (alone > 0.0).then(|| cost.seconds / alone)
    }

    /// Whether `limit` pays against single scenes by less than [`CLOSE`] (see there).
    fn close(&self, limit: usize) -> bool {
        limit > 1 && self.vs_single(limit).is_some_and(|ratio| ratio >= CLOSE)
    }

    /// When the `nth` scene from now (1: the first in line) is expected to go through the model: the
    /// batches ahead of it follow the limits [`limit`](Batcher::limit) will hand out next, each
    /// taking as many scenes as its limit allows and costing what its limit measured, on workers
    /// side by side that are free `busy` seconds from now (one entry a worker). `None` while a limit
    /// on the way is unmeasured.
    ///
    /// Admission's estimate follows this plan rather than the average cost per scene: under
    /// overload the queue holds just what the deadlines allow, and a phase of a smaller limit (the
    /// exploration) passes fewer scenes per second than the average says; scenes admitted by the
    /// average then miss their deadlines in it.
    pub fn schedule(&self, nth: usize, busy: Vec<f64>) -> Option<Planned> {
        let mut free = if busy.is_empty() { vec![0.0] } else { busy };
        let mut left = nth.max(1);
        let mut asked = self.asked;
        let judged = Judged::of(self);
        loop {
            let limit = self.limit_given(asked, &judged);
            asked += 1;
            let scenes = limit.min(left);
            let seconds = self.expected_seconds(limit, scenes)?;
            // The worker free first takes the next batch.
            let (worker, start) = free
                .iter()
                .copied()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((0, 0.0));
            let end = start + seconds;
            free[worker] = end;
            left -= scenes;
            if left == 0 {
                return Some(Planned { start, end });
            }
        }
    }

    /// The expected forward of a batch of `scenes` formed under `limit`, once that limit is measured.
    pub fn expected_seconds(&self, limit: usize, scenes: usize) -> Option<f64> {
        Some(self.cost(limit)?.batch_seconds(scenes))
    }

    /// The measured forwards of `limit`, if any.
    fn cost(&self, limit: usize) -> Option<Cost> {
        self.costs.get(limit.checked_sub(1)?).copied().flatten()
    }

    /// Records the forward of a batch formed under `limit` (of `scenes` scenes and `agents` agents
    /// in all) that took `elapsed`; returns that limit's updated averages (`None` for a limit beyond the batcher's).
    /// Only forwards that ran beside batches of their own limit (or alone) should be recorded
    /// ([`beside_its_limit`]).
    pub fn record(
        &mut self,
        limit: usize,
        scenes: usize,
        agents: usize,
        elapsed: Duration,
    ) -> Option<Cost> {
        let seconds = elapsed.as_secs_f64();
        let (scenes, agents) = (scenes as f64, agents as f64);
        let slot = limit.checked_sub(1).and_then(|i| self.costs.get_mut(i))?;
        if limit == 1 {
            self.singles.record(agents, seconds);
        }
        let cost = match *slot {
            None => Cost {
                seconds,
                scenes,
                agents,
            },
            Some(mean) => Cost {
                seconds: mean.seconds + WEIGHT * (seconds - mean.seconds),
                scenes: mean.scenes + WEIGHT * (scenes - mean.scenes),
                agents: mean.agents + WEIGHT * (agents - mean.agents),
            },
        };
        *slot = Some(cost);
        Some(cost)
    }

    /// The measured forwards per limit (index 0: single scenes), for telemetry and tests.
    pub fn costs(&self) -> &[Option<Cost>] {
        &self.costs
    }
}

/// Whether a forward of a batch formed under `limit` ran beside batches of that limit only:
/// `before` and `after` are the limits of the batches the other workers were running when it
/// started and when it ended (0: idle).
pub fn beside_its_limit(limit: usize, before: &[usize], after: &[usize]) -> bool {
    before
        .iter()
        .chain(after)
        .all(|&other| other == 0 || other == limit)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn nothing_measured_forms_no_batch() {
        assert_eq!(Batcher::new(4).best(), 1);
        assert_eq!(Batcher::new(0).best(), 1);
    }

    #[test]
    fn a_batch_is_formed_only_where_it_costs_less_per_agent() {
        // Batching pays: 4 scenes in 60 ms against 40 ms alone.
        let mut b = Batcher::new(4);
        for (limit, cost) in [(1, 40), (2, 60), (3, 70), (4, 60)] {
            b.record(limit, limit, 20 * limit, ms(cost));
        }
        assert_eq!(b.best(), 4);
        // Batching does not pay: every batch costs more than its scenes alone.
        let mut b = Batcher::new(4);
        for (limit, cost) in [(1, 40), (2, 90), (3, 130), (4, 170)] {
            b.record(limit, limit, 20 * limit, ms(cost));
        }
        assert_eq!(b.best(), 1);
        // Only 2 pays.
        let mut b = Batcher::new(4);
        for (limit, cost) in [(1, 40), (2, 50), (3, 130), (4, 170)] {
            b.record(limit, limit, 20 * limit, ms(cost));
        }
        assert_eq!(b.best(), 2);
    }

    #[test]
    fn batches_are_judged_per_agent_not_per_scene() {
        // A single forward measured on a large scene (104 agents, 116 ms) against batches of three
        // small ones (60 agents, 133 ms): per scene the batch looks cheap (44 against 116 ms), per
        // agent it costs 2.2 against 1.1 ms: alone.
        let mut b = Batcher::new(3);
        b.record(1, 1, 104, ms(116));
        b.record(2, 2, 40, ms(90));
        b.record(3, 3, 60, ms(133));
        assert_eq!(b.best(), 1);
        // The moving averages count agents too: singles of 20 agents at 40 ms (2 ms an agent)
        // make the batches of three (2.2 ms an agent) no better: still alone.
        for _ in 0..30 {
            b.record(1, 1, 20, ms(40));
        }
        assert_eq!(b.best(), 1);
        // Where three scenes of 20 agents cost 80 ms (1.3 ms an agent) they pay.
        for _ in 0..30 {
            b.record(3, 3, 60, ms(80));
        }
        assert_eq!(b.best(), 3);
        let single = b.costs()[0].expect("measured");
        assert!((single.agents - 20.0).abs() < 0.5, "{single:?}");
    }

    #[test]
    fn batches_are_judged_against_what_their_own_scenes_would_cost_alone() {
        // A single forward costs 10 ms plus 0.5 ms an agent. The singles measured are small scenes
        // (10 and 30 agents: 1.5 and 0.83 ms an agent), the batches hold three large ones (150
        // agents in all, 105 ms alone) and cost 5 % more than that: per agent (0.74 ms) they
        // would look 35 % cheaper than the singles; against their own scenes alone they do not pay.
        let single = |agents: usize| 10.0 + 0.5 * agents as f64;
        let mut b = Batcher::new(3);
        for i in 0..40 {
            let agents = [10, 30][i % 2];
            b.record(1, 1, agents, Duration::from_secs_f64(single(agents) / 1e3));
        }
        let alone = 3.0 * 10.0 + 0.5 * 150.0;
        b.record(3, 3, 150, Duration::from_secs_f64(1.05 * alone / 1e3));
        let ratio = b.vs_single(3).expect("measured");
        assert!((ratio - 1.05).abs() < 1e-9, "{ratio}");
        let per_agent = |l: usize| b.costs()[l - 1].unwrap().per_agent();
        assert!(per_agent(3) < PAYS * per_agent(1));
        assert_eq!(b.best(), 1);
        // Where the same batches cost 20 % less than alone, they pay.
        for _ in 0..30 {
            b.record(3, 3, 150, Duration::from_secs_f64(0.8 * alone / 1e3));
        }
        assert_eq!(b.best(), 3);
        // Singles of one size determine no line: cost proportional to agents (20 ms for 20).
        let mut flat = Batcher::new(2);
        flat.record(1, 1, 20, ms(20));
        flat.record(2, 2, 40, ms(30));
        assert!((flat.vs_single(2).unwrap() - 0.75).abs() < 1e-9);
    }

    #[test]
    fn a_measured_batch_must_pay_by_a_margin() {
        let mut b = Batcher::new(4);
        // Before single scenes are measured nothing is known to pay.
        b.record(2, 2, 40, ms(40));
        assert_eq!(b.best(), 1);
        b.record(1, 1, 20, ms(40));
        // Pairs at 20 ms a scene against 40 alone: they pay.
        assert_eq!(b.best(), 2);
        let mut close = Batcher::new(2);
        close.record(1, 1, 20, ms(40));
        // 38 ms a scene in pairs is cheaper, but not by 10 %: still alone.
        close.record(2, 2, 40, ms(76));
        assert_eq!(close.best(), 1);
        // Pairs got dear (the moving average follows): alone.
        for _ in 0..30 {
            b.record(2, 2, 40, ms(100));
        }
        assert_eq!(b.best(), 1);
    }

    /// The limits of the next `n` phases (every batch of a phase gets the same limit).
    fn phases(b: &mut Batcher, n: u64) -> Vec<usize> {
        (0..n)
            .map(|_| {
                let limits: Vec<usize> = (0..PHASE).map(|_| b.limit()).collect();
                assert!(limits.iter().all(|&l| l == limits[0]), "{limits:?}");
                limits[0]
            })
            .collect()
    }

    /// The limits of the exploring phases (every `EXPLORE`-th) among `limits`, one per phase.
    fn exploring(limits: &[usize]) -> Vec<usize> {
        limits
            .iter()
            .skip(EXPLORE as usize - 1)
            .step_by(EXPLORE as usize)
            .copied()
            .collect()
    }

    #[test]
    fn unmeasured_limits_are_tried_every_second_phase() {
        let mut b = Batcher::new(3);
        // Nothing measured: the largest limit, until it is.
        assert_eq!(phases(&mut b, 2), [3, 3]);
        b.record(3, 3, 60, ms(150));
        // Then single scenes, and every second phase the smallest unmeasured limit.
        assert_eq!(phases(&mut b, 1), [1]);
        b.record(1, 1, 20, ms(40));
        assert_eq!(phases(&mut b, 2), [2, 1]);
        b.record(2, 2, 40, ms(100));
        // All measured, none pays: single scenes until the first exploring phase.
        assert_eq!(phases(&mut b, EXPLORE - 6), vec![1; EXPLORE as usize - 6]);
        assert_eq!(phases(&mut b, 1), [2]);
    }

    #[test]
    fn every_explore_th_phase_tries_another_limit_in_turn() {
        let mut b = Batcher::new(3);
        for (limit, cost) in [(1, 40), (2, 100), (3, 150)] {
            b.record(limit, limit, 20 * limit, ms(cost));
        }
        let limits = phases(&mut b, EXPLORE * 12);
        // 2 and 3 in turn, 2 in one round of turns out of two and 3 in one out of three (their
        // phases hold two and three times the scenes of single scenes'): singles in between.
        assert_eq!(exploring(&limits), [2, 3, 1, 1, 2, 1, 1, 3, 2, 1, 1, 1]);
        // Single scenes but for those five exploring phases and the first (the largest limit).
        assert_eq!(limits[0], 3);
        let single = limits.iter().filter(|&&l| l == 1).count() as u64;
        assert_eq!(single, EXPLORE * 12 - 6);
        let mut b = Batcher::new(3);
        for (limit, cost) in [(1, 40), (2, 100), (3, 150)] {
            b.record(limit, limit, 20 * limit, ms(cost));
        }
        phases(&mut b, EXPLORE * 3);
        // Where batches of 3 are the best by a little (1.6 against 2 ms an agent), the exploring
        // phases try 1 and 2 in turn.
        for _ in 0..30 {
            b.record(3, 3, 60, ms(96));
        }
        let limits = phases(&mut b, EXPLORE * 2);
        assert_eq!(exploring(&limits), [2, 1]);
        // And single scenes, the reference, every `EXPLORE / 2`-th phase besides.
        let single: Vec<usize> = (0..limits.len())
            .filter(|&i| limits[i] == 1)
            .map(|i| i + 1)
            .collect();
        let half = EXPLORE as usize / 2;
        assert_eq!(single, vec![half, 3 * half, 4 * half]);
        // Where they pay by far (1 against 2 ms an agent), single scenes only in their turn.
        for _ in 0..30 {
            b.record(3, 3, 60, ms(60));
        }
        let limits = phases(&mut b, EXPLORE * 2);
        let single: Vec<usize> = (0..limits.len())
            .filter(|&i| limits[i] == 1)
            .map(|i| i + 1)
            .collect();
        assert_eq!(single, vec![2 * EXPLORE as usize]);
    }

    /// Pairs at 40 ms (best), single scenes at 40 ms; asked up to the start of phase 15, so that
    /// phase 15 runs pairs, the exploring phase 16 single scenes and phase 17 pairs again.
    pub(crate) fn before_an_exploring_phase() -> Batcher {
        let mut b = Batcher::new(2);
        b.record(1, 1, 20, ms(40));
        b.record(2, 2, 40, ms(40));
        for _ in 0..(EXPLORE - 2) * PHASE {
            b.limit();
        }
        assert_eq!(b.limit_at(b.asked + 3), 2);
        assert_eq!(b.limit_at(b.asked + 4), 1);
        b
    }

    fn assert_planned(planned: Option<Planned>, start: f64, end: f64) {
        let p = planned.expect("every limit measured");
        assert!(
            (p.start - start).abs() < 1e-9 && (p.end - end).abs() < 1e-9,
            "{p:?}, not {start}..{end}"
        );
    }

    #[test]
    fn the_schedule_follows_the_limits_planned_next() {
        let b = before_an_exploring_phase();
        // Four pairs: the 8th scene is in the 4th batch.
        assert_planned(b.schedule(8, vec![0.0]), 0.12, 0.16);
        // Then the exploring phase passes one scene a batch: the 12th ends 160 ms later, where the
        // average of pairs (20 ms a scene) would say 80.
        assert_planned(b.schedule(12, vec![0.0]), 0.28, 0.32);
        assert_planned(b.schedule(13, vec![0.0]), 0.32, 0.36);
        // A worker busy for 30 ms more delays it all.
        assert_planned(b.schedule(13, vec![0.03]), 0.35, 0.39);
        // Two workers take the batches in turn, each when it is free.
        assert_planned(b.schedule(3, vec![0.0, 0.02]), 0.02, 0.06);
        assert_planned(b.schedule(5, vec![0.0, 0.02]), 0.04, 0.08);
        // A batch fuller than its limit's average costs more, never less.
        let mut partial = Batcher::new(2);
        partial.record(2, 1, 20, ms(30));
        assert_eq!(partial.expected_seconds(2, 1), Some(0.03));
        assert_eq!(partial.expected_seconds(2, 2), Some(0.06));
        // Nothing is planned through an unmeasured limit (the first phase takes the largest).
        let mut unmeasured = Batcher::new(3);
        unmeasured.record(1, 1, 20, ms(40));
        assert_eq!(unmeasured.schedule(1, vec![0.0]), None);
    }

    #[test]
    fn a_forward_counts_only_beside_batches_of_its_limit() {
        // Alone, or beside idle workers and batches of its own limit.
        assert!(beside_its_limit(1, &[], &[]));
        assert!(beside_its_limit(1, &[0, 1], &[1, 0]));
        assert!(beside_its_limit(3, &[3], &[3]));
        // A single beside a batch formed under 3, at its start or at its end.
        assert!(!beside_its_limit(1, &[3], &[0]));
        assert!(!beside_its_limit(1, &[0], &[3]));
        assert!(!beside_its_limit(3, &[1, 3], &[3, 3]));
    }

    /// Drives the batcher as the engine does, on a queue that never holds more than `queued`
    /// scenes of 20 agents: each batch takes what its limit and the queue allow, costs
    /// `per_agent_ms(size)` an agent and is recorded under its limit. Returns the sizes formed.
    fn serve(
        b: &mut Batcher,
        batches: usize,
        queued: usize,
        per_agent_ms: impl Fn(usize) -> f64,
    ) -> Vec<usize> {
        (0..batches)
            .map(|_| {
                let limit = b.limit();
                let size = limit.min(queued);
                let agents = 20 * size;
                let seconds = per_agent_ms(size) * agents as f64 / 1e3;
                b.record(limit, size, agents, Duration::from_secs_f64(seconds));
                size
            })
            .collect()
    }

    /// The share of `sizes` that were batches of more than one scene.
    fn batched(sizes: &[usize]) -> f64 {
        sizes.iter().filter(|&&s| s > 1).count() as f64 / sizes.len() as f64
    }

    #[test]
    fn no_batch_forms_where_none_pays_even_where_the_largest_limit_never_fills() {
        // The 8-client case of BENCHMARKS.md §2–7f: at most 3 scenes queued, so a batch of 4 never
        // forms, and batches cost 5 % more per agent than single scenes. Judged by the size formed,
        // 4 stayed unmeasured, was allowed until measured, and every batch took the whole queue.
        let mut b = Batcher::new(4);
        let cost = |size: usize| if size == 1 { 2.0 } else { 2.1 };
        serve(&mut b, 1000, 3, cost);
        assert_eq!(b.best(), 1, "{:?}", b.costs());
        let sizes = serve(&mut b, 1024, 3, cost);
        // Only the exploring phases form batches.
        assert!(batched(&sizes) <= 1.0 / EXPLORE as f64, "{sizes:?}");
    }

    #[test]
    fn batches_form_where_they_pay_and_stop_where_they_stop_paying() {
        let mut b = Batcher::new(4);
        // Batches of 2 and 3 cost 25 and 40 % less per agent than single scenes.
        let pays = |size: usize| [2.0, 1.5, 1.2, 1.2][size - 1];
        serve(&mut b, 1000, 3, pays);
        assert!(b.best() >= 3, "{:?}", b.costs());
        let sizes = serve(&mut b, 1024, 3, pays);
        assert!(batched(&sizes) > 0.85, "{sizes:?}");
        // The machine changes (another load beside): batches now cost 30 % more per agent.
        let dear = |size: usize| if size == 1 { 2.0 } else { 2.6 };
        serve(&mut b, 200, 3, dear);
        assert_eq!(b.best(), 1, "{:?}", b.costs());
        // And back: the exploring phases notice that batches pay again.
        serve(&mut b, 2000, 3, pays);
        assert!(b.best() >= 3, "{:?}", b.costs());
    }
}
