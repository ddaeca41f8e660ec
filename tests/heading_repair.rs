//! The fixture `01844147`, whose focal vehicle reports heading ≈ 0 (east) for its whole track while it
//! drives south and turns west (docs/MODEL.md §1.3). A model that trusts the heading forecasts it
//! driving east (the synthetic-only model: focal minFDE6 62 m). The shipped model repairs the heading
//! from the motion; this scene is in the real validation split (MODEL_CARD.md), never trained on.

use std::f64::consts::{FRAC_PI_2, PI};
use std::path::Path;

use lanet::eval::evaluate::{evaluate, load_model, model_forecasts, Method, Scope};
use lanet::model::Config;
use lanet::scene::{av2, Scene, CURRENT_STEP};

const SCENE: &str = "tests/data/av2/scenarios/01844147-17ff-4335-8186-c10c2b989260";

/// The shipped model's focal minFDE6 must stay below this (the synthetic-only model: 62.0 m; the
/// model before the heading repair: 38.7 m; constant velocity: 28.7 m).
const BOUND_M: f64 = 32.0;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn angle_between(a: f64, b: f64) -> f64 {
    ((a - b + PI).rem_euclid(2.0 * PI) - PI).abs()
}

/// The directions from the focal agent's current position to each mode's endpoint.
fn mode_directions(model: &lanet::model::LaNet, scene: &Scene) -> Vec<f64> {
    let focal = scene.focal().unwrap();
    let now = focal.history[CURRENT_STEP];
    let (forecasts, _) = model_forecasts(model, scene).unwrap();
    let f = &forecasts[&focal.id];
    f.modes
        .iter()
        .map(|mode| {
            let end = mode.positions.last().unwrap();
            (end[1] - now.y).atan2(end[0] - now.x)
        })
        .collect()
}

#[test]
fn a_wrong_heading_is_repaired_from_the_motion() {
    let scene = av2::read_scenario_dir(&root().join(SCENE)).unwrap();
    let focal = scene.focal().unwrap();
    let now = focal.history[CURRENT_STEP];
    let motion = now.vy.atan2(now.vx);
    // The premise: heading and motion disagree by more than 90° at the current step.
    assert!(angle_between(motion, now.heading) > FRAC_PI_2);

    let dir = root().join("models/lanet-small");
    let model = load_model(&dir, None).unwrap();
    assert!(model.config().heading_repair.is_some());
    // Every mode goes the way the vehicle moves, none along its reported heading.
    for d in mode_directions(&model, &scene) {
        assert!(
            angle_between(d, motion) < PI / 3.0,
            "mode at {d:.2} rad, motion {motion:.2}"
        );
        assert!(
            angle_between(d, now.heading) > FRAC_PI_2,
            "mode at {d:.2} rad"
        );
    }
    let report = evaluate(Some(&model), std::slice::from_ref(&scene)).unwrap();
    let r = report.row(Method::Model, Scope::Focal).unwrap();
    assert_eq!(r.k6.agents, 1);
    assert!(
        r.k6.min_fde < BOUND_M,
        "focal minFDE6 {:.2} m",
        r.k6.min_fde
    );

    // The same weights trusting the reported heading: the modes turn towards it — the repair, not
    // the weights alone, is what sends them the right way.
    let tmp = tempfile::tempdir().unwrap();
    for file in ["config.json", "model.safetensors"] {
        std::fs::copy(dir.join(file), tmp.path().join(file)).unwrap();
    }
    let mut cfg = Config::load(&dir.join("config.json")).unwrap();
    cfg.heading_repair = None;
    cfg.save(&tmp.path().join("config.json")).unwrap();
    let trusting = load_model(tmp.path(), None).unwrap();
    let mean_off = |dirs: Vec<f64>| {
        dirs.iter().map(|&d| angle_between(d, motion)).sum::<f64>() / dirs.len() as f64
    };
    let repaired = mean_off(mode_directions(&model, &scene));
    let trusted = mean_off(mode_directions(&trusting, &scene));
    assert!(
        trusted > repaired + 0.2,
        "modes off the motion: {trusted:.2} rad trusting the heading, {repaired:.2} repaired"
    );
}
