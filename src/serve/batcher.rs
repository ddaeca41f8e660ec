//! How many scenes a batch may hold, chosen from what batches measurably cost.
//!
//! A batched forward is not linear in its size on a CPU: depending on the model and the machine a
//! batch of 4 can cost less than four single forwards (fixed per-forward costs shared) or more (a
//! larger working set out of cache). The batcher keeps, for each batch size it has run, moving
//! averages of the forward time and of the agents in the batch, and lets the engine form the size
//! with the lowest cost **per agent**, so a batch is formed only where it pays (measurably cheaper
//! per agent than a single forward) and the steady state is never worse than unbatched. Per agent,
//! not per scene: a forward's time follows its agents (7 to 104 in the recorded workload), and a
//! single forward measured on a large scene would otherwise make any batch of small ones look cheap.
//! Sizes are handed out in phases of [`PHASE`] batches, the same size to every worker, and a forward
//! counts only where the other workers ran its size too ([`beside_its_size`]): a single forward
//! beside a batch of three is slowed by it, and measured there it would make batching look cheap.
//! Larger sizes not measured yet are allowed (so that they get measured), and every [`EXPLORE`]-th
//! phase tries the sizes in turn, so that a size that stopped or started paying (load, scene mix)
//! is noticed; while a size is unmeasured, every fourth phase tries the smallest such size (under
//! steady load the queue never runs short enough to measure it otherwise).

use std::time::Duration;

/// Batch sizes are handed out in phases of this many batches: every worker asking within one phase
/// gets the same size, so that a size is measured while the other workers run that size too (a
/// single forward beside a batch of three shares the caches with the batch and is slower than
/// beside another single: measured that way, batching would look cheaper than it is).
pub const PHASE: u64 = 4;

/// Every this many phases, one phase tries the next size in turn instead of the best one.
pub const EXPLORE: u64 = 16;

/// A batch pays when its cost per agent is below this share of a single forward's.
pub const PAYS: f64 = 0.9;

/// Weight of the newest forward time of a size: about the last ten count.
const WEIGHT: f64 = 0.2;

/// Moving averages over the forwards of one batch size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cost {
    /// Forward seconds.
    pub seconds: f64,
    /// Agents in the batch.
    pub agents: f64,
}

impl Cost {
    /// Forward seconds per agent (the ratio of the averages, so that a batch counts by its agents).
    pub fn per_agent(&self) -> f64 {
        self.seconds / self.agents.max(1.0)
    }
}

/// The batch-size chooser of one engine (shared by its workers).
#[derive(Debug)]
pub struct Batcher {
    /// The forwards of a batch of `i + 1` scenes, when measured.
    costs: Vec<Option<Cost>>,
    /// Batch sizes handed out so far (what the phases count).
    asked: u64,
}

impl Batcher {
    /// Batches of at most `max_scenes` (at least 1).
    pub fn new(max_scenes: usize) -> Self {
        Batcher {
            costs: vec![None; max_scenes.max(1)],
            asked: 0,
        }
    }

    /// The most scenes the next batch may hold.
    pub fn limit(&mut self) -> usize {
        let phase = self.asked / PHASE + 1;
        self.asked += 1;
        let max = self.costs.len();
        // Under steady load the queue is always longer than the limit, so a smaller size is
        // measured only when it is asked for: while one is unmeasured, every fourth phase is.
        if phase % 4 == 0 {
            if let Some(size) = (1..=max).find(|&size| self.costs[size - 1].is_none()) {
                return size;
            }
        }
        if max > 1 && phase % EXPLORE == 0 {
            return 1 + ((phase / EXPLORE) as usize % max);
        }
        self.best()
    }

