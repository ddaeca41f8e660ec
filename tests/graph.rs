//! `lanet::graph` against the reference: QCNet's own preprocessing of the real AV2 scenario
//! `0a1e6f0a-…` (`tests/data/qcnet-golden/inputs.safetensors`), the reference's edge counts on that
//! scene (MODEL.md §9), and the invariances the model relies on (rotation/translation, agent order,
//! batching), plus degenerate scenes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use lanet::graph::{
    Angles, Batch, EdgeSet, GraphConfig, MapGraph, MapStyle, SceneFeatures, SceneInputs,
    TargetError, Targets,
};
use lanet::scene::av2::read_scenario_dir;
use lanet::scene::{
    Agent, AgentCategory, AgentType, ElementKind, LaneType, Limits, Map, MapElement, MarkType,
    Point, Relation, RelationKind, Scene, State, FUTURE_STEPS, HISTORY_STEPS,
};

// As in the `lanet` binary: the default allocator's page faults would dominate the timings.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const SAMPLE: &str = "0a1e6f0a-1817-4a98-b02e-db8c9327d151";
const T: usize = 110;

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

fn scene(id: &str) -> Scene {
    let mut s = read_scenario_dir(&data(&format!("av2/scenarios/{id}"))).unwrap();
    s.validate(&Limits::default()).unwrap();
    s
}

// ---- a minimal safetensors reader (candle has no bool dtype) ----

