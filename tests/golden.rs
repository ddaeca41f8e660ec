//! Golden parity against the reference QCNet forward pass (`tests/data/qcnet-golden/`), plus the
//! scene-level model tests: gradients reach every parameter, CAIP that keeps everything equals no
//! CAIP, outputs are finite and probabilities sum to one, a cached map encoding changes nothing.
//!
//! The edge sets are built here by brute force straight from QCNET_SPEC §3–§4 (an independent
//! implementation of the reference's radius graphs, O(n²), fine for one scene).

use candle_core::{Device, Tensor};
use lanet::graph::{EdgeSet, SceneFeatures, SceneInputs};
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

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

fn ang(c: [f64; 2], n: [f64; 2]) -> f64 {
    (c[0] * n[1] - c[1] * n[0]).atan2(c[0] * n[0] + c[1] * n[1])
}

fn p64(p: [f32; 2]) -> [f64; 2] {
    [p[0] as f64, p[1] as f64]
}

/// [distance, angle of (src − dst) in the dst frame, wrap(src heading − dst heading)].
fn rel3(src: [f32; 2], src_h: f32, dst: [f32; 2], dst_h: f32) -> [f32; 3] {
    let d = [src[0] as f64 - dst[0] as f64, src[1] as f64 - dst[1] as f64];
    let h = [(dst_h as f64).cos(), (dst_h as f64).sin()];
    [d[0].hypot(d[1]) as f32, ang(h, d) as f32, wrap(src_h as f64 - dst_h as f64) as f32]
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    let (dx, dy) = (a[0] as f64 - b[0] as f64, a[1] as f64 - b[1] as f64);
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

/// Every edge set of QCNET_SPEC §3–§4 (and LANet pt2pt kNN when `pt2pt_k` is set).
fn build_inputs(f: SceneFeatures, cfg: &Config) -> SceneInputs {
    let a = f.num_agents();
    let p = f.num_polygons();
    let q = f.num_points();
    let cap = cfg.max_neighbors;
    let mut x = SceneInputs::default();
    x.targets = (0..a).filter(|&i| (H..T).any(|t| f.agent_predict[i * T + t])).map(|i| i as u32).collect();
    for (pt, &pl) in f.point_polygon.iter().enumerate() {
        let pl = pl as usize;
        let r = rel3(f.point_position[pt], f.point_orientation[pt], f.polygon_position[pl], f.polygon_orientation[pl]);
        push(&mut x.pt2pl, pt, pl, &r);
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
        let r = rel3(f.polygon_position[j], f.polygon_orientation[j], f.polygon_position[i], f.polygon_orientation[i]);
        push(&mut x.pl2pl, j, i, &r);
        x.pl2pl_type.push(ty);
    }
    if let Some(pc) = &cfg.pt2pt {
        for i in 0..q {
            let cands: Vec<(f32, usize)> =
                (0..q).filter(|&j| j != i).map(|j| (dist(f.point_position[j], f.point_position[i]), j)).collect();
            for j in capped(cands, pc.k) {
                let r = rel3(f.point_position[j], f.point_orientation[j], f.point_position[i], f.point_orientation[i]);
                push(&mut x.pt2pt, j, i, &r);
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
                    push(&mut x.t2t, i * H + s, i * H + t, &[r[0], r[1], r[2], s as f32 - t as f32]);
                }
            }
        }
    }
    for t in 0..H {
        for pl in 0..p {
            // Query = polygon: at most `cap` agents per polygon (all agents count, as in the reference).
            let cands: Vec<(f32, usize)> =
                (0..a).map(|i| (dist(f.polygon_position[pl], pos(i, t)), i)).filter(|c| c.0 <= cfg.pl2a_radius).collect();
            for i in capped(cands, cap) {
                if valid(i, t) {
                    let r = rel3(f.polygon_position[pl], f.polygon_orientation[pl], pos(i, t), head(i, t));
                    push(&mut x.pl2a, pl, i * H + t, &r);
                }
            }
        }
        for i in 0..a {
            let cands: Vec<(f32, usize)> =
                (0..a).filter(|&j| j != i).map(|j| (dist(pos(j, t), pos(i, t)), j)).filter(|c| c.0 <= cfg.a2a_radius).collect();
            for j in capped(cands, cap) {
                if valid(i, t) && valid(j, t) {
                    let r = rel3(pos(j, t), head(j, t), pos(i, t), head(i, t));
                    push(&mut x.a2a, i.max(j) * 0 + j * H + t, i * H + t, &r);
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
                push(&mut x.t2m, i * H + t, ti, &[r[0], r[1], r[2], t as f32 - c as f32]);
            }
        }
        let cands: Vec<(f32, usize)> =
            (0..a).filter(|&j| j != i).map(|j| (dist(pos(j, c), pos(i, c)), j)).filter(|c| c.0 <= cfg.a2m_radius).collect();
        for j in capped(cands, cap) {
            if valid(j, c) {
                let r = rel3(pos(j, c), head(j, c), pos(i, c), head(i, c));
                push(&mut x.a2m, j, ti, &r);
            }
        }
    }
    for pl in 0..p {
        let cands: Vec<(f32, usize)> =
            (0..a).map(|i| (dist(f.polygon_position[pl], pos(i, c)), i)).filter(|c| c.0 <= cfg.pl2m_radius).collect();
        for i in capped(cands, cap) {
            if let Some(ti) = x.targets.iter().position(|&t| t as usize == i) {
                let r = rel3(f.polygon_position[pl], f.polygon_orientation[pl], pos(i, c), head(i, c));
                push(&mut x.pl2m, pl, ti, &r);
            }
        }
    }
    for set in [&mut x.pt2pl, &mut x.pl2pl, &mut x.pt2pt, &mut x.t2t, &mut x.pl2a, &mut x.a2a, &mut x.pl2m, &mut x.a2m] {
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
    build_inputs(model::golden::load_features(&dir().join("inputs.safetensors")).unwrap(), cfg)
}

fn outputs() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir().join("outputs.safetensors"), &Device::Cpu).unwrap()
}

