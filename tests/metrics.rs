//! lanet's AV2 metrics against the official av2 package on the same forecasts
//! (reference values made by tests/python/make_metric_reference.py).

use lanet::eval::{agent_metrics, Truth};
use lanet::forecast::{Forecast, Mode};
use serde::Deserialize;

#[derive(Deserialize)]
struct Reference {
    min_ade: f64,
    min_fde: f64,
    missed: bool,
    brier_min_fde: f64,
}

#[derive(Deserialize)]
struct Case {
    truth: Vec<[f64; 2]>,
    trajectories: Vec<Vec<[f64; 2]>>,
    probabilities: Vec<f64>,
    k6: Reference,
    k1: Reference,
}

#[derive(Deserialize)]
struct File {
    cases: Vec<Case>,
}

#[test]
fn metrics_match_the_official_av2_package() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/metrics/av2_reference.json"
    );
    let file: File = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(file.cases.len(), 60);
    let mut misses = 0;
    for (i, case) in file.cases.iter().enumerate() {
        let forecast = Forecast {
            agent_id: format!("case {i}"),
            modes: case
                .trajectories
                .iter()
                .zip(&case.probabilities)
                .map(|(t, &p)| Mode::new(p, t.clone()))
                .collect(),
        };
        let truth = Truth {
            positions: case.truth.clone(),
            valid: vec![true; case.truth.len()],
        };
        for (k, expected) in [(6, &case.k6), (1, &case.k1)] {
            let got = agent_metrics(&forecast, &truth, k).unwrap();
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
            assert!(
                close(got.ade, expected.min_ade),
                "case {i} K={k}: minADE {} vs {}",
                got.ade,
                expected.min_ade
            );
            assert!(
                close(got.fde, expected.min_fde),
                "case {i} K={k}: minFDE {} vs {}",
                got.fde,
                expected.min_fde
            );
            assert_eq!(got.missed, expected.missed, "case {i} K={k}: MR");
            assert!(
                close(got.brier_fde, expected.brier_min_fde),
                "case {i} K={k}: brier-minFDE {} vs {}",
                got.brier_fde,
                expected.brier_min_fde
            );
            misses += usize::from(got.missed);
        }
    }
    // The cases must exercise both sides of the 2 m threshold, or the MR check proves nothing.
    assert!(misses > 5 && misses < 115, "misses {misses}");
}
