//! Helpers shared by the integration tests (each test binary uses some of them).
#![allow(dead_code)]

pub mod recorded;
pub mod serving;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use lanet::graph::{SceneFeatures, SceneInputs, Targets};
use lanet::model::{weights, Config, LaNet};
use lanet::scene::{ElementKind, Scene};

/// max |a − b| over all elements.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// A randomly initialised model of `cfg` (GRU blocks seeded by `seed`) with plain tensors, as
/// loaded weights are.
pub fn random_model(cfg: &Config, seed: u64) -> LaNet {
    let varmap = VarMap::new();
    weights::init(cfg, &varmap, &Device::Cpu, seed).unwrap();
    weights::detached(cfg, &varmap, &Device::Cpu).unwrap()
}

/// The graph inputs of `scene` for `cfg`, decoding every agent observed now.
pub fn current_inputs(scene: &Scene, cfg: &Config) -> SceneInputs {
    let features = SceneFeatures::from_scene(scene, cfg.map_style);
    SceneInputs::build(features, &cfg.graph_config(Targets::CurrentObserved))
}

/// Rotates by `angle` about the origin, then translates by `shift`: every position, heading, velocity
/// and map point.
pub fn moved(scene: &Scene, angle: f64, shift: [f64; 2]) -> Scene {
    let (c, s) = (angle.cos(), angle.sin());
    let pt = |x: f64, y: f64| [c * x - s * y + shift[0], s * x + c * y + shift[1]];
    let mut out = scene.clone();
    for a in &mut out.agents {
        let states = a.history.iter_mut().chain(a.future.iter_mut().flatten());
        for st in states.filter(|st| st.observed) {
            [st.x, st.y] = pt(st.x, st.y);
            st.heading += angle;
            [st.vx, st.vy] = [c * st.vx - s * st.vy, s * st.vx + c * st.vy];
        }
    }
    for e in &mut out.map.elements {
        let extra = match &mut e.kind {
            ElementKind::Crosswalk { edge2 } => Some(edge2),
            _ => None,
        };
        for p in e.points.iter_mut().chain(extra.into_iter().flatten()) {
            [p.x, p.y] = pt(p.x, p.y);
        }
    }
    out
}
