//! Neighbour search and relative geometry: [`SceneInputs::build`] turns one scene's features into every
//! edge set the model consumes (MODEL.md §3.1, §3.2, §4; MODEL.md §11).
//!
//! Conventions:
//! - Every edge set is sorted by (dst, src), so the model never depends on hash or search order.
//! - Radius tests are strict (d² < r², in f64 from the f64 positions), like the reference's radius
//!   search (which runs in f32 city coordinates: a pair within its ~1e-4 m rounding of a radius is
//!   the only place the two can disagree). With more than `max_neighbours` hits for one query the
//!   nearest are kept (ties within `spatial::TIE` by index) — the spec leaves the choice open. The
//!   query side follows the reference: polygons for pl2a and pl2m (≤ 300 agents per polygon),
//!   destinations for pl2pl, a2a and a2m (≤ 300 sources each), destinations for pt2pt (k).
//! - Searches run over the eligible nodes only (valid agent-time nodes; targets for pl2m; agents valid
//!   at step 49 as a2m sources). The reference searches all agents (unobserved ones sit at the city
//!   origin) and filters afterwards, so its cap can count agents that are then dropped; the results
//!   differ only when a query has more than 300 candidates.
//! - pt2pt: the k nearest other points; distances within `spatial::TIE` (1 µm) of the k-th count as
//!   ties and go by index, so that true ties (evenly resampled vertices on both sides of a point),
//!   which rounding orders differently in a rotated frame, keep the same neighbours.
//! - Every relative feature is computed in f64 from the f64 positions and headings and cast to f32
//!   ([`geometry`](super::geometry)); with [`Angles::Invariant`] (what [`SceneInputs::build`]
//!   writes) it is the same, to f32 rounding, wherever the scene lies.
//! - The features must have the lengths [`SceneFeatures`] documents (as `from_scene` makes them).

use std::sync::Arc;

use rayon::prelude::*;

use super::agents::HeadingRepair;
use super::geometry::{relatives, Angles, Pose};
use super::spatial::{keep_nearest, Grid, Hit};
use super::{EdgeSet, SceneFeatures, SceneInputs};
use crate::scene::{CURRENT_STEP, HISTORY_STEPS, TOTAL_STEPS};

/// Which agents the decoder forecasts.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Targets {
    /// QCNet: every agent with at least one predict-mask step.
    #[default]
    PredictMask,
    /// Every agent observed at the current step (serving: forecast everyone who is there).
    CurrentObserved,
    /// These agent indices. Indices out of range and agents not observed at the current step (they
    /// have no anchor) are skipped; [`Targets::by_ids`] reports them as errors instead.
    Agents(Vec<u32>),
}

/// Why a requested target cannot be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TargetError {
    #[error("target agent {0:?} is not an agent of the scene (or has no observed history)")]
    Unknown(String),
    #[error("target agent {0:?} is not observed at the current step")]
    NotCurrent(String),
}

impl Targets {
    /// The agents with these track ids, checked: each must be an agent observed at the current step.
    pub fn by_ids<S: AsRef<str>>(
        features: &SceneFeatures,
        ids: &[S],
    ) -> Result<Targets, TargetError> {
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            let id = id.as_ref();
            let a = features
                .agent_index(id)
                .ok_or_else(|| TargetError::Unknown(id.to_string()))? as usize;
            if !features.agent_observed[a * TOTAL_STEPS + CURRENT_STEP] {
                return Err(TargetError::NotCurrent(id.to_string()));
            }
            out.push(a as u32);
        }
        Ok(Targets::Agents(out))
    }

    fn select(&self, f: &SceneFeatures) -> Vec<u32> {
        let agents = f.num_agents();
        let current = |a: usize| f.agent_observed[a * TOTAL_STEPS + CURRENT_STEP];
        let mut out: Vec<u32> = match self {
            Targets::PredictMask => (0..agents)
                .filter(|&a| {
                    f.agent_predict[a * TOTAL_STEPS..(a + 1) * TOTAL_STEPS]
                        .iter()
                        .any(|&p| p)
                })
                .map(|a| a as u32)
                .collect(),
            Targets::CurrentObserved => (0..agents)
                .filter(|&a| current(a))
                .map(|a| a as u32)
                .collect(),
            Targets::Agents(list) => list
                .iter()
                .copied()
                .filter(|&a| (a as usize) < agents && current(a as usize))
                .collect(),
        };
        out.sort_unstable();
        out.dedup();
        out
    }
}

