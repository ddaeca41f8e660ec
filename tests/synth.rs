//! The synthetic world: determinism, validity and the rules of the road over thousands of scenes.

use std::collections::BTreeMap;

use lanet::scene::synth::rules::{RuleChecker, Violation};
use lanet::scene::synth::{generate, generate_world, Manoeuvre, SynthConfig};
use lanet::scene::{AgentCategory, AgentType, CURRENT_STEP};

#[test]
#[ignore]
fn statistics() {
    let config = SynthConfig::default();
    let n = 1000;
    let t0 = std::time::Instant::now();
    let worlds: Vec<_> = (0..n).map(|s| generate_world(s, &config)).collect();
    let secs = t0.elapsed().as_secs_f64();
    println!("{n} scenes in {secs:.2} s = {:.0} scenes/s", n as f64 / secs);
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
    println!("tracks/scene min {} median {} max {}", q(&mut t, 0.0), q(&mut t, 0.5), q(&mut t, 1.0));
    println!("lanes/scene min {} median {} max {}", q(&mut l, 0.0), q(&mut l, 0.5), q(&mut l, 1.0));
    println!("crosswalks/scene min {} median {} max {}", q(&mut c, 0.0), q(&mut c, 0.5), q(&mut c, 1.0));
    println!("by type {by_type:?}");
    println!("by category {by_cat:?}");
    println!("focal manoeuvres {man:?}");
    println!("vehicle speed at t=49: median {:.2} p90 {:.2}", q(&mut veh_speed, 0.5), q(&mut veh_speed, 0.9));
    println!("pedestrian speed at t=49: median {:.2} p90 {:.2}", q(&mut ped_speed, 0.5), q(&mut ped_speed, 0.9));
    println!("violations {viol}");
    let _ = (CURRENT_STEP, AgentCategory::Focal, generate, Manoeuvre::Cruise, |v: Violation| v);
}
