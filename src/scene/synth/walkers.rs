//! Road users off the lane graph: pedestrians (walking or standing on sidewalks, crossing at
//! crosswalks during the walk phase), parked vehicles on the shoulders, and static objects (street
//! furniture, construction cones, parked bicycles, unclassified background).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::geom::{RefLine, V2};
use super::network::{Arm, Network};
use super::signals::Signals;
use super::traffic::{Pose, DT};
use crate::scene::{AgentType, TOTAL_STEPS};

/// An agent with a precomputed true track.
#[derive(Clone, Debug)]
pub struct Actor {
    pub agent_type: AgentType,
    pub track: Vec<Option<Pose>>,
}

fn still(agent_type: AgentType, p: V2, heading: f64) -> Actor {
    let pose = Pose {
        p,
        heading,
        vel: V2::default(),
    };
    Actor {
        agent_type,
        track: vec![Some(pose); TOTAL_STEPS],
    }
}

/// A sidewalk offset `extra` metres beyond the road edge on the left or right side of an arm.
fn sidewalk(arm: &Arm, left: bool, extra: f64) -> f64 {
    if left {
        arm.u_left + extra
    } else {
        arm.u_right - extra
    }
}

/// Walks along an arm at offset `u` from station `s0` with signed speed `speed` (m/s along s).
fn walk_along(
    refl: &RefLine,
    u: f64,
    s0: f64,
    speed: f64,
    sway: f64,
    rng: &mut ChaCha8Rng,
) -> Actor {
    let phase = rng.random_range(0.0..std::f64::consts::TAU);
    let mut track = vec![None; TOTAL_STEPS];
    let standing_heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    for (k, slot) in track.iter_mut().enumerate() {
        let t = k as f64 * DT;
        let s = s0 + speed * t;
        if !(0.0..=refl.length).contains(&s) {
            continue;
        }
        let du = sway * (phase + t * 1.7).sin();
        let (_, tan) = refl.pose(s);
        let vel = tan * speed + tan.left() * (sway * 1.7 * (phase + t * 1.7).cos());
        let heading = if speed.abs() > 0.1 {
            vel.angle()
        } else {
            standing_heading
        };
        *slot = Some(Pose {
            p: refl.at(s, u + du),
            heading,
            vel: if speed.abs() > 0.1 {
                vel
            } else {
                V2::default()
            },
        });
    }
    Actor {
        agent_type: AgentType::Pedestrian,
        track,
    }
}

/// A pedestrian waiting at one end of a crosswalk who crosses when the walk phase leaves enough
/// time, then walks on along the far sidewalk.
fn crosser(net: &Network, cw: usize, signals: &Signals, rng: &mut ChaCha8Rng) -> Actor {
    let c = net.crosswalks[cw];
    let arm = &net.arms[c.arm];
    let s = rng.random_range(c.s0 + 0.4..c.s1 - 0.4);
    let from_left = rng.random_bool(0.5);
    let (ua, ub) = if from_left {
        (arm.u_left + 1.2, arm.u_right - 1.2)
    } else {
        (arm.u_right - 1.2, arm.u_left + 1.2)
    };
    let speed = rng.random_range(1.0..1.7);
    let width = (ub - ua).abs();
    let onward = if rng.random_bool(0.5) { speed } else { -speed };
    let mut track = vec![None; TOTAL_STEPS];
    let (mut u, mut st, mut crossing, mut done) = (ua, s, false, false);
    let dir = (ub - ua).signum();
    let wait_heading = {
        let (_, t) = arm.refl.pose(s);
        (t.left() * dir).angle()
    };
    for (k, slot) in track.iter_mut().enumerate() {
        let t = k as f64 * DT;
        let (_, tan) = arm.refl.pose(st.clamp(0.0, arm.refl.length));
        let mut vel = V2::default();
        let mut heading = wait_heading;
        if !crossing && !done && signals.walk_left(t) * speed > 0.6 * width {
            crossing = true;
        }
        if crossing {
            u += dir * speed * DT;
            vel = tan.left() * (dir * speed);
            heading = vel.angle();
            if (u - ub) * dir >= 0.0 {
                crossing = false;
                done = true;
            }
        } else if done {
            st += onward * DT;
            vel = tan * onward;
            heading = vel.angle();
        }
        if !(0.0..=arm.refl.length).contains(&st) {
            break;
        }
        *slot = Some(Pose {
            p: arm.refl.at(st, u),
            heading,
            vel,
        });
    }
    Actor {
        agent_type: AgentType::Pedestrian,
        track,
    }
}

