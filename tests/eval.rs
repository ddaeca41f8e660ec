//! Evaluation: the model and both baselines are scored by the same code on the same agents, the AV2
//! challenge submission file round-trips (and loads with the official `av2` package when it is
//! installed).

use std::path::{Path, PathBuf};

use candle_nn::VarMap;
use lanet::eval::evaluate::{evaluate, evaluate_batched, Method, Scope};
use lanet::eval::submission::{self, Prediction};
use lanet::forecast::{Forecast, Mode};
use lanet::model::{weights, Config};
use lanet::scene::{av2, Scene, FUTURE_STEPS};

fn fixtures() -> Vec<Scene> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/av2");
    av2::Dataset::open(&root, "scenarios")
        .unwrap()
        .iter()
        .map(|s| s.unwrap())
        .collect()
}

fn micro_model() -> Config {
    Config {
        hidden_dim: 16,
        num_heads: 2,
        head_dim: 8,
        num_freq_bands: 4,
        num_agent_layers: 1,
        num_dec_layers: 1,
        pl2pl_radius: 30.0,
        pl2a_radius: 20.0,
        a2a_radius: 20.0,
        max_neighbors: 16,
        pt2pt: Some(lanet::model::Pt2ptConfig { k: 3 }),
        ..Config::small()
    }
}

/// Scenes batched four to a forward (the serving path: collate, forward, split per scene) score as
/// one scene per forward: the same agents, the same metrics up to float rounding, the same CAIP share.
#[test]
fn metrics_at_batch_four_equal_metrics_at_batch_one() {
    // 7 fixtures and 2 synthetic scenes: batches of 4, 4 and 1.
    let mut scenes = fixtures();
    scenes.extend(lanet::scene::synth::generate_batch(
        2_000_000_000,
        2,
        &lanet::scene::synth::SynthConfig::default(),
    ));
    let varmap = VarMap::new();
    weights::init(&micro_model(), &varmap, &candle_core::Device::Cpu, 1).unwrap();
    let model = weights::detached(&micro_model(), &varmap, &candle_core::Device::Cpu).unwrap();
    let run = |batch| {
        let mut seen = Vec::new();
        let report = evaluate_batched(
            Some(&model),
            scenes.iter().cloned().map(Ok),
            batch,
            |scene, forecasts| {
                seen.push((scene.scenario_id.clone(), forecasts.len()));
                Ok(())
            },
        )
        .unwrap();
        (report, seen)
    };
    let (one, seen_one) = run(1);
    let (four, seen_four) = run(4);
    assert_eq!(seen_one, seen_four, "scenes or forecast counts differ");
    assert_eq!(one.scenes, scenes.len());
    assert_eq!(one.scenes, four.scenes);
    assert_eq!(one.model_fallbacks, four.model_fallbacks);
    assert_eq!(one.rows.len(), four.rows.len());
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * (1.0 + a.abs());
    for (a, b) in one.rows.iter().zip(&four.rows) {
        assert_eq!((a.method, a.scope), (b.method, b.scope));
        for (x, y) in [(&a.k6, &b.k6), (&a.k1, &b.k1)] {
            assert_eq!((x.k, x.agents), (y.k, y.agents));
            for (u, v) in [
                (x.min_ade, y.min_ade),
                (x.min_fde, y.min_fde),
                (x.miss_rate, y.miss_rate),
                (x.brier_min_fde, y.brier_min_fde),
                (x.mean_p_best, y.mean_p_best),
                (x.top_is_best, y.top_is_best),
            ] {
                assert!(close(u, v), "{:?} {:?}: {x:?} vs {y:?}", a.method, a.scope);
            }
        }
    }
    match (one.caip_kept_fraction, four.caip_kept_fraction) {
        (Some(a), Some(b)) => assert!(close(a, b), "CAIP kept {a} vs {b}"),
        (a, b) => assert_eq!(a, b),
    }
    assert!(one.row(Method::Model, Scope::Scored).unwrap().k6.agents > 0);
    assert!(
        evaluate_batched(Some(&model), scenes.iter().cloned().map(Ok), 0, |_, _| Ok(
            ()
        ))
        .is_err()
    );
}