/// Neighbour-search settings (MODEL.md §8 defaults).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GraphConfig {
    pub pl2pl_radius: f32,
    pub pl2a_radius: f32,
    pub a2a_radius: f32,
    pub pl2m_radius: f32,
    pub a2m_radius: f32,
    /// t2t: a step receives from the `time_span` steps before it.
    pub time_span: usize,
    /// t2m: the last `num_t2m_steps` history steps of a target send to it.
    pub num_t2m_steps: usize,
    /// Most sources kept per query (nearest first).
    pub max_neighbours: usize,
    /// LANet's point → point kNN (`None`: no pt2pt edges, the QCNet configuration).
    pub pt2pt_k: Option<usize>,
    /// Headings replaced by the direction of motion where they disagree with it (`None`: the
    /// reported headings, as QCNet uses them).
    pub heading_repair: Option<HeadingRepair>,
    pub targets: Targets,
}

impl GraphConfig {
    /// The QCNet reference configuration (no pt2pt).
    pub fn qcnet() -> GraphConfig {
        GraphConfig {
            pl2pl_radius: 150.0,
            pl2a_radius: 50.0,
            a2a_radius: 50.0,
            pl2m_radius: 150.0,
            a2m_radius: 150.0,
            time_span: 10,
            num_t2m_steps: 30,
            max_neighbours: 300,
            pt2pt_k: None,
            heading_repair: None,
            targets: Targets::PredictMask,
        }
    }

    /// LANet: QCNet's radii plus pt2pt with k = 16.
    pub fn lanet() -> GraphConfig {
        GraphConfig {
            pt2pt_k: Some(16),
            ..GraphConfig::qcnet()
        }
    }
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig::lanet()
    }
}

const H: usize = HISTORY_STEPS;
const T: usize = TOTAL_STEPS;

/// Edges as (dst, src), made into an [`EdgeSet`] in (dst, src) order.
struct Pairs(Vec<(u32, u32)>);

impl Pairs {
    /// Stable counting sort by dst: callers emit each destination's sources in ascending order, so the
    /// result is ordered by (dst, src) in O(E).
    fn sorted_by_dst(self, num_dst: usize) -> Vec<(u32, u32)> {
        let mut start = vec![0u32; num_dst + 1];
        for &(d, _) in &self.0 {
            start[d as usize + 1] += 1;
        }
        for i in 0..num_dst {
            start[i + 1] += start[i];
        }
        let mut out = vec![(0, 0); self.0.len()];
        for (d, s) in self.0 {
            out[start[d as usize] as usize] = (d, s);
            start[d as usize] += 1;
        }
        out
    }
}

/// The relative features ([`relatives`]) of `pairs`, (dst, src) each, from the poses `pose(src, dst)`.
fn pair_relatives(
    pairs: &[(u32, u32)],
    pose: impl Fn(u32, u32) -> (Pose, Pose),
    angles: Angles,
) -> Vec<[f32; 3]> {
    relatives(
        pairs.len(),
        |i| {
            let (d, s) = pairs[i];
            pose(s, d)
        },
        angles,
    )
}

/// The edge set of `pairs`, (dst, src) each, with `rel` (`width` values an edge) as its features.
fn with_features(pairs: &[(u32, u32)], rel: Vec<f32>, width: usize) -> EdgeSet {
    EdgeSet {
        src: pairs.iter().map(|p| p.1).collect(),
        dst: pairs.iter().map(|p| p.0).collect(),
        rel,
        width,
    }
}

/// The edge set of `pairs`, (dst, src) each, with the relative features of the poses
/// `pose(src, dst)`.
fn edge_set(
    pairs: &[(u32, u32)],
    pose: impl Fn(u32, u32) -> (Pose, Pose),
    angles: Angles,
) -> EdgeSet {
    let rel = pair_relatives(pairs, pose, angles).into_flattened();
    with_features(pairs, rel, 3)
}

/// [`edge_set`] with a fourth feature per edge, `dt(src, dst)` (the time edges' step offset).
fn timed_edge_set(
    pairs: &[(u32, u32)],
    pose: impl Fn(u32, u32) -> (Pose, Pose),
    dt: impl Fn(u32, u32) -> f32,
    angles: Angles,
) -> EdgeSet {
    let rel = pair_relatives(pairs, pose, angles)
        .into_iter()
        .zip(pairs)
        .flat_map(|(r, &(d, s))| [r[0], r[1], r[2], dt(s, d)])
        .collect();
    with_features(pairs, rel, 4)
}

