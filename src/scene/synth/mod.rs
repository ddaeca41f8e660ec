//! The synthetic driving world: procedural road networks (multi-lane straight and curved roads, 3- and
//! 4-way signalised intersections with turning lanes, bike lanes, crosswalks, drivable areas) as AV2
//! map archives, and 11 s of traffic on them (IDM car-following, route choice, lane changes only
//! across marks crossable from the vehicle's side, cyclists, pedestrians, parked cars and static
//! objects), seen through an AV2-like tracker (sensor range, fragments, noise, categories).
//!
//! Every scene has exactly one focal vehicle whose future is a manoeuvre (turn, through movement at an
//! intersection, lane change, braking or pulling away), the ego track `"AV"`, and passes
//! [`Scene::validate`]. Same seed → identical scene. The world keeps the rules that
//! [`rules::RuleChecker`] checks; the tests hold it to them over thousands of scenes.

pub mod faults;
mod geom;
mod network;
pub mod rules;
mod signals;
mod tracks;
mod traffic;
mod walkers;

pub use network::Layout;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use self::geom::wrap_angle;
use self::network::{Network, Turn};
use self::signals::Signals;
use self::tracks::{Role, Truth};
use self::traffic::{Chain, FocalSpawn, Mover, Traffic};
use crate::scene::av2::LogMap;
use crate::scene::types::Side;
#[cfg(debug_assertions)]
use crate::scene::Limits;
use crate::scene::{AgentType, Point, Scene, CURRENT_STEP};

/// Knobs of the synthetic world. The defaults give scenes shaped like the AV2 samples (README yardstick).
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Relative frequency (≥ 0) of 4-way intersections, T-junctions and plain road stretches.
    pub weight_four_way: f64,
    pub weight_three_way: f64,
    pub weight_road: f64,
    /// Chance that an intersection arm has a crosswalk.
    pub crosswalk_probability: f64,
    /// Scales vehicle and cyclist numbers (each scene also draws its own factor around this).
    pub traffic_density: f64,
    /// Scales pedestrian and static-object numbers.
    pub pedestrian_density: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            weight_four_way: 0.45,
            weight_three_way: 0.35,
            weight_road: 0.2,
            crosswalk_probability: 0.8,
            traffic_density: 1.0,
            pedestrian_density: 1.0,
        }
    }
}

/// What the focal agent does in the future (t = 5 … 11 s), from its true trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Manoeuvre {
    TurnLeft,
    TurnRight,
    /// Goes straight through an intersection.
    Straight,
    LaneChangeLeft,
    LaneChangeRight,
    /// Slows to below half its current speed (red light, queue).
    Brake,
    /// Gains more than 3 m/s (pulling away at green, leaving a queue).
    Accelerate,
    /// None of the above (only when no other candidate exists).
    Cruise,
}

impl Manoeuvre {
    pub fn as_str(self) -> &'static str {
        match self {
            Manoeuvre::TurnLeft => "turn_left",
            Manoeuvre::TurnRight => "turn_right",
            Manoeuvre::Straight => "straight",
            Manoeuvre::LaneChangeLeft => "lane_change_left",
            Manoeuvre::LaneChangeRight => "lane_change_right",
            Manoeuvre::Brake => "brake",
            Manoeuvre::Accelerate => "accelerate",
            Manoeuvre::Cruise => "cruise",
        }
    }

    pub const ALL: [Manoeuvre; 8] = [
        Manoeuvre::TurnLeft,
        Manoeuvre::TurnRight,
        Manoeuvre::Straight,
        Manoeuvre::LaneChangeLeft,
        Manoeuvre::LaneChangeRight,
        Manoeuvre::Brake,
        Manoeuvre::Accelerate,
        Manoeuvre::Cruise,
    ];
}