#[test]
fn every_method_is_scored_on_the_same_agents() {
    let scenes = fixtures();
    let model =
        weights::init(&micro_model(), &VarMap::new(), &candle_core::Device::Cpu, 1).unwrap();
    let report = evaluate(Some(&model), &scenes).unwrap();
    assert_eq!(report.scenes, scenes.len());
    let focal_with_future = scenes
        .iter()
        .filter(|s| s.focal().is_some_and(|f| f.future.is_some()))
        .count();
    for scope in [Scope::Focal, Scope::Scored] {
        let n: Vec<usize> = [
            Method::Model,
            Method::ConstantVelocity,
            Method::LaneFollowing,
        ]
        .iter()
        .map(|&m| report.row(m, scope).unwrap().k6.agents)
        .collect();
        assert!(n.iter().all(|&x| x == n[0] && x > 0), "{scope:?}: {n:?}");
        if scope == Scope::Focal {
            assert_eq!(n[0], focal_with_future);
        }
    }
    // Constant velocity has one mode: its K = 6 and K = 1 numbers coincide; brier adds nothing.
    let cv = report.row(Method::ConstantVelocity, Scope::Scored).unwrap();
    assert_eq!(cv.k6.min_fde, cv.k1.min_fde);
    assert_eq!(cv.k6.brier_min_fde, cv.k6.min_fde);
    // K = 6 can only be better than K = 1 for the multi-modal forecasters.
    for m in [Method::Model, Method::LaneFollowing] {
        let r = report.row(m, Scope::Scored).unwrap();
        assert!(r.k6.min_fde <= r.k1.min_fde + 1e-9, "{m:?}");
    }
    assert_eq!(report.model_fallbacks, 0);
    assert!(report
        .caip_kept_fraction
        .is_some_and(|k| (0.0..=1.0).contains(&k)));
    // A model in training mode is refused (CAIP would not prune, dropout would be on).
    let mut training = model.clone();
    training.set_mode(lanet::model::Mode::Training);
    assert!(evaluate(Some(&training), &scenes).is_err());
}

fn predictions() -> Vec<Prediction> {
    let traj = |a: f64| {
        (0..FUTURE_STEPS)
            .map(|t| [a + t as f64 * 0.5, -a * t as f64])
            .collect::<Vec<_>>()
    };
    vec![
        Prediction {
            scenario_id: "scene-a".into(),
            track_id: "17".into(),
            forecast: Forecast {
                agent_id: "17".into(),
                modes: [0.3, 0.25, 0.2, 0.1, 0.1, 0.05]
                    .into_iter()
                    .enumerate()
                    .map(|(k, p)| Mode::new(p, traj(k as f64)))
                    .collect(),
            },
        },
        Prediction {
            scenario_id: "scene-b".into(),
            track_id: "AV".into(),
            // Unnormalised: written renormalised.
            forecast: Forecast {
                agent_id: "AV".into(),
                modes: vec![Mode::new(3.0, traj(9.0)), Mode::new(1.0, traj(-3.0))],
            },
        },
    ]
}

fn write_submission(dir: &Path) -> PathBuf {
    let path = dir.join("submission.parquet");
    submission::write(&path, &predictions()).unwrap();
    path
}

#[test]
fn submission_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_submission(dir.path());
    let back = submission::read(&path).unwrap();
    let mut want = predictions();
    want[1].forecast.modes[0].probability = 0.75;
    want[1].forecast.modes[1].probability = 0.25;
    assert_eq!(back, want);
    // Bad forecasts are refused with the scenario named.
    let mut bad = predictions();
    bad[0].forecast.modes[2].positions.pop();
    let err = submission::write(&dir.path().join("bad.parquet"), &bad)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("scene-a") && err.contains("steps"), "{err}");
    let mut bad = predictions();
    for m in &mut bad[1].forecast.modes {
        m.probability = 0.0;
    }
    assert!(submission::write(&dir.path().join("bad.parquet"), &bad).is_err());
}

