//! DESIGN.md's model invariants on real scenes, through the whole path scene → graph → batch → model:
//! a rigidly moved scene gives rigidly moved forecasts, a scene inside a batch equals the scene alone,
//! and reordering the agents reorders the forecasts and changes nothing else.

mod common;

use std::path::PathBuf;

use candle_core::{IndexOp, Tensor};
use common::{current_inputs, moved, random_model};
use lanet::graph::{Batch, SceneInputs};
use lanet::model::{Config, LaNet};
use lanet::scene::{av2, Limits, Scene};

fn fixture(id: &str) -> Scene {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/av2/scenarios")
        .join(id);
    let mut scene = av2::read_scenario_dir(&dir).unwrap();
    scene.validate(&Limits::default()).unwrap();
    scene
}

fn model(cfg: &Config) -> LaNet {
    random_model(cfg, 11)
}

fn inputs(scene: &Scene, cfg: &Config) -> SceneInputs {
    current_inputs(scene, cfg)
}

/// Max distance (m) between the forecasts of `scene` moved rigidly by (`angle`, `shift`) and the
/// moved forecasts of `scene`, over every mode and step of every target, and the max change of a
/// mode probability.
fn rigid_motion_error(
    net: &LaNet,
    cfg: &Config,
    scene: &Scene,
    angle: f64,
    shift: [f64; 2],
) -> (f64, f64) {
    let forecast = |s: &Scene| {
        let x = inputs(s, cfg);
        net.forward(&x, None).unwrap().forecasts(&x).unwrap()
    };
    let (base, after) = (forecast(scene), forecast(&moved(scene, angle, shift)));
    assert_eq!(base.len(), after.len());
    assert!(!base.is_empty());
    let (c, s) = (angle.cos(), angle.sin());
    let (mut worst, mut worst_p) = (0f64, 0f64);
    for (a, b) in base.iter().zip(&after) {
        assert_eq!(a.agent_id, b.agent_id);
        for (pa, pb) in a.probabilities().zip(b.probabilities()) {
            worst_p = worst_p.max((pa - pb).abs());
        }
        for (ta, tb) in a
            .modes
            .iter()
            .map(|m| &m.positions)
            .zip(b.modes.iter().map(|m| &m.positions))
        {
            for (p, q) in ta.iter().zip(tb) {
                let expect = [
                    c * p[0] - s * p[1] + shift[0],
                    s * p[0] + c * p[1] + shift[1],
                ];
                worst = worst.max((expect[0] - q[0]).hypot(expect[1] - q[1]));
            }
        }
    }
    (worst, worst_p)
}

const FIXTURES: [&str; 7] = [
    "000f20cc-2507-4d6e-9490-73cf07e66eb3",
    "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff",
    "01844147-17ff-4335-8186-c10c2b989260",
    "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
    "0a0af725-fbc3-41de-b969-3be718f694e2",
    "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
    "fff0dc7c-2001-4393-a24e-bdbc4eab4fb0",
];

/// Every real fixture, each under one of two rigid motions, through the `small` preset whole (LANet
/// map, pt2pt kNN, CAIP on pl2a and pl2m), and the `paper` preset (4× the cost) on one fixture.
///
/// Tolerance 1e-4 m on positions and 1e-4 on probabilities. What is left is f32 rounding: the edge
/// and node features are computed in f64 and cast, so they differ between the two frames by about
/// an ulp (2.4e-7 rad on angles, 1.5e-5 m on a 150 m distance), and the network carries that to the
/// forecasts. Measured (random init, seed 11) over all 7 fixtures × both motions × {pt2pt off, on}
/// × {CAIP off, on} with `small`: at most 1.9e-5 m and 2.5e-6 in probability; `paper` 2.7e-5 m. The
/// defects this test guards against are far above that: with f32 positions and headings, f32 kNN
/// ranking and the reference's ±π convention the same runs gave 0.5–4.9 mm with pt2pt off, up to
/// 9 cm with pt2pt on and 17 cm with CAIP on as well. CAIP's hard threshold could still flip an edge
/// whose score sits within ~1e-7 of θ.
#[test]
fn a_rigidly_moved_scene_gives_rigidly_moved_forecasts() {
    let motions = [(1.1, [2_345.6, -7_890.1]), (-2.9, [-5.0e3, 3.0e3])];
    for (preset, cfg, ids) in [
        ("small", Config::small(), &FIXTURES[..]),
        ("paper", Config::paper(), &FIXTURES[5..6]),
    ] {
        let net = model(&cfg);
        for (i, id) in ids.iter().enumerate() {
            let (angle, shift) = motions[i % 2];
            let (worst, worst_p) = rigid_motion_error(&net, &cfg, &fixture(id), angle, shift);
            eprintln!("{preset} {id}: positions {worst:.2e} m, probabilities {worst_p:.2e}");
            assert!(
                worst < 1e-4 && worst_p < 1e-4,
                "{preset} {id}: forecasts moved off by {worst} m, probabilities by {worst_p}"
            );
        }
    }
}

/// Rows `range` of every agent-frame output of `out`, as one flat vector.
fn rows(t: &Tensor, range: std::ops::Range<usize>) -> Vec<f32> {
    t.i(range)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

#[test]
fn a_scene_inside_a_batch_equals_the_scene_alone() {
    let cfg = Config::small();
    let net = model(&cfg);
    let scenes: Vec<SceneInputs> = [
        "0a1e6f0a-1817-4a98-b02e-db8c9327d151",
        "01844147-17ff-4335-8186-c10c2b989260",
        "0a0af725-fbc3-41de-b969-3be718f694e2",
    ]
    .iter()
    .map(|id| inputs(&fixture(id), &cfg))
    .collect();
    let batch = Batch::collate(&scenes);
    let together = net.forward(&batch.inputs, None).unwrap();
    for (scene, span) in scenes.iter().zip(&batch.scenes) {
        let alone = net.forward(scene, None).unwrap();
        let n = scene.targets.len();
        assert_eq!(span.targets.len(), n);
        for (a, b) in [
            (&alone.loc_refine_pos, &together.loc_refine_pos),
            (&alone.scale_refine_pos, &together.scale_refine_pos),
            (&alone.pi, &together.pi),
        ] {
            let (x, y) = (rows(a, 0..n), rows(b, span.targets.clone()));
            let worst = x
                .iter()
                .zip(&y)
                .map(|(p, q)| (p - q).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-4, "batched output differs by {worst}");
        }
    }
}

#[test]
fn reordering_agents_reorders_forecasts_only() {
    let cfg = Config::small();
    let net = model(&cfg);
    let scene = fixture("00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff");
    let mut reversed = scene.clone();
    reversed.agents.reverse();
    let (ia, ib) = (inputs(&scene, &cfg), inputs(&reversed, &cfg));
    let fa = net.forward(&ia, None).unwrap().forecasts(&ia).unwrap();
    let fb = net.forward(&ib, None).unwrap().forecasts(&ib).unwrap();
    assert_eq!(fa.len(), fb.len());
    for a in &fa {
        let b = fb
            .iter()
            .find(|b| b.agent_id == a.agent_id)
            .expect("same agents forecast");
        for (ta, tb) in a
            .modes
            .iter()
            .map(|m| &m.positions)
            .zip(b.modes.iter().map(|m| &m.positions))
        {
            for (p, q) in ta.iter().zip(tb) {
                let d = (p[0] - q[0]).hypot(p[1] - q[1]);
                assert!(
                    d < 1e-4,
                    "agent {} moved by {d} m when the agents were reordered",
                    a.agent_id
                );
            }
        }
    }
}
