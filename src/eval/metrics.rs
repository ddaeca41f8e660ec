//! Argoverse 2 motion-forecasting metrics, as AV2 defines them (MODEL.md §7, av2-api
//! `datasets/motion_forecasting/eval/metrics.py`): the best of the K modes is chosen by **endpoint**
//! error, minADE is the ADE of that endpoint-best mode (not the smallest ADE over modes), a miss is an
//! endpoint error above 2 m, and brier-minFDE adds (1 − p)² of the endpoint-best mode.
//!
//! Missing future steps (tracks that leave the scene) are handled as in QCNet: the endpoint is the last
//! valid step, ADE averages over valid steps only, and an agent with no valid future step is skipped.

use serde::{Deserialize, Serialize};

use crate::forecast::Forecast;
use crate::scene::FUTURE_STEPS;

/// The displacement beyond which an endpoint counts as a miss (AV2: 2 m).
pub const MISS_THRESHOLD_M: f64 = 2.0;

/// One agent's ground truth: [`FUTURE_STEPS`] positions, each with a validity flag.
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    pub positions: Vec<[f64; 2]>,
    pub valid: Vec<bool>,
}

/// The metrics of one agent for one K.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentMetrics {
    pub ade: f64,
    pub fde: f64,
    pub missed: bool,
    pub brier_fde: f64,
    /// The probability of the endpoint-best mode (renormalised over the top k).
    pub p_best: f64,
    /// Whether the most probable mode is the endpoint-best one (how well the probabilities rank).
    pub top_is_best: bool,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Metrics of the top-`k` modes by probability (renormalised over those k), or `None` when the agent
/// has no valid future step. Ties (equal probability, equal endpoint error) go to the lower mode index,
/// as `numpy.argsort` / `argmin` do in the reference. `k` larger than the number of modes uses them all.
pub fn agent_metrics(forecast: &Forecast, truth: &Truth, k: usize) -> Option<AgentMetrics> {
    let t_last = truth.valid.iter().rposition(|&v| v)?;
    let mut order: Vec<usize> = (0..forecast.modes.len()).collect();
    // Stable sort: equal probabilities keep mode order.
    order.sort_by(|&a, &b| {
        forecast.modes[b]
            .probability
            .total_cmp(&forecast.modes[a].probability)
    });
    order.truncate(k.max(1));
    // The endpoint-best search runs in mode order, so a tie goes to the lower mode index as with
    // av2's `np.argmin` over the forecast array.
    order.sort_unstable();
    let total: f64 = order.iter().map(|&m| forecast.modes[m].probability).sum();

    let mut best: Option<(usize, f64)> = None;
    for &m in &order {
        let fde = dist(forecast.modes[m].positions[t_last], truth.positions[t_last]);
        // Strictly smaller: a tie keeps the mode that comes first.
        if best.is_none_or(|(_, b)| fde < b) {
            best = Some((m, fde));
        }
    }
    let (m, fde) = best?;
    let (sum, n) =
        truth
            .valid
            .iter()
            .enumerate()
            .filter(|(_, &v)| v)
            .fold((0.0, 0usize), |(s, n), (t, _)| {
                (
                    s + dist(forecast.modes[m].positions[t], truth.positions[t]),
                    n + 1,
                )
            });
    let p = if total > 0.0 {
        forecast.modes[m].probability / total
    } else {
        // All-zero probabilities carry no information: treat the modes as equally likely.
        1.0 / order.len() as f64
    };
    // The first of the most probable modes, as the K = 1 selection takes it.
    let top = order.iter().copied().fold(order[0], |t, m| {
        if forecast.modes[m].probability > forecast.modes[t].probability {
            m
        } else {
            t
        }
    });
    Some(AgentMetrics {
        ade: sum / n as f64,
        fde,
        missed: fde > MISS_THRESHOLD_M,
        brier_fde: fde + (1.0 - p).powi(2),
        p_best: p,
        top_is_best: top == m,
    })
}