/// A generated scene with what only the generator knows.
#[derive(Clone, Debug)]
pub struct SynthScene {
    pub scene: Scene,
    /// The map archive the scene's map was converted from (what `scene::av2` writes as JSON).
    pub log_map: LogMap,
    pub layout: Layout,
    pub focal_manoeuvre: Manoeuvre,
}

/// The scenario id of a seed: a UUID-shaped hex string, distinct for distinct seeds.
pub fn scenario_id(seed: u64) -> String {
    // splitmix64 is a bijection on u64, so the first 64 bits alone keep seeds apart.
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let a = mix(seed);
    let b = mix(a);
    format!(
        "{:08x}-{:04x}-{:04x}-{:04x}-{:012x}",
        a >> 32,
        (a >> 16) & 0xffff,
        a & 0xffff,
        b >> 48,
        b & 0xffff_ffff_ffff
    )
}

/// One scene from a seed.
pub fn generate(seed: u64, config: &SynthConfig) -> Scene {
    generate_world(seed, config).scene
}

/// `count` scenes from seeds `seed, seed + 1, …` (so disjoint seed ranges give disjoint sets).
pub fn generate_batch(
    seed: u64,
    count: usize,
    config: &SynthConfig,
) -> impl Iterator<Item = Scene> {
    let config = config.clone();
    (0..count as u64).map(move |i| generate(seed.wrapping_add(i), &config))
}

/// The focal manoeuvre a scene is built around.
#[derive(Clone, Copy, Debug)]
enum Plan {
    Turn(Turn),
    LaneChange(bool),
    Stop,
    Go,
}

fn choose<T: Copy>(rng: &mut ChaCha8Rng, items: &[T]) -> Option<T> {
    (!items.is_empty()).then(|| items[rng.random_range(0..items.len())])
}

