//! The synthetic world: determinism, validity and the rules of the road over thousands of scenes,
//! and a checker that is shown to catch violations.

use std::collections::{BTreeMap, HashSet};

use lanet::scene::synth::rules::{RuleChecker, Side, Violation};
use lanet::scene::synth::{
    generate, generate_batch, generate_world, scenario_id, Manoeuvre, SynthConfig,
};
use lanet::scene::{AgentCategory, AgentType, ElementClass, Limits, MarkType, State, TOTAL_STEPS};

fn full_track(a: &lanet::scene::Agent) -> Vec<State> {
    let mut s = a.history.clone();
    s.extend(a.future.iter().flatten().copied());
    s
}

#[test]
fn the_seed_decides_the_scene() {
    let c = SynthConfig::default();
    let a = generate(42, &c);
    assert_eq!(a, generate(42, &c));
    let b = generate(43, &c);
    assert_ne!(a, b);
    assert_ne!(a.scenario_id, b.scenario_id);
    assert_eq!(a.scenario_id, scenario_id(42));
    let batch: Vec<_> = generate_batch(42, 2, &c).collect();
    assert_eq!(batch, vec![a, b]);
    let ids: HashSet<String> = (0..20_000).map(scenario_id).collect();
    assert_eq!(ids.len(), 20_000);
    assert!(ids
        .iter()
        .all(|id| id.len() == 36 && id.matches('-').count() == 4));
}

#[test]
fn thousands_of_scenes_are_valid_keep_the_rules_and_vary_the_focal_future() {
    let c = SynthConfig::default();
    let n = 2000;
    let mut manoeuvres: BTreeMap<Manoeuvre, usize> = BTreeMap::new();
    let mut categories: BTreeMap<AgentCategory, usize> = BTreeMap::new();
    let mut marks: BTreeMap<MarkType, usize> = BTreeMap::new();
    let mut violations = vec![];
    for seed in 10_000..10_000 + n {
        let w = generate_world(seed, &c);
        let mut scene = w.scene.clone();
        let report = scene
            .validate(&Limits::default())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        assert_eq!(report.dropped_relations, 0, "seed {seed}");
        assert_eq!(
            scene.map.count(ElementClass::LaneCenterline),
            w.log_map.lane_segments.len()
        );
        assert_eq!(
            scene.map.count(ElementClass::Crosswalk),
            w.log_map.pedestrian_crossings.len()
        );
        assert!(scene.map.count(ElementClass::RoadEdge) > 0);

        let focal: Vec<_> = scene
            .agents
            .iter()
            .filter(|a| a.category == AgentCategory::Focal)
            .collect();
        assert_eq!(focal.len(), 1, "seed {seed}");
        assert_eq!(focal[0].agent_type, AgentType::Vehicle);
        assert!(
            full_track(focal[0]).iter().all(|s| s.observed),
            "seed {seed}: focal not full"
        );
        let av: Vec<_> = scene.agents.iter().filter(|a| a.id == "AV").collect();
        assert_eq!(av.len(), 1, "seed {seed}");
        assert_eq!(av[0].category, AgentCategory::Unscored);
        assert!(full_track(av[0]).iter().all(|s| s.observed));
        for a in &scene.agents {
            let t = full_track(a);
            assert_eq!(t.len(), TOTAL_STEPS);
            assert!(
                t.iter().filter(|s| s.observed).count() >= 2,
                "seed {seed}: empty track"
            );
            if a.category == AgentCategory::Scored {
                assert!(t.iter().all(|s| s.observed));
            }
            *categories.entry(a.category).or_default() += 1;
        }
        for l in w
            .log_map
            .lane_segments
            .values()
            .filter(|l| !l.is_intersection)
        {
            *marks.entry(l.left_lane_mark_type).or_default() += 1;
            *marks.entry(l.right_lane_mark_type).or_default() += 1;
        }
        *manoeuvres.entry(w.focal_manoeuvre).or_default() += 1;
        violations.extend(
            RuleChecker::new(&w.log_map)
                .check_scene(&w.scene)
                .into_iter()
                .map(|v| (seed, v)),
        );
    }
    assert!(
        violations.is_empty(),
        "{} violations, first: {:?}",
        violations.len(),
        &violations[..violations.len().min(5)]
    );

    // Multi-modal focal futures: every manoeuvre shows up, cruising (the fallback) almost never.
    let share = |m: Manoeuvre| *manoeuvres.get(&m).unwrap_or(&0) as f64 / n as f64;
    for m in [
        Manoeuvre::TurnLeft,
        Manoeuvre::TurnRight,
        Manoeuvre::Straight,
        Manoeuvre::LaneChangeLeft,
        Manoeuvre::LaneChangeRight,
        Manoeuvre::Brake,
        Manoeuvre::Accelerate,
    ] {
        assert!(share(m) > 0.03, "{m:?}: {manoeuvres:?}");
    }
    assert!(share(Manoeuvre::Cruise) < 0.02, "{manoeuvres:?}");
    // Most tracks are fragments, as in AV2.
    let total: usize = categories.values().sum();
    assert!(
        categories[&AgentCategory::Fragment] as f64 > 0.6 * total as f64,
        "{categories:?}"
    );
    assert_eq!(categories[&AgentCategory::Focal], n as usize);
    // The marks really differ: dashed and solid dividers and the yellow centre lines all occur.
    let sides: usize = marks.values().sum();
    for m in [
        MarkType::DashedWhite,
        MarkType::SolidWhite,
        MarkType::DoubleSolidYellow,
        MarkType::DashedYellow,
    ] {
        assert!(
            marks.get(&m).copied().unwrap_or(0) as f64 > 0.03 * sides as f64,
            "{m:?}: {marks:?}"
        );
    }
}