    /// The size to form now: among the measured sizes, the one of least cost per agent, where a
    /// batch counts only when it measured at least [`PAYS`] cheaper per agent than a single forward
    /// (the moving averages are noisy on a busy machine); but a larger size not measured yet is
    /// allowed (the largest such: optimism until measured).
    pub fn best(&self) -> usize {
        let per_agent = |size: usize| self.costs[size - 1].map(|c| c.per_agent());
        let max = self.costs.len();
        let single = per_agent(1);
        let mut best: Option<(usize, f64)> = single.map(|c| (1, c));
        for size in 2..=max {
            let Some(cost) = per_agent(size) else {
                continue;
            };
            let pays = single.is_none_or(|s| cost < PAYS * s);
            if pays && best.is_none_or(|(_, b)| cost < b) {
                best = Some((size, cost));
            }
        }
        let measured = best.map_or(0, |(size, _)| size);
        (measured + 1..=max)
            .rev()
            .find(|&size| self.costs[size - 1].is_none())
            .unwrap_or(measured)
            .max(1)
    }

    /// Records a forward of `scenes` scenes of `agents` agents in all that took `elapsed`; returns
    /// that size's updated averages (`None` for a size beyond the batcher's). Only forwards that
    /// ran beside batches of their own size (or alone) should be recorded ([`beside_its_size`]).
    pub fn record(&mut self, scenes: usize, agents: usize, elapsed: Duration) -> Option<Cost> {
        let seconds = elapsed.as_secs_f64();
        let agents = agents as f64;
        let slot = scenes.checked_sub(1).and_then(|i| self.costs.get_mut(i))?;
        let cost = match *slot {
            None => Cost { seconds, agents },
            Some(mean) => Cost {
                seconds: mean.seconds + WEIGHT * (seconds - mean.seconds),
                agents: mean.agents + WEIGHT * (agents - mean.agents),
            },
        };
        *slot = Some(cost);
        Some(cost)
    }

    /// The measured forwards per batch size (index 0: one scene), for telemetry and tests.
    pub fn costs(&self) -> &[Option<Cost>] {
        &self.costs
    }
}

