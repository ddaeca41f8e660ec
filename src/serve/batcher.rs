//! How many scenes a batch may hold, chosen from what batches measurably cost.
//!
//! A batched forward is not linear in its size on a CPU: depending on the model and the machine a
//! batch of 4 can cost less than four single forwards (fixed per-forward costs shared) or more (a
//! larger working set out of cache). The batcher keeps a moving average of the forward time of
//! each batch size it has run and lets the engine form the size with the lowest cost per scene, so
//! a batch is formed only where it pays and the steady state is never worse than unbatched. Larger
//! sizes not measured yet are allowed (so that they get measured), and every [`EXPLORE`]-th batch tries the sizes
//! in turn, so that a size that stopped or started paying (load, scene mix) is noticed.

use std::time::Duration;

/// Every this many batches, one batch tries the next size in turn instead of the best one.
pub const EXPLORE: u64 = 16;

/// Weight of the newest forward time of a size: about the last ten count.
const WEIGHT: f64 = 0.2;

/// The batch-size chooser of one engine (shared by its workers).
#[derive(Debug)]
pub struct Batcher {
    /// Forward seconds of a batch of `i + 1` scenes, when measured.
    costs: Vec<Option<f64>>,
    /// Batch sizes handed out so far (what the exploration counts).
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
        self.asked += 1;
        let max = self.costs.len();
        if max > 1 && self.asked % EXPLORE == 0 {
            return 1 + ((self.asked / EXPLORE) as usize % max);
        }
        self.best()
    }

    /// The size of least measured cost per scene, unless a larger size is not measured yet: the
    /// largest such size may pay better, and is allowed so that it gets measured (optimism until
    /// measured; a queue shorter than the limit measures the smaller sizes on the way).
    pub fn best(&self) -> usize {
        let per_scene = |size: usize| self.costs[size - 1].map(|c| c / size as f64);
        let mut best: Option<(usize, f64)> = None;
        for size in 1..=self.costs.len() {
            if let Some(cost) = per_scene(size) {
                if best.is_none_or(|(_, b)| cost < b) {
                    best = Some((size, cost));
                }
            }
        }
        let measured = best.map_or(0, |(size, _)| size);
        (measured + 1..=self.costs.len())
            .rev()
            .find(|&size| self.costs[size - 1].is_none())
            .unwrap_or(measured)
    }

    /// Records a forward of `scenes` that took `elapsed`.
    pub fn record(&mut self, scenes: usize, elapsed: Duration) {
        let seconds = elapsed.as_secs_f64();
        let Some(slot) = scenes.checked_sub(1).and_then(|i| self.costs.get_mut(i)) else {
            return;
        };
        *slot = Some(match *slot {
            None => seconds,
            Some(mean) => mean + WEIGHT * (seconds - mean),
        });
    }

    /// The measured forward seconds per batch size (index 0: one scene), for telemetry and tests.
    pub fn costs(&self) -> &[Option<f64>] {
        &self.costs
    }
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
            b.record(size, ms(cost));
        }
        assert_eq!(b.best(), 4);
        // Batching does not pay: every batch costs more than its scenes alone.
        let mut b = Batcher::new(4);
        for (size, cost) in [(1, 40), (2, 90), (3, 130), (4, 170)] {
            b.record(size, ms(cost));
        }
        assert_eq!(b.best(), 1);
        // Only up to 2 pays.
        let mut b = Batcher::new(4);
        for (size, cost) in [(1, 40), (2, 50), (3, 130), (4, 170)] {
            b.record(size, ms(cost));
        }
        assert_eq!(b.best(), 2);
    }

    #[test]
    fn larger_sizes_are_tried_until_measured_and_costs_follow_the_machine() {
        let mut b = Batcher::new(4);
        b.record(1, ms(40));
        assert_eq!(b.best(), 4);
        b.record(4, ms(200));
        assert_eq!(b.best(), 3);
        b.record(3, ms(150));
        assert_eq!(b.best(), 2);
        b.record(2, ms(100));
        assert_eq!(b.best(), 1);
        // Batches of two got cheap (the moving average follows).
        for _ in 0..30 {
            b.record(2, ms(50));
        }
        assert_eq!(b.best(), 2);
    }

    #[test]
    fn every_explore_th_batch_tries_the_sizes_in_turn() {
        let mut b = Batcher::new(3);
        for (size, cost) in [(1, 40), (2, 100), (3, 150)] {
            b.record(size, ms(cost));
        }
        let limits: Vec<usize> = (0..EXPLORE * 3).map(|_| b.limit()).collect();
        let tried: Vec<usize> = limits
            .iter()
            .enumerate()
            .filter(|(i, _)| (*i as u64 + 1) % EXPLORE == 0)
            .map(|(_, &l)| l)
            .collect();
        assert_eq!(tried, vec![2, 3, 1]);
        let others = limits.iter().filter(|&&l| l == 1).count() as u64;
        assert_eq!(others, EXPLORE * 3 - 2);
    }
}