#[test]
fn the_checker_catches_violations_in_generated_scenes() {
    let c = SynthConfig::default();
    let mut checked_solid = 0;
    let mut checked_dashed = 0;
    for seed in 0..20 {
        let w = generate_world(seed, &c);
        let checker = RuleChecker::new(&w.log_map);
        for lane in w
            .log_map
            .lane_segments
            .values()
            .filter(|l| !l.is_intersection)
        {
            // Drive from the lane's centre straight across its left boundary, 1.2 m beyond it.
            let cl = lane.centerline.as_ref().unwrap();
            let k = cl.len() / 2;
            let (c0, b0) = (cl[k], lane.left_lane_boundary[k]);
            let (dx, dy) = (b0.x - c0.x, b0.y - c0.y);
            let d = dx.hypot(dy);
            let track: Vec<State> = (0..=10)
                .map(|i| {
                    let f = i as f64 / 10.0 * (d + 1.2) / d;
                    State {
                        x: c0.x + dx * f,
                        y: c0.y + dy * f,
                        observed: true,
                        ..State::default()
                    }
                })
                .collect();
            let v = checker.check_track("x", &track);
            let crossed_own = v.iter().any(|v| {
                matches!(v, Violation::CrossedBoundary { lane_id, side: Side::Left, .. } if *lane_id == lane.id)
            });
            if lane.left_lane_mark_type.crossable_from(Side::Left) {
                assert!(
                    !crossed_own,
                    "seed {seed}: lane {} {:?}: {v:?}",
                    lane.id, lane.left_lane_mark_type
                );
                checked_dashed += 1;
            } else {
                assert!(
                    crossed_own,
                    "seed {seed}: lane {} {:?} not flagged",
                    lane.id, lane.left_lane_mark_type
                );
                checked_solid += 1;
            }
        }
        // The focal's future moved 500 m away leaves the road.
        let mut scene = w.scene.clone();
        let focal = scene
            .agents
            .iter_mut()
            .find(|a| a.category == AgentCategory::Focal)
            .unwrap();
        for s in focal.future.as_mut().unwrap() {
            s.x += 500.0;
            s.y += 500.0;
        }
        let v = checker.check_scene(&scene);
        assert!(
            v.iter().any(|v| matches!(v, Violation::OffRoad { .. })),
            "seed {seed}"
        );
    }
    assert!(
        checked_solid > 100 && checked_dashed > 100,
        "{checked_solid} {checked_dashed}"
    );
}