/// Steps of one agent whose pl2a searches share one grid query (their positions lie close
/// together: a few metres apart at most for the agents of a scene).
const PL2A_STEPS: usize = 10;

/// One step's pl2a hit from the agents' side: (agent, polygon, squared distance, the agent's index
/// among the step's agents).
type StepHit = (u32, u32, f64, u32);

/// Drops from one step's pl2a `hits` (in any order) every hit of a polygon with more than `cap`
/// agents in reach except its `cap` nearest: what [`Grid::within`] with `max = cap` keeps from the
/// polygon's side over a grid of the step's agents, distances and ties (by the agent's index among
/// the step's agents) alike, since the squared distance is the same either way round. `in_reach`
/// (one zero per polygon) is left zeroed.
fn capped_by_polygon(hits: &mut Vec<StepHit>, in_reach: &mut [u32], cap: usize) {
    for h in hits.iter() {
        in_reach[h.1 as usize] += 1;
    }
    let mut crowded: Vec<u32> = hits
        .iter()
        .map(|h| h.1)
        .filter(|&p| in_reach[p as usize] as usize > cap)
        .collect();
    crowded.sort_unstable();
    crowded.dedup();
    let mut kept: Vec<(u32, u32)> = Vec::new();
    let mut nearest: Vec<Hit> = Vec::new();
    for &p in &crowded {
        nearest.clear();
        nearest.extend(hits.iter().filter(|h| h.1 == p).map(|h| (h.2, h.3)));
        keep_nearest(&mut nearest, cap);
        kept.extend(nearest.iter().map(|n| (p, n.1)));
    }
    kept.sort_unstable();
    hits.retain(|h| {
        in_reach[h.1 as usize] as usize <= cap || kept.binary_search(&(h.1, h.3)).is_ok()
    });
    for h in hits.iter() {
        in_reach[h.1 as usize] = 0;
    }
    for &p in &crowded {
        in_reach[p as usize] = 0;
    }
}

/// pl2a's (node, polygon) pairs from the agents' side of the agents `agents`, in the order they
/// are built: for each agent-time node `a * H + t` (`within(a, t)`: its position, `None` when invalid) every polygon of
/// `grid` strictly within `radius`. The same pairs as one [`Grid::within`] per node:
/// each run of [`PL2A_STEPS`] steps queries the grid once around its first position, with the radius
/// grown by the run's spread (and a micrometre for rounding), so the polygons within `radius` of
/// any of its steps are among the candidates; each step then keeps the candidates with the same
/// strict test on the same f64 squared distance as `Grid::within`. One query and one sort per run
/// instead of one per step (BENCHMARKS.md §2–7e).
fn pl2a_from_agents(
    agents: std::ops::Range<usize>,
    within: impl Fn(usize, usize) -> Option<[f64; 2]>,
    grid: &Grid,
    radius: f64,
) -> Vec<(u32, u32)> {
    let mut pairs = Vec::new();
    let r2 = radius * radius;
    let mut candidates: Vec<Hit> = Vec::new();
    let mut run: Vec<(usize, [f64; 2])> = Vec::with_capacity(PL2A_STEPS);
    for a in agents {
        for first in (0..H).step_by(PL2A_STEPS) {
            run.clear();
            run.extend(
                (first..(first + PL2A_STEPS).min(H))
                    .filter_map(|t| within(a, t).map(|p| (t, p)))
                    // A non-finite position has no neighbours (as `Grid::within` answers it).
                    .filter(|(_, p)| p[0].is_finite() && p[1].is_finite()),
            );
            let Some(&(_, centre)) = run.first() else {
                continue;
            };
            let spread = run
                .iter()
                .map(|(_, p)| super::geometry::dist2(*p, centre).sqrt())
                .fold(0.0, f64::max);
            grid.within(
                centre,
                radius + spread + 1e-6,
                None,
                usize::MAX,
                &mut candidates,
            );
            candidates.sort_unstable_by_key(|h| h.1);
            for &(t, q) in &run {
                let node = (a * H + t) as u32;
                for &(_, p) in &candidates {
                    if super::geometry::dist2(grid.point(p), q) < r2 {
                        pairs.push((node, p));
                    }
                }
            }
        }
    }
    pairs
}

impl SceneInputs {
    /// Every edge set of one scene, with its relative features (see the field docs of
    /// [`SceneInputs`] and the module docs for the conventions), the same wherever the scene lies
    /// ([`Angles::Invariant`]).
    pub fn build(features: SceneFeatures, cfg: &GraphConfig) -> SceneInputs {
        SceneInputs::build_with(features, cfg, Angles::Invariant)
    }