/// Where the focal starts and how the signals are timed so that `plan` happens in the future window.
fn plan_focal(
    plan: Plan,
    net: &Network,
    chains: &[Chain],
    signals: &mut Signals,
    rng: &mut ChaCha8Rng,
) -> Option<FocalSpawn> {
    let vehicle_chains: Vec<usize> = (0..chains.len()).filter(|&i| !chains[i].bike).collect();
    let with_stop: Vec<usize> = vehicle_chains
        .iter()
        .copied()
        .filter(|&i| chains[i].stop(net).is_some())
        .collect();
    let limit = |ci: usize| net.arms[chains[ci].arm].speed_limit;
    let spawn = |chain, x, v| FocalSpawn {
        chain,
        x,
        v,
        force_turn: None,
        lc_wish: None,
        clear_radius: 12.0,
        clear_ahead: false,
        clear_beside: vec![],
    };
    match plan {
        Plan::Turn(turn) => {
            let cands: Vec<usize> = with_stop
                .iter()
                .copied()
                .filter(|&i| {
                    let last = chains[i].lanes[chains[i].lanes.len() - 1];
                    net.lanes[last]
                        .succ
                        .iter()
                        .any(|&s| net.lanes[s].turn == turn)
                })
                .collect();
            let ci = choose(rng, &cands)?;
            let (xs, group) = chains[ci].stop(net)?;
            let v = rng.random_range(7.0..12.0f64).min(limit(ci));
            let x = (xs - v * rng.random_range(3.5..7.0)).max(2.0);
            signals.align_green_start(group, (xs - x) / v - rng.random_range(1.0..4.0));
            Some(FocalSpawn {
                force_turn: Some(turn),
                clear_ahead: true,
                ..spawn(ci, x, v)
            })
        }
        Plan::LaneChange(left) => {
            let side = if left { Side::Left } else { Side::Right };
            let mut order = vehicle_chains.clone();
            // Deterministic shuffle.
            for i in (1..order.len()).rev() {
                order.swap(i, rng.random_range(0..=i));
            }
            for ci in order {
                let c = &chains[ci];
                // First stretch ≥ 45 m where the neighbour exists and the mark allows crossing.
                let (mut at, mut start, mut found) = (0.0, None, None);
                for &l in &c.lanes {
                    let lane = &net.lanes[l];
                    let (nb, mark) = if left {
                        (lane.left, lane.left_mark)
                    } else {
                        (lane.right, lane.right_mark)
                    };
                    let len = lane.path.length();
                    if nb.is_some() && mark.crossable_from(side) {
                        let s = *start.get_or_insert((at, l));
                        if at + len - s.0 >= 45.0 {
                            found = Some((s.0, at + len, s.1));
                        }
                    } else {
                        if found.is_some() {
                            break;
                        }
                        start = None;
                    }
                    at += len;
                }
                let Some((xa, xb, first)) = found else {
                    continue;
                };
                // Start the manoeuvre at ~4 s so that the crossing (halfway) falls in the future,
                // with the crossable stretch and the road long enough for all of it.
                let v = rng.random_range(7.0..11.0f64).min(limit(ci));
                let x = (xa + 3.0 - v * 4.0).max(2.0);
                let x4 = x + v * 4.0;
                let len = c.length(net);
                // A chain that ends at the map edge must also keep the focal on the map for 11 s.
                let ends = net.lanes[c.lanes[c.lanes.len() - 1]].succ.is_empty();
                if x4 < xa
                    || x4 + 40.0 > xb
                    || x4 + 75.0 > len
                    || (ends && x + 11.0 * 1.15 * limit(ci) > len)
                {
                    continue;
                }
                let nb = if left {
                    net.lanes[first].left
                } else {
                    net.lanes[first].right
                };
                let beside = chains
                    .iter()
                    .position(|o| nb.is_some_and(|n| o.lanes.contains(&n)));
                if let Some((_, group)) = c.stop(net) {
                    signals.align_green_start(group, rng.random_range(0.0..3.0));
                }
                return Some(FocalSpawn {
                    lc_wish: Some((left, rng.random_range(38..=46))),
                    clear_beside: beside.into_iter().collect(),
                    ..spawn(ci, x, v)
                });
            }
            None
        }
        Plan::Stop => {
            let ci = choose(rng, &with_stop)?;
            let (xs, group) = chains[ci].stop(net)?;
            let v = rng.random_range(8.0..13.0f64).min(limit(ci) * 1.05);
            let x = (xs - v * rng.random_range(6.5..9.5)).max(2.0);
            let t_arrive = (xs - x) / v;
            if t_arrive < 5.5 {
                return None;
            }
            signals.align_green_end(group, rng.random_range(2.5..4.5f64).min(t_arrive - 2.0));
            Some(spawn(ci, x, v))
        }
        Plan::Go => {
            let ci = choose(rng, &with_stop)?;
            let (xs, group) = chains[ci].stop(net)?;
            let x = xs - 3.0 - rng.random_range(0..=2) as f64 * 7.5;
            if x < 2.0 {
                return None;
            }
            // Green shortly before the current step: the focal is just pulling away at t = 4.9 s.
            signals.align_green_start(group, rng.random_range(3.0..4.8));
            Some(FocalSpawn {
                clear_radius: 5.0,
                ..spawn(ci, x, 0.0)
            })
        }
    }
}

/// What a mover does in the future window.
fn classify(m: &Mover) -> Manoeuvre {
    if let Some(&(_, left)) = m.crossings.iter().find(|(k, _)| *k > CURRENT_STEP) {
        return if left {
            Manoeuvre::LaneChangeLeft
        } else {
            Manoeuvre::LaneChangeRight
        };
    }
    let poses: Vec<_> = m.track[CURRENT_STEP..].iter().flatten().collect();
    let (Some(first), Some(last)) = (poses.first(), poses.last()) else {
        return Manoeuvre::Cruise;
    };
    let turn = wrap_angle(last.heading - first.heading);
    if turn > 0.5 {
        return Manoeuvre::TurnLeft;
    }
    if turn < -0.5 {
        return Manoeuvre::TurnRight;
    }
    if m.turns
        .iter()
        .any(|&(k, t)| k > CURRENT_STEP - 5 && t == Turn::Straight)
    {
        return Manoeuvre::Straight;
    }
    let v_now = first.vel.norm();
    let speeds = poses.iter().map(|p| p.vel.norm());
    let v_min = speeds.clone().fold(f64::INFINITY, f64::min);
    let v_max = speeds.fold(0.0, f64::max);
    if v_now > 2.5 && v_min < 0.5 * v_now {
        Manoeuvre::Brake
    } else if v_max > v_now + 3.0 {
        Manoeuvre::Accelerate
    } else {
        Manoeuvre::Cruise
    }
}