/// Prints the world's statistics and speed (for reports):
/// `cargo test --release --test synth statistics -- --ignored --nocapture`.
#[test]
#[ignore]
fn statistics() {
    let config = SynthConfig::default();
    let n = 1000;
    let t0 = std::time::Instant::now();
    let worlds: Vec<_> = (0..n).map(|s| generate_world(s, &config)).collect();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{n} scenes in {secs:.2} s = {:.0} scenes/s (one thread)",
        n as f64 / secs
    );
    let mut by_type: BTreeMap<AgentType, usize> = BTreeMap::new();
    let mut by_cat: BTreeMap<AgentCategory, usize> = BTreeMap::new();
    let mut man: BTreeMap<Manoeuvre, usize> = BTreeMap::new();
    let mut layouts: BTreeMap<String, usize> = BTreeMap::new();
    let mut marks: BTreeMap<MarkType, usize> = BTreeMap::new();
    let mut lane_types: BTreeMap<String, usize> = BTreeMap::new();
    let mut q: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    let (mut viol, mut close_pairs, mut intersection_lanes, mut all_lanes) = (0, 0, 0, 0);
    for w in &worlds {
        *layouts.entry(format!("{:?}", w.layout)).or_default() += 1;
        *man.entry(w.focal_manoeuvre).or_default() += 1;
        let mut push = |k: &'static str, v: f64| q.entry(k).or_default().push(v);
        push("tracks per scene", w.scene.agents.len() as f64);
        push(
            "lane segments per scene",
            w.log_map.lane_segments.len() as f64,
        );
        push(
            "crosswalks per scene",
            w.log_map.pedestrian_crossings.len() as f64,
        );
        push("map elements per scene", w.scene.map.elements.len() as f64);
        push("map points per scene", w.scene.map.num_points() as f64);
        for l in w.log_map.lane_segments.values() {
            all_lanes += 1;
            intersection_lanes += l.is_intersection as usize;
            *lane_types.entry(l.lane_type.to_string()).or_default() += 1;
            *marks.entry(l.left_lane_mark_type).or_default() += 1;
            *marks.entry(l.right_lane_mark_type).or_default() += 1;
            let c = l.centerline.as_ref().unwrap();
            let len: f64 = c
                .windows(2)
                .map(|p| (p[1].x - p[0].x).hypot(p[1].y - p[0].y))
                .sum();
            push("lane segment length (m)", len);
        }
        for a in &w.scene.agents {
            *by_type.entry(a.agent_type).or_default() += 1;
            *by_cat.entry(a.category).or_default() += 1;
            let t = full_track(a);
            push(
                "observed steps per track",
                t.iter().filter(|s| s.observed).count() as f64,
            );
            if let Some(s) = a.current() {
                let v = s.vx.hypot(s.vy);
                match a.agent_type {
                    AgentType::Vehicle => push("vehicle speed at t=49 (m/s)", v),
                    AgentType::Pedestrian => push("pedestrian speed at t=49", v),
                    AgentType::Cyclist => push("cyclist speed at t=49", v),
                    _ => {}
                }
            }
            if a.category == AgentCategory::Focal {
                let (c, e) = (t[49], t[109]);
                let v = c.vx.hypot(c.vy);
                push("focal speed at t=49", v);
                let path: f64 = t[49..]
                    .windows(2)
                    .map(|p| (p[1].x - p[0].x).hypot(p[1].y - p[0].y))
                    .sum();
                push("focal distance travelled in 6 s (m)", path);
                let (px, py) = (c.x + c.vx * 6.0, c.y + c.vy * 6.0);
                push(
                    "focal constant-velocity endpoint error (m)",
                    (px - e.x).hypot(py - e.y),
                );
            }
        }
        // Lane-bound agents closer than 2 m centre to centre while both move (a collision proxy).
        let movers: Vec<Vec<State>> = w
            .scene
            .agents
            .iter()
            .filter(|a| {
                matches!(
                    a.agent_type,
                    AgentType::Vehicle | AgentType::Bus | AgentType::Motorcyclist
                )
            })
            .map(full_track)
            .collect();
        for i in 0..movers.len() {
            for j in i + 1..movers.len() {
                let hit = (0..TOTAL_STEPS).any(|k| {
                    let (a, b) = (movers[i][k], movers[j][k]);
                    a.observed
                        && b.observed
                        && a.vx.hypot(a.vy) > 1.0
                        && b.vx.hypot(b.vy) > 1.0
                        && (a.x - b.x).hypot(a.y - b.y) < 2.0
                });
                close_pairs += hit as usize;
            }
        }
        viol += RuleChecker::new(&w.log_map).check_scene(&w.scene).len();
    }
    println!("layouts {layouts:?}");
    println!("agents by type {by_type:?}");
    println!("agents by category {by_cat:?}");
    println!("focal manoeuvres {man:?}");
    println!(
        "lane types {lane_types:?}, in intersections {:.0} %",
        100.0 * intersection_lanes as f64 / all_lanes as f64
    );
    println!("mark types (lane sides) {marks:?}");
    for (k, v) in &mut q {
        v.sort_by(|a, b| a.total_cmp(b));
        let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        println!(
            "{k}: min {:.1} p10 {:.1} median {:.1} p90 {:.1} max {:.1}",
            at(0.0),
            at(0.1),
            at(0.5),
            at(0.9),
            at(1.0)
        );
    }
    println!("moving vehicle pairs closer than 2 m: {close_pairs}; rule violations: {viol}");
}

