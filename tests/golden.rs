//! Golden parity against the reference QCNet forward pass (`tests/data/qcnet-golden/`), plus the
//! scene-level model tests: gradients reach every parameter, CAIP that keeps everything equals no
//! CAIP, outputs are finite and probabilities sum to one, a cached map encoding changes nothing.
//!
//! The edge sets are built here by brute force straight from MODEL.md §3–§4 (an independent
//! implementation of the reference's radius graphs, O(n²), fine for one scene).

mod common;

use common::max_abs_diff as max_diff;

use candle_core::{Device, Tensor};
use lanet::graph::{Angles, EdgeSet, SceneFeatures, SceneInputs};
use lanet::model::{self, Config};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const T: usize = 110;
const H: usize = 50;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/qcnet-golden")
}

/// atan2(cross, dot) with the dot product summed from +0.0 as torch's reduction does: for a zero
/// offset the reference gets dot = +0 and angle 0, while a plain `c·n` can give −0 and ±π.
fn ang(c: [f64; 2], n: [f64; 2]) -> f64 {
    (c[0] * n[1] - c[1] * n[0]).atan2(0.0 + c[0] * n[0] + c[1] * n[1])
}

/// The reference's wrap_angle op by op in f32 (x + π, floor-mod 2π, − π): a heading difference
/// within an ulp of ±π (a crosswalk against its reversed twin) must land on the same side as in
/// the reference, and f64 arithmetic can round it to the other one.
fn wrap_f32(a: f32) -> f32 {
    let tau = (2.0 * std::f64::consts::PI) as f32;
    let x = a + std::f32::consts::PI;
    let mut m = x % tau;
    if m != 0.0 && m < 0.0 {
        m += tau;
    }
    -std::f32::consts::PI + m
}

/// [distance, angle of (src − dst) in the dst frame, wrap(src heading − dst heading)]; the headings
/// are the reference's f32 values (widened to f64 by the loader), so their difference is taken in f32
/// as there.
fn rel3(src: [f64; 2], src_h: f64, dst: [f64; 2], dst_h: f64) -> [f32; 3] {
    let d = [src[0] - dst[0], src[1] - dst[1]];
    let h = [dst_h.cos(), dst_h.sin()];
    [
        d[0].hypot(d[1]) as f32,
        ang(h, d) as f32,
        wrap_f32(src_h as f32 - dst_h as f32),
    ]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f32 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    dx.hypot(dy) as f32
}

fn push(set: &mut EdgeSet, s: usize, d: usize, rel: &[f32]) {
    set.src.push(s as u32);
    set.dst.push(d as u32);
    set.rel.extend_from_slice(rel);
    set.width = rel.len();
}

/// Keeps, per destination, the `cap` nearest sources (the reference's max_num_neighbors).
fn capped(mut cands: Vec<(f32, usize)>, cap: usize) -> Vec<usize> {
    cands.sort_by(|a, b| a.0.total_cmp(&b.0));
    cands.truncate(cap);
    cands.into_iter().map(|c| c.1).collect()
}