/// Whether a forward of `scenes` scenes ran beside batches of its own size only: `before` and
/// `after` are the batch sizes the other workers were running when it started and when it ended
/// (0: idle).
pub fn beside_its_size(scenes: usize, before: &[usize], after: &[usize]) -> bool {
    before
        .iter()
        .chain(after)
        .all(|&other| other == 0 || other == scenes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn nothing_measured_allows_the_largest_batch() {
        assert_eq!(Batcher::new(4).best(), 4);
        assert_eq!(Batcher::new(0).best(), 1);
    }

    #[test]
    fn a_batch_is_formed_only_where_it_costs_less_per_scene() {
        // Batching pays: 4 scenes in 60 ms against 40 ms alone.
        let mut b = Batcher::new(4);
        for (size, cost) in [(1, 40), (2, 60), (3, 70), (4, 60)] {
            b.record(size, 20 * size, ms(cost));
        }
        assert_eq!(b.best(), 4);
        // Batching does not pay: every batch costs more than its scenes alone.
        let mut b = Batcher::new(4);
        for (size, cost) in [(1, 40), (2, 90), (3, 130), (4, 170)] {
            b.record(size, 20 * size, ms(cost));
        }
        assert_eq!(b.best(), 1);
        // Only 2 pays.
        let mut b = Batcher::new(4);
        for (size, cost) in [(1, 40), (2, 50), (3, 130), (4, 170)] {
            b.record(size, 20 * size, ms(cost));
        }
        assert_eq!(b.best(), 2);
    }

    #[test]
    fn batches_are_judged_per_agent_not_per_scene() {
        // A single forward measured on a large scene (104 agents, 116 ms) against batches of three
        // small ones (60 agents, 133 ms): per scene the batch looks cheap (44 against 116 ms), per
        // agent it costs 2.2 against 1.1 ms: alone.
        let mut b = Batcher::new(3);
        b.record(1, 104, ms(116));
        b.record(2, 40, ms(90));
        b.record(3, 60, ms(133));
        assert_eq!(b.best(), 1);
        // The moving averages count agents too: singles of 20 agents at 40 ms (2 ms an agent)
        // make the batches of three (2.2 ms an agent) no better: still alone.
        for _ in 0..30 {
            b.record(1, 20, ms(40));
        }
        assert_eq!(b.best(), 1);
        // Where three scenes of 20 agents cost 80 ms (1.3 ms an agent) they pay.
        for _ in 0..30 {
            b.record(3, 60, ms(80));
        }
        assert_eq!(b.best(), 3);
        let single = b.costs()[0].expect("measured");
        assert!((single.agents - 20.0).abs() < 0.5, "{single:?}");
    }

    #[test]
    fn a_measured_batch_must_pay_by_a_margin() {
        let mut b = Batcher::new(4);
        // Before singles: the largest size not measured yet above the best measured one.
        b.record(2, 40, ms(100));
        assert_eq!(b.best(), 4);
        b.record(1, 20, ms(40));
        // 2 at 50 ms a scene does not pay against 40 alone; 4 is not measured yet: tried.
        assert_eq!(b.best(), 4);
        b.record(4, 80, ms(200));
        b.record(3, 60, ms(150));
        // Neither pays: alone.
        assert_eq!(b.best(), 1);
        let mut close = Batcher::new(2);
        close.record(1, 20, ms(40));
        // 38 ms a scene in pairs is cheaper, but not by 10 %: still alone.
        close.record(2, 40, ms(76));
        assert_eq!(close.best(), 1);
        // Batches of two got cheap (the moving average follows): they pay.
        for _ in 0..30 {
            b.record(2, 40, ms(50));
        }
        assert_eq!(b.best(), 2);
    }

    /// The sizes of the next `n` phases (every batch of a phase gets the same size).
    fn phases(b: &mut Batcher, n: u64) -> Vec<usize> {
        (0..n)
            .map(|_| {
                let sizes: Vec<usize> = (0..PHASE).map(|_| b.limit()).collect();
                assert!(sizes.iter().all(|&s| s == sizes[0]), "{sizes:?}");
                sizes[0]
            })
            .collect()
    }

    #[test]
    fn unmeasured_smaller_sizes_are_asked_for_every_fourth_phase() {
        let mut b = Batcher::new(4);
        // Nothing measured: the largest size, and every fourth phase the smallest unmeasured one.
        assert_eq!(phases(&mut b, 8), [4, 4, 4, 1, 4, 4, 4, 1]);
        b.record(1, 20, ms(40));
        b.record(4, 80, ms(200));
        assert_eq!(phases(&mut b, 4), [3, 3, 3, 2]);
    }

    #[test]
    fn every_explore_th_phase_tries_the_sizes_in_turn() {
        let mut b = Batcher::new(3);
        for (size, cost) in [(1, 40), (2, 100), (3, 150)] {
            b.record(size, 20 * size, ms(cost));
        }
        let sizes = phases(&mut b, EXPLORE * 3);
        let tried: Vec<usize> = sizes
            .iter()
            .enumerate()
            .filter(|(i, _)| (*i as u64 + 1) % EXPLORE == 0)
            .map(|(_, &l)| l)
            .collect();
        assert_eq!(tried, vec![2, 3, 1]);
        let others = sizes.iter().filter(|&&l| l == 1).count() as u64;
        assert_eq!(others, EXPLORE * 3 - 2);
    }

    #[test]
    fn a_forward_counts_only_beside_batches_of_its_size() {
        // Alone, or beside idle workers and batches of its own size.
        assert!(beside_its_size(1, &[], &[]));
        assert!(beside_its_size(1, &[0, 1], &[1, 0]));
        assert!(beside_its_size(3, &[3], &[3]));
        // A single beside a batch of three, at its start or at its end.
        assert!(!beside_its_size(1, &[3], &[0]));
        assert!(!beside_its_size(1, &[0], &[3]));
        assert!(!beside_its_size(3, &[1, 3], &[3, 3]));
    }
}
