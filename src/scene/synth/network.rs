//! Procedural road networks: a 4-way or 3-way signalised intersection, or a plain road stretch with a
//! mid-block crosswalk, built from road "arms" (multi-lane roads along a straight or circular reference
//! line). The result is both the AV2 [`LogMap`] (what the files and the model see) and the lane graph the
//! traffic simulation drives on (same lanes, same geometry, indices instead of ids).

use std::collections::BTreeMap;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::geom::{bezier, offset, resample, wrap_angle, Polyline, RefLine, V2};
use super::SynthConfig;
use crate::scene::av2::{DrivableArea, LaneSegment, LogMap, PedestrianCrossing};
use crate::scene::{LaneType, MarkType, Point};

/// Centerline and boundary vertices are at most this far apart (AV2 centerlines: ~1–2 m).
const VERTEX_SPACING: f64 = 1.5;
/// Bézier control distance of straight-through connectors, as a fraction of the chord.
const STRAIGHT_CONTROL: f64 = 0.33;
/// The same for turns: 0.39 of the chord makes a 90° turn a near-circular arc.
const TURN_CONTROL: f64 = 0.39;
/// Lateral acceleration a vehicle accepts in a turn; sets the speed cap of turning connectors.
const TURN_LATERAL_ACCEL: f64 = 2.8;

/// The movement a lane makes through an intersection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Turn {
    /// A road lane, not an intersection connector.
    None,
    Straight,
    Left,
    Right,
}

/// A stop line on a lane: vehicles wait there while signal `group` is not green.
#[derive(Clone, Copy, Debug)]
pub struct Stop {
    pub dist: f64,
    pub group: usize,
}

/// One lane segment of the lane graph (index = position in [`Network::lanes`]).
#[derive(Clone, Debug)]
pub struct Lane {
    pub id: u64,
    pub lane_type: LaneType,
    pub is_intersection: bool,
    pub path: Polyline,
    pub succ: Vec<usize>,
    pub pred: Vec<usize>,
    /// Same-direction vehicle-lane neighbours: the only lanes a lane change can go to.
    pub left: Option<usize>,
    pub right: Option<usize>,
    pub left_mark: MarkType,
    pub right_mark: MarkType,
    pub turn: Turn,
    /// Highest comfortable speed on this lane (turn connectors), m/s.
    pub speed_cap: f64,
    pub stop: Option<Stop>,
}

/// A road arm: lanes on both sides of a reference line; outgoing lanes (right of the line) run along
/// it, incoming lanes (left) against it. Lane indices count from the centre line outwards.
#[derive(Clone, Debug)]
pub struct Arm {
    pub refl: RefLine,
    /// Road-edge offsets: `u_left` > 0 (incoming side), `u_right` < 0 (outgoing side).
    pub u_left: f64,
    pub u_right: f64,
    /// `[lane][piece]`, pieces in station order (so incoming lanes are travelled from the last piece).
    pub out_lanes: Vec<Vec<usize>>,
    pub in_lanes: Vec<Vec<usize>>,
    pub out_bike: Option<Vec<usize>>,
    pub in_bike: Option<Vec<usize>>,
    /// Parking shoulders: (centre offset, width) on the outgoing / incoming side.
    pub shoulder_out: Option<(f64, f64)>,
    pub shoulder_in: Option<(f64, f64)>,
    pub speed_limit: f64,
}

/// A crosswalk across an arm between stations `s0` and `s1`.
#[derive(Clone, Copy, Debug)]
pub struct Crosswalk {
    pub arm: usize,
    pub s0: f64,
    pub s1: f64,
}

/// The kind of road network of a scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// A signalised 4-way intersection.
    FourWay,
    /// A signalised T-junction.
    ThreeWay,
    /// A straight or curved road with a signalised mid-block crosswalk.
    Road,
}

/// The whole synthetic map.
#[derive(Clone, Debug)]
pub struct Network {
    pub layout: Layout,
    pub lanes: Vec<Lane>,
    pub arms: Vec<Arm>,
    pub crosswalks: Vec<Crosswalk>,
    /// Signal groups (one per intersection arm; one for a road's mid-block crossing).
    pub groups: usize,
    pub log_map: LogMap,
}

