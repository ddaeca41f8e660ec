//! From true trajectories to AV2-like tracks: what the AV's tracker would report. Agents are seen only
//! within sensor range of the AV, most tracks are short fragments (occlusion, tracker id switches split
//! one object into several tracks), positions/headings/velocities carry temporally correlated noise,
//! and the categories follow AV2 (fragment / unscored / scored / focal). Tracks seen only in the
//! future are dropped, as readers of AV2 files drop them.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, LogNormal, Normal};

use super::geom::{wrap_angle, V2};
use super::traffic::Pose;
use crate::scene::{
    Agent, AgentCategory, AgentType, State, CURRENT_STEP, HISTORY_STEPS, TOTAL_STEPS,
};

/// What the track builder knows about one simulated agent.
pub struct Truth<'a> {
    pub agent_type: AgentType,
    pub track: &'a [Option<Pose>],
    pub role: Role,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Av,
    Focal,
    /// A candidate for a scored track (fully present, moving type).
    Other,
}

/// Noise levels of one agent: position σ (m), heading σ (rad), velocity σ (m/s).
fn noise_levels(ty: AgentType, moving: bool) -> (f64, f64, f64) {
    match ty {
        AgentType::Pedestrian => (0.06, if moving { 0.12 } else { 0.3 }, 0.1),
        AgentType::Vehicle | AgentType::Bus | AgentType::Motorcyclist => {
            (0.04, if moving { 0.015 } else { 0.03 }, 0.08)
        }
        AgentType::Cyclist => (0.05, 0.04, 0.1),
        _ => (0.04, 0.05, 0.03),
    }
}

/// AR(1) noise with stationary standard deviation `sigma`.
struct Ar1 {
    value: f64,
    sigma: f64,
}

const RHO: f64 = 0.85;

impl Ar1 {
    fn new(sigma: f64, rng: &mut ChaCha8Rng) -> Self {
        let n: f64 = Normal::new(0.0, 1.0).expect("unit normal").sample(rng);
        Ar1 {
            value: n * sigma,
            sigma,
        }
    }

    fn next(&mut self, rng: &mut ChaCha8Rng) -> f64 {
        let n: f64 = Normal::new(0.0, 1.0).expect("unit normal").sample(rng);
        self.value = RHO * self.value + (1.0 - RHO * RHO).sqrt() * self.sigma * n;
        self.value
    }
}

/// Observation windows `[start, end)` of one agent: one per track id it gets.
fn windows(visible: &[bool], full: bool, rng: &mut ChaCha8Rng) -> Vec<(usize, usize)> {
    // The longest visible run.
    let (mut best, mut start) = ((0, 0), None);
    for (k, &v) in visible.iter().chain(std::iter::once(&false)).enumerate() {
        match (v, start) {
            (true, None) => start = Some(k),
            (false, Some(s)) => {
                if k - s > best.1 - best.0 {
                    best = (s, k);
                }
                start = None;
            }
            _ => {}
        }
    }
    let run = best.1 - best.0;
    if run < 2 {
        return vec![];
    }
    if full {
        return vec![best];
    }
    let len_dist = LogNormal::new(28f64.ln(), 0.9).expect("valid lognormal");
    let len = |rng: &mut ChaCha8Rng| (len_dist.sample(rng).round() as usize).clamp(2, run);
    let l1 = len(rng);
    let s1 = best.0 + rng.random_range(0..=run - l1);
    let mut out = vec![(s1, s1 + l1)];
    // A tracker id switch: the same object comes back later under a new id.
    if rng.random_bool(0.3) && best.1 > s1 + l1 + 5 {
        let s2 = rng.random_range(s1 + l1 + 3..best.1 - 1);
        let l2 = len(rng).min(best.1 - s2);
        if l2 >= 2 {
            out.push((s2, s2 + l2));
        }
    }
    out
}