    /// [`build`](Self::build) with a choice of angle convention ([`Angles::Reference`]: the
    /// reference's values bit for bit).
    pub fn build_with(features: SceneFeatures, cfg: &GraphConfig, angles: Angles) -> SceneInputs {
        let map = Arc::new(MapInputs::build(&features, cfg, angles));
        SceneInputs::build_on_map(features, map, None, cfg, angles)
    }

    /// [`build_with`](Self::build_with) with the map's edge sets given: `map` must be what
    /// [`MapInputs::build`] makes of these features' map with the same settings, and `grids` (built
    /// here when not given) the [`PolygonGrids`] of its polygons (a cached map's,
    /// [`MapGraph`](super::MapGraph)). The agents' edge sets are built here.
    pub fn build_on_map(
        mut features: SceneFeatures,
        map: Arc<MapInputs>,
        grids: Option<&PolygonGrids>,
        cfg: &GraphConfig,
        angles: Angles,
    ) -> SceneInputs {
        let built;
        let grids = match grids {
            Some(g) if g.serve(cfg) => g,
            _ => {
                built = PolygonGrids::new(&features, cfg);
                &built
            }
        };
        if let Some(repair) = &cfg.heading_repair {
            repair.apply(&mut features);
        }
        let f = &features;
        let targets = cfg.targets.select(f);
        let scene = AgentSide {
            f,
            cfg,
            angles,
            grids,
            // Agent-time nodes (a * H + t).
            nodes: (0..f.num_agents())
                .flat_map(|a| (0..H).map(move |t| (a, t)))
                .map(|(a, t)| Pose::new(f.agent_position[a * T + t], f.agent_heading[a * T + t]))
                .collect(),
            polygon_poses: poses(&f.polygon_position, &f.polygon_orientation),
            targets: &targets,
        };
        // The edge sets are independent of each other, and pl2a and a2a (the largest) are built in
        // blocks of agents: on a thread of a rayon pool, the pool's idle threads take some of them
        // (a prepare at low load, `serve::prepare_pool`); on a busy pool they run in sequence, and
        // off a pool in sequence, each in one block (`in_blocks`). Every set is the same any way.
        let ((t2t, a2a), (pl2a, (t2m, pl2m, a2m))) = join(
            || join(|| scene.t2t(), || scene.a2a()),
            || join(|| scene.pl2a(), || scene.decoder()),
        );
        SceneInputs {
            targets,
            map,
            t2t,
            pl2a,
            a2a,
            t2m,
            pl2m,
            a2m,
            features,
        }
    }
}

/// Agents in one block of pl2a's and a2a's searches and features (a few blocks per scene, so that
/// the threads of a pool share them evenly).
const AGENT_BLOCK: usize = 16;

/// Whether the calling thread is a rayon pool's: only then do [`join`] and [`in_blocks`] hand work
/// to other threads. From any other thread rayon would send the whole call to its global pool and
/// wait for it there, which costs more than it saves (a serving prepare thread, `lanet eval`'s
/// callers) and would queue it behind a training step's compute.
fn in_pool() -> bool {
    rayon::current_thread_index().is_some()
}

/// `(a(), b())`, the two side by side when [`in_pool`].
fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    if in_pool() {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

/// `f` of each block of `block` items of `0..n`, in order, side by side, when [`in_pool`]; else
/// `f(0..n)` alone (nothing to gain from splitting it, and one allocation per edge set instead of
/// one per block and a copy).
fn in_blocks<T: Send>(
    n: usize,
    block: usize,
    f: impl Fn(std::ops::Range<usize>) -> T + Sync + Send,
) -> Vec<T> {
    if !in_pool() {
        return vec![f(0..n)];
    }
    (0..n.div_ceil(block))
        .into_par_iter()
        .map(|b| f(b * block..((b + 1) * block).min(n)))
        .collect()
}

/// What the agent encoder's and decoder's edge sets of one scene are built from.
struct AgentSide<'a> {
    f: &'a SceneFeatures,
    cfg: &'a GraphConfig,
    angles: Angles,
    grids: &'a PolygonGrids,
    /// Agent-time nodes, `a * H + t`.
    nodes: Vec<Pose>,
    polygon_poses: Vec<Pose>,
    targets: &'a [u32],
}