/// Per-direction lane layout of a road (direction 0 is "outgoing" on the road's first arm).
struct RoadSpec {
    lanes: [usize; 2],
    lane_w: f64,
    bike_w: Option<f64>,
    shoulder: [Option<f64>; 2],
    /// Centre mark as the leftmost lane of direction 0 sees it (its left boundary).
    centre: MarkType,
    divider: [MarkType; 2],
    /// Whether dividers turn solid within `SOLID_ZONE` of an intersection or crossing.
    solid_near_stop: bool,
    speed_limit: f64,
}

/// Length of the solid-white zone before intersections and crossings, m.
const SOLID_ZONE: f64 = 30.0;

/// The same mark seen from the opposite direction (AV2 names mixed marks left line first).
fn flipped(m: MarkType) -> MarkType {
    match m {
        MarkType::DashSolidYellow => MarkType::SolidDashYellow,
        MarkType::SolidDashYellow => MarkType::DashSolidYellow,
        MarkType::DashSolidWhite => MarkType::SolidDashWhite,
        MarkType::SolidDashWhite => MarkType::DashSolidWhite,
        m => m,
    }
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[(T, f64)]) -> T {
    let total: f64 = items.iter().map(|(_, w)| w).sum();
    let mut x = rng.random::<f64>() * total;
    for (item, w) in items {
        if x < *w {
            return *item;
        }
        x -= w;
    }
    items[items.len() - 1].0
}

fn road_spec(rng: &mut ChaCha8Rng, max_lanes: usize) -> RoadSpec {
    let mut count = || pick(rng, &[(1usize, 0.4), (2, 0.42), (3, 0.18)]).min(max_lanes);
    let lanes = [count(), count()];
    let divider = |rng: &mut ChaCha8Rng| {
        pick(
            rng,
            &[
                (MarkType::DashedWhite, 0.55),
                (MarkType::SolidWhite, 0.25),
                (MarkType::DashSolidWhite, 0.1),
                (MarkType::SolidDashWhite, 0.1),
            ],
        )
    };
    let shoulder = |rng: &mut ChaCha8Rng| rng.random_bool(0.45).then(|| rng.random_range(2.2..2.8));
    RoadSpec {
        lanes,
        lane_w: rng.random_range(3.2..3.8),
        bike_w: rng.random_bool(0.35).then(|| rng.random_range(1.5..2.0)),
        shoulder: [shoulder(rng), shoulder(rng)],
        centre: pick(
            rng,
            &[
                (MarkType::DoubleSolidYellow, 0.45),
                (MarkType::DashedYellow, 0.2),
                (MarkType::SolidYellow, 0.1),
                (MarkType::DashSolidYellow, 0.125),
                (MarkType::SolidDashYellow, 0.125),
            ],
        ),
        divider: [divider(rng), divider(rng)],
        solid_near_stop: rng.random_bool(0.7),
        speed_limit: pick(rng, &[(11.2, 0.35), (13.4, 0.35), (15.6, 0.2), (17.9, 0.1)]),
    }
}

/// Hands out unique AV2-style integer ids.
struct Ids(u64);

impl Ids {
    fn next(&mut self, rng: &mut ChaCha8Rng) -> u64 {
        self.0 += rng.random_range(1..4);
        self.0
    }
}

/// Station cuts of a road of length `len`: segments of 14–24 m (AV2's median is ≈ 19 m).
fn stations(rng: &mut ChaCha8Rng, len: f64) -> Vec<f64> {
    let mut s = vec![0.0];
    let mut at = 0.0;
    loop {
        let step = rng.random_range(14.0..24.0);
        if len - at - step < 10.0 {
            s.push(len);
            return s;
        }
        at += step;
        s.push(at);
    }
}

struct Builder<'a> {
    rng: &'a mut ChaCha8Rng,
    ids: Ids,
    lanes: Vec<Lane>,
    segments: Vec<LaneSegment>,
}

fn pts(v: &[V2]) -> Vec<Point> {
    v.iter().map(|p| p.to_point()).collect()
}

