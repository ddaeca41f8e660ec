//! Fixed-time traffic signals: each group (intersection arm) gets an exclusive green in turn, every
//! green is followed by an all-red clearance, and a pedestrian "walk" phase (all vehicles red) closes
//! the cycle where there are crosswalks. Exclusive greens keep conflicting vehicle movements apart.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Debug)]
pub struct Signals {
    green: Vec<f64>,
    clear: f64,
    walk: f64,
    /// Seconds added to scene time before reducing modulo the cycle.
    offset: f64,
}

impl Signals {
    /// `groups` vehicle groups; `walk` = length of the walk phase (0 for none).
    pub fn random(rng: &mut ChaCha8Rng, groups: usize, walk: f64) -> Self {
        let single = groups == 1;
        let green = (0..groups)
            .map(|_| {
                if single {
                    rng.random_range(14.0..30.0)
                } else {
                    rng.random_range(8.0..15.0)
                }
            })
            .collect();
        let mut s = Signals {
            green,
            clear: 3.0,
            walk,
            offset: 0.0,
        };
        s.offset = rng.random_range(0.0..s.cycle());
        s
    }

    fn cycle(&self) -> f64 {
        let walk = if self.walk > 0.0 {
            self.walk + self.clear
        } else {
            0.0
        };
        self.green.iter().map(|g| g + self.clear).sum::<f64>() + walk
    }

    /// In-cycle start of group `g`'s green.
    fn green_start(&self, g: usize) -> f64 {
        self.green[..g].iter().map(|x| x + self.clear).sum()
    }

    fn walk_start(&self) -> f64 {
        self.green_start(self.green.len())
    }

    fn local(&self, t: f64) -> f64 {
        (t + self.offset).rem_euclid(self.cycle())
    }

    pub fn is_green(&self, g: usize, t: f64) -> bool {
        let x = self.local(t);
        let s = self.green_start(g);
        x >= s && x < s + self.green[g]
    }

    /// Seconds of walk phase left at `t` (0 outside the walk phase).
    pub fn walk_left(&self, t: f64) -> f64 {
        if self.walk <= 0.0 {
            return 0.0;
        }
        let x = self.local(t) - self.walk_start();
        if (0.0..self.walk).contains(&x) {
            self.walk - x
        } else {
            0.0
        }
    }

    /// Shifts the cycle so that group `g`'s green starts at scene time `t`.
    pub fn align_green_start(&mut self, g: usize, t: f64) {
        self.offset = (self.green_start(g) - t).rem_euclid(self.cycle());
    }

    /// Shifts the cycle so that group `g`'s green ends at scene time `t`.
    pub fn align_green_end(&mut self, g: usize, t: f64) {
        self.align_green_start(g, t - self.green[g]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn groups_are_exclusive_and_alignment_holds() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut s = Signals::random(&mut rng, 4, 8.0);
        for k in 0..2000 {
            let t = k as f64 * 0.1;
            let greens = (0..4).filter(|&g| s.is_green(g, t)).count();
            assert!(greens <= 1);
            if s.walk_left(t) > 0.0 {
                assert_eq!(greens, 0);
            }
        }
        s.align_green_start(2, 5.0);
        assert!(!s.is_green(2, 4.95) && s.is_green(2, 5.05));
        s.align_green_end(1, 4.0);
        assert!(s.is_green(1, 3.95) && !s.is_green(1, 4.05));
    }
}