/// Written and read back, a generated scene keeps its map and tracks (to float printing precision:
/// the JSON map may lose the last bit of a coordinate).
#[test]
fn generated_scenes_round_trip_through_av2_files() {
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(1.0);
    let dir = tempfile::tempdir().unwrap();
    for seed in 0..5 {
        let w = generate_world(seed, &SynthConfig::default());
        let sub = dir.path().join(&w.scene.scenario_id);
        lanet::scene::av2::write_scenario(&w.scene, &sub).unwrap();
        let back = lanet::scene::av2::read_scenario_dir(&sub).unwrap();
        assert_eq!(back.scenario_id, w.scene.scenario_id);
        let (a, b) = (&back.map, &w.scene.map);
        assert_eq!(a.relations, b.relations, "seed {seed}");
        assert_eq!(a.elements.len(), b.elements.len(), "seed {seed}");
        for (x, y) in a.elements.iter().zip(&b.elements) {
            assert_eq!(
                (x.id, x.kind.class()),
                (y.id, y.kind.class()),
                "seed {seed}"
            );
            assert_eq!(x.points.len(), y.points.len());
            for (p, q) in x.points.iter().zip(&y.points) {
                assert!(
                    close(p.x, q.x) && close(p.y, q.y),
                    "seed {seed}: {p:?} vs {q:?}"
                );
            }
        }
        let mut agents = w.scene.agents.clone();
        agents.sort_by(|a, b| a.id.cmp(&b.id));
        assert_eq!(back.agents.len(), agents.len());
        for (x, y) in back.agents.iter().zip(&agents) {
            assert_eq!(
                (&x.id, x.agent_type, x.category),
                (&y.id, y.agent_type, y.category)
            );
            let (sx, sy) = (full_track(x), full_track(y));
            for (p, q) in sx.iter().zip(&sy) {
                assert_eq!(p.observed, q.observed, "seed {seed}: track {}", x.id);
                if p.observed {
                    assert!(close(p.x, q.x) && close(p.y, q.y) && close(p.heading, q.heading));
                    assert!(close(p.vx, q.vx) && close(p.vy, q.vy));
                }
            }
        }
    }
}

#[test]
fn extreme_configs_still_give_valid_scenes() {
    let empty = SynthConfig {
        traffic_density: 0.0,
        pedestrian_density: 0.0,
        ..SynthConfig::default()
    };
    let roads = SynthConfig {
        weight_four_way: 0.0,
        weight_three_way: 0.0,
        weight_road: 1.0,
        ..SynthConfig::default()
    };
    for seed in 0..30 {
        for (c, road_only) in [(&empty, false), (&roads, true)] {
            let w = generate_world(seed, c);
            let mut scene = w.scene.clone();
            scene.validate(&Limits::default()).unwrap();
            assert_eq!(
                scene.focal().map(|a| a.agent_type),
                Some(AgentType::Vehicle)
            );
            assert!(scene.agents.iter().any(|a| a.id == "AV"));
            if road_only {
                assert_eq!(w.layout, lanet::scene::synth::Layout::Road);
            }
            assert!(RuleChecker::new(&w.log_map)
                .check_scene(&w.scene)
                .is_empty());
        }
    }
}