fn present_throughout(m: &Mover) -> bool {
    m.track.iter().all(|p| p.is_some())
}

/// One attempt at a scene; None when the focal or the AV could not be found (the caller retries).
fn attempt(
    rng: &mut ChaCha8Rng,
    config: &SynthConfig,
    relaxed: bool,
) -> Option<(Network, Vec<crate::scene::Agent>, Manoeuvre)> {
    let net = network::build(rng, config);
    let widest = net
        .arms
        .iter()
        .map(|a| a.u_left - a.u_right)
        .fold(0.0, f64::max);
    let walk = if net.crosswalks.is_empty() {
        0.0
    } else {
        (widest / 1.25 + 3.0).max(8.0)
    };
    let mut signals = Signals::random(rng, net.groups, walk);
    let chains = traffic::chains(&net);
    let plans: Vec<Plan> = if net.layout == Layout::Road {
        vec![
            Plan::LaneChange(true),
            Plan::LaneChange(false),
            Plan::Stop,
            Plan::Go,
            Plan::Go,
        ]
    } else {
        vec![
            Plan::Turn(Turn::Left),
            Plan::Turn(Turn::Left),
            Plan::Turn(Turn::Right),
            Plan::Turn(Turn::Right),
            Plan::Turn(Turn::Straight),
            Plan::LaneChange(true),
            Plan::LaneChange(false),
            Plan::LaneChange(true),
            Plan::LaneChange(false),
            Plan::Stop,
            Plan::Go,
        ]
    };
    let mut spawn = None;
    for _ in 0..4 {
        let plan = plans[rng.random_range(0..plans.len())];
        spawn = plan_focal(plan, &net, &chains, &mut signals, rng);
        if spawn.is_some() {
            break;
        }
    }
    let density = config.traffic_density * rng.random_range(0.5..1.3);
    let mut sim = Traffic::new(&net, &signals);
    let planned = sim.populate(rng, density, spawn.as_ref());
    sim.run(rng);
    let movers = &sim.movers;

    let eligible = |i: usize| {
        let m = &movers[i];
        m.agent_type == AgentType::Vehicle && present_throughout(m)
    };
    let good = |i: usize| {
        let label = classify(&movers[i]);
        (relaxed || label != Manoeuvre::Cruise).then_some(label)
    };
    let focal = planned
        .filter(|&i| eligible(i))
        .and_then(|i| good(i).map(|l| (i, l)))
        .or_else(|| {
            let others: Vec<(usize, Manoeuvre)> = (0..movers.len())
                .filter(|&i| eligible(i))
                .filter_map(|i| good(i).map(|l| (i, l)))
                .collect();
            choose(rng, &others)
        });
    let (focal, manoeuvre) = focal?;
    // The AV: a vehicle present throughout, among the three nearest to the focal now.
    let focal_now = movers[focal].track[CURRENT_STEP]?.p;
    let mut near: Vec<(f64, usize)> = (0..movers.len())
        .filter(|&i| i != focal && eligible(i))
        .filter_map(|i| {
            let d = (movers[i].track[CURRENT_STEP]?.p - focal_now).norm();
            (d < 60.0).then_some((d, i))
        })
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    near.truncate(3);
    let av = choose(rng, &near)?.1;

    let ped_density = config.pedestrian_density * rng.random_range(0.3..1.5);
    let actors = walkers::populate(&net, &signals, ped_density, rng);
    let mut truths: Vec<Truth> = movers
        .iter()
        .enumerate()
        .map(|(i, m)| Truth {
            agent_type: m.agent_type,
            track: &m.track,
            role: if i == focal {
                Role::Focal
            } else if i == av {
                Role::Av
            } else {
                Role::Other
            },
        })
        .collect();
    truths.extend(actors.iter().map(|a| Truth {
        agent_type: a.agent_type,
        track: &a.track,
        role: Role::Other,
    }));
    let agents = tracks::build(&truths, rng);
    drop(sim);
    Some((net, agents, manoeuvre))
}