/// Every edge set of MODEL.md §3–§4 (and LANet pt2pt kNN when `pt2pt_k` is set).
fn build_inputs(f: SceneFeatures, cfg: &Config) -> SceneInputs {
    let a = f.num_agents();
    let p = f.num_polygons();
    let q = f.num_points();
    let cap = cfg.max_neighbors;
    let mut x = SceneInputs {
        targets: (0..a)
            .filter(|&i| (H..T).any(|t| f.agent_predict[i * T + t]))
            .map(|i| i as u32)
            .collect(),
        ..Default::default()
    };
    // Unique (just made), so this borrows it without a copy.
    let map = std::sync::Arc::make_mut(&mut x.map);
    for (pt, &pl) in f.point_polygon.iter().enumerate() {
        let pl = pl as usize;
        let r = rel3(
            f.point_position[pt],
            f.point_orientation[pt],
            f.polygon_position[pl],
            f.polygon_orientation[pl],
        );
        push(&mut map.pt2pl, pt, pl, &r);
    }
    // pl2pl: radius ∪ typed, max type on duplicates.
    let mut pl2pl: BTreeMap<(usize, usize), u8> = BTreeMap::new();
    for i in 0..p {
        let cands: Vec<(f32, usize)> = (0..p)
            .filter(|&j| j != i)
            .map(|j| (dist(f.polygon_position[j], f.polygon_position[i]), j))
            .filter(|c| c.0 <= cfg.pl2pl_radius)
            .collect();
        for j in capped(cands, cap) {
            pl2pl.insert((j, i), 0);
        }
    }
    for (e, &[s, d]) in f.pl2pl_edges.iter().enumerate() {
        let v = pl2pl.entry((s as usize, d as usize)).or_insert(0);
        *v = (*v).max(f.pl2pl_type[e]);
    }
    for (&(j, i), &ty) in &pl2pl {
        let r = rel3(
            f.polygon_position[j],
            f.polygon_orientation[j],
            f.polygon_position[i],
            f.polygon_orientation[i],
        );
        push(&mut map.pl2pl, j, i, &r);
        map.pl2pl_type.push(ty);
    }
    if let Some(pc) = &cfg.pt2pt {
        for i in 0..q {
            let cands: Vec<(f32, usize)> = (0..q)
                .filter(|&j| j != i)
                .map(|j| (dist(f.point_position[j], f.point_position[i]), j))
                .collect();
            for j in capped(cands, pc.k) {
                let r = rel3(
                    f.point_position[j],
                    f.point_orientation[j],
                    f.point_position[i],
                    f.point_orientation[i],
                );
                push(&mut map.pt2pt, j, i, &r);
            }
        }
    }
    let valid = |i: usize, t: usize| f.agent_valid[i * T + t];
    let pos = |i: usize, t: usize| f.agent_position[i * T + t];
    let head = |i: usize, t: usize| f.agent_heading[i * T + t];
    for i in 0..a {
        for t in 0..H {
            for s in t.saturating_sub(cfg.time_span)..t {
                if valid(i, s) && valid(i, t) {
                    let r = rel3(pos(i, s), head(i, s), pos(i, t), head(i, t));
                    push(
                        &mut x.t2t,
                        i * H + s,
                        i * H + t,
                        &[r[0], r[1], r[2], s as f32 - t as f32],
                    );
                }
            }
        }
    }
    for t in 0..H {
        for pl in 0..p {
            // Query = polygon: at most `cap` agents per polygon (all agents count, as in the reference).
            let cands: Vec<(f32, usize)> = (0..a)
                .map(|i| (dist(f.polygon_position[pl], pos(i, t)), i))
                .filter(|c| c.0 <= cfg.pl2a_radius)
                .collect();
            for i in capped(cands, cap) {
                if valid(i, t) {
                    let r = rel3(
                        f.polygon_position[pl],
                        f.polygon_orientation[pl],
                        pos(i, t),
                        head(i, t),
                    );
                    push(&mut x.pl2a, pl, i * H + t, &r);
                }
            }
        }
        for i in 0..a {
            let cands: Vec<(f32, usize)> = (0..a)
                .filter(|&j| j != i)
                .map(|j| (dist(pos(j, t), pos(i, t)), j))
                .filter(|c| c.0 <= cfg.a2a_radius)
                .collect();
            for j in capped(cands, cap) {
                if valid(i, t) && valid(j, t) {
                    let r = rel3(pos(j, t), head(j, t), pos(i, t), head(i, t));
                    push(&mut x.a2a, j * H + t, i * H + t, &r);
                }
            }
        }
    }
    let c = H - 1;
    for (ti, &i) in x.targets.clone().iter().enumerate() {
        let i = i as usize;
        for t in H - cfg.num_t2m_steps..H {
            if valid(i, t) {
                let r = rel3(pos(i, t), head(i, t), pos(i, c), head(i, c));
                push(
                    &mut x.t2m,
                    i * H + t,
                    ti,
                    &[r[0], r[1], r[2], t as f32 - c as f32],
                );
            }
        }
        let cands: Vec<(f32, usize)> = (0..a)
            .filter(|&j| j != i)
            .map(|j| (dist(pos(j, c), pos(i, c)), j))
            .filter(|c| c.0 <= cfg.a2m_radius)
            .collect();
        for j in capped(cands, cap) {
            if valid(j, c) {
                let r = rel3(pos(j, c), head(j, c), pos(i, c), head(i, c));
                push(&mut x.a2m, j, ti, &r);
            }
        }
    }
    for pl in 0..p {
        let cands: Vec<(f32, usize)> = (0..a)
            .map(|i| (dist(f.polygon_position[pl], pos(i, c)), i))
            .filter(|c| c.0 <= cfg.pl2m_radius)
            .collect();
        for i in capped(cands, cap) {
            if let Some(ti) = x.targets.iter().position(|&t| t as usize == i) {
                let r = rel3(
                    f.polygon_position[pl],
                    f.polygon_orientation[pl],
                    pos(i, c),
                    head(i, c),
                );
                push(&mut x.pl2m, pl, ti, &r);
            }
        }
    }
    for set in [
        &mut map.pt2pl,
        &mut map.pl2pl,
        &mut map.pt2pt,
        &mut x.t2t,
        &mut x.pl2a,
        &mut x.a2a,
        &mut x.pl2m,
        &mut x.a2m,
    ] {
        if set.width == 0 {
            set.width = 3;
        }
    }
    if x.t2m.width == 0 {
        x.t2m.width = 4;
    }
    x.features = f;
    x
}