/// Builds the agents; `truths[i]` with role `Av` / `Focal` must be present at every step.
pub fn build(truths: &[Truth], rng: &mut ChaCha8Rng) -> Vec<Agent> {
    let Some(av) = truths.iter().find(|t| t.role == Role::Av) else {
        return vec![];
    };
    let av_pos: Vec<Option<V2>> = av.track.iter().map(|p| p.map(|p| p.p)).collect();
    let range = rng.random_range(55.0..90.0);
    let av_now = av_pos[CURRENT_STEP].unwrap_or_default();
    // Scored tracks: fully present moving agents near the AV, as AV2 scores the relevant ones.
    let mut candidates: Vec<usize> = truths
        .iter()
        .enumerate()
        .filter(|(_, t)| {
            t.role == Role::Other
                && matches!(
                    t.agent_type,
                    AgentType::Vehicle
                        | AgentType::Pedestrian
                        | AgentType::Cyclist
                        | AgentType::Bus
                )
                && t.track.iter().all(|p| p.is_some())
                && t.track[CURRENT_STEP].is_some_and(|p| (p.p - av_now).norm() < 40.0)
                && t.track.iter().flatten().any(|p| p.vel.norm() > 0.5)
        })
        .map(|(i, _)| i)
        .collect();
    let n_scored = rng.random_range(0..=4).min(candidates.len());
    let mut scored = vec![];
    for _ in 0..n_scored {
        scored.push(candidates.swap_remove(rng.random_range(0..candidates.len())));
    }

    let mut agents = vec![];
    let mut next_id: u64 = rng.random_range(10_000..80_000);
    for (i, t) in truths.iter().enumerate() {
        let forced = t.role != Role::Other || scored.contains(&i);
        let visible: Vec<bool> = (0..TOTAL_STEPS)
            .map(|k| {
                t.track[k]
                    .is_some_and(|p| forced || av_pos[k].is_some_and(|a| (p.p - a).norm() < range))
            })
            .collect();
        let full = forced || rng.random_bool(0.08);
        let moving = t.track.iter().flatten().any(|p| p.vel.norm() > 0.3);
        let (sp, sh, sv) = noise_levels(t.agent_type, moving);
        let scale = if t.role == Role::Av { 0.25 } else { 1.0 };
        for (a, b) in windows(&visible, full, rng) {
            let mut nx = Ar1::new(sp * scale, rng);
            let mut ny = Ar1::new(sp * scale, rng);
            let mut nh = Ar1::new(sh * scale, rng);
            let mut nvx = Ar1::new(sv * scale, rng);
            let mut nvy = Ar1::new(sv * scale, rng);
            let mut states = vec![State::default(); TOTAL_STEPS];
            for (slot, pose) in states[a..b].iter_mut().zip(&t.track[a..b]) {
                if let Some(p) = pose {
                    *slot = State {
                        x: p.p.x + nx.next(rng),
                        y: p.p.y + ny.next(rng),
                        heading: wrap_angle(p.heading + nh.next(rng)),
                        vx: p.vel.x + nvx.next(rng),
                        vy: p.vel.y + nvy.next(rng),
                        observed: true,
                    };
                }
            }
            // Tracks seen only in the future are not agents (QCNet's rule, and what `scene::av2`
            // reads back from a written file), so the in-memory scene matches its files.
            if !states[..HISTORY_STEPS].iter().any(|s| s.observed) {
                continue;
            }
            let observed = states.iter().filter(|s| s.observed).count();
            let category = match t.role {
                Role::Focal => AgentCategory::Focal,
                Role::Av => AgentCategory::Unscored,
                Role::Other if scored.contains(&i) => AgentCategory::Scored,
                // Long, current tracks are context; AV2 calls most others fragments.
                Role::Other if states[CURRENT_STEP].observed && observed >= 80 => {
                    AgentCategory::Unscored
                }
                Role::Other => AgentCategory::Fragment,
            };
            let id = if t.role == Role::Av {
                "AV".to_string()
            } else {
                next_id += rng.random_range(1..20);
                next_id.to_string()
            };
            let future = states.split_off(HISTORY_STEPS);
            agents.push(Agent {
                id,
                agent_type: t.agent_type,
                category,
                history: states,
                future: Some(future),
            });
        }
    }
    agents
}
