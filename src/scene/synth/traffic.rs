//! Vehicles and cyclists on the lane graph: IDM car-following (leaders, red signals and turn speeds
//! as obstacles), route choice at intersections, and lane changes that start only where the mark
//! between the lanes is crossable from the vehicle's side over the whole stretch where it will cross.

use std::collections::VecDeque;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp};

use super::geom::V2;
use super::network::{Layout, Network, Turn};
use super::signals::Signals;
use crate::scene::types::Side;
use crate::scene::{AgentType, LaneType, TOTAL_STEPS};

pub const DT: f64 = 0.1;
/// How far ahead a driver looks for leaders, signals and turns, m.
const HORIZON: f64 = 110.0;
const MAX_BRAKE: f64 = 9.0;
/// Movers appear and vanish this far inside the map edge, so noisy positions stay on the road.
const EDGE_MARGIN: f64 = 1.5;

/// A true (noise-free) state at one step.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    pub p: V2,
    pub heading: f64,
    pub vel: V2,
}

/// Intelligent Driver Model parameters plus the body length.
#[derive(Clone, Copy, Debug)]
pub struct Idm {
    pub v0: f64,
    pub a: f64,
    pub b: f64,
    pub headway: f64,
    pub s0: f64,
    pub len: f64,
}

impl Idm {
    pub fn sample(rng: &mut ChaCha8Rng, ty: AgentType, speed_limit: f64) -> Self {
        let f = rng.random_range(0.8..1.15);
        let (v0, a, len) = match ty {
            AgentType::Cyclist => (rng.random_range(3.0..7.0), 1.0, 1.8),
            AgentType::Bus => (speed_limit * 0.85 * f, 0.8, 12.0),
            AgentType::Motorcyclist => (speed_limit * 1.1 * f, 2.5, 2.2),
            _ => (
                speed_limit * f,
                rng.random_range(1.0..2.0),
                rng.random_range(4.2..5.3),
            ),
        };
        Idm {
            v0,
            a,
            b: rng.random_range(2.0..3.0),
            headway: rng.random_range(1.0..1.8),
            s0: rng.random_range(1.5..3.0),
            len,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct LaneChange {
    d0: f64,
    t0: f64,
    dur: f64,
    left: bool,
    crossed: bool,
    /// Progress through the manoeuvre, 0..1.
    tau: f64,
}

/// A vehicle or cyclist on the lane graph.
#[derive(Clone, Debug)]
pub struct Mover {
    pub agent_type: AgentType,
    pub lane: usize,
    pub dist: f64,
    pub v: f64,
    lat: f64,
    lc: Option<LaneChange>,
    plan: VecDeque<usize>,
    pub idm: Idm,
    pub alive: bool,
    /// The movement this mover takes at the next intersection (the focal's planned manoeuvre).
    pub force_turn: Option<Turn>,
    /// A lane change this mover wants: (to the left, not before this step).
    pub lc_wish: Option<(bool, usize)>,
    /// True states per step (None before it appears or after it left the map).
    pub track: Vec<Option<Pose>>,
    /// Steps at which it crossed into a neighbouring lane, and whether to the left.
    pub crossings: Vec<(usize, bool)>,
    /// Steps at which it entered an intersection lane, with the movement.
    pub turns: Vec<(usize, Turn)>,
}

impl Mover {
    pub fn new(agent_type: AgentType, lane: usize, dist: f64, v: f64, idm: Idm) -> Self {
        Mover {
            agent_type,
            lane,
            dist,
            v,
            lat: 0.0,
            lc: None,
            plan: VecDeque::new(),
            idm,
            alive: true,
            force_turn: None,
            lc_wish: None,
            track: vec![None; TOTAL_STEPS],
            crossings: vec![],
            turns: vec![],
        }
    }
}

/// A road lane chain: the pieces of one lane of one arm, in travel order.
#[derive(Clone, Debug)]
pub struct Chain {
    pub lanes: Vec<usize>,
    pub arm: usize,
    pub bike: bool,
    /// Starts at the edge of the map: traffic flows in here.
    pub entry: bool,
}

impl Chain {
    pub fn length(&self, net: &Network) -> f64 {
        self.lanes.iter().map(|&l| net.lanes[l].path.length()).sum()
    }

    /// Lane and distance along it at chain distance `x` (None beyond the ends).
    pub fn locate(&self, net: &Network, x: f64) -> Option<(usize, f64)> {
        if x < 0.0 {
            return None;
        }
        let mut at = 0.0;
        for &l in &self.lanes {
            let len = net.lanes[l].path.length();
            if x < at + len {
                return Some((l, x - at));
            }
            at += len;
        }
        None
    }

    /// Chain distance and signal group of the chain's stop line, if it has one.
    pub fn stop(&self, net: &Network) -> Option<(f64, usize)> {
        let mut at = 0.0;
        for &l in &self.lanes {
            if let Some(s) = net.lanes[l].stop {
                return Some((at + s.dist, s.group));
            }
            at += net.lanes[l].path.length();
        }
        None
    }
}

/// All road lane chains of a network.
pub fn chains(net: &Network) -> Vec<Chain> {
    let mut out = vec![];
    let road = net.layout == Layout::Road;
    for (ai, arm) in net.arms.iter().enumerate() {
        for (c, bike) in arm
            .out_lanes
            .iter()
            .map(|c| (c, false))
            .chain(arm.out_bike.iter().map(|c| (c, true)))
        {
            out.push(Chain {
                lanes: c.clone(),
                arm: ai,
                bike,
                entry: road,
            });
        }
        for (c, bike) in arm
            .in_lanes
            .iter()
            .map(|c| (c, false))
            .chain(arm.in_bike.iter().map(|c| (c, true)))
        {
            out.push(Chain {
                lanes: c.iter().rev().copied().collect(),
                arm: ai,
                bike,
                entry: true,
            });
        }
    }
    out
}

/// How the focal vehicle enters the world.
#[derive(Clone, Debug)]
pub struct FocalSpawn {
    pub chain: usize,
    pub x: f64,
    pub v: f64,
    pub force_turn: Option<Turn>,
    pub lc_wish: Option<(bool, usize)>,
    /// Other traffic on the focal's chain keeps at least this far from its start.
    pub clear_radius: f64,
    /// Keep the focal's own chain free downstream of it (turn and through manoeuvres).
    pub clear_ahead: bool,
    /// Chains where other traffic keeps 40 m away from the focal's start (lane changes).
    pub clear_beside: Vec<usize>,
}

fn smootherstep(x: f64) -> (f64, f64) {
    let x = x.clamp(0.0, 1.0);
    (
        x * x * x * (x * (x * 6.0 - 15.0) + 10.0),
        30.0 * x * x * (x - 1.0) * (x - 1.0),
    )
}

pub struct Traffic<'a> {
    net: &'a Network,
    signals: &'a Signals,
    pub chains: Vec<Chain>,
    pub movers: Vec<Mover>,
    occ: Vec<Vec<(usize, f64)>>,
    /// Entry lanes with their inflow rate (movers per second).
    inflow: Vec<(usize, f64, bool, f64)>,
}

impl<'a> Traffic<'a> {
    pub fn new(net: &'a Network, signals: &'a Signals) -> Self {
        Traffic {
            net,
            signals,
            chains: chains(net),
            movers: vec![],
            occ: vec![vec![]; net.lanes.len()],
            inflow: vec![],
        }
    }

    fn speed_limit(&self, chain: &Chain) -> f64 {
        self.net.arms[chain.arm].speed_limit
    }

    fn vehicle_type(rng: &mut ChaCha8Rng) -> AgentType {
        let x: f64 = rng.random();
        if x < 0.025 {
            AgentType::Bus
        } else if x < 0.035 {
            AgentType::Motorcyclist
        } else {
            AgentType::Vehicle
        }
    }

    /// Places the initial traffic (queues at red signals, moving traffic elsewhere) and the focal
    /// vehicle; returns the focal's mover index.
    pub fn populate(
        &mut self,
        rng: &mut ChaCha8Rng,
        density: f64,
        focal: Option<&FocalSpawn>,
    ) -> Option<usize> {
        let net = self.net;
        let mut focal_idx = None;
        for ci in 0..self.chains.len() {
            let chain = self.chains[ci].clone();
            let len = chain.length(net);
            let limit = self.speed_limit(&chain);
            let mut cands: Vec<(f64, f64, AgentType)> = vec![];
            if chain.bike {
                let n = (rng.random::<f64>() * 2.4 * density) as usize;
                for _ in 0..n {
                    cands.push((
                        rng.random_range(EDGE_MARGIN..len - EDGE_MARGIN),
                        rng.random_range(3.0..6.5),
                        AgentType::Cyclist,
                    ));
                }
                cands.sort_by(|a, b| b.0.total_cmp(&a.0));
                cands.dedup_by(|a, b| (a.0 - b.0).abs() < 8.0);
            } else {
                let stop = chain.stop(net);
                let red_stop = stop.filter(|&(_, g)| !self.signals.is_green(g, 0.0));
                let mut x = len - 3.0;
                let mut lead_v = limit;
                let gap_mean = 22.0 / density.max(0.1);
                let exp = Exp::new(1.0 / gap_mean).expect("positive rate");
                let mut queued = false;
                loop {
                    let ty = Self::vehicle_type(rng);
                    let v_des = limit * rng.random_range(0.8..1.0);
                    if let Some((xs, _)) = red_stop {
                        if !queued && x < xs + 6.0 {
                            // A standing queue at the red light.
                            queued = true;
                            let q = (rng.random::<f64>() * 6.0 * density) as usize;
                            x = xs - 3.0;
                            for _ in 0..q {
                                cands.push((x, 0.0, ty));
                                x -= rng.random_range(6.5..8.5);
                            }
                            lead_v = 0.0;
                        }
                    }
                    let gap = 8.0 + lead_v * 1.4 + exp.sample(rng);
                    x -= gap;
                    // Stay clear of the map edge (the drivable area ends there).
                    if x < EDGE_MARGIN {
                        break;
                    }
                    let mut v = v_des.min(lead_v + (gap - 6.0) / 1.5).max(0.0);
                    if let Some((xs, _)) = red_stop {
                        if x < xs {
                            v = v.min((2.0 * 2.5 * (xs - x - 3.0).max(0.0)).sqrt());
                        }
                    }
                    cands.push((x, v, ty));
                    lead_v = v;
                }
            }
            // Keep other traffic out of the focal's way.
            if let Some(f) = focal {
                cands.retain(|&(x, _, _)| {
                    if f.chain == ci {
                        (x - f.x).abs() > f.clear_radius && !(f.clear_ahead && x > f.x)
                    } else if f.clear_beside.contains(&ci) {
                        (x - f.x).abs() > 40.0
                    } else {
                        true
                    }
                });
            }
            for (x, v, ty) in cands {
                if let Some((lane, dist)) = chain.locate(net, x) {
                    let idm = Idm::sample(rng, ty, limit);
                    self.movers.push(Mover::new(ty, lane, dist, v, idm));
                }
            }
            if let Some(f) = focal.filter(|f| f.chain == ci) {
                if let Some((lane, dist)) = chain.locate(net, f.x) {
                    let mut idm = Idm::sample(rng, AgentType::Vehicle, limit);
                    idm.v0 = idm.v0.max(f.v);
                    let mut m = Mover::new(AgentType::Vehicle, lane, dist, f.v, idm);
                    m.force_turn = f.force_turn;
                    m.lc_wish = f.lc_wish;
                    focal_idx = Some(self.movers.len());
                    self.movers.push(m);
                }
            }
            if chain.entry {
                let rate = if chain.bike {
                    rng.random_range(0.0..0.05)
                } else {
                    density * rng.random_range(0.03..0.15)
                };
                self.inflow.push((chain.lanes[0], rate, chain.bike, limit));
            }
        }
        focal_idx
    }

    fn pose(&self, m: &Mover) -> Pose {
        let lane = &self.net.lanes[m.lane];
        let (c, t) = lane.path.pose(m.dist);
        let n = t.left();
        let lat_rate = match m.lc {
            Some(lc) => -lc.d0 * smootherstep(lc.tau).1 / lc.dur,
            None => 0.0,
        };
        let vel = t * m.v + n * lat_rate;
        let heading = if vel.norm() > 0.3 {
            vel.angle()
        } else {
            t.angle()
        };
        Pose {
            p: c + n * m.lat,
            heading,
            vel,
        }
    }

    fn extend_plan(&mut self, i: usize, rng: &mut ChaCha8Rng) {
        let net = self.net;
        let m = &mut self.movers[i];
        let mut ahead = net.lanes[m.lane].path.length() - m.dist
            + m.plan
                .iter()
                .map(|&l| net.lanes[l].path.length())
                .sum::<f64>();
        let mut last = m.plan.back().copied().unwrap_or(m.lane);
        while ahead < HORIZON {
            let succ = &net.lanes[last].succ;
            let next = match succ.len() {
                0 => return,
                1 => succ[0],
                _ => {
                    let forced = m
                        .force_turn
                        .and_then(|t| succ.iter().copied().find(|&s| net.lanes[s].turn == t));
                    forced.unwrap_or_else(|| {
                        let w = |s: usize| match net.lanes[s].turn {
                            Turn::Straight => 0.55,
                            _ => 0.225,
                        };
                        let total: f64 = succ.iter().map(|&s| w(s)).sum();
                        let mut x = rng.random::<f64>() * total;
                        for &s in succ {
                            if x < w(s) {
                                return s;
                            }
                            x -= w(s);
                        }
                        succ[succ.len() - 1]
                    })
                }
            };
            m.plan.push_back(next);
            ahead += net.lanes[next].path.length();
            last = next;
        }
    }

    /// IDM acceleration of mover `i` at time `t`, with the gap and speed of its leader (if any).
    fn accel(&self, i: usize, t: f64) -> (f64, Option<(f64, f64)>) {
        let net = self.net;
        let m = &self.movers[i];
        let v = m.v;
        let p = m.idm;
        let v0 = p.v0.min(net.lanes[m.lane].speed_cap).max(0.5);
        let mut a_cap = f64::INFINITY;
        let mut obstacle: Option<(f64, f64, f64)> = None; // (gap, speed, standstill distance)
        let mut leader: Option<(f64, f64)> = None;
        let mut stop_seen = false;
        let mut offset = -m.dist;
        for (idx, l) in std::iter::once(m.lane)
            .chain(m.plan.iter().copied())
            .enumerate()
        {
            let lane = &net.lanes[l];
            if idx > 0 && lane.speed_cap < v {
                let d = offset.max(2.0);
                a_cap = a_cap.min((lane.speed_cap * lane.speed_cap - v * v) / (2.0 * d));
            }
            if let (false, Some(stop)) = (stop_seen, lane.stop) {
                let gap = offset + stop.dist - p.len / 2.0;
                if gap > -1.0 {
                    stop_seen = true;
                    if !self.signals.is_green(stop.group, t)
                        && (v * v / (2.0 * gap.max(0.1)) < 4.5 || v < 3.0)
                    {
                        obstacle = Some((gap.max(0.05), 0.0, 0.5));
                    }
                }
            }
            if leader.is_none() {
                let mut best: Option<(f64, f64)> = None;
                for &(j, d) in &self.occ[l] {
                    if j == i || (idx == 0 && d <= m.dist) {
                        continue;
                    }
                    let gap = offset + d - (p.len + self.movers[j].idm.len) / 2.0;
                    if best.is_none_or(|b| gap < b.0) {
                        best = Some((gap, self.movers[j].v));
                    }
                }
                leader = best;
            }
            offset += lane.path.length();
            if offset > HORIZON {
                break;
            }
        }
        if let Some((g, lv)) = leader {
            if obstacle.is_none_or(|o| g < o.0) {
                obstacle = Some((g, lv, p.s0));
            }
        }
        let mut acc = p.a * (1.0 - (v / v0).powi(4));
        if let Some((gap, lv, s0)) = obstacle {
            let s_star = s0 + (v * p.headway + v * (v - lv) / (2.0 * (p.a * p.b).sqrt())).max(0.0);
            acc -= p.a * (s_star / gap.max(0.05)).powi(2);
        }
        (acc.min(a_cap).clamp(-MAX_BRAKE, p.a), leader)
    }

    /// Starts a lane change of mover `i` if the mark allows it from this side over the stretch where
    /// the vehicle will cross, the road goes on long enough to finish, and the target lane has room.
    fn try_lane_change(&mut self, i: usize, left: bool, t: f64, rng: &mut ChaCha8Rng) -> bool {
        let net = self.net;
        let m = &self.movers[i];
        let cur = &net.lanes[m.lane];
        if cur.is_intersection || cur.lane_type != LaneType::Vehicle || m.v < 3.0 {
            return false;
        }
        let Some(target) = (if left { cur.left } else { cur.right }) else {
            return false;
        };
        let dur = rng.random_range(3.5..5.5);
        let a = m.idm.a;
        // Crossing happens halfway through the manoeuvre; allow for speeding up meanwhile.
        let need_cross = m.v * dur / 2.0 + 0.5 * a * (dur / 2.0).powi(2) + 6.0;
        let need_total = m.v * dur + 0.5 * a * dur * dur + 10.0;
        let side = if left { Side::Left } else { Side::Right };
        let mut l = m.lane;
        let mut covered = -m.dist;
        loop {
            let lane = &net.lanes[l];
            let mark = if left {
                lane.left_mark
            } else {
                lane.right_mark
            };
            if covered < need_cross && !mark.crossable_from(side) {
                return false;
            }
            covered += lane.path.length();
            if covered >= need_total {
                break;
            }
            match lane.succ.as_slice() {
                [n] if !net.lanes[*n].is_intersection => l = *n,
                _ => return false,
            }
        }
        let tl = &net.lanes[target];
        let td = m.dist * tl.path.length() / cur.path.length();
        let road_next = |l: &[usize]| match l {
            [n] if !net.lanes[*n].is_intersection => Some(*n),
            _ => None,
        };
        let mut around = vec![(target, 0.0)];
        if let Some(n) = road_next(&tl.succ) {
            around.push((n, tl.path.length()));
        }
        if let Some(pv) = road_next(&tl.pred) {
            around.push((pv, -net.lanes[pv].path.length()));
        }
        for (lane, shift) in around {
            for &(j, d) in &self.occ[lane] {
                if j == i {
                    continue;
                }
                let o = &self.movers[j];
                let rel = d + shift - td;
                let gap = rel.abs() - (m.idm.len + o.idm.len) / 2.0;
                let need = if rel >= 0.0 {
                    4.0 + 0.6 * m.v + (m.v - o.v).max(0.0)
                } else {
                    4.0 + 0.8 * o.v + 1.5 * (o.v - m.v).max(0.0)
                };
                if gap < need {
                    return false;
                }
            }
        }
        let (pc, _) = cur.path.pose(m.dist);
        let (pt, tt) = tl.path.pose(td);
        let d0 = (pc - pt).dot(tt.left());
        let m = &mut self.movers[i];
        m.lane = target;
        m.dist = td;
        m.lat = d0;
        m.plan.clear();
        m.lc = Some(LaneChange {
            d0,
            t0: t,
            dur,
            left,
            crossed: false,
            tau: 0.0,
        });
        true
    }

    fn build_occupancy(&mut self) {
        for o in &mut self.occ {
            o.clear();
        }
        let net = self.net;
        for (i, m) in self.movers.iter().enumerate() {
            if !m.alive {
                continue;
            }
            self.occ[m.lane].push((i, m.dist));
            // Halfway through a lane change the vehicle still blocks the lane it is leaving.
            if let Some(lc) = m.lc {
                if m.lat.abs() > 0.5 {
                    let lane = &net.lanes[m.lane];
                    if let Some(src) = if lc.left { lane.right } else { lane.left } {
                        let d = m.dist * net.lanes[src].path.length() / lane.path.length();
                        self.occ[src].push((i, d));
                    }
                }
            }
        }
    }

    /// Runs the whole 11 s.
    pub fn run(&mut self, rng: &mut ChaCha8Rng) {
        for k in 0..TOTAL_STEPS {
            let t = k as f64 * DT;
            self.build_occupancy();
            for i in 0..self.movers.len() {
                if self.movers[i].alive {
                    let pose = self.pose(&self.movers[i]);
                    self.movers[i].track[k] = Some(pose);
                }
            }
            if k + 1 == TOTAL_STEPS {
                break;
            }
            let mut accs = vec![0.0; self.movers.len()];
            for (i, slot) in accs.iter_mut().enumerate() {
                if !self.movers[i].alive {
                    continue;
                }
                self.extend_plan(i, rng);
                let (acc, leader) = self.accel(i, t);
                *slot = acc;
                let m = &self.movers[i];
                if m.lc.is_none() && m.agent_type != AgentType::Cyclist {
                    if let Some((left, from)) = m.lc_wish {
                        if k >= from && self.try_lane_change(i, left, t, rng) {
                            self.movers[i].lc_wish = None;
                        }
                    } else {
                        let blocked = leader.is_some_and(|(g, lv)| g < 35.0 && lv < m.idm.v0 - 3.0);
                        let rate = if blocked { 0.25 } else { 0.015 };
                        if rng.random::<f64>() < rate * DT {
                            let left = rng.random_bool(0.5);
                            if !self.try_lane_change(i, left, t, rng) {
                                self.try_lane_change(i, !left, t, rng);
                            }
                        }
                    }
                }
            }
            for (i, &acc) in accs.iter().enumerate() {
                self.advance(i, acc, t + DT, k + 1, rng);
            }
            self.spawn(rng);
        }
    }

    fn advance(&mut self, i: usize, acc: f64, t_next: f64, step: usize, rng: &mut ChaCha8Rng) {
        let net = self.net;
        let m = &mut self.movers[i];
        if !m.alive {
            return;
        }
        let v1 = (m.v + acc * DT).max(0.0);
        m.dist += (m.v + v1) / 2.0 * DT;
        m.v = v1;
        if let Some(mut lc) = m.lc {
            lc.tau = ((t_next - lc.t0) / lc.dur).min(1.0);
            m.lat = lc.d0 * (1.0 - smootherstep(lc.tau).0);
            if !lc.crossed && m.lat.abs() < lc.d0.abs() / 2.0 {
                lc.crossed = true;
                m.crossings.push((step, lc.left));
            }
            m.lc = (lc.tau < 1.0).then_some(lc);
        }
        loop {
            let m = &self.movers[i];
            let lane = &net.lanes[m.lane];
            let len = lane.path.length();
            if lane.succ.is_empty() && m.dist > len - EDGE_MARGIN {
                // Left the map (or the end of a lane that goes nowhere).
                self.movers[i].alive = false;
                return;
            }
            if m.dist < len {
                return;
            }
            if m.plan.is_empty() {
                self.extend_plan(i, rng);
            }
            let m = &mut self.movers[i];
            let Some(next) = m.plan.pop_front() else {
                m.alive = false;
                return;
            };
            m.dist -= len;
            m.lane = next;
            if net.lanes[next].turn != Turn::None {
                m.turns.push((step, net.lanes[next].turn));
            }
        }
    }

    /// New traffic entering at the map edge.
    fn spawn(&mut self, rng: &mut ChaCha8Rng) {
        for k in 0..self.inflow.len() {
            let (lane, rate, bike, limit) = self.inflow[k];
            if rng.random::<f64>() >= rate * DT {
                continue;
            }
            if self.occ[lane].iter().any(|&(_, d)| d < 20.0) {
                continue;
            }
            let ty = if bike {
                AgentType::Cyclist
            } else {
                Self::vehicle_type(rng)
            };
            let idm = Idm::sample(rng, ty, limit);
            let v = idm.v0 * rng.random_range(0.7..0.95);
            self.movers.push(Mover::new(ty, lane, EDGE_MARGIN, v, idm));
        }
    }
}