fn golden_inputs(cfg: &Config) -> SceneInputs {
    build_inputs(
        model::golden::load_features(&dir().join("inputs.safetensors")).unwrap(),
        cfg,
    )
}

fn outputs() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir().join("outputs.safetensors"), &Device::Cpu).unwrap()
}

/// (max |a − b|, max |a − b| / max |b|).
fn err(a: &Tensor, b: &Tensor) -> (f32, f32) {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    let abs = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    (abs, abs / scale.max(1e-12))
}

#[test]
fn golden_parity_stage_by_stage() {
    let dev = Device::Cpu;
    let cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let inputs = golden_inputs(&cfg);
    let net = model::weights::load(&cfg, &dir().join("weights.safetensors"), &dev).unwrap();
    let out = net.forward(&inputs, None).unwrap();
    let gold = outputs();
    let targets = Tensor::from_slice(&inputs.targets, inputs.targets.len(), &dev).unwrap();
    let d = cfg.hidden_dim;
    println!(
        "edges: pt2pl {} pl2pl {} t2t {} pl2a {} a2a {} t2m {} pl2m {} a2m {}; targets {}",
        inputs.map.pt2pl.len(),
        inputs.map.pl2pl.len(),
        inputs.t2t.len(),
        inputs.pl2a.len(),
        inputs.a2a.len(),
        inputs.t2m.len(),
        inputs.pl2m.len(),
        inputs.a2m.len(),
        inputs.targets.len()
    );
    let report = |name: &str, ours: &Tensor, theirs: &Tensor, rel_tol: f32, abs_tol: f32| {
        let (abs, rel) = err(ours, theirs);
        println!("{name:>20}: max abs err {abs:.3e}, max rel err {rel:.3e}");
        assert!(
            abs <= abs_tol && rel <= rel_tol,
            "{name}: max abs {abs:e}, rel {rel:e}"
        );
    };
    report(
        "scene_enc.x_pt",
        &out.map.x_pt,
        &gold["scene_enc.x_pt"],
        1e-4,
        1e-3,
    );
    let x_pl = gold["scene_enc.x_pl"]
        .narrow(1, 0, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    report("scene_enc.x_pl", &out.map.x_pl, &x_pl, 1e-4, 1e-3);
    report(
        "scene_enc.x_a",
        &out.x_a,
        &gold["scene_enc.x_a"].reshape(((), d)).unwrap(),
        1e-4,
        1e-3,
    );
    let pick = |n: &str| gold[n].index_select(&targets, 0).unwrap();
    report(
        "loc_propose_pos",
        &out.loc_propose_pos,
        &pick("pred.loc_propose_pos"),
        1e-4,
        1e-3,
    );
    report(
        "scale_propose_pos",
        &out.scale_propose_pos,
        &pick("pred.scale_propose_pos"),
        1e-4,
        1e-3,
    );
    report(
        "loc_refine_pos",
        &out.loc_refine_pos,
        &pick("pred.loc_refine_pos"),
        1e-4,
        1e-3,
    );
    report(
        "scale_refine_pos",
        &out.scale_refine_pos,
        &pick("pred.scale_refine_pos"),
        1e-4,
        1e-3,
    );
    report("pi", &out.pi, &pick("pred.pi"), 1e-4, 1e-3);
}

/// Every parameter tensor of `cfg` gets a non-zero gradient from the training loss (ARCHITECTURE.md, engineering notes: a
/// missing backward anywhere silently freezes the modules before it).
fn check_all_gradients(cfg: &Config) {
    let dev = Device::Cpu;
    // The golden scene (a QCNet-style map is a valid LANet map with only lane and crosswalk kinds),
    // with pt2pt kNN edges when the preset uses them.
    let inputs = golden_inputs(cfg);
    let vm = candle_nn::VarMap::new();
    let mut net = model::weights::init(cfg, &vm, &dev, 7).unwrap();
    net.set_mode(model::Mode::Training);
    let out = net.forward(&inputs, None).unwrap();
    let tg = model::loss::Targets::from_inputs(&inputs, &dev).unwrap();
    let lambda = cfg.caip.as_ref().map(|c| c.lambda);
    let loss =
        model::loss::qcnet_loss(&out, &tg, lambda, Default::default(), Default::default()).unwrap();
    assert!(loss.total.to_scalar::<f32>().unwrap().is_finite());
    let grads = loss.total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        let ok = grads.get(var.as_tensor()).map(|g| {
            let s = g
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            s > 0.0 && s.is_finite()
        });
        // The mode-logit head maps each mode query to one logit, so its output bias adds the same
        // constant to all K logits; softmax ignores that shift, and the bias's gradient is zero
        // analytically (QCNet's design: it never trains). Any value seen is rounding noise.
        if name == "decoder.to_pi.mlp.3.bias" {
            continue;
        }
        if ok != Some(true) {
            let values = grads
                .get(var.as_tensor())
                .map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            missing.push(format!("{name} (gradient {values:?})"));
        }
    }
    missing.sort();
    println!(
        "{} parameter tensors, {} without gradient",
        data.len(),
        missing.len()
    );
    assert!(
        missing.is_empty(),
        "no (or non-finite) gradient for: {missing:?}"
    );
}

