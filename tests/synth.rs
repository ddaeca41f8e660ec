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

#[test]
#[ignore]
/// Prints the world's statistics and speed (for reports):
/// `cargo test --release --test synth statistics -- --ignored --nocapture`.
fn statistics() {
    let config = SynthConfig::default();
    let n = 1000;
    let t0 = std::time::Instant::now();
    let worlds: Vec<_> = (0..n).map(|s| generate_world(s, &config)).collect();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{n} scenes in {secs:.2} s = {:.0} scenes/s",
        n as f64 / secs
    );
    let mut by_type = BTreeMap::new();
    let mut by_cat = BTreeMap::new();
    let mut man = BTreeMap::new();
    let mut tracks = vec![];
    let mut lanes = vec![];
    let mut cws = vec![];
    let mut veh_speed = vec![];
    let mut ped_speed = vec![];
    let mut viol = 0;
    for w in &worlds {
        tracks.push(w.scene.agents.len());
        lanes.push(w.log_map.lane_segments.len());
        cws.push(w.log_map.pedestrian_crossings.len());
        *man.entry(w.focal_manoeuvre).or_insert(0) += 1;
        for a in &w.scene.agents {
            *by_type.entry(a.agent_type).or_insert(0) += 1;
            *by_cat.entry(a.category).or_insert(0) += 1;
            if let Some(s) = a.current() {
                let v = s.vx.hypot(s.vy);
                match a.agent_type {
                    AgentType::Vehicle => veh_speed.push(v),
                    AgentType::Pedestrian => ped_speed.push(v),
                    _ => {}
                }
            }
        }
        let v = RuleChecker::new(&w.log_map).check_scene(&w.scene);
        viol += v.len();
        if !v.is_empty() {
            println!("{}: {:?}", w.scene.scenario_id, &v[..v.len().min(3)]);
        }
    }
    let q = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[((v.len() - 1) as f64 * p) as usize]
    };
    let mut t: Vec<f64> = tracks.iter().map(|&x| x as f64).collect();
    let mut l: Vec<f64> = lanes.iter().map(|&x| x as f64).collect();
    let mut c: Vec<f64> = cws.iter().map(|&x| x as f64).collect();
    println!(
        "tracks/scene min {} median {} max {}",
        q(&mut t, 0.0),
        q(&mut t, 0.5),
        q(&mut t, 1.0)
    );
    println!(
        "lanes/scene min {} median {} max {}",
        q(&mut l, 0.0),
        q(&mut l, 0.5),
        q(&mut l, 1.0)
    );
    println!(
        "crosswalks/scene min {} median {} max {}",
        q(&mut c, 0.0),
        q(&mut c, 0.5),
        q(&mut c, 1.0)
    );
    println!("by type {by_type:?}");
    println!("by category {by_cat:?}");
    println!("focal manoeuvres {man:?}");
    println!(
        "vehicle speed at t=49: median {:.2} p90 {:.2}",
        q(&mut veh_speed, 0.5),
        q(&mut veh_speed, 0.9)
    );
    println!(
        "pedestrian speed at t=49: median {:.2} p90 {:.2}",
        q(&mut ped_speed, 0.5),
        q(&mut ped_speed, 0.9)
    );
    println!("violations {viol}");
}