fn node(a: usize, t: usize) -> u32 {
    (a * H + t) as u32
}

fn step_of(n: u32) -> f32 {
    (n as usize % H) as f32
}

impl AgentSide<'_> {
    fn pos(&self, a: usize, t: usize) -> [f64; 2] {
        self.f.agent_position[a * T + t]
    }

    fn valid(&self, a: usize, t: usize) -> bool {
        self.f.agent_valid[a * T + t]
    }

    /// The agents valid at step `t`, with their positions.
    fn at_step(&self, t: usize, agents: &mut Vec<u32>, positions: &mut Vec<[f64; 2]>) {
        agents.clear();
        positions.clear();
        for a in (0..self.f.num_agents()).filter(|&a| self.valid(a, t)) {
            agents.push(a as u32);
            positions.push(self.pos(a, t));
        }
    }

    fn t2t(&self) -> EdgeSet {
        let mut pairs = Vec::new();
        for a in 0..self.f.num_agents() {
            for t in 0..H {
                if !self.valid(a, t) {
                    continue;
                }
                for s in t.saturating_sub(self.cfg.time_span)..t {
                    if self.valid(a, s) {
                        pairs.push((node(a, t), node(a, s)));
                    }
                }
            }
        }
        let nodes = &self.nodes;
        timed_edge_set(
            &pairs,
            |s, d| (nodes[s as usize], nodes[d as usize]),
            |s, d| step_of(s) - step_of(d),
            self.angles,
        )
    }

    fn pl2a(&self) -> EdgeSet {
        let (f, cfg) = (self.f, self.cfg);
        let agents = f.num_agents();
        let radius = cfg.pl2a_radius as f64;
        let set = |pairs: &[(u32, u32)]| {
            edge_set(
                pairs,
                |p, n| (self.polygon_poses[p as usize], self.nodes[n as usize]),
                self.angles,
            )
        };
        // From the agents' side when no polygon can have more agents in reach than the cap at any
        // step (distances are symmetric, so the pairs are the polygons' side's), in blocks of agents
        // whose pairs follow each other in (node, polygon) order; otherwise per step, below.
        if (0..H).all(|t| (0..agents).filter(|&a| self.valid(a, t)).count() <= cfg.max_neighbours) {
            let within = |a: usize, t: usize| self.valid(a, t).then(|| self.pos(a, t));
            let blocks = in_blocks(agents, AGENT_BLOCK, |block| {
                set(&pl2a_from_agents(block, within, &self.grids.pl2a, radius))
            });
            return EdgeSet::concat(blocks, 3);
        }
        let mut hits: Vec<Hit> = Vec::new();
        let mut pairs = Vec::new();
        let (mut step_agents, mut step_pos) = (Vec::with_capacity(agents), Vec::new());
        let mut step_pl2a: Vec<StepHit> = Vec::new();
        let mut in_reach: Vec<u32> = vec![0; f.num_polygons()];
        for t in 0..H {
            self.at_step(t, &mut step_agents, &mut step_pos);
            if step_agents.len() <= cfg.max_neighbours {
                // No polygon can have more agents in reach than the cap at this step: the same
                // pairs as from the polygons' side.
                for (local, &a) in step_agents.iter().enumerate() {
                    self.grids
                        .pl2a
                        .within(step_pos[local], radius, None, usize::MAX, &mut hits);
                    hits.sort_unstable_by_key(|h| h.1);
                    pairs.extend(hits.iter().map(|h| (node(a as usize, t), h.1)));
                }
            } else {
                // More agents than the cap at this step: still searched from the agents' side (one
                // query an agent instead of one a polygon, most of which reach no agent), then each
                // polygon with more agents in reach than the cap keeps its nearest, as the
                // polygons' side ranks them (`capped_by_polygon`).
                step_pl2a.clear();
                for (local, &a) in step_agents.iter().enumerate() {
                    self.grids
                        .pl2a
                        .within(step_pos[local], radius, None, usize::MAX, &mut hits);
                    hits.sort_unstable_by_key(|h| h.1);
                    step_pl2a.extend(hits.iter().map(|h| (a, h.1, h.0, local as u32)));
                }
                capped_by_polygon(&mut step_pl2a, &mut in_reach, cfg.max_neighbours);
                pairs.extend(
                    step_pl2a
                        .iter()
                        .map(|&(a, p, _, _)| (node(a as usize, t), p)),
                );
            }
        }
        set(&Pairs(pairs).sorted_by_dst(self.nodes.len()))
    }

    /// a2a per destination node, in blocks of agents: each step's valid agents and their grid
    /// first, then each agent's steps (so the pairs come in (dst, src) order as they are found).
    fn a2a(&self) -> EdgeSet {
        let (f, cfg) = (self.f, self.cfg);
        let agents = f.num_agents();
        let radius = cfg.a2a_radius as f64;
        // Per step: its valid agents and their grid; per node: its index among its step's agents.
        let mut local = vec![0u32; agents * H];
        let (mut step_pos, mut steps) = (Vec::new(), Vec::with_capacity(H));
        for t in 0..H {
            let mut step_agents = Vec::new();
            self.at_step(t, &mut step_agents, &mut step_pos);
            for (i, &a) in step_agents.iter().enumerate() {
                local[node(a as usize, t) as usize] = i as u32;
            }
            let grid = Grid::new(&step_pos, radius);
            steps.push((step_agents, grid));
        }
        let nodes = &self.nodes;
        let blocks = in_blocks(agents, AGENT_BLOCK, |block| {
            let mut hits: Vec<Hit> = Vec::new();
            let mut pairs = Vec::new();
            for a in block {
                for (t, (step_agents, grid)) in steps.iter().enumerate() {
                    if !self.valid(a, t) {
                        continue;
                    }
                    let n = node(a, t);
                    grid.within(
                        self.pos(a, t),
                        radius,
                        Some(local[n as usize]),
                        cfg.max_neighbours,
                        &mut hits,
                    );
                    hits.sort_unstable_by_key(|h| h.1);
                    pairs.extend(
                        hits.iter()
                            .map(|h| (n, node(step_agents[h.1 as usize] as usize, t))),
                    );
                }
            }
            edge_set(
                &pairs,
                |s, d| (nodes[s as usize], nodes[d as usize]),
                self.angles,
            )
        });
        EdgeSet::concat(blocks, 3)
    }

    /// The decoder's context per target agent (the model broadcasts over the K modes): t2m, pl2m,
    /// a2m.
    fn decoder(&self) -> (EdgeSet, EdgeSet, EdgeSet) {
        let (f, cfg, angles, targets) = (self.f, self.cfg, self.angles, self.targets);
        let nodes = &self.nodes;
        let mut hits: Vec<Hit> = Vec::new();
        let c = CURRENT_STEP;
        let anchor = |k: u32| nodes[targets[k as usize] as usize * H + c];
        let mut t2m_pairs = Vec::new();
        for (k, &a) in targets.iter().enumerate() {
            for t in H.saturating_sub(cfg.num_t2m_steps)..H {
                if self.valid(a as usize, t) {
                    t2m_pairs.push((k as u32, node(a as usize, t)));
                }
            }
        }
        let t2m = timed_edge_set(
            &t2m_pairs,
            |n, k| (nodes[n as usize], anchor(k)),
            |n, _| step_of(n) - c as f32,
            angles,
        );

        let radius = |r: f32| r as f64;
        let target_pos: Vec<[f64; 2]> = targets.iter().map(|&a| self.pos(a as usize, c)).collect();
        let mut pl2m_pairs = Vec::new();
        if targets.len() <= cfg.max_neighbours {
            // As pl2a: from the targets' side when no polygon can reach past the cap.
            for (k, &q) in target_pos.iter().enumerate() {
                self.grids
                    .pl2m
                    .within(q, radius(cfg.pl2m_radius), None, usize::MAX, &mut hits);
                hits.sort_unstable_by_key(|h| h.1);
                pl2m_pairs.extend(hits.iter().map(|h| (k as u32, h.1)));
            }
        } else {
            let target_grid = Grid::new(&target_pos, radius(cfg.pl2m_radius));
            for p in 0..f.num_polygons() {
                target_grid.within(
                    f.polygon_position[p],
                    radius(cfg.pl2m_radius),
                    None,
                    cfg.max_neighbours,
                    &mut hits,
                );
                pl2m_pairs.extend(hits.iter().map(|h| (h.1, p as u32)));
            }
        }
        let pl2m_pairs = Pairs(pl2m_pairs).sorted_by_dst(targets.len());
        let pl2m = edge_set(
            &pl2m_pairs,
            |p, k| (self.polygon_poses[p as usize], anchor(k)),
            angles,
        );

        // a2m sources: agents valid at the current step under the vector rule.
        let sources: Vec<u32> = (0..f.num_agents())
            .filter(|&a| self.valid(a, c))
            .map(|a| a as u32)
            .collect();
        let source_pos: Vec<[f64; 2]> = sources.iter().map(|&a| self.pos(a as usize, c)).collect();
        let source_grid = Grid::new(&source_pos, radius(cfg.a2m_radius));
        let mut a2m_pairs = Vec::new();
        for (k, &a) in targets.iter().enumerate() {
            let own = sources.binary_search(&a).ok().map(|i| i as u32);
            source_grid.within(
                self.pos(a as usize, c),
                radius(cfg.a2m_radius),
                own,
                cfg.max_neighbours,
                &mut hits,
            );
            hits.sort_unstable_by_key(|h| h.1);
            a2m_pairs.extend(hits.iter().map(|h| (k as u32, sources[h.1 as usize])));
        }
        let a2m = edge_set(
            &a2m_pairs,
            |j, k| (nodes[j as usize * H + c], anchor(k)),
            angles,
        );
        (t2m, pl2m, a2m)
    }
}