#[test]
fn paper_preset_every_parameter_gets_a_gradient() {
    check_all_gradients(&Config::paper());
}

#[test]
fn small_preset_every_parameter_gets_a_gradient() {
    check_all_gradients(&Config::small());
}

/// CAIP that keeps every edge (θ = 2, τ small enough that w == 1.0 in f32) equals the model without
/// CAIP bit for bit; θ = 0 prunes every pl2m edge and the counts say so.
#[test]
fn caip_keep_everything_equals_no_caip() {
    let dev = Device::Cpu;
    let base = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let inputs = golden_inputs(&base);
    let caip = |theta: f32| Config {
        caip: Some(model::CaipConfig {
            theta,
            tau: 0.01,
            lambda: 0.0,
            on_pl2a: true,
            hidden: 16,
        }),
        ..base.clone()
    };
    let vm = candle_nn::VarMap::new();
    // θ = 2 > every score s ∈ (0, 1), so (θ − s)/τ ≥ 100 and w == 1.0 in f32 whatever the random
    // scorer weights (θ = 1 left w < 1 whenever a random score exceeded 0.83: a rare flake).
    let with = model::weights::init(&caip(2.0), &vm, &dev, 3).unwrap();
    // Same VarMap: every shared weight is the same tensor, the CAIP scorers are simply unused.
    let without = model::LaNet::new(
        &base,
        candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev),
    )
    .unwrap();
    let a = with.forward(&inputs, None).unwrap();
    let b = without.forward(&inputs, None).unwrap();
    assert_eq!(
        a.caip.pl2m,
        Some(model::CaipCounts {
            kept: inputs.pl2m.len(),
            pruned: 0
        })
    );
    assert_eq!(
        a.caip.pl2a,
        Some(model::CaipCounts {
            kept: inputs.pl2a.len(),
            pruned: 0
        })
    );
    assert_eq!(b.caip.pl2m, None);
    for (x, y) in [
        (&a.loc_refine_pos, &b.loc_refine_pos),
        (&a.scale_refine_pos, &b.scale_refine_pos),
        (&a.pi, &b.pi),
        (&a.x_a, &b.x_a),
    ] {
        assert_eq!(max_diff(x, y), 0.0);
    }
    let vm = candle_nn::VarMap::new();
    let prune_all = model::weights::init(&caip(0.0), &vm, &dev, 3).unwrap();
    let c = prune_all.forward(&inputs, None).unwrap();
    assert_eq!(
        c.caip.pl2m,
        Some(model::CaipCounts {
            kept: 0,
            pruned: inputs.pl2m.len()
        })
    );
    assert!(max_diff(&c.loc_refine_pos, &a.loc_refine_pos).is_finite());
}