/// Means over agents of each metric for one K.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub k: usize,
    /// Agents that had at least one valid future step.
    pub agents: usize,
    pub min_ade: f64,
    pub min_fde: f64,
    pub miss_rate: f64,
    pub brier_min_fde: f64,
    /// Mean probability of the endpoint-best mode: with calibrated probabilities it matches
    /// `top_is_best` when the top mode is usually the best one.
    #[serde(default)]
    pub mean_p_best: f64,
    /// Share of agents whose most probable mode is the endpoint-best of the k.
    #[serde(default)]
    pub top_is_best: f64,
}

/// Accumulates [`AgentMetrics`] over agents and scenes.
#[derive(Clone, Debug)]
pub struct Accumulator {
    k: usize,
    agents: usize,
    ade: f64,
    fde: f64,
    missed: usize,
    brier_fde: f64,
    p_best: f64,
    top_is_best: usize,
}

impl Accumulator {
    pub fn new(k: usize) -> Self {
        Accumulator {
            k,
            agents: 0,
            ade: 0.0,
            fde: 0.0,
            missed: 0,
            brier_fde: 0.0,
            p_best: 0.0,
            top_is_best: 0,
        }
    }

    /// Adds one agent; agents without a valid future step are skipped.
    pub fn add(&mut self, forecast: &Forecast, truth: &Truth) {
        if let Some(m) = agent_metrics(forecast, truth, self.k) {
            self.agents += 1;
            self.ade += m.ade;
            self.fde += m.fde;
            self.missed += usize::from(m.missed);
            self.brier_fde += m.brier_fde;
            self.p_best += m.p_best;
            self.top_is_best += usize::from(m.top_is_best);
        }
    }

    pub fn summary(&self) -> Summary {
        let n = self.agents.max(1) as f64;
        Summary {
            k: self.k,
            agents: self.agents,
            min_ade: self.ade / n,
            min_fde: self.fde / n,
            miss_rate: self.missed as f64 / n,
            brier_min_fde: self.brier_fde / n,
            mean_p_best: self.p_best / n,
            top_is_best: self.top_is_best as f64 / n,
        }
    }
}