/// The map's share of a scene's edge sets (pt2pl, pl2pl with its types, pt2pt): they depend on the
/// map and the graph settings alone (positions relative to the map's first point, [`scene_origin`]),
/// so a map sent once serves every later scene on it without rebuilding them.
///
/// [`scene_origin`]: super::scene_origin
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapInputs {
    /// point → its polygon; rel = [distance, angle, orientation difference] (MODEL.md §3.1).
    pub pt2pl: EdgeSet,
    /// polygon → polygon (radius ∪ typed relations); rel as pt2pl; type per edge in `pl2pl_type`.
    pub pl2pl: EdgeSet,
    pub pl2pl_type: Vec<u8>,
    /// LANet point → point kNN (MODEL.md §11); rel = [distance, angle, orientation difference].
    pub pt2pt: EdgeSet,
}

impl MapInputs {
    /// The map edge sets of `features` (only its polygon and point arrays are read).
    pub fn build(features: &SceneFeatures, cfg: &GraphConfig, angles: Angles) -> MapInputs {
        let point_poses = poses(&features.point_position, &features.point_orientation);
        let polygon_poses = poses(&features.polygon_position, &features.polygon_orientation);
        let map = MapSide {
            f: features,
            cfg,
            angles,
            point_poses,
            polygon_poses,
        };
        // Side by side on a rayon pool's thread, as the agents' sets (`SceneInputs::build_on_map`).
        let (pt2pl, ((pl2pl, pl2pl_type), pt2pt)) =
            join(|| map.pt2pl(), || join(|| map.pl2pl(), || map.pt2pt()));
        MapInputs {
            pt2pl,
            pl2pl,
            pl2pl_type,
            pt2pt,
        }
    }

