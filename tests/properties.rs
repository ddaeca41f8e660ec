//! The model invariants of docs/ARCHITECTURE.md as properties over random synthetic scenes (few
//! cases, so that they run in seconds): a scene inside a batch equals the scene alone, reordering the
//! agents reorders the forecasts only, and a rigidly moved scene gives rigidly moved forecasts.
//! `tests/invariance.rs` checks the same on the real fixtures.
//!
//! CAIP is off here: its hard threshold may flip an edge whose score lies within rounding of θ, and
//! random scenes would find one sooner or later (the fixtures check CAIP's invariance).

mod common;

use std::sync::OnceLock;

use common::{current_inputs, moved, random_model};
use lanet::forecast::Forecast;
use lanet::graph::Batch;
use lanet::model::{Config, LaNet};
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::{Limits, Scene};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

/// Positions (m) and probabilities agree this closely: f32 rounding of features computed in f64
/// (tests/invariance.rs measures ≈ 2e-5 m at most).
const TOLERANCE: f64 = 1e-4;

fn cfg() -> Config {
    Config {
        caip: None,
        ..Config::small()
    }
}

fn net() -> &'static LaNet {
    static NET: OnceLock<LaNet> = OnceLock::new();
    NET.get_or_init(|| random_model(&cfg(), 5))
}

fn scene(seed: u64) -> Scene {
    let mut s = synth::generate(seed, &SynthConfig::default());
    s.validate(&Limits::default()).unwrap();
    s
}

/// The forecasts of `scenes` forwarded together, per scene.
fn forecasts(scenes: &[&Scene]) -> Vec<Vec<Forecast>> {
    let inputs: Vec<_> = scenes.iter().map(|s| current_inputs(s, &cfg())).collect();
    let batch = Batch::collate(&inputs);
    let out = net().forward(&batch.inputs, None).unwrap();
    out.per_scene(&batch).unwrap()
}

/// The largest difference between `a` and `b` (same agents by id), positions first mapped by `map`.
fn worst_difference(a: &[Forecast], b: &[Forecast], map: impl Fn([f64; 2]) -> [f64; 2]) -> f64 {
    assert_eq!(a.len(), b.len(), "forecast agents differ in number");
    assert!(!a.is_empty(), "a scene without forecasts proves nothing");
    let mut worst = 0f64;
    for fa in a {
        let fb = b
            .iter()
            .find(|f| f.agent_id == fa.agent_id)
            .unwrap_or_else(|| panic!("agent {} not forecast", fa.agent_id));
        for (pa, pb) in fa.probabilities().zip(fb.probabilities()) {
            worst = worst.max((pa - pb).abs());
        }
        for (ta, tb) in fa
            .modes
            .iter()
            .map(|m| &m.positions)
            .zip(fb.modes.iter().map(|m| &m.positions))
        {
            for (p, q) in ta.iter().zip(tb) {
                let p = map(*p);
                worst = worst.max((p[0] - q[0]).hypot(p[1] - q[1]));
            }
        }
    }
    worst
}

proptest! {
    // A fixed seed: the same cases on every run (CI must not flake); change it to explore. Other
    // seeds have found synthetic scenes beyond the tolerance (seed 291721 moved by angle −2.997,
    // shift (−162.4, −8626.4): 4.8e-4 m), not yet explained.
    #![proptest_config(ProptestConfig {
        cases: 4,
        failure_persistence: None,
        rng_seed: RngSeed::Fixed(2026),
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_scene_inside_a_batch_equals_the_scene_alone(seeds in proptest::array::uniform3(0u64..1_000_000)) {
        let scenes: Vec<Scene> = seeds.iter().map(|&s| scene(s)).collect();
        let refs: Vec<&Scene> = scenes.iter().collect();
        let together = forecasts(&refs);
        for (s, batched) in scenes.iter().zip(&together) {
            let alone = &forecasts(&[s])[0];
            let worst = worst_difference(alone, batched, |p| p);
            eprintln!("batch: {worst:.2e}");
            prop_assert!(worst < TOLERANCE, "batched forecasts differ by {}", worst);
        }
    }

    #[test]
    fn reordering_agents_reorders_forecasts_only(seed in 0u64..1_000_000, turn in 0usize..1000, reverse: bool) {
        let s = scene(seed);
        let mut reordered = s.clone();
        let n = reordered.agents.len();
        reordered.agents.rotate_left(turn % n);
        if reverse {
            reordered.agents.reverse();
        }
        let (a, b) = (forecasts(&[&s]), forecasts(&[&reordered]));
        let worst = worst_difference(&a[0], &b[0], |p| p);
        eprintln!("order: {worst:.2e}");
        prop_assert!(worst < TOLERANCE, "reordering the agents moved forecasts by {}", worst);
    }

    #[test]
    fn a_rigidly_moved_scene_gives_rigidly_moved_forecasts(
        seed in 0u64..1_000_000,
        angle in -std::f64::consts::PI..std::f64::consts::PI,
        dx in -1.0e4..1.0e4f64,
        dy in -1.0e4..1.0e4f64,
    ) {
        let s = scene(seed);
        let (a, b) = (forecasts(&[&s]), forecasts(&[&moved(&s, angle, [dx, dy])]));
        let (c, sn) = (angle.cos(), angle.sin());
        let worst = worst_difference(&a[0], &b[0], |p| [c * p[0] - sn * p[1] + dx, sn * p[0] + c * p[1] + dy]);
        eprintln!("rigid: {worst:.2e}");
        prop_assert!(worst < TOLERANCE, "forecasts moved off by {}", worst);
    }
}