impl Builder<'_> {
    #[allow(clippy::too_many_arguments)]
    fn add_lane(
        &mut self,
        lane_type: LaneType,
        is_intersection: bool,
        centre: Vec<V2>,
        left: Vec<V2>,
        right: Vec<V2>,
        marks: (MarkType, MarkType),
        turn: Turn,
        speed_cap: f64,
    ) -> usize {
        let id = self.ids.next(self.rng);
        self.segments.push(LaneSegment {
            id,
            is_intersection,
            lane_type,
            centerline: Some(pts(&centre)),
            left_lane_boundary: pts(&left),
            right_lane_boundary: pts(&right),
            left_lane_mark_type: marks.0,
            right_lane_mark_type: marks.1,
            left_neighbor_id: None,
            right_neighbor_id: None,
            predecessors: vec![],
            successors: vec![],
        });
        self.lanes.push(Lane {
            id,
            lane_type,
            is_intersection,
            path: Polyline::new(centre),
            succ: vec![],
            pred: vec![],
            left: None,
            right: None,
            left_mark: marks.0,
            right_mark: marks.1,
            turn,
            speed_cap,
            stop: None,
        });
        self.lanes.len() - 1
    }

    fn link(&mut self, from: usize, to: usize) {
        self.lanes[from].succ.push(to);
        self.lanes[to].pred.push(from);
    }

    /// Neighbours as AV2 stores them (the opposite-direction lane across the centre line too).
    fn set_neighbours(&mut self, lane: usize, left: Option<usize>, right: Option<usize>) {
        self.segments[lane].left_neighbor_id = left.map(|l| self.lanes[l].id);
        self.segments[lane].right_neighbor_id = right.map(|l| self.lanes[l].id);
    }

    /// Builds the lanes of one arm; `flip` says which road direction is outgoing here. `solid` holds
    /// station ranges where dividers turn solid (near stop lines).
    fn arm(&mut self, refl: RefLine, spec: &RoadSpec, flip: bool, solid: &[(f64, f64)]) -> Arm {
        let (dout, din) = if flip { (1, 0) } else { (0, 1) };
        let (n_out, n_in) = (spec.lanes[dout], spec.lanes[din]);
        let w = spec.lane_w;
        let centre_out = if flip {
            flipped(spec.centre)
        } else {
            spec.centre
        };
        let centre_in = flipped(centre_out);
        let bw = spec.bike_w.unwrap_or(0.0);
        let sh_out = spec.shoulder[dout];
        let sh_in = spec.shoulder[din];
        let u_right = -(n_out as f64 * w + bw + sh_out.unwrap_or(0.0));
        let u_left = n_in as f64 * w + bw + sh_in.unwrap_or(0.0);
        let st = stations(self.rng, refl.length);
        let pieces = st.len() - 1;
        let edge_mark = |bike: bool, shoulder: Option<f64>| {
            if bike || shoulder.is_some() {
                MarkType::SolidWhite
            } else {
                MarkType::None
            }
        };
        let mut arm = Arm {
            refl,
            u_left,
            u_right,
            out_lanes: vec![Vec::with_capacity(pieces); n_out],
            in_lanes: vec![Vec::with_capacity(pieces); n_in],
            out_bike: spec.bike_w.map(|_| Vec::new()),
            in_bike: spec.bike_w.map(|_| Vec::new()),
            shoulder_out: sh_out.map(|s| (u_right + s / 2.0, s)),
            shoulder_in: sh_in.map(|s| (u_left - s / 2.0, s)),
            speed_limit: spec.speed_limit,
        };
        for p in 0..pieces {
            let (s0, s1) = (st[p], st[p + 1]);
            let n = ((s1 - s0) / VERTEX_SPACING).ceil() as usize;
            let ss: Vec<f64> = (0..=n)
                .map(|j| s0 + (s1 - s0) * j as f64 / n as f64)
                .collect();
            let line = |u: f64| -> Vec<V2> { ss.iter().map(|&s| refl.at(s, u)).collect() };
            let rev = |mut v: Vec<V2>| {
                v.reverse();
                v
            };
            let in_solid = spec.solid_near_stop && solid.iter().any(|&(a, b)| s0 < b && s1 > a);
            let divider = |d: usize| {
                if in_solid {
                    MarkType::SolidWhite
                } else {
                    spec.divider[d]
                }
            };
            // Outgoing side: boundaries at u = −k·w; each shared polyline is built once.
            let out_b: Vec<Vec<V2>> = (0..=n_out).map(|k| line(-(k as f64) * w)).collect();
            for k in 0..n_out {
                let lm = if k == 0 { centre_out } else { divider(dout) };
                let rm = if k + 1 == n_out {
                    edge_mark(spec.bike_w.is_some(), sh_out)
                } else {
                    divider(dout)
                };
                let l = self.add_lane(
                    LaneType::Vehicle,
                    false,
                    line(-(k as f64 + 0.5) * w),
                    out_b[k].clone(),
                    out_b[k + 1].clone(),
                    (lm, rm),
                    Turn::None,
                    f64::INFINITY,
                );
                arm.out_lanes[k].push(l);
            }
            if let Some(bw) = spec.bike_w {
                let u0 = -(n_out as f64) * w;
                let l = self.add_lane(
                    LaneType::Bike,
                    false,
                    line(u0 - bw / 2.0),
                    out_b[n_out].clone(),
                    line(u0 - bw),
                    (MarkType::SolidWhite, MarkType::None),
                    Turn::None,
                    f64::INFINITY,
                );
                if let Some(v) = arm.out_bike.as_mut() {
                    v.push(l);
                }
            }
            // Incoming side: travelled against the reference line, so polylines are reversed and the
            // centre line (u = 0) is the exact reverse of the outgoing side's.
            let in_b: Vec<Vec<V2>> = (0..=n_in).map(|k| rev(line(k as f64 * w))).collect();
            for k in 0..n_in {
                let lm = if k == 0 { centre_in } else { divider(din) };
                let rm = if k + 1 == n_in {
                    edge_mark(spec.bike_w.is_some(), sh_in)
                } else {
                    divider(din)
                };
                let l = self.add_lane(
                    LaneType::Vehicle,
                    false,
                    rev(line((k as f64 + 0.5) * w)),
                    in_b[k].clone(),
                    in_b[k + 1].clone(),
                    (lm, rm),
                    Turn::None,
                    f64::INFINITY,
                );
                arm.in_lanes[k].push(l);
            }
            if let Some(bw) = spec.bike_w {
                let u0 = n_in as f64 * w;
                let l = self.add_lane(
                    LaneType::Bike,
                    false,
                    rev(line(u0 + bw / 2.0)),
                    in_b[n_in].clone(),
                    rev(line(u0 + bw)),
                    (MarkType::SolidWhite, MarkType::None),
                    Turn::None,
                    f64::INFINITY,
                );
                if let Some(v) = arm.in_bike.as_mut() {
                    v.push(l);
                }
            }
        }
        // Links along the road and neighbours across it.
        let chains: Vec<(Vec<usize>, bool)> = arm
            .out_lanes
            .iter()
            .chain(arm.out_bike.iter())
            .map(|c| (c.clone(), true))
            .chain(
                arm.in_lanes
                    .iter()
                    .chain(arm.in_bike.iter())
                    .map(|c| (c.clone(), false)),
            )
            .collect();
        for (chain, forward) in &chains {
            for p in 0..pieces - 1 {
                if *forward {
                    self.link(chain[p], chain[p + 1]);
                } else {
                    self.link(chain[p + 1], chain[p]);
                }
            }
        }
        let sides = [
            (
                arm.out_lanes.clone(),
                arm.in_lanes.clone(),
                arm.out_bike.clone(),
            ),
            (
                arm.in_lanes.clone(),
                arm.out_lanes.clone(),
                arm.in_bike.clone(),
            ),
        ];
        for p in 0..pieces {
            for (side, other, bike) in &sides {
                for k in 0..side.len() {
                    let lane = side[k][p];
                    let left = if k == 0 {
                        other.first().map(|c| c[p])
                    } else {
                        Some(side[k - 1][p])
                    };
                    let right = if k + 1 < side.len() {
                        Some(side[k + 1][p])
                    } else {
                        bike.as_ref().map(|b| b[p])
                    };
                    self.set_neighbours(lane, left, right);
                    self.lanes[lane].left = (k > 0).then(|| side[k - 1][p]);
                    self.lanes[lane].right = (k + 1 < side.len()).then(|| side[k + 1][p]);
                }
                if let Some(b) = bike {
                    let last = side.last().map(|c| c[p]);
                    self.set_neighbours(b[p], last, None);
                }
            }
        }
        arm
    }

    /// An intersection lane from the end of `from` to the start of `to`.
    fn connector(&mut self, from: usize, to: usize, turn: Turn, width: f64, ty: LaneType) {
        let a = &self.lanes[from].path;
        let b = &self.lanes[to].path;
        let (p0, h0) = a.pose(a.length());
        let (p3, h3) = b.pose(0.0);
        let chord = (p3 - p0).norm();
        let c = chord
            * if turn == Turn::Straight {
                STRAIGHT_CONTROL
            } else {
                0.39
            };
        let raw = bezier(p0, p0 + h0 * c, p3 - h3 * c, p3, 32);
        let centre = resample(&raw, 1.25);
        let left = offset(&centre, width / 2.0);
        let right = offset(&centre, -width / 2.0);
        let line = Polyline::new(centre.clone());
        let dtheta = wrap_angle(h3.angle() - h0.angle()).abs();
        let cap = if dtheta > 0.3 {
            (TURN_LATERAL_ACCEL * line.length() / dtheta).sqrt()
        } else {
            f64::INFINITY
        };
        let l = self.add_lane(
            ty,
            true,
            centre,
            left,
            right,
            (MarkType::None, MarkType::None),
            turn,
            cap,
        );
        self.link(from, l);
        self.link(l, to);
    }
}