    /// Bytes of its arrays.
    pub fn heap_bytes(&self) -> usize {
        [&self.pt2pl, &self.pl2pl, &self.pt2pt]
            .iter()
            .map(|e| e.heap_bytes())
            .sum::<usize>()
            + size_of_val(&self.pl2pl_type[..])
    }

    /// Whether edge sets built with `a` serve a scene built with `b` (the settings they read agree).
    pub fn same_settings(a: &GraphConfig, b: &GraphConfig) -> bool {
        a.pl2pl_radius == b.pl2pl_radius
            && a.max_neighbours == b.max_neighbours
            && a.pt2pt_k == b.pt2pt_k
    }
}

/// What a map's edge sets are built from.
struct MapSide<'a> {
    f: &'a SceneFeatures,
    cfg: &'a GraphConfig,
    angles: Angles,
    point_poses: Vec<Pose>,
    polygon_poses: Vec<Pose>,
}

/// Points in one block of pt2pt's search and features.
const POINT_BLOCK: usize = 1024;

impl MapSide<'_> {
    fn pt2pl(&self) -> EdgeSet {
        let (f, polygons) = (self.f, self.f.num_polygons());
        let mut pairs: Vec<(u32, u32)> = (0..f.num_points())
            .filter(|&q| (f.point_polygon[q] as usize) < polygons)
            .map(|q| (f.point_polygon[q], q as u32))
            .collect();
        pairs.sort_unstable();
        edge_set(
            &pairs,
            |q, p| (self.point_poses[q as usize], self.polygon_poses[p as usize]),
            self.angles,
        )
    }

    fn pl2pl(&self) -> (EdgeSet, Vec<u8>) {
        let (f, cfg) = (self.f, self.cfg);
        let polygons = f.num_polygons();
        let radius = cfg.pl2pl_radius as f64;
        let mut hits: Vec<Hit> = Vec::new();
        let polygon_grid = Grid::new(&f.polygon_position, radius);
        let mut typed: Vec<(u32, u32, u8)> = Vec::new();
        for i in 0..polygons {
            polygon_grid.within(
                f.polygon_position[i],
                radius,
                Some(i as u32),
                cfg.max_neighbours,
                &mut hits,
            );
            typed.extend(hits.iter().map(|h| (i as u32, h.1, 0u8)));
        }
        for (e, &[s, d]) in f.pl2pl_edges.iter().enumerate() {
            if (s as usize) < polygons && (d as usize) < polygons {
                typed.push((d, s, f.pl2pl_type.get(e).copied().unwrap_or(0)));
            }
        }
        // Duplicates merged keeping the largest type: a typed relation overrides the radius NONE.
        typed.sort_unstable();
        let mut pairs: Vec<(u32, u32)> = Vec::with_capacity(typed.len());
        let mut types: Vec<u8> = Vec::with_capacity(typed.len());
        for (d, s, k) in typed {
            if pairs.last() == Some(&(d, s)) {
                let last = types.len() - 1;
                types[last] = types[last].max(k);
            } else {
                pairs.push((d, s));
                types.push(k);
            }
        }
        let set = edge_set(
            &pairs,
            |s, d| {
                (
                    self.polygon_poses[s as usize],
                    self.polygon_poses[d as usize],
                )
            },
            self.angles,
        );
        (set, types)
    }

    /// The k nearest other points of each point, in blocks of points.
    fn pt2pt(&self) -> EdgeSet {
        let f = self.f;
        let points = f.num_points();
        let k = match self.cfg.pt2pt_k {
            Some(k) if k > 0 && points > 1 => k,
            _ => {
                return EdgeSet {
                    width: 3,
                    ..EdgeSet::default()
                }
            }
        };
        let grid = Grid::new(&f.point_position, knn_cell(&f.point_position, k));
        let blocks = in_blocks(points, POINT_BLOCK, |block| {
            let mut hits: Vec<Hit> = Vec::new();
            let mut pairs = Vec::with_capacity(block.len() * k);
            for q in block {
                grid.nearest(f.point_position[q], k, Some(q as u32), &mut hits);
                pairs.extend(hits.iter().map(|h| (q as u32, h.1)));
            }
            edge_set(
                &pairs,
                |s, d| (self.point_poses[s as usize], self.point_poses[d as usize]),
                self.angles,
            )
        });
        EdgeSet::concat(blocks, 3)
    }
}