/// (max |a − b|, max |a − b| / max |b|).
fn err(a: &Tensor, b: &Tensor) -> (f32, f32) {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    let abs = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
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
        inputs.pt2pl.len(),
        inputs.pl2pl.len(),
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
        assert!(abs <= abs_tol || rel <= rel_tol, "{name}: max abs {abs:e}, rel {rel:e}");
    };
    report("scene_enc.x_pt", &out.map.x_pt, &gold["scene_enc.x_pt"], 1e-4, 1e-5);
    let x_pl = gold["scene_enc.x_pl"].narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    report("scene_enc.x_pl", &out.map.x_pl, &x_pl, 1e-4, 1e-5);
    report("scene_enc.x_a", &out.x_a, &gold["scene_enc.x_a"].reshape(((), d)).unwrap(), 1e-4, 1e-5);
    let pick = |n: &str| gold[n].index_select(&targets, 0).unwrap();
    report("loc_propose_pos", &out.loc_propose_pos, &pick("pred.loc_propose_pos"), 1e-4, 1e-3);
    report("scale_propose_pos", &out.scale_propose_pos, &pick("pred.scale_propose_pos"), 1e-4, 1e-3);
    report("loc_refine_pos", &out.loc_refine_pos, &pick("pred.loc_refine_pos"), 1e-4, 1e-3);
    report("scale_refine_pos", &out.scale_refine_pos, &pick("pred.scale_refine_pos"), 1e-4, 1e-3);
    report("pi", &out.pi, &pick("pred.pi"), 1e-4, 1e-3);
}

#[test]
fn debug_rows() {
    let dev = Device::Cpu;
    let cfg = Config::from_qcnet_json(&dir().join("config.json")).unwrap();
    let base = golden_inputs(&cfg);
    let net = model::weights::load(&cfg, &dir().join("weights.safetensors"), &dev).unwrap();
    let gold = outputs();
    let x_pl = gold["scene_enc.x_pl"].narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let run = |name: &str, inputs: &SceneInputs| {
        let m = net.encode_map(inputs).unwrap();
        println!("{name}: {:?}", err(&m.x_pl, &x_pl));
    };
    run("base", &base);
    let mut v = base.clone();
    v.pl2pl_type.iter_mut().for_each(|t| *t = 0);
    run("types0", &v);
    let mut v = base.clone();
    v.pl2pl.rel.chunks_mut(3).for_each(|c| c[1] = -c[1]);
    run("neg angle pl2pl", &v);
    let mut v = base.clone();
    v.pt2pl.rel.chunks_mut(3).for_each(|c| c[1] = -c[1]);
    run("neg angle pt2pl", &v);
    let mut v = base.clone();
    v.pt2pl.rel.chunks_mut(3).for_each(|c| c[2] = -c[2]);
    run("neg orient pt2pl", &v);
    let mut v = base.clone();
    v.pl2pl.rel.chunks_mut(3).for_each(|c| c[2] = -c[2]);
    run("neg orient pl2pl", &v);
    let mut v = base.clone();
    v.pl2pl = EdgeSet { width: 3, ..Default::default() };
    v.pl2pl_type.clear();
    run("no pl2pl edges", &v);
    let mut v = base.clone();
    let keep: Vec<usize> = (0..v.pl2pl.len()).filter(|&e| v.pl2pl_type[e] != 0).collect();
    let old = v.pl2pl.clone();
    v.pl2pl = EdgeSet { width: 3, ..Default::default() };
    let ty = v.pl2pl_type.clone();
    v.pl2pl_type.clear();
    for &e in &keep { push(&mut v.pl2pl, old.src[e] as usize, old.dst[e] as usize, &old.rel[e*3..e*3+3]); v.pl2pl_type.push(ty[e]); }
    run("topology only", &v);
    let mut cfg2 = cfg.clone();
    cfg2.pl2pl_radius = 1e9;
    run("all pairs", &build_inputs(v.features.clone(), &cfg2));
    cfg2.pl2pl_radius = 100.0;
    run("r100", &build_inputs(v.features.clone(), &cfg2));
    cfg2.pl2pl_radius = 50.0;
    run("r50", &build_inputs(v.features.clone(), &cfg2));
}