/// Outputs are finite, probabilities sum to one, a cached map encoding changes nothing, and the
/// global-frame forecast is the agent-frame output rotated by the current heading and moved to the
/// current position.
#[test]
fn forecasts_are_consistent() {
    let dev = Device::Cpu;
    let cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let inputs = golden_inputs(&cfg);
    let net = model::weights::load(&cfg, &dir().join("weights.safetensors"), &dev).unwrap();
    let map = net.encode_map(&inputs).unwrap();
    let cached = net.forward(&inputs, Some(&map)).unwrap();
    let fresh = net.forward(&inputs, None).unwrap();
    assert_eq!(max_diff(&cached.loc_refine_pos, &fresh.loc_refine_pos), 0.0);
    assert_eq!(max_diff(&cached.pi, &fresh.pi), 0.0);
    let fc = fresh.forecasts(&inputs).unwrap();
    assert_eq!(fc.len(), inputs.targets.len());
    let loc = fresh
        .loc_refine_pos
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let f = &inputs.features;
    for (row, fcst) in fc.iter().enumerate() {
        let s: f64 = fcst.probabilities().sum();
        assert!((s - 1.0).abs() < 1e-5, "probabilities sum to {s}");
        assert_eq!(fcst.modes.len(), cfg.num_modes);
        let a = inputs.targets[row] as usize;
        let (p0, psi) = (
            f.agent_position[a * T + H - 1],
            f.agent_heading[a * T + H - 1],
        );
        for (k, mode) in fcst.modes.iter().enumerate() {
            assert_eq!(mode.positions.len(), 60);
            let headings = mode.headings.as_ref().expect("the model predicts headings");
            for (t, p) in mode.positions.iter().enumerate() {
                assert!(p[0].is_finite() && p[1].is_finite() && headings[t].is_finite());
                let i = ((row * cfg.num_modes + k) * 60 + t) * 2;
                let (x, y) = (loc[i] as f64, loc[i + 1] as f64);
                let want = [
                    p0[0] + psi.cos() * x - psi.sin() * y,
                    p0[1] + psi.sin() * x + psi.cos() * y,
                ];
                assert!((p[0] - want[0]).abs() < 1e-6 && (p[1] - want[1]).abs() < 1e-6);
            }
        }
    }
}