/// Grids over a map's polygons for the agents' searches of pl2a and pl2m (cells of each radius).
pub struct PolygonGrids {
    pl2a: Grid,
    pl2m: Grid,
    radii: [f32; 2],
}

impl PolygonGrids {
    pub fn new(features: &SceneFeatures, cfg: &GraphConfig) -> PolygonGrids {
        let cell = |r: f32| r as f64;
        PolygonGrids {
            pl2a: Grid::new(&features.polygon_position, cell(cfg.pl2a_radius)),
            pl2m: Grid::new(&features.polygon_position, cell(cfg.pl2m_radius)),
            radii: [cfg.pl2a_radius, cfg.pl2m_radius],
        }
    }

    /// Whether these grids were built for `cfg`'s radii (a grid answers any radius exactly; its
    /// cell only sets the speed).
    fn serve(&self, cfg: &GraphConfig) -> bool {
        self.radii == [cfg.pl2a_radius, cfg.pl2m_radius]
    }
}

fn poses(p: &[[f64; 2]], h: &[f64]) -> Vec<Pose> {
    p.iter().zip(h).map(|(&p, &h)| Pose::new(p, h)).collect()
}

/// A grid cell for kNN over points: about k/2 points per cell at the scene's mean density.
fn knn_cell(points: &[[f64; 2]], k: usize) -> f64 {
    let mut min = [f64::INFINITY; 2];
    let mut max = [f64::NEG_INFINITY; 2];
    for p in points
        .iter()
        .filter(|p| p[0].is_finite() && p[1].is_finite())
    {
        for d in 0..2 {
            min[d] = min[d].min(p[d]);
            max[d] = max[d].max(p[d]);
        }
    }
    let area = (max[0] - min[0]).max(1.0) * (max[1] - min[1]).max(1.0);
    (area * k as f64 / (2.0 * points.len().max(1) as f64))
        .sqrt()
        .max(0.5)
}
