//! A faulty tracker on top of the synthetic world's tracks. The world's own tracker ([`super::tracks`])
//! reports headings within a few degrees of the direction of motion; real AV2 tracks do not always:
//! some report a heading of 0 for a whole track while the object drives elsewhere, some a stale or
//! flipped heading, some noisy velocities, and tracks have gaps. A model trained only on clean
//! states learns to trust the heading and forecasts such an agent along it (MODEL_CARD.md, "Real
//! roads"). [`apply`] corrupts a share of the tracks of a generated scene in these ways.
//!
//! Only the reported states change: positions stay as tracked (so the future a model is trained to
//! forecast is the true one) and the map and the world's rules are untouched. The ego track `"AV"` is
//! left alone (its pose comes from localisation, not from the tracker).

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::geom::wrap_angle;
use crate::scene::{AgentCategory, Scene, State, CURRENT_STEP};

/// How often each fault hits a track (shares of the non-ego tracks) and how large it is.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackerFaults {
    /// Heading 0 at every step of the track.
    pub zero_heading: f64,
    /// Heading frozen at the track's first observed value.
    pub stale_heading: f64,
    /// Heading turned by π (front and back confused) at every step.
    pub flipped_heading: f64,
    /// Heading with extra temporally correlated noise of standard deviation `heading_sigma`.
    pub noisy_heading: f64,
    pub heading_sigma: f64,
    /// Velocity with extra correlated noise of standard deviation `velocity_sigma` (m/s) per axis.
    pub noisy_velocity: f64,
    pub velocity_sigma: f64,
    /// History with one gap of 1 … `max_gap` unobserved steps (never the current step; focal and
    /// scored tracks stay complete, as AV2 requires of them).
    pub gap: f64,
    pub max_gap: usize,
    /// The focal track gets one of the heading faults with this probability (zero, stale, flipped,
    /// noisy in equal parts), so that the scored agent of every scene sometimes has one.
    pub focal_heading_fault: f64,
}

impl Default for TrackerFaults {
    /// Shaped after the real AV2 scenes (MODEL_CARD.md, "Real roads"): about 3 % of their moving
    /// states (> 1 m/s) have a heading more than 45° off the velocity, concentrated in a few tracks
    /// whose heading is wrong throughout, while the other headings are within a degree; reported
    /// velocities are smooth; and AV2 tracks have no gaps (fragments are short, not holed), so gaps
    /// are off by default. With the focal's own share this gives about 5 % wrong headings: a little
    /// more than real, so that the model sees enough of them to stop trusting the heading.
    fn default() -> Self {
        TrackerFaults {
            zero_heading: 0.03,
            stale_heading: 0.02,
            flipped_heading: 0.01,
            noisy_heading: 0.02,
            heading_sigma: 0.4,
            noisy_velocity: 0.05,
            velocity_sigma: 0.4,
            gap: 0.0,
            max_gap: 6,
            focal_heading_fault: 0.15,
        }
    }
}

impl TrackerFaults {
    /// Every share multiplied by `k` (each capped at 1; the heading shares together at 1), the sizes
    /// unchanged: more faulty tracks of the same kinds.
    pub fn scaled(&self, k: f64) -> TrackerFaults {
        let k = if k.is_finite() { k.max(0.0) } else { 1.0 };
        let heading =
            self.zero_heading + self.stale_heading + self.flipped_heading + self.noisy_heading;
        let h = if heading * k > 1.0 { 1.0 / heading } else { k };
        TrackerFaults {
            zero_heading: self.zero_heading * h,
            stale_heading: self.stale_heading * h,
            flipped_heading: self.flipped_heading * h,
            noisy_heading: self.noisy_heading * h,
            noisy_velocity: (self.noisy_velocity * k).min(1.0),
            gap: (self.gap * k).min(1.0),
            focal_heading_fault: (self.focal_heading_fault * k).min(1.0),
            ..self.clone()
        }
    }
}

/// The heading fault of one track.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Heading {
    Zero,
    Stale,
    Flipped,
    Noisy,
}