/// Curb of the drivable area from `a` (heading `ha` into the junction) to `b` (heading `hb` into the
/// junction): the same cubic as the connectors that run along it (right turns between adjacent arms,
/// straight on across the open side of a T-junction). The outermost connector then stays about its
/// distance from the edge inside the curb all the way, whatever the angle between the arms.
fn curb(a: V2, ha: V2, b: V2, hb: V2, out: &mut Vec<V2>) {
    let frac = if ha.cross(hb).abs() > 0.5 {
        TURN_CONTROL
    } else {
        STRAIGHT_CONTROL
    };
    let c = (b - a).norm() * frac;
    let pts = bezier(a, a + ha * c, b + hb * c, b, 16);
    out.extend_from_slice(&pts[1..16]);
}

/// The ring along one arm: its right edge outwards, then its left edge back in.
fn arm_edges(arm: &Arm, out: &mut Vec<V2>) {
    let n = (arm.refl.length / 2.0).ceil() as usize;
    for j in 0..=n {
        out.push(
            arm.refl
                .at(arm.refl.length * j as f64 / n as f64, arm.u_right),
        );
    }
    for j in (0..=n).rev() {
        out.push(
            arm.refl
                .at(arm.refl.length * j as f64 / n as f64, arm.u_left),
        );
    }
}