/// A checkpoint with a tensor missing, one extra, or one of the wrong shape is refused with an
/// error that names the tensor.
#[test]
fn strict_weight_loading() {
    let dev = Device::Cpu;
    let cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let full = candle_core::safetensors::load(dir().join("weights.safetensors"), &dev).unwrap();
    let name = "decoder.to_pi.mlp.3.weight";
    let mut missing = full.clone();
    missing.remove(name);
    let e = model::weights::from_tensors(&cfg, missing, "w", &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing tensor") && e.contains(name), "{e}");
    let mut extra = full.clone();
    extra.insert(
        "decoder.surplus.weight".into(),
        Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap(),
    );
    let e = model::weights::from_tensors(&cfg, extra, "w", &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains("decoder.surplus.weight"), "{e}");
    let mut shaped = full.clone();
    shaped.insert(
        name.into(),
        Tensor::zeros((2, 32), candle_core::DType::F32, &dev).unwrap(),
    );
    let e = model::weights::from_tensors(&cfg, shaped, "w", &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains(name) && e.contains("shape"), "{e}");
    let mut alias = full.clone();
    let k = "encoder.map_encoder.pl2pl_layers.0.attn_prenorm_x_dst.weight";
    alias.insert(k.into(), (&full[k] + 1.0).unwrap());
    let e = model::weights::from_tensors(&cfg, alias, "w", &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains(k), "{e}");
    assert!(model::weights::from_tensors(&cfg, full, "w", &dev).is_ok());
}

/// The crate's graph builder (`graph::build`) on the fixture reproduces the reference as well.
/// Bit for bit in the reference's angle convention (`Angles::Reference`). `SceneInputs::build` writes
/// `Angles::Invariant`, which differs from it only on edges whose angle sits on the ±π cut (the
/// reference's side there follows its f32 city-frame rounding, so it is noise the reference itself
/// would change in a rotated city frame) or whose offset is shorter than a micrometre; checked edge
/// by edge here, and the forward pass then moves by what those few edges carry.
#[test]
fn golden_parity_with_crate_graph_builder() {
    let dev = Device::Cpu;
    let cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let net = model::weights::load(&cfg, &dir().join("weights.safetensors"), &dev).unwrap();
    let gold = outputs();
    let build = |angles| {
        let f = model::golden::load_features(&dir().join("inputs.safetensors")).unwrap();
        SceneInputs::build_with(f, &lanet::graph::GraphConfig::qcnet(), angles)
    };
    let (reference, invariant) = (build(Angles::Reference), build(Angles::Invariant));
    let sets = |x: &SceneInputs| {
        [
            ("pt2pl", x.map.pt2pl.clone()),
            ("pl2pl", x.map.pl2pl.clone()),
            ("t2t", x.t2t.clone()),
            ("pl2a", x.pl2a.clone()),
            ("a2a", x.a2a.clone()),
            ("t2m", x.t2m.clone()),
            ("pl2m", x.pl2m.clone()),
            ("a2m", x.a2m.clone()),
        ]
    };
    use std::f32::consts::PI;
    for ((name, r), (_, i)) in sets(&reference).into_iter().zip(sets(&invariant)) {
        assert!(r.src == i.src && r.dst == i.dst, "{name}: edges differ");
        let mut moved = 0;
        for (e, (a, b)) in r.rel.chunks(r.width).zip(i.rel.chunks(i.width)).enumerate() {
            for c in 0..r.width {
                let d = (a[c] - b[c]).abs();
                let on_cut = (c == 1 || c == 2)
                    && (d - 2.0 * PI).abs() < 1e-5
                    && (a[c].abs() - PI).abs() < 1e-5;
                let tiny = c == 1 && a[0] < 1e-6 && b[c] == 0.0;
                assert!(
                    d < 1e-5 || on_cut || tiny,
                    "{name} edge {e}: {a:?} vs {b:?}"
                );
                moved += usize::from(d >= 1e-5);
            }
        }
        println!("{name}: {moved} angles changed (other side of ±π, or a tiny offset's)");
    }
    for (angles, inputs, rel_tol) in [
        (Angles::Reference, &reference, 1e-4),
        // Measured 1.8e-4 (x_a 1.6e-4), from two pl2pl edges: a crosswalk and its reversed twin,
        // whose heading difference (π up to the fixture's f32 heading rounding) the reference's f32
        // arithmetic puts at −π and f64 just below +π.
        (Angles::Invariant, &invariant, 1e-3),
    ] {
        let out = net.forward(inputs, None).unwrap();
        let targets = Tensor::from_slice(&inputs.targets, inputs.targets.len(), &dev).unwrap();
        let (abs, rel) = err(
            &out.x_a,
            &gold["scene_enc.x_a"].reshape(((), cfg.hidden_dim)).unwrap(),
        );
        println!("{angles:?}: x_a: {abs:e} {rel:e}");
        let (abs, rel) = err(
            &out.loc_refine_pos,
            &gold["pred.loc_refine_pos"]
                .index_select(&targets, 0)
                .unwrap(),
        );
        println!("{angles:?}: loc_refine_pos: {abs:e} {rel:e}");
        assert!(abs < 1e-2 && rel < rel_tol, "{angles:?}: {abs:e} {rel:e}");
    }
}

/// On-CPU time of the calling thread in ns (Linux schedstat): with RAYON_NUM_THREADS=1 every op
/// runs on this thread, so this is the forward's cost without the time spent waiting for a core
/// that other processes hold.
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Forward latency (eval, release; graph building excluded). Run with
/// `RAYON_NUM_THREADS=2 cargo test --release --test golden forward_timings -- --ignored --nocapture`
/// (wall time) or `RAYON_NUM_THREADS=1 …` (then the on-CPU column is the single-thread cost
/// independent of other load).
#[test]
#[ignore]
fn forward_timings() {
    let dev = Device::Cpu;
    let runs = 7;
    let time = |name: &str, net: &model::LaNet, inputs: &SceneInputs| {
        net.forward(inputs, None).unwrap();
        let mut ms = Vec::new();
        let mut cpu = Vec::new();
        for _ in 0..runs {
            let (t0, c0) = (std::time::Instant::now(), thread_cpu_ns());
            let out = net.forward(inputs, None).unwrap();
            out.pi.to_vec2::<f32>().unwrap();
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
            if let (Some(a), Some(b)) = (c0, thread_cpu_ns()) {
                cpu.push((b - a) as f64 / 1e6);
            }
        }
        ms.sort_by(f64::total_cmp);
        cpu.sort_by(f64::total_cmp);
        let f = &inputs.features;
        println!(
            "{name:<34} A {:>3} P {:>4} Q {:>5} targets {:>3}: wall median {:7.1} ms, min {:7.1} ms; on-CPU min {:7.1} ms",
            f.num_agents(),
            f.num_polygons(),
            f.num_points(),
            inputs.targets.len(),
            ms[runs / 2],
            ms[0],
            cpu.first().copied().unwrap_or(f64::NAN)
        );
    };
    let golden_cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let golden =
        model::weights::load(&golden_cfg, &dir().join("weights.safetensors"), &dev).unwrap();
    time(
        "golden config (488k params)",
        &golden,
        &golden_inputs(&golden_cfg),
    );
    for (name, cfg) in [
        ("qcnet preset (7.66M)", Config::qcnet()),
        ("paper preset", Config::paper()),
        ("small preset", Config::small()),
    ] {
        let vm = candle_nn::VarMap::new();
        model::weights::init(&cfg, &vm, &dev, 1).unwrap();
        let net = model::weights::detached(&cfg, &vm, &dev).unwrap();
        time(&format!("{name}, golden scene"), &net, &golden_inputs(&cfg));
    }
    // An AV2-size synthetic scene (LANet map style), built by the crate's graph builder.
    let synth_cfg = lanet::scene::synth::SynthConfig::default();
    let mut best: Option<(usize, SceneFeatures)> = None;
    for seed in 0..40 {
        let scene = lanet::scene::synth::generate(seed, &synth_cfg);
        let f = SceneFeatures::from_scene(&scene, lanet::graph::MapStyle::Lanet);
        let score = f.num_agents().abs_diff(50) * 3 + f.num_polygons().abs_diff(150);
        if best.as_ref().is_none_or(|b| score < b.0) {
            best = Some((score, f));
        }
    }
    let f = best.unwrap().1;
    for (name, cfg) in [
        ("small preset, synthetic", Config::small()),
        ("paper preset, synthetic", Config::paper()),
    ] {
        let mut gc = lanet::graph::GraphConfig::lanet();
        gc.pt2pt_k = cfg.pt2pt.as_ref().map(|p| p.k);
        gc.targets = lanet::graph::Targets::CurrentObserved;
        let inputs = SceneInputs::build(f.clone(), &gc);
        let vm = candle_nn::VarMap::new();
        model::weights::init(&cfg, &vm, &dev, 1).unwrap();
        let net = model::weights::detached(&cfg, &vm, &dev).unwrap();
        time(name, &net, &inputs);
    }
}