/// The official loader (`av2` 0.3: `ChallengeSubmission.from_parquet`) reads our file to the same
/// predictions. The Python is `LANET_PYTHON` (default `python3`). Skipped, with a note, on a
/// machine without the `av2` package, unless `LANET_REQUIRE_AV2=1` (CI sets it): then that fails.
#[test]
fn submission_loads_with_the_official_av2_package() {
    let python = std::env::var("LANET_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let probe = std::process::Command::new(&python)
        .args([
            "-c",
            "import av2.datasets.motion_forecasting.eval.submission",
        ])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        assert!(
            std::env::var("LANET_REQUIRE_AV2").as_deref() != Ok("1"),
            "LANET_REQUIRE_AV2=1, but {python} cannot import the av2 package"
        );
        eprintln!("note: {python} with the av2 package is not installed; skipping the official-loader check");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = write_submission(dir.path());
    let script = r#"
import sys, numpy as np
from av2.datasets.motion_forecasting.eval import submission as s
load = getattr(s.ChallengeSubmission, "from_parquets", None) or s.ChallengeSubmission.from_parquet
sub = load(sys.argv[1]) if load.__name__ == "from_parquet" else load([sys.argv[1]])
a_prob, a_tracks = sub.predictions["scene-a"]
b_prob, b_tracks = sub.predictions["scene-b"]
assert set(a_tracks) == {"17"} and set(b_tracks) == {"AV"}
assert a_tracks["17"].shape == (6, 60, 2) and b_tracks["AV"].shape == (2, 60, 2)
# The loader sorts rows by descending probability.
assert np.allclose(a_prob, [0.3, 0.25, 0.2, 0.1, 0.1, 0.05]) and np.allclose(b_prob, [0.75, 0.25])
k = 1
assert np.allclose(a_tracks["17"][1][:, 0], k + np.arange(60) * 0.5)
assert np.allclose(a_tracks["17"][1][:, 1], -k * np.arange(60))
assert np.allclose(b_tracks["AV"][0][:, 0], 9 + np.arange(60) * 0.5)
print("ok")
"#;
    let out = std::process::Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "ok");
}

#[test]
fn caip_threshold_override_sets_what_is_pruned() {
    let dir = tempfile::tempdir().unwrap();
    let vm = VarMap::new();
    weights::init(&micro_model(), &vm, &candle_core::Device::Cpu, 3).unwrap();
    vm.save(dir.path().join("model.safetensors")).unwrap();
    micro_model().save(&dir.path().join("config.json")).unwrap();
    let scenes: Vec<Scene> = fixtures().into_iter().take(2).collect();
    let kept = |theta: Option<f32>| {
        let m = lanet::eval::evaluate::load_model(dir.path(), theta).unwrap();
        evaluate(Some(&m), &scenes)
            .unwrap()
            .caip_kept_fraction
            .unwrap()
    };
    // Scores lie in (0, 1): θ above every score keeps every edge, θ below every score none.
    assert_eq!(kept(Some(2.0)), 1.0);
    assert_eq!(kept(Some(-1.0)), 0.0);
    let learned = kept(None);
    assert!((0.0..=1.0).contains(&learned));
}

/// The shipped model loads and reproduces the check values printed in MODEL_CARD.md (the block between
/// `<!-- check:begin -->` and `<!-- check:end -->`), so the card cannot drift from the weights.
/// Tolerance: 0.01 m on minADE/minFDE/brier-minFDE (f32 compute, any CPU), and one agent's worth on
/// the miss rate (an endpoint within float noise of the 2 m threshold may flip).
#[test]
fn shipped_model_matches_its_model_card() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let card = std::fs::read_to_string(root.join("MODEL_CARD.md")).unwrap();
    let block = card
        .split("<!-- check:begin -->")
        .nth(1)
        .expect("MODEL_CARD.md has no check block");
    let block = block.split("<!-- check:end -->").next().unwrap();
    let json = block
        .trim()
        .trim_start_matches("```json")
        .trim_end_matches("```")
        .trim();
    let want: serde_json::Value = serde_json::from_str(json).unwrap();
    let model = lanet::eval::evaluate::load_model(&root.join("models/lanet-small"), None).unwrap();
    let seed = want["synthetic_seed"].as_u64().unwrap();
    let n = want["scenes"].as_u64().unwrap() as usize;
    let scenes = lanet::train::data::synthetic_set(seed, n);
    let report = evaluate(Some(&model), &scenes).unwrap();
    for (scope, key) in [(Scope::Focal, "focal"), (Scope::Scored, "scored")] {
        let r = report.row(Method::Model, scope).unwrap();
        let w = &want[key];
        let agents = w["agents"].as_u64().unwrap() as usize;
        assert_eq!(r.k6.agents, agents, "{key}: agent count");
        for (got, name) in [
            (r.k6.min_ade, "min_ade"),
            (r.k6.min_fde, "min_fde"),
            (r.k6.brier_min_fde, "brier_min_fde"),
            (r.k1.min_fde, "min_fde_k1"),
        ] {
            let exp = w[name].as_f64().unwrap();
            assert!(
                (got - exp).abs() <= 0.01,
                "{key} {name}: measured {got:.4}, card {exp:.4}"
            );
        }
        let exp = w["miss_rate"].as_f64().unwrap();
        assert!(
            (r.k6.miss_rate - exp).abs() <= 1.0 / agents as f64 + 1e-4,
            "{key} MR6: {} vs {exp}",
            r.k6.miss_rate
        );
    }
}