/// AR(1) noise with stationary standard deviation `sigma` (as the world's own tracker uses).
struct Ar1 {
    value: f64,
    sigma: f64,
}

impl Ar1 {
    const RHO: f64 = 0.9;

    fn new(sigma: f64, rng: &mut ChaCha8Rng) -> Self {
        Ar1 {
            value: unit_normal(rng) * sigma,
            sigma,
        }
    }

    fn next(&mut self, rng: &mut ChaCha8Rng) -> f64 {
        self.value = Self::RHO * self.value
            + (1.0 - Self::RHO * Self::RHO).sqrt() * self.sigma * unit_normal(rng);
        self.value
    }
}

fn unit_normal(rng: &mut ChaCha8Rng) -> f64 {
    Normal::new(0.0, 1.0).expect("unit normal").sample(rng)
}

/// Corrupts the tracks of `scene` as `faults` says, with draws seeded by `seed` (same seed, same
/// faults; independent of the draws that generated the scene).
pub fn apply(scene: &mut Scene, seed: u64, faults: &TrackerFaults) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7472_6163_6b65_7221);
    for agent in &mut scene.agents {
        if agent.id == "AV" {
            continue;
        }
        let focal = agent.category == AgentCategory::Focal;
        let heading = if focal {
            rng.random_bool(faults.focal_heading_fault.clamp(0.0, 1.0))
                .then(|| {
                    [
                        Heading::Zero,
                        Heading::Stale,
                        Heading::Flipped,
                        Heading::Noisy,
                    ][rng.random_range(0..4)]
                })
        } else {
            let u: f64 = rng.random_range(0.0..1.0);
            let shares = [
                (faults.zero_heading, Heading::Zero),
                (faults.stale_heading, Heading::Stale),
                (faults.flipped_heading, Heading::Flipped),
                (faults.noisy_heading, Heading::Noisy),
            ];
            let mut at = 0.0;
            shares.iter().find_map(|&(p, h)| {
                at += p;
                (u < at).then_some(h)
            })
        };
        let noisy_velocity = rng.random_bool(faults.noisy_velocity.clamp(0.0, 1.0));
        let complete = focal || agent.category == AgentCategory::Scored;
        let gap = !complete && faults.max_gap > 0 && rng.random_bool(faults.gap.clamp(0.0, 1.0));

        let mut hn = Ar1::new(faults.heading_sigma, &mut rng);
        let (mut vxn, mut vyn) = (
            Ar1::new(faults.velocity_sigma, &mut rng),
            Ar1::new(faults.velocity_sigma, &mut rng),
        );
        let first_heading = agent
            .history
            .iter()
            .chain(agent.future.iter().flatten())
            .find(|s| s.observed)
            .map(|s| s.heading);
        let states = agent
            .history
            .iter_mut()
            .chain(agent.future.iter_mut().flatten());
        for s in states.filter(|s| s.observed) {
            match heading {
                Some(Heading::Zero) => s.heading = 0.0,
                Some(Heading::Stale) => s.heading = first_heading.unwrap_or(s.heading),
                Some(Heading::Flipped) => s.heading = wrap_angle(s.heading + std::f64::consts::PI),
                Some(Heading::Noisy) => s.heading = wrap_angle(s.heading + hn.next(&mut rng)),
                None => {}
            }
            if noisy_velocity {
                s.vx += vxn.next(&mut rng);
                s.vy += vyn.next(&mut rng);
            }
        }
        if gap {
            // A gap strictly inside the observed history before the current step, so that the track
            // keeps its start, its current state and its future.
            let observed: Vec<usize> = (0..CURRENT_STEP)
                .filter(|&t| agent.history[t].observed)
                .collect();
            if observed.len() > 4 {
                let len = rng.random_range(1..=faults.max_gap).min(observed.len() - 2);
                let start = observed[rng.random_range(1..observed.len() - len)];
                for s in agent.history[start..(start + len).min(CURRENT_STEP)].iter_mut() {
                    *s = State::default();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::synth::{generate, SynthConfig};
    use crate::scene::Limits;

    /// Share of moving states (> 1 m/s) whose heading is more than 45° off the velocity direction.
    fn off_heading_share(scenes: &[Scene]) -> f64 {
        let (mut off, mut moving) = (0usize, 0usize);
        for s in scenes
            .iter()
            .flat_map(|s| &s.agents)
            .flat_map(|a| a.history.iter().chain(a.future.iter().flatten()))
            .filter(|s| s.observed && s.vx.hypot(s.vy) > 1.0)
        {
            moving += 1;
            off += usize::from(
                wrap_angle(s.vy.atan2(s.vx) - s.heading).abs() > std::f64::consts::FRAC_PI_4,
            );
        }
        off as f64 / moving.max(1) as f64
    }

    #[test]
    fn faults_make_headings_disagree_with_motion_and_keep_scenes_valid() {
        let clean: Vec<Scene> = (0..100)
            .map(|s| generate(300 + s, &SynthConfig::default()))
            .collect();
        let faults = TrackerFaults {
            gap: 0.2,
            ..TrackerFaults::default()
        };
        let mut faulty = clean.clone();
        for (i, s) in faulty.iter_mut().enumerate() {
            apply(s, 300 + i as u64, &faults);
            s.validate(&Limits::default()).unwrap();
        }
        let (before, after) = (off_heading_share(&clean), off_heading_share(&faulty));
        assert!(before < 0.01, "the clean world: {before}");
        assert!((0.02..0.10).contains(&after), "with faults: {after}");
        let mut zeroed = 0;
        let mut gaps = 0;
        for (c, f) in clean.iter().zip(&faulty) {
            assert_eq!(c.agents.len(), f.agents.len());
            for (ca, fa) in c.agents.iter().zip(&f.agents) {
                // Positions and the future's observed flags are never touched; the AV never.
                let pos = |a: &crate::scene::Agent| -> Vec<(f64, f64)> {
                    a.future.iter().flatten().map(|s| (s.x, s.y)).collect()
                };
                assert_eq!(pos(ca), pos(fa));
                if ca.id == "AV" {
                    assert_eq!(ca, fa);
                }
                let (cc, fc) = (ca.history[CURRENT_STEP], fa.history[CURRENT_STEP]);
                assert_eq!((cc.x, cc.y, cc.observed), (fc.x, fc.y, fc.observed));
                let observed =
                    |a: &crate::scene::Agent| a.history.iter().filter(|s| s.observed).count();
                if observed(fa) < observed(ca) {
                    gaps += 1;
                    assert!(
                        fa.category != AgentCategory::Focal && fa.category != AgentCategory::Scored
                    );
                }
                let moving_steps: Vec<&State> = fa.history.iter().filter(|s| s.observed).collect();
                if moving_steps.len() > 5 && moving_steps.iter().all(|s| s.heading == 0.0) {
                    zeroed += 1;
                }
            }
        }
        assert!(
            zeroed > 0 && gaps > 0,
            "zero-heading tracks {zeroed}, tracks with gaps {gaps}"
        );
        // Same seed, same faults.
        let mut again = clean[0].clone();
        apply(&mut again, 300, &faults);
        assert_eq!(again, faulty[0]);
    }

    #[test]
    fn scaling_multiplies_the_shares_and_keeps_the_heading_shares_a_distribution() {
        let base = TrackerFaults::default();
        let two = base.scaled(2.0);
        assert_eq!(two.zero_heading, 2.0 * base.zero_heading);
        assert_eq!(two.focal_heading_fault, 2.0 * base.focal_heading_fault);
        assert_eq!(two.heading_sigma, base.heading_sigma);
        let all = base.scaled(1e6);
        let sum = all.zero_heading + all.stale_heading + all.flipped_heading + all.noisy_heading;
        assert!((sum - 1.0).abs() < 1e-9, "{sum}");
        assert_eq!(all.focal_heading_fault, 1.0);
        assert_eq!(base.scaled(0.0).zero_heading, 0.0);
    }
}