impl Truth {
    /// The ground truth of an agent from its future states, or `None` when it has none.
    pub fn of(agent: &crate::scene::Agent) -> Option<Truth> {
        let future = agent.future.as_ref()?;
        debug_assert_eq!(future.len(), FUTURE_STEPS);
        Some(Truth {
            positions: future.iter().map(|s| [s.x, s.y]).collect(),
            valid: future.iter().map(|s| s.observed).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::forecast::Mode;

    /// A straight trajectory along x at `speed` m/step, offset by `dy`.
    fn line(speed: f64, dy: f64) -> Vec<[f64; 2]> {
        (1..=FUTURE_STEPS).map(|t| [speed * t as f64, dy]).collect()
    }

    fn truth() -> Truth {
        Truth {
            positions: line(1.0, 0.0),
            valid: vec![true; FUTURE_STEPS],
        }
    }

    #[test]
    fn hand_computed_values() {
        // Mode 0: 3 m to the side all along (ADE 3, FDE 3). Mode 1: right lateral, but 10 % too fast:
        // error at step t (1-based) is 0.1 t, so FDE = 6.0 and ADE = 0.1 · 30.5 = 3.05.
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![
                Mode::new(0.25, line(1.0, 3.0)),
                Mode::new(0.75, line(1.1, 0.0)),
            ],
        };
        let m = agent_metrics(&f, &truth(), 6).unwrap();
        // Endpoint-best is mode 0 (FDE 3 < 6) although its probability is lower.
        assert!((m.fde - 3.0).abs() < 1e-12);
        assert!((m.ade - 3.0).abs() < 1e-12);
        assert!(m.missed);
        assert!((m.brier_fde - (3.0 + 0.75f64.powi(2))).abs() < 1e-12);

        // K = 1 keeps the most probable mode (mode 1) and renormalises its probability to 1.
        let m1 = agent_metrics(&f, &truth(), 1).unwrap();
        assert!((m1.fde - 6.0).abs() < 1e-9);
        assert!((m1.ade - 3.05).abs() < 1e-9);
        assert!((m1.brier_fde - m1.fde).abs() < 1e-12);
    }

    #[test]
    fn min_ade_is_the_ade_of_the_endpoint_best_mode() {
        // Mode 0 is perfect until the last step, then 2.5 m off: best ADE, worse FDE.
        // Mode 1 is 1 m off everywhere: FDE 1, ADE 1. AV2 reports mode 1's ADE (1.0), not mode 0's.
        let mut m0 = line(1.0, 0.0);
        m0[FUTURE_STEPS - 1][1] = 2.5;
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![Mode::new(0.5, m0), Mode::new(0.5, line(1.0, 1.0))],
        };
        let m = agent_metrics(&f, &truth(), 6).unwrap();
        assert!((m.fde - 1.0).abs() < 1e-12);
        assert!((m.ade - 1.0).abs() < 1e-12);
        assert!(!m.missed);
    }

    #[test]
    fn ties_go_to_the_first_mode() {
        // Same endpoint error, different probabilities: the first mode is chosen, so the brier term
        // uses its probability (0.2), not the second's (0.8).
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![
                Mode::new(0.2, line(1.0, 1.0)),
                Mode::new(0.8, line(1.0, -1.0)),
            ],
        };
        let m = agent_metrics(&f, &truth(), 6).unwrap();
        assert!((m.brier_fde - (1.0 + 0.8f64.powi(2))).abs() < 1e-12);
        // Equal probabilities and K = 1: the first mode is the top-1.
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![
                Mode::new(0.5, line(1.0, 5.0)),
                Mode::new(0.5, line(1.0, 0.0)),
            ],
        };
        assert!((agent_metrics(&f, &truth(), 1).unwrap().fde - 5.0).abs() < 1e-12);
    }

    #[test]
    fn missing_future_steps() {
        // Valid only for the first 20 steps: the endpoint is step 19 and ADE averages those 20 steps.
        let mut t = truth();
        for v in &mut t.valid[20..] {
            *v = false;
        }
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![Mode::new(1.0, line(1.1, 0.0))],
        };
        let m = agent_metrics(&f, &t, 6).unwrap();
        assert!((m.fde - 2.0).abs() < 1e-9);
        assert!((m.ade - 0.1 * 10.5).abs() < 1e-9);
        // 2.0 m is not a miss: the threshold is strict.
        assert!(!m.missed);
        // No valid step at all: skipped.
        t.valid.fill(false);
        assert!(agent_metrics(&f, &t, 6).is_none());
        let mut acc = Accumulator::new(6);
        acc.add(&f, &t);
        assert_eq!(acc.summary().agents, 0);
    }

    #[test]
    fn accumulator_averages_agents() {
        let mut acc = Accumulator::new(6);
        let exact = Forecast {
            agent_id: String::new(),
            modes: vec![Mode::new(1.0, line(1.0, 0.0))],
        };
        let off = Forecast {
            agent_id: String::new(),
            modes: vec![Mode::new(1.0, line(1.0, 4.0))],
        };
        acc.add(&exact, &truth());
        acc.add(&off, &truth());
        let s = acc.summary();
        assert_eq!(s.agents, 2);
        assert!((s.min_fde - 2.0).abs() < 1e-12);
        assert!((s.miss_rate - 0.5).abs() < 1e-12);
        assert_eq!((s.top_is_best, s.mean_p_best), (1.0, 1.0));
    }

    #[test]
    fn ranking_counts_whether_the_most_probable_mode_is_the_best() {
        // Mode 1 ends on the truth but mode 0 is the most probable: minFDE6 is 0, the ranking wrong.
        let f = Forecast {
            agent_id: String::new(),
            modes: vec![
                Mode::new(0.75, line(1.0, 3.0)),
                Mode::new(0.25, line(1.0, 0.0)),
            ],
        };
        let m = agent_metrics(&f, &truth(), 6).unwrap();
        assert_eq!((m.fde, m.top_is_best, m.p_best), (0.0, false, 0.25));
        let m = agent_metrics(&f, &truth(), 1).unwrap();
        assert!(m.top_is_best && m.p_best == 1.0 && m.fde > 2.9);
    }
}