/// Builds a network with the given RNG (the caller owns the seed).
pub fn build(rng: &mut ChaCha8Rng, config: &SynthConfig) -> Network {
    let layout = pick(
        rng,
        &[
            (Layout::FourWay, config.weight_four_way),
            (Layout::ThreeWay, config.weight_three_way),
            (Layout::Road, config.weight_road),
        ],
    );
    let start = rng.random_range(10_000_000..90_000_000);
    let mut b = Builder {
        rng,
        ids: Ids(start),
        lanes: vec![],
        segments: vec![],
    };
    let mut arms = vec![];
    let mut crosswalks = vec![];
    let mut ring = vec![];
    let groups;
    if layout == Layout::Road {
        let spec = road_spec(b.rng, 3);
        let len = b.rng.random_range(180.0..260.0);
        let kappa = if b.rng.random_bool(0.5) {
            b.rng.random_range(-0.6..0.6) / len
        } else {
            0.0
        };
        let refl = RefLine {
            origin: V2::new(-len / 2.0, 0.0),
            heading: 0.0,
            kappa,
            length: len,
        };
        let s_cw = len * b.rng.random_range(0.4..0.6);
        let cw_w = b.rng.random_range(3.0..4.5);
        let arm = b.arm(
            refl,
            &spec,
            false,
            &[(s_cw - SOLID_ZONE, s_cw + cw_w + SOLID_ZONE)],
        );
        // Stop lines 2 m before the crossing in both directions.
        for chain in arm.out_lanes.iter().chain(arm.out_bike.iter()) {
            set_stop(&mut b.lanes, chain, s_cw - 2.0, &arm.refl, true, 0);
        }
        for chain in arm.in_lanes.iter().chain(arm.in_bike.iter()) {
            set_stop(&mut b.lanes, chain, s_cw + cw_w + 2.0, &arm.refl, false, 0);
        }
        crosswalks.push(Crosswalk {
            arm: 0,
            s0: s_cw,
            s1: s_cw + cw_w,
        });
        arm_edges(&arm, &mut ring);
        arms.push(arm);
        groups = 1;
    } else {
        let four = layout == Layout::FourWay;
        let road_a = road_spec(b.rng, 3);
        // A T-junction's stem has at most 2 lanes per direction: each of its lanes then has a turn.
        let road_b = road_spec(b.rng, if four { 3 } else { 2 });
        let base = b.rng.random_range(0.0..std::f64::consts::TAU);
        let present: Vec<usize> = if four {
            vec![0, 1, 2, 3]
        } else {
            vec![0, 1, 2]
        };
        let half_width = |s: &RoadSpec, d: usize| {
            s.lanes[d] as f64 * s.lane_w + s.bike_w.unwrap_or(0.0) + s.shoulder[d].unwrap_or(0.0)
        };
        let w_max = [&road_a, &road_b]
            .iter()
            .flat_map(|s| [half_width(s, 0), half_width(s, 1)])
            .fold(0.0, f64::max);
        // Adjacent arms are ≥ 74° apart (±8° jitter); this keeps their corners from overlapping.
        let r0 = (1.6 * w_max).max(w_max + 6.0);
        let cw_w = b.rng.random_range(3.0..4.5);
        for &k in &present {
            let theta =
                base + k as f64 * std::f64::consts::FRAC_PI_2 + b.rng.random_range(-0.14..0.14);
            let len = b.rng.random_range(85.0..130.0);
            let kappa = if b.rng.random_bool(0.4) {
                b.rng.random_range(-0.35..0.35) / len
            } else {
                0.0
            };
            let dir = V2::from_angle(theta);
            let refl = RefLine {
                origin: dir * r0,
                heading: theta,
                kappa,
                length: len,
            };
            let (spec, flip) = match k {
                0 => (&road_a, false),
                2 => (&road_a, true),
                1 => (&road_b, false),
                _ => (&road_b, true),
            };
            let arm = b.arm(refl, spec, flip, &[(0.0, SOLID_ZONE)]);
            let has_cw = b.rng.random_bool(config.crosswalk_probability);
            let s_stop = if has_cw { 1.0 + cw_w + 1.0 } else { 1.5 };
            let idx = arms.len();
            for chain in arm.in_lanes.iter().chain(arm.in_bike.iter()) {
                set_stop(&mut b.lanes, chain, s_stop, &arm.refl, false, idx);
            }
            if has_cw {
                crosswalks.push(Crosswalk {
                    arm: idx,
                    s0: 1.0,
                    s1: 1.0 + cw_w,
                });
            }
            arms.push(arm);
        }
        groups = arms.len();
        connect_arms(&mut b, &arms, &road_a, &road_b);
        let n = arms.len();
        for i in 0..n {
            let (a, na) = (&arms[i], &arms[(i + 1) % n]);
            arm_edges(a, &mut ring);
            let (pa, ta) = a.refl.pose(0.0);
            let (pb, tb) = na.refl.pose(0.0);
            curb(
                pa + ta.left() * a.u_left,
                ta * -1.0,
                pb + tb.left() * na.u_right,
                tb * -1.0,
                &mut ring,
            );
        }
    }

    let Builder {
        ids: mut id_gen,
        lanes,
        mut segments,
        rng,
    } = b;
    for (seg, lane) in segments.iter_mut().zip(&lanes) {
        seg.predecessors = lane.pred.iter().map(|&p| lanes[p].id).collect();
        seg.successors = lane.succ.iter().map(|&s| lanes[s].id).collect();
    }
    let mut log_map = LogMap {
        lane_segments: segments
            .into_iter()
            .map(|s| (s.id.to_string(), s))
            .collect(),
        pedestrian_crossings: BTreeMap::new(),
        drivable_areas: BTreeMap::new(),
    };
    for cw in &crosswalks {
        let arm = &arms[cw.arm];
        // Crosswalks reach half a metre onto the sidewalks, as painted ones do.
        let edge = |s: f64| {
            vec![
                arm.refl.at(s, arm.u_right - 0.5).to_point(),
                arm.refl.at(s, arm.u_left + 0.5).to_point(),
            ]
        };
        let id = id_gen.next(rng);
        log_map.pedestrian_crossings.insert(
            id.to_string(),
            PedestrianCrossing {
                id,
                edge1: edge(cw.s0),
                edge2: edge(cw.s1),
            },
        );
    }
    let id = id_gen.next(rng);
    log_map.drivable_areas.insert(
        id.to_string(),
        DrivableArea {
            id,
            area_boundary: pts(&ring),
        },
    );
    Network {
        layout,
        lanes,
        arms,
        crosswalks,
        groups,
        log_map,
    }
}