/// All off-lane actors of a scene; `density` scales their numbers.
pub fn populate(
    net: &Network,
    signals: &Signals,
    density: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<Actor> {
    let mut out = vec![];
    let speed = Normal::new(1.4, 0.3).expect("valid normal");
    let count = |rng: &mut ChaCha8Rng, max: f64| (rng.random::<f64>() * max * density) as usize;
    // Sidewalk pedestrians: a fifth stand still (waiting, talking); crossers wait for the walk phase.
    for _ in 0..count(rng, 20.0) {
        let arm = &net.arms[rng.random_range(0..net.arms.len())];
        let u = sidewalk(arm, rng.random_bool(0.5), rng.random_range(1.5..4.5));
        let s0 = rng.random_range(2.0..arm.refl.length - 2.0);
        let v = if rng.random_bool(0.2) {
            0.0
        } else {
            let v: f64 = speed.sample(rng);
            v.clamp(0.5, 2.2) * if rng.random_bool(0.5) { 1.0 } else { -1.0 }
        };
        let sway = if v == 0.0 { 0.0 } else { 0.05 };
        out.push(walk_along(&arm.refl, u, s0, v, sway, rng));
    }
    for cw in 0..net.crosswalks.len() {
        for _ in 0..count(rng, 2.0) {
            out.push(crosser(net, cw, signals, rng));
        }
    }
    for arm in &net.arms {
        let (_, t_end) = arm.refl.pose(0.0);
        let base = t_end.angle();
        for (shoulder, heading) in [
            (arm.shoulder_out, base),
            (arm.shoulder_in, base + std::f64::consts::PI),
        ] {
            let Some((u, _)) = shoulder else { continue };
            if !rng.random_bool(0.75) {
                continue;
            }
            // Parked cars bumper to bumper with gaps, away from the junction.
            let mut s = rng.random_range(30.0..45.0);
            while s < arm.refl.length - 5.0 {
                if rng.random_bool(0.6 * density.min(1.0)) {
                    let (_, tan) = arm.refl.pose(s);
                    let h = tan.angle() + (heading - base) + rng.random_range(-0.03..0.03);
                    let p = arm.refl.at(s, u + rng.random_range(-0.15..0.15));
                    out.push(still(AgentType::Vehicle, p, h));
                }
                s += rng.random_range(6.5..9.0);
            }
        }
    }
    let spot = |rng: &mut ChaCha8Rng, near: f64, far: f64| {
        let arm = &net.arms[rng.random_range(0..net.arms.len())];
        let u = sidewalk(arm, rng.random_bool(0.5), rng.random_range(near..far));
        let s = rng.random_range(1.0..arm.refl.length - 1.0);
        (
            arm.refl.at(s, u),
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        )
    };
    for (ty, max, near, far) in [
        (AgentType::Static, 10.0, 0.5, 5.0),
        (AgentType::RiderlessBicycle, 4.0, 1.0, 4.0),
        (AgentType::Background, 7.0, 4.0, 15.0),
        (AgentType::Unknown, 1.0, 1.0, 10.0),
    ] {
        for _ in 0..count(rng, max) {
            let (p, h) = spot(rng, near, far);
            out.push(still(ty, p, h));
        }
    }
    // A short row of construction cones on a shoulder (or just off the road edge).
    if rng.random_bool(0.15) {
        let arm = &net.arms[rng.random_range(0..net.arms.len())];
        let u = arm
            .shoulder_out
            .map(|(u, _)| u)
            .unwrap_or(arm.u_right - 0.8);
        let mut s = rng.random_range(20.0..arm.refl.length - 20.0);
        for _ in 0..rng.random_range(2..6) {
            out.push(still(AgentType::Construction, arm.refl.at(s, u), 0.0));
            s += rng.random_range(2.0..4.0);
        }
    }
    out
}