struct Tensor {
    dtype: String,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl Tensor {
    fn f32(&self) -> Vec<f32> {
        assert_eq!(self.dtype, "F32");
        self.bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    fn u8(&self) -> Vec<u8> {
        assert!(self.dtype == "U8" || self.dtype == "BOOL", "{}", self.dtype);
        self.bytes.clone()
    }
    fn i64(&self) -> Vec<i64> {
        assert_eq!(self.dtype, "I64");
        self.bytes
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
}

fn load_safetensors(path: &Path) -> HashMap<String, Tensor> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let body = &bytes[8 + n..];
    let mut out = HashMap::new();
    for (name, v) in header.as_object().unwrap() {
        if name == "__metadata__" {
            continue;
        }
        let offsets: Vec<usize> = v["data_offsets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let shape = v["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        out.insert(
            name.clone(),
            Tensor {
                dtype: v["dtype"].as_str().unwrap().to_string(),
                shape,
                bytes: body[offsets[0]..offsets[1]].to_vec(),
            },
        );
    }
    out
}

/// |a − b| mod 2π, for our f64 headings against the reference's f32 ones.
fn angle_diff(a: f64, b: f32) -> f32 {
    let tau = 2.0 * std::f64::consts::PI;
    let d = (a - b as f64).rem_euclid(tau);
    d.min(tau - d) as f32
}

/// Max |ours + origin − golden| over the rows of a [N, 3] golden position tensor.
fn max_position_error(ours: &[[f64; 2]], origin: [f64; 2], golden: &[f32], rows: &[usize]) -> f64 {
    let mut worst: f64 = 0.0;
    for &i in rows {
        for d in 0..2 {
            let g = golden[i * 3 + d] as f64;
            worst = worst.max((ours[i][d] + origin[d] - g).abs());
        }
    }
    worst
}

#[test]
fn qcnet_features_match_the_reference_preprocessing() {
    let golden = load_safetensors(&data("qcnet-golden/inputs.safetensors"));
    let g = |name: &str| {
        golden
            .get(name)
            .unwrap_or_else(|| panic!("golden tensor {name} missing"))
    };
    let f = SceneFeatures::from_scene(&scene(SAMPLE), MapStyle::Qcnet);

    // ---- agents ----
    let a = f.num_agents();
    assert_eq!(g("agent.position").shape, vec![a, T, 3]);
    assert_eq!(f.agent_type, g("agent.type").u8());
    assert_eq!(f.agent_category, g("agent.category").u8());
    let valid: Vec<bool> = g("agent.valid_mask").u8().iter().map(|&v| v != 0).collect();
    let predict: Vec<bool> = g("agent.predict_mask")
        .u8()
        .iter()
        .map(|&v| v != 0)
        .collect();
    assert_eq!(f.agent_valid, valid, "valid_mask");
    assert_eq!(f.agent_predict, predict, "predict_mask");
    let observed: Vec<usize> = (0..a * T).filter(|&i| f.agent_observed[i]).collect();
    let gpos = g("agent.position").f32();
    let gvel = g("agent.velocity").f32();
    let ghead = g("agent.heading").f32();
    let pos_err = max_position_error(&f.agent_position, f.origin, &gpos, &observed);
    let mut head_err: f32 = 0.0;
    let mut vel_err: f32 = 0.0;
    for i in 0..a * T {
        if f.agent_observed[i] {
            head_err = head_err.max(angle_diff(f.agent_heading[i], ghead[i]));
            for d in 0..2 {
                vel_err = vel_err.max((f.agent_velocity[i][d] - gvel[i * 3 + d]).abs());
            }
        } else {
            // The reference stores zeros where a track has no row.
            assert_eq!([gpos[i * 3], gpos[i * 3 + 1], ghead[i]], [0.0; 3], "{i}");
        }
    }
    println!("agents: position {pos_err:.2e} m, heading {head_err:.2e}, velocity {vel_err:.2e}");
    assert!(pos_err < 1e-3 && head_err < 1e-6 && vel_err < 1e-5);

    // ---- polygons ----
    let p = f.num_polygons();
    assert_eq!(p, 83);
    assert_eq!(f.polygon_type, g("map_polygon.type").u8());
    assert_eq!(
        f.polygon_is_intersection,
        g("map_polygon.is_intersection").u8()
    );
    let all: Vec<usize> = (0..p).collect();
    let pl_err = max_position_error(
        &f.polygon_position,
        f.origin,
        &g("map_polygon.position").f32(),
        &all,
    );
    let gorient = g("map_polygon.orientation").f32();
    let pl_orient_err = (0..p)
        .map(|i| angle_diff(f.polygon_orientation[i], gorient[i]))
        .fold(0.0, f32::max);
    println!("polygons: position {pl_err:.2e} m, orientation {pl_orient_err:.2e} rad");
    assert!(pl_err < 1e-3 && pl_orient_err < 1e-3);

    // ---- points ----
    let q = f.num_points();
    assert_eq!(q, 1479);
    let e = g("map_point__to__map_polygon.edge_index").i64();
    assert_eq!(e[..q], (0..q as i64).collect::<Vec<_>>()[..]);
    let owner: Vec<u32> = e[q..].iter().map(|&x| x as u32).collect();
    assert_eq!(f.point_polygon, owner, "point → polygon");
    assert_eq!(f.point_type, g("map_point.type").u8(), "point types");
    assert_eq!(f.point_side, g("map_point.side").u8(), "point sides");
    let all: Vec<usize> = (0..q).collect();
    let pt_err = max_position_error(
        &f.point_position,
        f.origin,
        &g("map_point.position").f32(),
        &all,
    );
    let gmag = g("map_point.magnitude").f32();
    let gorient = g("map_point.orientation").f32();
    let mag_err = (0..q)
        .map(|i| (f.point_magnitude[i] - gmag[i]).abs())
        .fold(0.0, f32::max);
    // A heading error is only meaningful in proportion to the segment's length (the reference computes
    // it from f32 city coordinates, ~1e-4 m apart): compare the lateral offset it implies.
    let orient_err = (0..q)
        .map(|i| angle_diff(f.point_orientation[i], gorient[i]) * gmag[i].max(1e-3))
        .fold(0.0, f32::max);
    let orient_rad = (0..q)
        .map(|i| angle_diff(f.point_orientation[i], gorient[i]))
        .fold(0.0, f32::max);
    println!(
        "points: position {pt_err:.2e} m, magnitude {mag_err:.2e} m, orientation {orient_rad:.2e} rad \
         (× length {orient_err:.2e} m)"
    );
    assert!(pt_err < 1e-3 && mag_err < 1e-3 && orient_err < 1e-3);

    // ---- topology ----
    let te = g("map_polygon__to__map_polygon.edge_index").i64();
    let n = te.len() / 2;
    assert_eq!(n, 200);
    let edges: Vec<[u32; 2]> = (0..n).map(|i| [te[i] as u32, te[n + i] as u32]).collect();
    assert_eq!(
        f.pl2pl_edges, edges,
        "topology edges, in the reference's order"
    );
    assert_eq!(f.pl2pl_type, g("map_polygon__to__map_polygon.type").u8());
}

#[test]
fn edge_counts_match_the_reference_on_the_sample_scene() {
    let f = SceneFeatures::from_scene(&scene(SAMPLE), MapStyle::Qcnet);
    let x = SceneInputs::build(f, &GraphConfig::qcnet());
    let counts = [
        ("pt2pl", x.map.pt2pl.len(), 1_479),
        ("pl2pl", x.map.pl2pl.len(), 6_252),
        ("t2t", x.t2t.len(), 8_913),
        ("pl2a", x.pl2a.len(), 24_531),
        ("a2a", x.a2a.len(), 10_356),
        ("t2m", x.t2m.len() * 6, 3_402),
        ("pl2m", x.pl2m.len() * 6, 10_212),
        ("a2m", x.a2m.len() * 6, 3_432),
    ];
    for (name, ours, reference) in counts {
        println!("{name}: {ours} (reference {reference})");
        assert_eq!(ours, reference, "{name}");
    }
    assert_eq!(x.targets.len(), 25);
    assert!(x.map.pt2pt.is_empty());
    // Every topology edge survives the merge with its type.
    assert_eq!(x.map.pl2pl_type.iter().filter(|&&t| t > 0).count(), 200);
    check_well_formed(&x);
}

/// Structural checks every built SceneInputs must pass.
fn check_well_formed(x: &SceneInputs) {
    let f = &x.features;
    let (a, p, q) = (f.num_agents(), f.num_polygons(), f.num_points());
    let nodes = a * HISTORY_STEPS;
    let m = x.targets.len();
    let sets: [(&str, &EdgeSet, usize, usize, usize); 9] = [
        ("pt2pl", &x.map.pt2pl, q, p, 3),
        ("pl2pl", &x.map.pl2pl, p, p, 3),
        ("pt2pt", &x.map.pt2pt, q, q, 3),
        ("t2t", &x.t2t, nodes, nodes, 4),
        ("pl2a", &x.pl2a, p, nodes, 3),
        ("a2a", &x.a2a, nodes, nodes, 3),
        ("t2m", &x.t2m, nodes, m, 4),
        ("pl2m", &x.pl2m, p, m, 3),
        ("a2m", &x.a2m, a, m, 3),
    ];
    for (name, e, n_src, n_dst, width) in sets {
        assert_eq!(e.width, width, "{name} width");
        assert_eq!(e.src.len(), e.dst.len(), "{name}");
        assert_eq!(e.rel.len(), e.len() * width, "{name} rel");
        assert!(
            e.src.iter().all(|&s| (s as usize) < n_src),
            "{name} src range"
        );
        assert!(
            e.dst.iter().all(|&d| (d as usize) < n_dst),
            "{name} dst range"
        );
        assert!(
            e.rel.iter().all(|v| v.is_finite()),
            "{name} has a non-finite feature"
        );
        let keys: Vec<(u32, u32)> = e.dst.iter().copied().zip(e.src.iter().copied()).collect();
        assert!(
            keys.windows(2).all(|w| w[0] < w[1]),
            "{name} not strictly sorted by (dst, src)"
        );
    }
    assert_eq!(x.map.pl2pl_type.len(), x.map.pl2pl.len());
    assert!(f.point_magnitude.iter().all(|v| v.is_finite()));
    assert!(f
        .point_orientation
        .iter()
        .chain(&f.polygon_orientation)
        .all(|v| v.is_finite()));
    assert!(f.point_position.iter().flatten().all(|v| v.is_finite()));
    assert!(f.polygon_position.iter().flatten().all(|v| v.is_finite()));
}

// ---- invariances ----

fn transform(scene: &Scene, theta: f64, shift: [f64; 2]) -> Scene {
    let (s, c) = theta.sin_cos();
    let rot = |x: f64, y: f64| [c * x - s * y + shift[0], s * x + c * y + shift[1]];
    let mut out = scene.clone();
    for a in &mut out.agents {
        let states = a.history.iter_mut().chain(a.future.iter_mut().flatten());
        for st in states.filter(|st| st.observed) {
            let [x, y] = rot(st.x, st.y);
            let (vx, vy) = (c * st.vx - s * st.vy, s * st.vx + c * st.vy);
            *st = State {
                x,
                y,
                heading: st.heading + theta,
                vx,
                vy,
                observed: true,
            };
        }
    }
    let point = |p: &mut Point| {
        let [x, y] = rot(p.x, p.y);
        p.x = x;
        p.y = y;
    };
    for e in &mut out.map.elements {
        e.points.iter_mut().for_each(point);
        if let ElementKind::Crosswalk { edge2 } = &mut e.kind {
            edge2.iter_mut().for_each(point);
        }
    }
    out
}

fn edge_sets(x: &SceneInputs) -> [(&'static str, &EdgeSet); 9] {
    [
        ("pt2pl", &x.map.pt2pl),
        ("pl2pl", &x.map.pl2pl),
        ("pt2pt", &x.map.pt2pt),
        ("t2t", &x.t2t),
        ("pl2a", &x.pl2a),
        ("a2a", &x.a2a),
        ("t2m", &x.t2m),
        ("pl2m", &x.pl2m),
        ("a2m", &x.a2m),
    ]
}

/// Max deviation between two rel arrays of one edge set, column by column and with no angle taken
/// mod 2π: a feature that jumps from +π to −π is a different input to the Fourier embedding.
fn rel_deviation(a: &EdgeSet, b: &EdgeSet) -> f32 {
    a.rel
        .iter()
        .zip(&b.rel)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn rotating_and_translating_the_scene_changes_no_relative_feature() {
    let base = scene(SAMPLE);
    for style in [MapStyle::Qcnet, MapStyle::Lanet] {
        let cfg = GraphConfig::lanet();
        let build = |s: &Scene| SceneInputs::build(SceneFeatures::from_scene(s, style), &cfg);
        let x0 = build(&base);
        check_well_formed(&x0);
        for (theta, shift) in [(0.7, [1234.5, -987.25]), (-2.9, [-5.0e3, 3.0e3])] {
            let moved = transform(&base, theta, shift);
            let x1 = build(&moved);
            assert_eq!(x1.targets, x0.targets);
            assert_eq!(x1.map.pl2pl_type, x0.map.pl2pl_type);
            for ((name, a), (_, b)) in edge_sets(&x0).into_iter().zip(edge_sets(&x1)) {
                // pt2pt included: kNN ties (evenly resampled vertices) go by index in every frame.
                assert!(a.src == b.src, "{style:?} {name}: sources differ");
                assert!(a.dst == b.dst, "{style:?} {name}: destinations differ");
                let dev = rel_deviation(a, b);
                assert!(dev < 1e-4, "{style:?} {name}: rel deviates by {dev}");
            }
            // The agent encoder's motion features, on the nodes it reads (valid ones): a parked
            // agent's millimetre steps keep their direction.
            let node =
                |x: &SceneInputs| lanet::model::agent_encoder::agent_node_features(x).unwrap();
            let (n0, n1) = (node(&x0), node(&x1));
            let f = &x0.features;
            for n in 0..f.num_agents() * HISTORY_STEPS {
                if f.agent_valid[(n / HISTORY_STEPS) * T + n % HISTORY_STEPS] {
                    for c in 0..4 {
                        let d = (n0[n * 4 + c] - n1[n * 4 + c]).abs();
                        assert!(d < 1e-5, "{style:?} node {n} feature {c} deviates by {d}");
                    }
                }
            }
            // The reference's convention is not frame invariant: exact half turns (crosswalk twins,
            // collinear vertices) change sides, which is why `build` does not use it.
            let reference = |s: &Scene| {
                let f = SceneFeatures::from_scene(s, style);
                SceneInputs::build_with(f, &cfg, Angles::Reference)
            };
            let (r0, r1) = (reference(&base), reference(&moved));
            let jumps = edge_sets(&r0)
                .into_iter()
                .zip(edge_sets(&r1))
                .filter(|((_, a), (_, b))| rel_deviation(a, b) > 6.0)
                .count();
            assert!(
                jumps > 0,
                "{style:?}: no ±π side change under Angles::Reference"
            );
        }
    }
}

#[test]
fn zero_offset_edges_have_angle_zero() {
    // Every target's own step-49 t2m edge has a zero offset. The reference sums the dot product from
    // +0.0, so its angle is 0 whatever the heading; a plain f32 dot product would be −0 for headings
    // in the third quadrant and give ±π there.
    let f = SceneFeatures::from_scene(&scene(SAMPLE), MapStyle::Qcnet);
    let third_quadrant = |h: f64| h.cos() < 0.0 && h.sin() < 0.0;
    for angles in [Angles::Reference, Angles::Invariant] {
        let x = SceneInputs::build_with(f.clone(), &GraphConfig::qcnet(), angles);
        let step49: Vec<(usize, f32)> = (0..x.t2m.len())
            .filter(|&i| x.t2m.rel[i * 4 + 3] == 0.0)
            .map(|i| {
                (
                    x.targets[x.t2m.dst[i] as usize] as usize,
                    x.t2m.rel[i * 4 + 1],
                )
            })
            .collect();
        assert_eq!(step49.len(), 25);
        assert!(
            step49
                .iter()
                .any(|&(a, _)| third_quadrant(f.agent_heading[a * T + 49])),
            "the sample scene has a target heading into the third quadrant"
        );
        for (a, angle) in step49 {
            assert_eq!(angle, 0.0, "agent {a}");
            if angles == Angles::Invariant {
                assert!(angle.is_sign_positive());
            }
        }
    }
    let (c, s) = (-0.6f32, -0.8f32);
    assert_eq!(
        (c * 0.0 - s * 0.0).atan2(c * 0.0 + s * 0.0),
        std::f32::consts::PI
    );
}

#[test]
fn reordering_agents_permutes_the_edges_consistently() {
    let base = scene(SAMPLE);
    let mut shuffled = base.clone();
    shuffled.agents.reverse();
    shuffled.agents.rotate_left(7);
    let cfg = GraphConfig::lanet();
    let x0 = SceneInputs::build(SceneFeatures::from_scene(&base, MapStyle::Lanet), &cfg);
    let x1 = SceneInputs::build(SceneFeatures::from_scene(&shuffled, MapStyle::Lanet), &cfg);
    let f0 = &x0.features;
    let f1 = &x1.features;
    assert_eq!(f0.origin, f1.origin);
    // new index of each old agent
    let new_of: Vec<u32> = f0
        .agent_ids
        .iter()
        .map(|id| f1.agent_ids.iter().position(|x| x == id).unwrap() as u32)
        .collect();
    let h = HISTORY_STEPS as u32;
    let node = |n: u32| new_of[(n / h) as usize] * h + n % h;
    let agent = |a: u32| new_of[a as usize];
    let same = |n: u32| n;
    let target_new: Vec<u32> = x0
        .targets
        .iter()
        .map(|&a| x1.targets.binary_search(&new_of[a as usize]).unwrap() as u32)
        .collect();
    let target = |k: u32| target_new[k as usize];
    assert_eq!(x0.targets.len(), x1.targets.len());

    type IndexMap<'a> = dyn Fn(u32) -> u32 + 'a;
    let cases: [(&str, &EdgeSet, &EdgeSet, &IndexMap, &IndexMap); 9] = [
        ("pt2pl", &x0.map.pt2pl, &x1.map.pt2pl, &same, &same),
        ("pl2pl", &x0.map.pl2pl, &x1.map.pl2pl, &same, &same),
        ("pt2pt", &x0.map.pt2pt, &x1.map.pt2pt, &same, &same),
        ("t2t", &x0.t2t, &x1.t2t, &node, &node),
        ("pl2a", &x0.pl2a, &x1.pl2a, &same, &node),
        ("a2a", &x0.a2a, &x1.a2a, &node, &node),
        ("t2m", &x0.t2m, &x1.t2m, &node, &target),
        ("pl2m", &x0.pl2m, &x1.pl2m, &same, &target),
        ("a2m", &x0.a2m, &x1.a2m, &agent, &target),
    ];
    for (name, e0, e1, map_src, map_dst) in cases {
        assert_eq!(e0.len(), e1.len(), "{name}");
        let w = e0.width;
        let index: HashMap<(u32, u32), usize> =
            (0..e1.len()).map(|i| ((e1.src[i], e1.dst[i]), i)).collect();
        for i in 0..e0.len() {
            let key = (map_src(e0.src[i]), map_dst(e0.dst[i]));
            let j = *index
                .get(&key)
                .unwrap_or_else(|| panic!("{name}: edge {i} has no image"));
            assert_eq!(
                e0.rel[i * w..(i + 1) * w],
                e1.rel[j * w..(j + 1) * w],
                "{name} edge {i}"
            );
        }
    }
}

#[test]
fn a_batch_is_its_scenes_side_by_side() {
    let ids = [
        SAMPLE,
        "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
        "0a0af725-fbc3-41de-b969-3be718f694e2",
    ];
    let cfg = GraphConfig::lanet();
    let alone: Vec<SceneInputs> = ids
        .iter()
        .map(|id| SceneInputs::build(SceneFeatures::from_scene(&scene(id), MapStyle::Lanet), &cfg))
        .collect();
    let batch = Batch::collate(&alone);
    check_well_formed(&batch.inputs);
    assert_eq!(batch.scenes.len(), 3);
    let b = &batch.inputs;
    let h = HISTORY_STEPS;
    for (s, x) in alone.iter().enumerate() {
        let span = &batch.scenes[s];
        let (a0, p0, q0, m0) = (
            span.agents.start,
            span.polygons.start,
            span.points.start,
            span.targets.start,
        );
        assert_eq!(span.origin, x.features.origin);
        assert_eq!(span.agents.len(), x.features.num_agents());
        assert_eq!(span.targets.len(), x.targets.len());
        assert_eq!(
            b.features.agent_ids[span.agents.clone()],
            x.features.agent_ids[..]
        );
        assert_eq!(
            b.features.point_position[span.points.clone()],
            x.features.point_position[..]
        );
        let shifted: Vec<u32> = x.targets.iter().map(|&t| t + a0 as u32).collect();
        assert_eq!(b.targets[span.targets.clone()], shifted[..]);
        let ranges = |n_src: usize, n_dst: usize, s_off: usize, d_off: usize| {
            (s_off..s_off + n_src, d_off..d_off + n_dst)
        };
        let f = &x.features;
        let (a, p, q, m) = (
            f.num_agents(),
            f.num_polygons(),
            f.num_points(),
            x.targets.len(),
        );
        let cases = [
            ("pt2pl", &x.map.pt2pl, &b.map.pt2pl, ranges(q, p, q0, p0)),
            ("pl2pl", &x.map.pl2pl, &b.map.pl2pl, ranges(p, p, p0, p0)),
            ("pt2pt", &x.map.pt2pt, &b.map.pt2pt, ranges(q, q, q0, q0)),
            ("t2t", &x.t2t, &b.t2t, ranges(a * h, a * h, a0 * h, a0 * h)),
            ("pl2a", &x.pl2a, &b.pl2a, ranges(p, a * h, p0, a0 * h)),
            ("a2a", &x.a2a, &b.a2a, ranges(a * h, a * h, a0 * h, a0 * h)),
            ("t2m", &x.t2m, &b.t2m, ranges(a * h, m, a0 * h, m0)),
            ("pl2m", &x.pl2m, &b.pl2m, ranges(p, m, p0, m0)),
            ("a2m", &x.a2m, &b.a2m, ranges(a, m, a0, m0)),
        ];
        for (name, e, be, (src_range, dst_range)) in cases {
            // The batch edges whose destination lies in this scene are exactly this scene's edges,
            // shifted, and their sources lie in this scene too (no edge between scenes).
            let mine: Vec<usize> = (0..be.len())
                .filter(|&i| dst_range.contains(&(be.dst[i] as usize)))
                .collect();
            assert_eq!(mine.len(), e.len(), "scene {s} {name}");
            for (k, &i) in mine.iter().enumerate() {
                assert!(
                    src_range.contains(&(be.src[i] as usize)),
                    "scene {s} {name}: cross-scene edge"
                );
                assert_eq!(be.src[i] as usize - src_range.start, e.src[k] as usize);
                assert_eq!(be.dst[i] as usize - dst_range.start, e.dst[k] as usize);
                let w = e.width;
                assert_eq!(be.rel[i * w..(i + 1) * w], e.rel[k * w..(k + 1) * w]);
            }
        }
    }
    assert_eq!(
        b.pl2a.len(),
        alone.iter().map(|x| x.pl2a.len()).sum::<usize>()
    );
}

// ---- LANet map style ----

#[test]
fn lanet_style_makes_every_element_a_polygon() {
    let s = scene(SAMPLE);
    let f = SceneFeatures::from_scene(&s, MapStyle::Lanet);
    let count = |c| s.map.count(c);
    use lanet::scene::ElementClass as C;
    let crosswalks = count(C::Crosswalk);
    assert_eq!(
        f.num_polygons(),
        count(C::LaneCenterline) + count(C::LaneBoundary) + count(C::RoadEdge) + 2 * crosswalks
    );
    // Kinds come in blocks: centerlines, boundaries, road edges, crosswalks.
    assert!(f.polygon_kind.windows(2).all(|w| w[0] <= w[1]));
    for (kind, class) in [
        (0u8, C::LaneCenterline),
        (1, C::LaneBoundary),
        (2, C::RoadEdge),
    ] {
        assert_eq!(
            f.polygon_kind.iter().filter(|&&k| k == kind).count(),
            count(class)
        );
    }
    assert!(f.point_type.contains(&17), "road-edge points");
    // Each element's points are its own segments.
    let polyline_points: usize = s
        .map
        .elements
        .iter()
        .filter(|e| !matches!(e.kind, ElementKind::Crosswalk { .. }))
        .map(|e| e.points.len() - 1)
        .sum();
    let qcnet = SceneFeatures::from_scene(&s, MapStyle::Qcnet);
    let crosswalk_points = qcnet.point_polygon.iter().filter(|&&p| p >= 71).count();
    assert_eq!(f.num_points(), polyline_points + crosswalk_points);
    // Every lane has a left and a right boundary relation in the AV2 map.
    let lanes = count(C::LaneCenterline);
    for t in [5u8, 6] {
        assert_eq!(f.pl2pl_type.iter().filter(|&&k| k == t).count(), lanes);
    }
    // pt2pt: k per point, no self edge.
    let x = SceneInputs::build(f, &GraphConfig::lanet());
    check_well_formed(&x);
    let pt2pt = &x.map.pt2pt;
    assert_eq!(pt2pt.len(), 16 * x.features.num_points());
    assert!(pt2pt.src.iter().zip(&pt2pt.dst).all(|(s, d)| s != d));
}

// ---- degenerate scenes ----

fn state(x: f64, y: f64) -> State {
    State {
        x,
        y,
        heading: 0.3,
        vx: 1.0,
        vy: 0.0,
        observed: true,
    }
}

fn agent(id: &str, category: AgentCategory, history: Vec<State>) -> Agent {
    Agent {
        id: id.into(),
        agent_type: AgentType::Vehicle,
        category,
        history,
        future: None,
    }
}

fn p(x: f64, y: f64) -> Point {
    Point::new(x, y)
}

#[test]
fn degenerate_scenes_build_without_panic_or_nan() {
    let unobserved = vec![State::default(); HISTORY_STEPS];
    let mut single = unobserved.clone();
    single[HISTORY_STEPS - 1] = state(3.0, 4.0);
    let mut early = unobserved.clone();
    early[10] = state(5.0, 5.0);
    let full: Vec<State> = (0..HISTORY_STEPS).map(|t| state(t as f64, 0.0)).collect();
    let parked = vec![state(7.0, 7.0); HISTORY_STEPS];
    let agents = vec![
        agent("single", AgentCategory::Focal, single),
        agent("early", AgentCategory::Scored, early),
        agent("full", AgentCategory::Unscored, full),
        agent("parked", AgentCategory::Fragment, parked),
        agent("never", AgentCategory::Fragment, unobserved),
    ];
    let lane = |id, points| MapElement {
        id,
        kind: ElementKind::LaneCenterline {
            lane_type: LaneType::Vehicle,
            is_intersection: false,
        },
        points,
    };
    let boundary = |id, points| MapElement {
        id,
        kind: ElementKind::LaneBoundary {
            mark_type: MarkType::SolidWhite,
        },
        points,
    };
    let rel = |from, to, kind| Relation { from, to, kind };
    let map = Map {
        elements: vec![
            // Zero-length first segment and a repeated vertex.
            lane(
                1,
                vec![p(0.0, 0.0), p(0.0, 0.0), p(10.0, 0.0), p(10.0, 0.0)],
            ),
            // A lane of zero length.
            lane(2, vec![p(10.0, 0.0), p(10.0, 0.0)]),
            // A boundary that runs against its lane (shared, stored once).
            boundary(3, vec![p(10.0, 1.5), p(0.0, 1.5)]),
            boundary(4, vec![p(0.0, -1.5), p(0.0, -1.5)]),
            MapElement {
                id: 5,
                kind: ElementKind::RoadEdge { area_id: 9 },
                points: vec![p(-5.0, -5.0), p(-5.0, -5.0)],
            },
            // A crosswalk of zero length and one whose edges coincide.
            MapElement {
                id: 6,
                kind: ElementKind::Crosswalk {
                    edge2: vec![p(2.0, 2.0), p(2.0, 2.0)],
                },
                points: vec![p(2.0, 2.0), p(2.0, 2.0)],
            },
            MapElement {
                id: 7,
                kind: ElementKind::Crosswalk {
                    edge2: vec![p(0.0, 5.0), p(6.0, 5.0)],
                },
                points: vec![p(0.0, 5.0), p(6.0, 5.0)],
            },
        ],
        relations: vec![
            rel(1, 2, RelationKind::Predecessor),
            rel(2, 2, RelationKind::Successor),
            rel(3, 1, RelationKind::LeftBoundaryOf),
            rel(4, 1, RelationKind::RightBoundaryOf),
            // Malformed: a boundary relation between lanes and a lane relation from a boundary.
            rel(2, 1, RelationKind::LeftBoundaryOf),
            rel(3, 2, RelationKind::Predecessor),
        ],
    };
    let test_scene = Scene {
        scenario_id: "degenerate".into(),
        city: "synthetic".into(),
        start_timestamp_ns: 0.0,
        agents,
        map,
    };
    let empty_map = Scene {
        map: Map::default(),
        ..test_scene.clone()
    };
    let no_agents = Scene {
        agents: Vec::new(),
        ..test_scene.clone()
    };
    for s in [&test_scene, &empty_map, &no_agents] {
        for style in [MapStyle::Qcnet, MapStyle::Lanet] {
            for cfg in [GraphConfig::qcnet(), GraphConfig::lanet()] {
                let x = SceneInputs::build(SceneFeatures::from_scene(s, style), &cfg);
                check_well_formed(&x);
            }
        }
    }

    let f = SceneFeatures::from_scene(&test_scene, MapStyle::Qcnet);
    // "never" has no observed history: not an agent.
    assert_eq!(f.agent_ids, ["single", "early", "full", "parked"]);
    // Test split (no futures): current-valid, scored and focal agents predict the whole future.
    let predicts = |a: usize| {
        f.agent_predict[a * T..(a + 1) * T]
            .iter()
            .filter(|&&v| v)
            .count()
    };
    assert_eq!(
        (0..4).map(predicts).collect::<Vec<_>>(),
        [FUTURE_STEPS, FUTURE_STEPS, FUTURE_STEPS, FUTURE_STEPS]
    );
    // A single observed step is never a valid node (no motion vector).
    assert!(f.agent_valid[..T].iter().all(|&v| !v));
    let first = test_scene.map.elements[0].points[0];
    assert_eq!(
        f.origin,
        [first.x, first.y],
        "origin = the first point of the first map element"
    );
    // Lane 1: its boundary 3 is turned round to run with the lane; polygon 0's first point is (0, 1.5).
    let expected = [0.0 - first.x, 1.5 - first.y];
    assert_eq!(f.point_position[0], expected);
    assert_eq!(f.point_type[0], MarkType::SolidWhite.index() as u8);
    // Zero-length segments are kept with heading 0 and length 0.
    let zero: Vec<usize> = (0..f.num_points())
        .filter(|&i| f.point_magnitude[i] == 0.0)
        .collect();
    assert!(!zero.is_empty());
    assert!(zero.iter().all(|&i| f.point_orientation[i] == 0.0));
    // Only the well-formed relations survive: 1 → 2 PRED and the self-loop 2 → 2 SUCC.
    assert_eq!(f.pl2pl_edges, [[0, 1], [1, 1]]);
    assert_eq!(f.pl2pl_type, [1, 2]);

    let fl = SceneFeatures::from_scene(&test_scene, MapStyle::Lanet);
    // boundary → lane edges, plus PRED and SUCC.
    let mut types = fl.pl2pl_type.clone();
    types.sort();
    assert_eq!(types, [1, 2, 5, 6]);

    // Serving targets by id.
    let x = SceneInputs::build(
        f.clone(),
        &GraphConfig {
            targets: Targets::by_ids(&f, &["parked", "single"]).unwrap(),
            ..GraphConfig::qcnet()
        },
    );
    assert_eq!(x.targets, [0, 3]);
    assert_eq!(
        Targets::by_ids(&f, &["early"]),
        Err(TargetError::NotCurrent("early".into()))
    );
    assert_eq!(
        Targets::by_ids(&f, &["never"]),
        Err(TargetError::Unknown("never".into()))
    );
    // A target with one observed step has no t2m edge (its steps are not valid) but still receives
    // map and agent context.
    assert!(x.t2m.dst.iter().all(|&k| k != 0));
    assert!(x.pl2m.dst.contains(&0));
}

#[test]
fn many_identical_points_do_not_break_the_search() {
    // 400 agents parked on one spot: the neighbour cap binds and keeps exactly 300.
    let parked = vec![state(1.0, 1.0); HISTORY_STEPS];
    let agents: Vec<Agent> = (0..400)
        .map(|i| agent(&format!("a{i}"), AgentCategory::Scored, parked.clone()))
        .collect();
    let s = Scene {
        scenario_id: "crowd".into(),
        city: "synthetic".into(),
        start_timestamp_ns: 0.0,
        agents,
        map: Map::default(),
    };
    let x = SceneInputs::build(
        SceneFeatures::from_scene(&s, MapStyle::Lanet),
        &GraphConfig::lanet(),
    );
    check_well_formed(&x);
    assert_eq!(x.a2m.len(), 400 * 300);
    assert_eq!(x.a2a.len(), 49 * 400 * 300);
}

// ---- speed (run with `--ignored --nocapture`; timings are printed, not asserted) ----

/// MODEL.md §9's synthetic dense scene: 50 agents (all targets) in a 150 m box, 150 lanes of
/// 16 + 16 + 16 segments (7,200 QCNet points), with boundaries and topology.
fn dense_scene() -> Scene {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut elements = Vec::new();
    let mut relations = Vec::new();
    let rel = |from, to, kind| Relation { from, to, kind };
    for i in 0..150u64 {
        let (row, col) = ((i / 10) as f64, (i % 10) as f64);
        let (x0, y0) = (col * 16.0 - 80.0, row * 10.0 - 75.0);
        let line = |dy: f64| -> Vec<Point> {
            (0..17)
                .map(|k| p(x0 + k as f64 * 0.9, y0 + dy + (k as f64 * 0.3).sin() * 0.2))
                .collect()
        };
        let id = i + 1;
        elements.push(MapElement {
            id,
            kind: ElementKind::LaneCenterline {
                lane_type: LaneType::Vehicle,
                is_intersection: i % 7 == 0,
            },
            points: line(0.0),
        });
        for (side, dy, kind) in [
            (1000, 1.75, RelationKind::LeftBoundaryOf),
            (2000, -1.75, RelationKind::RightBoundaryOf),
        ] {
            elements.push(MapElement {
                id: id + side,
                kind: ElementKind::LaneBoundary {
                    mark_type: MarkType::DashedWhite,
                },
                points: line(dy),
            });
            relations.push(rel(id + side, id, kind));
        }
        if i % 10 != 0 {
            relations.push(rel(id - 1, id, RelationKind::Predecessor));
            relations.push(rel(id, id - 1, RelationKind::Successor));
        }
    }
    let agents = (0..50)
        .map(|i| {
            let (x, y) = (rng.random_range(-75.0..75.0), rng.random_range(-75.0..75.0));
            let heading: f64 = rng.random_range(-3.1..3.1);
            let speed = rng.random_range(0.0..12.0);
            let at = |t: usize| {
                let d = speed * (t as f64 - 49.0) / 10.0;
                State {
                    x: x + d * heading.cos(),
                    y: y + d * heading.sin(),
                    heading,
                    vx: speed * heading.cos(),
                    vy: speed * heading.sin(),
                    observed: true,
                }
            };
            Agent {
                id: format!("{i}"),
                agent_type: AgentType::Vehicle,
                category: if i == 0 {
                    AgentCategory::Focal
                } else {
                    AgentCategory::Scored
                },
                history: (0..HISTORY_STEPS).map(at).collect(),
                future: Some(
                    (HISTORY_STEPS..HISTORY_STEPS + FUTURE_STEPS)
                        .map(at)
                        .collect(),
                ),
            }
        })
        .collect();
    Scene {
        scenario_id: "dense".into(),
        city: "synthetic".into(),
        start_timestamp_ns: 0.0,
        agents,
        map: Map {
            elements,
            relations,
        },
    }
}

/// (min, median) wall time in ms over `runs` calls (the min is the number to compare on a shared,
/// busy machine).
fn time_ms(mut f: impl FnMut(), runs: usize) -> (f64, f64) {
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = std::time::Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (times[0], times[runs / 2])
}

#[test]
#[ignore = "timing; run with --ignored --nocapture"]
fn graph_building_speed() {
    let scenes = [
        ("AV2 sample 0a1e6f0a", scene(SAMPLE)),
        (
            "AV2 densest fff0dc7c",
            scene("fff0dc7c-2001-4393-a24e-bdbc4eab4fb0"),
        ),
        ("synthetic dense", dense_scene()),
    ];
    for (name, s) in &scenes {
        for (style, cfg) in [
            (MapStyle::Qcnet, GraphConfig::qcnet()),
            (MapStyle::Lanet, GraphConfig::lanet()),
        ] {
            let f = SceneFeatures::from_scene(s, style);
            let x = SceneInputs::build(f.clone(), &cfg);
            let (features_min, features_med) =
                time_ms(|| drop(SceneFeatures::from_scene(s, style)), 31);
            let (build_min, build_med) = time_ms(|| drop(SceneInputs::build(f.clone(), &cfg)), 31);
            let graph = MapGraph::new(&s.map, style, &cfg).unwrap();
            let (kept_min, kept_med) = time_ms(|| drop(graph.scene_inputs(s, style, &cfg)), 31);
            let edges: usize = edge_sets(&x).iter().map(|(_, e)| e.len()).sum();
            println!(
                "{name} {style:?}: A {} P {} Q {} targets {} edges {edges} (pt2pt {}) — \
                 features {features_min:.2} / {features_med:.2} ms, build {build_min:.2} / \
                 {build_med:.2} ms, both on a kept map graph {kept_min:.2} / {kept_med:.2} ms \
                 (min / median of 31)",
                f.num_agents(),
                f.num_polygons(),
                f.num_points(),
                x.targets.len(),
                x.map.pt2pt.len(),
            );
        }
    }
    let three: Vec<SceneInputs> = scenes
        .iter()
        .map(|(_, s)| {
            SceneInputs::build(
                SceneFeatures::from_scene(s, MapStyle::Lanet),
                &GraphConfig::lanet(),
            )
        })
        .collect();
    let (collate_min, collate_med) = time_ms(|| drop(Batch::collate(&three)), 31);
    println!(
        "collate of the 3 LANet scenes: {collate_min:.2} / {collate_med:.2} ms (min / median)"
    );
}

#[test]
fn test_split_scenes_predict_the_whole_future_of_current_scored_and_focal_agents() {
    let s = scene("0a0af725-fbc3-41de-b969-3be718f694e2");
    assert!(!s.has_future());
    let f = SceneFeatures::from_scene(&s, MapStyle::Qcnet);
    let x = SceneInputs::build(f.clone(), &GraphConfig::qcnet());
    let expect: Vec<u32> = (0..f.num_agents())
        .filter(|&a| {
            f.agent_observed[a * T + 49]
                || f.agent_category[a] >= AgentCategory::Scored.index() as u8
        })
        .map(|a| a as u32)
        .collect();
    assert!(!expect.is_empty());
    assert_eq!(x.targets, expect);
    for a in 0..f.num_agents() {
        let future = &f.agent_predict[a * T + HISTORY_STEPS..(a + 1) * T];
        let on = expect.contains(&(a as u32));
        assert!(future.iter().all(|&p| p == on), "agent {a}");
        // No future states: the future is never valid.
        assert!(f.agent_valid[a * T + HISTORY_STEPS..(a + 1) * T]
            .iter()
            .all(|&v| !v));
    }
}

#[test]
fn typed_relations_survive_beyond_the_radius_and_the_cap() {
    // Two lanes 400 m apart related as predecessor / successor, plus 320 lanes packed around the
    // first one so that its radius neighbours exceed the 300 cap.
    let lane = |id: u64, x: f64, y: f64| MapElement {
        id,
        kind: ElementKind::LaneCenterline {
            lane_type: LaneType::Bike,
            is_intersection: true,
        },
        points: vec![p(x, y), p(x + 1.0, y)],
    };
    let mut elements = vec![lane(1, 0.0, 0.0), lane(2, 400.0, 0.0)];
    elements
        .extend((0..320).map(|i| lane(10 + i, (i % 20) as f64 * 2.0, (i / 20) as f64 * 2.0 + 1.0)));
    let s = Scene {
        scenario_id: "far".into(),
        city: "synthetic".into(),
        start_timestamp_ns: 0.0,
        agents: vec![agent(
            "a",
            AgentCategory::Focal,
            vec![state(0.0, 0.0); HISTORY_STEPS],
        )],
        map: Map {
            elements,
            relations: vec![
                Relation {
                    from: 2,
                    to: 1,
                    kind: RelationKind::Successor,
                },
                Relation {
                    from: 1,
                    to: 2,
                    kind: RelationKind::Predecessor,
                },
            ],
        },
    };
    let f = SceneFeatures::from_scene(&s, MapStyle::Qcnet);
    assert_eq!(f.polygon_type[0], LaneType::Bike.index() as u8);
    assert_eq!(f.polygon_is_intersection[0], 0);
    let x = SceneInputs::build(f, &GraphConfig::qcnet());
    check_well_formed(&x);
    let typed: Vec<(u32, u32, u8)> = (0..x.map.pl2pl.len())
        .filter(|&i| x.map.pl2pl_type[i] > 0)
        .map(|i| (x.map.pl2pl.src[i], x.map.pl2pl.dst[i], x.map.pl2pl_type[i]))
        .collect();
    assert_eq!(typed, [(1, 0, 2), (0, 1, 1)]);
    // Lane 0 receives 300 radius edges (the cap) plus the typed one from 400 m away.
    assert_eq!(x.map.pl2pl.dst.iter().filter(|&&d| d == 0).count(), 301);
}

/// The reference's own f32 rounding, re-applied to our features: it works in f32 *city* coordinates, so
/// its positions carry ~1e-4 m of rounding and its headings are atan2 of f32 differences. Two of its
/// features are ill-conditioned enough for that to show in the outputs: the motion direction of a
/// near-stationary agent (a 1e-4 m jitter turns it anywhere) and a crosswalk against its reversed twin
/// (heading difference ±π, which side depends on the last ulp). Our features are recentred in f64 and
/// do not carry that noise; to compare with the reference bit for bit we put it back.
fn with_reference_rounding(f: &mut SceneFeatures, s: &Scene) {
    let o = f.origin;
    let mut agents = s
        .agents
        .iter()
        .filter(|a| a.history.iter().any(|st| st.observed));
    for a in 0..f.num_agents() {
        let agent = agents.next().unwrap();
        let states = agent.history.iter().chain(agent.future.iter().flatten());
        for (t, st) in states.enumerate() {
            if st.observed {
                f.agent_position[a * T + t] = [st.x as f32 as f64, st.y as f32 as f64];
                f.agent_heading[a * T + t] = st.heading as f32 as f64;
            }
        }
    }
    let city = |p: &mut [f64; 2]| *p = [(p[0] + o[0]) as f32 as f64, (p[1] + o[1]) as f32 as f64];
    f.polygon_position.iter_mut().for_each(city);
    f.point_position.iter_mut().for_each(city);
    f.origin = [0.0, 0.0];
    let f32p = |p: &Point| [p.x as f32, p.y as f32];
    let heading = |a: [f32; 2], b: [f32; 2]| (b[1] - a[1]).atan2(b[0] - a[0]) as f64;
    let mut polygon = 0;
    for e in &s.map.elements {
        if let ElementKind::LaneCenterline { .. } = e.kind {
            f.polygon_orientation[polygon] = heading(f32p(&e.points[0]), f32p(&e.points[1]));
            polygon += 1;
        }
    }
    let crosswalks: Vec<(&Vec<Point>, &Vec<Point>)> = s
        .map
        .elements
        .iter()
        .filter_map(|e| match &e.kind {
            ElementKind::Crosswalk { edge2 } => Some((&e.points, edge2)),
            _ => None,
        })
        .collect();
    for (k, (e1, e2)) in crosswalks.iter().enumerate() {
        let mid = |a: &Point, b: &Point| {
            [
                (a.x as f32 + b.x as f32) / 2.0,
                (a.y as f32 + b.y as f32) / 2.0,
            ]
        };
        let start = mid(&e1[0], &e2[0]);
        let end = mid(e1.last().unwrap(), e2.last().unwrap());
        f.polygon_orientation[polygon + k] = heading(start, end);
        f.polygon_orientation[polygon + crosswalks.len() + k] = heading(end, start);
    }
}

/// End to end: the raw AV2 files → our preprocessing → our graph → the model with the reference's
/// weights reproduce the reference's outputs (`outputs.safetensors`) to float precision once the
/// reference's city-frame rounding is re-applied ([`with_reference_rounding`]); as computed (recentred)
/// they agree to the precision those two ill-conditioned features allow. Compared on valid agent-time
/// nodes of x_a (an invalid node's input motion depends on where the frame's origin is) and on every
/// decoded trajectory.
#[test]
fn av2_files_through_our_graph_reproduce_the_reference_forward() {
    use candle_core::{Device, Tensor};
    let dev = Device::Cpu;
    let dir = data("qcnet-golden");
    let cfg = lanet::model::Config::from_qcnet_json(&dir.join("config.json")).unwrap();
    let net = lanet::model::weights::load(&cfg, &dir.join("weights.safetensors"), &dev).unwrap();
    let gold = candle_core::safetensors::load(dir.join("outputs.safetensors"), &dev).unwrap();
    let err = |a: &Tensor, b: &Tensor| {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let abs = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
        (abs, abs / scale)
    };
    let s = scene(SAMPLE);
    let recentred = SceneFeatures::from_scene(&s, MapStyle::Qcnet);
    let mut rounded = recentred.clone();
    with_reference_rounding(&mut rounded, &s);
    for (label, f, angles, tolerance) in [
        ("reference rounding", rounded, Angles::Reference, 1e-4),
        ("recentred", recentred, Angles::Invariant, 5e-2),
    ] {
        let valid_nodes: Vec<u32> = (0..f.num_agents() * HISTORY_STEPS)
            .filter(|&n| f.agent_valid[(n / HISTORY_STEPS) * T + n % HISTORY_STEPS])
            .map(|n| n as u32)
            .collect();
        let inputs = SceneInputs::build_with(f, &GraphConfig::qcnet(), angles);
        let out = net.forward(&inputs, None).unwrap();
        let nodes = Tensor::from_slice(&valid_nodes, valid_nodes.len(), &dev).unwrap();
        let gold_x_a = gold["scene_enc.x_a"].reshape(((), cfg.hidden_dim)).unwrap();
        let (abs, rel) = err(
            &out.x_a.index_select(&nodes, 0).unwrap(),
            &gold_x_a.index_select(&nodes, 0).unwrap(),
        );
        println!(
            "{label}: x_a at {} valid nodes: max abs {abs:.2e}, rel {rel:.2e}",
            valid_nodes.len()
        );
        assert!(
            rel < tolerance,
            "{label}: x_a deviates by {abs} ({rel} relative)"
        );
        let targets = Tensor::from_slice(&inputs.targets, inputs.targets.len(), &dev).unwrap();
        for (name, ours) in [
            ("loc_refine_pos", &out.loc_refine_pos),
            ("loc_propose_pos", &out.loc_propose_pos),
            ("pi", &out.pi),
        ] {
            let reference = gold[&format!("pred.{name}")]
                .index_select(&targets, 0)
                .unwrap();
            let (abs, rel) = err(ours, &reference);
            println!("{label}: {name}: max abs {abs:.2e}, rel {rel:.2e}");
            assert!(
                rel < tolerance,
                "{label}: {name} deviates by {abs} ({rel} relative)"
            );
        }
    }
}

/// A scene built on its map's cached graph ([`MapGraph`], what the server keeps per map) is bit for
/// bit the scene built from scratch: every recorded scenario, both map styles, the shipped model's
/// settings (heading repair on), and another scene (other agents) on the same graph. A graph built
/// with other map settings is not reused.
#[test]
fn a_cached_map_graph_builds_what_a_fresh_scene_builds() {
    let mut ids: Vec<String> = std::fs::read_dir(data("av2/scenarios"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    ids.sort();
    assert!(ids.len() >= 7, "{ids:?}");
    let shipped = lanet::model::Config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small/config.json"),
    )
    .unwrap()
    .graph_config(Targets::CurrentObserved);
    assert!(shipped.heading_repair.is_some());
    let fresh = |s: &Scene, style, cfg: &GraphConfig| {
        SceneInputs::build(SceneFeatures::from_scene(s, style), cfg)
    };
    for id in &ids {
        let s = scene(id);
        // Every second agent: other agents, other targets, the same map.
        let mut other = s.clone();
        let mut keep = false;
        other.agents.retain(|_| {
            keep = !keep;
            keep
        });
        for (style, cfg) in [
            (MapStyle::Qcnet, GraphConfig::qcnet()),
            (MapStyle::Lanet, GraphConfig::lanet()),
            (MapStyle::Lanet, shipped.clone()),
        ] {
            let graph = MapGraph::new(&s.map, style, &cfg).unwrap();
            let built: Vec<SceneInputs> = [&s, &other]
                .into_iter()
                .map(|scene| graph.scene_inputs(scene, style, &cfg))
                .collect();
            for (cached, scene) in built.iter().zip([&s, &other]) {
                assert!(cached.map.pt2pt.len() + cached.map.pl2pl.len() > 0, "{id}");
                assert!(
                    *cached == fresh(scene, style, &cfg),
                    "{id} {style:?}: the cached map graph built other inputs"
                );
            }
            // Shared, not copied: both scenes hold the graph's map edge sets, and so does a batch
            // of one of them; a batch of both holds a copy with offsets
            // (`a_batch_is_its_scenes_side_by_side`).
            assert!(Arc::ptr_eq(&built[0].map, &built[1].map), "{id}");
            assert!(Arc::ptr_eq(
                &Batch::collate([&built[0]]).inputs.map,
                &built[0].map
            ));
            let both = Batch::collate([&built[0], &built[1]]);
            assert!(!Arc::ptr_eq(&both.inputs.map, &built[0].map));
            assert_eq!(both.inputs.map.pt2pl.len(), 2 * built[0].map.pt2pl.len());
        }
        let k8 = GraphConfig {
            pt2pt_k: Some(8),
            ..GraphConfig::lanet()
        };
        let graph = MapGraph::new(&s.map, MapStyle::Lanet, &k8).unwrap();
        let lanet = GraphConfig::lanet();
        assert!(
            graph.scene_inputs(&s, MapStyle::Lanet, &lanet) == fresh(&s, MapStyle::Lanet, &lanet)
        );
        assert!(graph.scene_inputs(&s, MapStyle::Qcnet, &k8) == fresh(&s, MapStyle::Qcnet, &k8));
    }
}

/// pl2a and pl2m are searched from the agents' side when no cap can bind: they hold exactly the
/// pairs closer than the radius (strictly), in (dst, src) order, as a brute-force search finds them.
#[test]
fn polygon_to_agent_edges_are_every_pair_within_the_radius() {
    for id in [SAMPLE, "fff0dc7c-2001-4393-a24e-bdbc4eab4fb0"] {
        let s = scene(id);
        let cfg = GraphConfig {
            targets: Targets::CurrentObserved,
            ..GraphConfig::lanet()
        };
        let f = SceneFeatures::from_scene(&s, MapStyle::Lanet);
        let x = SceneInputs::build(f.clone(), &cfg);
        let d2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
        let h = HISTORY_STEPS;
        let mut pl2a = Vec::new();
        for a in 0..f.num_agents() {
            for t in 0..h {
                if !f.agent_valid[a * T + t] {
                    continue;
                }
                for p in 0..f.num_polygons() {
                    let r = cfg.pl2a_radius as f64;
                    if d2(f.polygon_position[p], f.agent_position[a * T + t]) < r * r {
                        pl2a.push(((a * h + t) as u32, p as u32));
                    }
                }
            }
        }
        let got: Vec<(u32, u32)> = x.pl2a.dst.iter().copied().zip(x.pl2a.src.clone()).collect();
        assert!(!got.is_empty());
        assert_eq!(got, pl2a, "{id}: pl2a");
        let mut pl2m = Vec::new();
        for (k, &a) in x.targets.iter().enumerate() {
            for p in 0..f.num_polygons() {
                let r = cfg.pl2m_radius as f64;
                let q = f.agent_position[a as usize * T + HISTORY_STEPS - 1];
                if d2(f.polygon_position[p], q) < r * r {
                    pl2m.push((k as u32, p as u32));
                }
            }
        }
        let got: Vec<(u32, u32)> = x.pl2m.dst.iter().copied().zip(x.pl2m.src.clone()).collect();
        assert!(!got.is_empty());
        assert_eq!(got, pl2m, "{id}: pl2m");
    }
}

#[test]
fn pl2a_from_the_polygons_side_is_the_agents_side() {
    // With the cap below the agents of some step, pl2a is searched per step and capped per polygon;
    // with the cap still at or above the agents any polygon has in reach, it keeps every pair, so it
    // must give what the agents' side over runs of steps (`pl2a_from_agents`) gives with the default
    // cap.
    let mut exercised = 0;
    for id in [SAMPLE, "fff0dc7c-2001-4393-a24e-bdbc4eab4fb0"] {
        let s = scene(id);
        let f = SceneFeatures::from_scene(&s, MapStyle::Lanet);
        let h = HISTORY_STEPS;
        let r = GraphConfig::lanet().pl2a_radius as f64;
        let d2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
        let fr = &f;
        let valid_at =
            move |t: usize| (0..fr.num_agents()).filter(move |&a| fr.agent_valid[a * T + t]);
        let most_at_a_step = (0..h).map(|t| valid_at(t).count()).max().unwrap();
        let most_in_reach = (0..h)
            .flat_map(|t| {
                (0..fr.num_polygons()).map(move |p| {
                    valid_at(t)
                        .filter(|&a| {
                            d2(fr.polygon_position[p], fr.agent_position[a * T + t]) < r * r
                        })
                        .count()
                })
            })
            .max()
            .unwrap();
        if most_in_reach >= most_at_a_step {
            continue;
        }
        let cfg = |cap: usize| GraphConfig {
            targets: Targets::CurrentObserved,
            max_neighbours: cap,
            ..GraphConfig::lanet()
        };
        let agents_side = SceneInputs::build(f.clone(), &cfg(300)).pl2a;
        let polygons_side = SceneInputs::build(f.clone(), &cfg(most_in_reach.max(1))).pl2a;
        assert!(!agents_side.is_empty());
        assert_eq!(agents_side, polygons_side, "{id}");
        exercised += 1;
    }
    assert!(exercised > 0, "the test must reach the polygons' side");
}

/// With a cap that binds, each polygon keeps, per step, its `cap` nearest agents in reach (ties by
/// agent), as a brute-force search from the polygon's side finds them; pairs in (dst, src) order.
#[test]
fn a_binding_cap_keeps_each_polygons_nearest_agents_per_step() {
    let mut bound = 0;
    for id in [SAMPLE, "fff0dc7c-2001-4393-a24e-bdbc4eab4fb0"] {
        let s = scene(id);
        let f = SceneFeatures::from_scene(&s, MapStyle::Lanet);
        let h = HISTORY_STEPS;
        let cap = 3;
        let cfg = GraphConfig {
            targets: Targets::CurrentObserved,
            max_neighbours: cap,
            ..GraphConfig::lanet()
        };
        let r = cfg.pl2a_radius as f64;
        let d2 = |a: [f64; 2], b: [f64; 2]| {
            let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
            dx * dx + dy * dy
        };
        let mut want = Vec::new();
        for t in 0..h {
            let step: Vec<usize> = (0..f.num_agents())
                .filter(|&a| f.agent_valid[a * T + t])
                .collect();
            for p in 0..f.num_polygons() {
                let mut reach: Vec<(f64, usize)> = step
                    .iter()
                    .map(|&a| (d2(f.agent_position[a * T + t], f.polygon_position[p]), a))
                    .filter(|&(d, _)| d < r * r)
                    .collect();
                if step.len() > cap && reach.len() > cap {
                    bound += 1;
                    reach.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
                    reach.truncate(cap);
                }
                want.extend(reach.iter().map(|&(_, a)| ((a * h + t) as u32, p as u32)));
            }
        }
        want.sort_unstable();
        let x = SceneInputs::build(f.clone(), &cfg);
        let got: Vec<(u32, u32)> = x.pl2a.dst.iter().copied().zip(x.pl2a.src.clone()).collect();
        assert!(!got.is_empty());
        assert_eq!(got, want, "{id}: pl2a with a cap of {cap}");
    }
    assert!(bound > 0, "the cap must bind somewhere");
}

/// Graph building splits its edge sets into blocks when it runs on a thread of a rayon pool (the
/// serving prepare pool, `graph::build`): the sets must be those built in sequence, bit for bit,
/// for real scenes (tens of agents, thousands of points: several blocks), a crowded one and
/// synthetic ones, fresh and on a cached map graph.
#[test]
fn graph_building_on_a_pool_builds_what_one_thread_builds() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let mut ids: Vec<String> = std::fs::read_dir(data("av2/scenarios"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    ids.sort();
    let mut scenes: Vec<Scene> = ids.iter().map(|id| scene(id)).collect();
    scenes.push(dense_scene());
    scenes.extend(lanet::scene::synth::generate_batch(
        7,
        3,
        &lanet::scene::synth::SynthConfig::default(),
    ));
    let shipped = lanet::model::Config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small/config.json"),
    )
    .unwrap()
    .graph_config(Targets::CurrentObserved);
    let mut blocks = 0;
    for s in &scenes {
        for (style, cfg) in [
            (MapStyle::Qcnet, GraphConfig::qcnet()),
            (MapStyle::Lanet, shipped.clone()),
        ] {
            let fresh = || SceneInputs::build(SceneFeatures::from_scene(s, style), &cfg);
            let alone = fresh();
            assert!(
                pool.install(fresh) == alone,
                "{}: built on the pool, {style:?} differs",
                s.scenario_id
            );
            let graph = MapGraph::new(&s.map, style, &cfg).unwrap();
            let on_pool = pool.install(|| {
                MapGraph::new(&s.map, style, &cfg)
                    .unwrap()
                    .scene_inputs(s, style, &cfg)
            });
            assert!(
                on_pool == graph.scene_inputs(s, style, &cfg) && on_pool == alone,
                "{}: on a cached map graph built on the pool, {style:?} differs",
                s.scenario_id
            );
            blocks += usize::from(alone.features.num_agents() > 16)
                + usize::from(alone.features.num_points() > 1024);
        }
    }
    // Scenes large enough to be split (several blocks of agents and of points).
    assert!(blocks >= 8, "{blocks}");
}