/// Puts a stop line of signal `group` at station `s` on the piece of `chain` (pieces in station
/// order) that contains it; `forward` chains are travelled along the reference line.
fn set_stop(
    lanes: &mut [Lane],
    chain: &[usize],
    s: f64,
    refl: &RefLine,
    forward: bool,
    group: usize,
) {
    let (p0, t0) = refl.pose(0.0);
    let path = &lanes[chain[0]].path;
    // The chain's first piece touches station 0 at its first (forward) or last (backward) vertex.
    let anchor = if forward {
        path.pts[0]
    } else {
        path.pts[path.pts.len() - 1]
    };
    let scale = refl.scale((anchor - p0).dot(t0.left()));
    let mut at = 0.0;
    for &l in chain {
        let len = lanes[l].path.length() / scale;
        if s >= at && s <= at + len {
            let d = if forward { s - at } else { at + len - s };
            lanes[l].stop = Some(Stop {
                dist: d * scale,
                group,
            });
            return;
        }
        at += len;
    }
}

/// Intersection connectors between every incoming lane and the lanes it may turn into.
fn connect_arms(b: &mut Builder, arms: &[Arm], road_a: &RoadSpec, road_b: &RoadSpec) {
    let n = arms.len();
    for (ia, a) in arms.iter().enumerate() {
        let (_, ta) = a.refl.pose(0.0);
        let arrive = (ta * -1.0).angle();
        let n_in = a.in_lanes.len();
        for (ib, bb) in arms.iter().enumerate() {
            if ib == ia {
                continue;
            }
            let (_, tb) = bb.refl.pose(0.0);
            let ang = wrap_angle(tb.angle() - arrive);
            let turn = if ang.abs() < 0.8 {
                Turn::Straight
            } else if ang > 0.0 {
                Turn::Left
            } else {
                Turn::Right
            };
            let road = if ia % 2 == 0 { road_a } else { road_b };
            let w = road.lane_w;
            let n_out = bb.out_lanes.len();
            let pairs: Vec<(usize, usize)> = match turn {
                Turn::Straight => (0..n_in.min(n_out)).map(|i| (i, i)).collect(),
                Turn::Left => vec![(0, 0)],
                _ => vec![(n_in - 1, n_out - 1)],
            };
            for (i, j) in pairs {
                let from = a.in_lanes[i][0];
                let to = bb.out_lanes[j][0];
                b.connector(from, to, turn, w, LaneType::Vehicle);
            }
            // Bike lanes go straight on, or turn right where the road ends (T-junction stem).
            let bike_turn = turn == Turn::Straight || (turn == Turn::Right && n == 3 && ia == 1);
            if bike_turn {
                if let (Some(fa), Some(tbk)) = (&a.in_bike, &bb.out_bike) {
                    let bw = road.bike_w.unwrap_or(1.5);
                    b.connector(fa[0], tbk[0], turn, bw, LaneType::Bike);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::synth::geom::{point_in_ring, ring_area};

    /// Proper crossing with a tolerance, so that collinear neighbours on a straight edge do not count.
    fn properly_cross(a: V2, b: V2, c: V2, d: V2) -> bool {
        let e = 1e-6;
        let d1 = (b - a).cross(c - a);
        let d2 = (b - a).cross(d - a);
        let d3 = (d - c).cross(a - c);
        let d4 = (d - c).cross(b - c);
        ((d1 > e && d2 < -e) || (d1 < -e && d2 > e)) && ((d3 > e && d4 < -e) || (d3 < -e && d4 > e))
    }
    use rand::SeedableRng;

    fn ring_of(net: &Network) -> Vec<V2> {
        let area = net.log_map.drivable_areas.values().next().unwrap();
        area.area_boundary.iter().map(V2::of).collect()
    }

    #[test]
    fn drivable_rings_are_simple_counter_clockwise_and_hold_every_lane() {
        for seed in 0..1500 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let net = build(&mut rng, &SynthConfig::default());
            let ring = ring_of(&net);
            assert!(ring_area(&ring) > 0.0, "seed {seed}: ring is clockwise");
            let n = ring.len();
            for i in 0..n {
                for j in i + 2..n {
                    if i == 0 && j == n - 1 {
                        continue;
                    }
                    let (a, b) = (ring[i], ring[(i + 1) % n]);
                    let (c, d) = (ring[j], ring[(j + 1) % n]);
                    assert!(
                        !properly_cross(a, b, c, d),
                        "seed {seed}: ring crosses itself at {i}/{j}"
                    );
                }
            }
            for lane in &net.lanes {
                // Vertices ~1–2 m apart, and every lane on the road surface (ends may touch the edge).
                for w in lane.path.pts.windows(2) {
                    assert!(
                        (w[1] - w[0]).norm() <= 2.0,
                        "seed {seed}: sparse centerline"
                    );
                }
                for p in &lane.path.pts[1..lane.path.pts.len() - 1] {
                    assert!(
                        point_in_ring(*p, &ring),
                        "seed {seed}: lane {} {:?} {:?} {:?} {} arms: off the road at {p:?}",
                        lane.id,
                        lane.lane_type,
                        lane.turn,
                        net.layout,
                        net.arms.len()
                    );
                }
            }
        }
    }

    #[test]
    fn neighbours_share_identical_boundaries_and_links_are_symmetric() {
        for seed in 0..100 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let net = build(&mut rng, &SynthConfig::default());
            let segs = &net.log_map.lane_segments;
            for l in segs.values() {
                if let Some(r) = l.right_neighbor_id {
                    let r = &segs[&r.to_string()];
                    // Same direction: the right neighbour's left boundary is this lane's right one.
                    assert_eq!(r.left_lane_boundary, l.right_lane_boundary);
                    assert_eq!(r.left_lane_mark_type, l.right_lane_mark_type);
                }
                if let Some(o) = l.left_neighbor_id {
                    let o = &segs[&o.to_string()];
                    let mut rev = o.left_lane_boundary.clone();
                    rev.reverse();
                    let same_dir = o.right_lane_boundary == l.left_lane_boundary;
                    // Either a same-direction neighbour or the opposite lane across the centre line.
                    assert!(
                        same_dir || rev == l.left_lane_boundary,
                        "seed {seed}: lane {}",
                        l.id
                    );
                }
                for s in &l.successors {
                    assert!(segs[&s.to_string()].predecessors.contains(&l.id));
                    let next = &segs[&s.to_string()];
                    let a = l.centerline.as_ref().unwrap().last().unwrap();
                    let b = &next.centerline.as_ref().unwrap()[0];
                    assert!(
                        (a.x - b.x).hypot(a.y - b.y) < 1e-6,
                        "seed {seed}: gap between lanes"
                    );
                }
            }
            let lengths: Vec<f64> = net
                .lanes
                .iter()
                .filter(|l| !l.is_intersection)
                .map(|l| l.path.length())
                .collect();
            assert!(
                lengths.iter().all(|&x| (9.0..35.0).contains(&x)),
                "{lengths:?}"
            );
        }
    }
}