/// One scene with its map archive, layout and focal manoeuvre.
pub fn generate_world(seed: u64, config: &SynthConfig) -> SynthScene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // An attempt fails when no vehicle does anything but cruise or none is there to be the AV; the
    // next one draws a new world from the same stream (so the seed still decides everything). After
    // a few, any focal future is accepted and sparse-traffic configs get normal traffic.
    const STRICT: usize = 12;
    const RELAXED: usize = 100;
    let dense = SynthConfig {
        traffic_density: config.traffic_density.max(1.0),
        ..config.clone()
    };
    let found = (0..STRICT)
        .find_map(|_| attempt(&mut rng, config, false))
        .or_else(|| (0..RELAXED).find_map(|_| attempt(&mut rng, &dense, true)));
    let Some((net, mut agents, manoeuvre)) = found else {
        // With normal traffic an attempt fails only when no two vehicles stay on the map for 11 s;
        // a hundred failures in a row mean the generator is broken, not unlucky.
        panic!("synthetic world: no scene with a focal vehicle and an AV for seed {seed}");
    };
    // Place the scene somewhere in a city-sized frame, as AV2 coordinates are.
    let (dx, dy) = (
        rng.random_range(-4000.0..4000.0),
        rng.random_range(-4000.0..4000.0),
    );
    let mut log_map = net.log_map;
    translate_map(&mut log_map, dx, dy);
    for a in &mut agents {
        for s in a.history.iter_mut().chain(a.future.iter_mut().flatten()) {
            if s.observed {
                s.x += dx;
                s.y += dy;
            }
        }
    }
    let start_timestamp_ns = (1.6e18 + rng.random_range(0.0..1.0e17f64)).round();
    let scene = Scene {
        scenario_id: scenario_id(seed),
        city: "synthetic".to_string(),
        start_timestamp_ns,
        agents,
        map: log_map.to_map(),
    };
    // Validation costs more than generating (it formats a field name per coordinate), so release
    // builds rely on the tests, which validate thousands of generated scenes.
    #[cfg(debug_assertions)]
    let scene = {
        let mut scene = scene;
        if let Err(e) = scene.validate(&Limits::default()) {
            panic!("synthetic scene {seed} is invalid (a generator bug): {e}");
        }
        scene
    };
    SynthScene {
        scene,
        log_map,
        layout: net.layout,
        focal_manoeuvre: manoeuvre,
    }
}

fn translate_map(map: &mut LogMap, dx: f64, dy: f64) {
    let shift = |pts: &mut Vec<Point>| {
        for p in pts {
            p.x += dx;
            p.y += dy;
        }
    };
    for l in map.lane_segments.values_mut() {
        if let Some(c) = l.centerline.as_mut() {
            shift(c);
        }
        shift(&mut l.left_lane_boundary);
        shift(&mut l.right_lane_boundary);
    }
    for c in map.pedestrian_crossings.values_mut() {
        shift(&mut c.edge1);
        shift(&mut c.edge2);
    }
    for a in map.drivable_areas.values_mut() {
        shift(&mut a.area_boundary);
    }
}
