//! Decoder (MODEL.md §4): K learned mode queries per target agent attend to the agent's history
//! (t2m), the map (pl2m, optionally pruned by CAIP) and neighbouring agents (a2m), then to each
//! other (m2m); a recurrent propose stage emits the trajectory in R chunks, a GRU embeds it, and a
//! refine stage predicts a residual, Laplace scales and the mode logits (plus, with the heading head,
//! headings and von Mises concentrations).
//!
//! Query nodes are `target · K + mode`; context edges are per target (one embedding per agent edge,
//! broadcast over the K modes inside the attention layer).

use super::attention::{AttentionLayer, Flavour, KeysValues};
use super::caip::{upload_pruned, Caip};
use super::config::Config;
use super::edges::{upload, Edges};
use super::fourier::FourierEmbedding;
use super::gru::Gru;
use super::layers::MlpHead;
use super::map_encoder::{embed_rel, MapEncoding};
use super::CaipCounts;
use super::Mode;
use crate::graph::EdgeSet;
use crate::graph::SceneInputs;
use crate::kernels::gemm::{add_matmul_flops, matmul_flops};
use crate::scene::HISTORY_STEPS;
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;
use std::borrow::Cow;
use std::f64::consts::PI;
use std::ops::Range;

/// Agent-frame outputs for the target agents, T = number of targets.
#[derive(Debug)]
pub struct DecoderOutput {
    /// [T, K, F, 2] each.
    pub loc_propose_pos: Tensor,
    pub scale_propose_pos: Tensor,
    pub loc_refine_pos: Tensor,
    pub scale_refine_pos: Tensor,
    /// [T, K] mode logits.
    pub pi: Tensor,
    /// With the heading head: [T, K, F] each.
    pub heading: Option<HeadingOutput>,
    pub caip: Option<CaipCounts>,
    pub caip_mean_weight: Option<Tensor>,
}

#[derive(Debug)]
pub struct HeadingOutput {
    pub loc_propose_head: Tensor,
    pub conc_propose_head: Tensor,
    pub loc_refine_head: Tensor,
    pub conc_refine_head: Tensor,
}

/// One stage's layer stack: num_dec_layers × (t2m, pl2m, a2m) and one m2m layer.
#[derive(Clone, Debug)]
struct Stage {
    t2m: Vec<AttentionLayer>,
    pl2m: Vec<AttentionLayer>,
    a2m: Vec<AttentionLayer>,
    m2m: AttentionLayer,
}

/// Context shared by every layer of both stages; each source set holds only the rows its edges
/// read ([`read_rows`]).
struct Context {
    x_t: Tensor,
    x_pl: Tensor,
    x_a_now: Tensor,
    t2m: (Edges, Option<Tensor>),
    pl2m: (Edges, Option<Tensor>),
    a2m: (Edges, Option<Tensor>),
    m2m: Edges,
    modes: usize,
}

impl Stage {
    fn new(vb: &VarBuilder, cfg: &Config, stage: &str) -> Result<Self> {
        let layer = |name: String, flavour, has_r| {
            AttentionLayer::new(
                &vb.pp(name),
                cfg.hidden_dim,
                cfg.num_heads,
                cfg.head_dim,
                cfg.dropout,
                flavour,
                has_r,
            )
        };
        let stack = |kind: &str| -> Result<Vec<AttentionLayer>> {
            (0..cfg.num_dec_layers)
                .map(|i| {
                    layer(
                        format!("{kind}_{stage}_attn_layers.{i}"),
                        Flavour::Bipartite,
                        true,
                    )
                })
                .collect()
        };
        Ok(Self {
            t2m: stack("t2m")?,
            pl2m: stack("pl2m")?,
            a2m: stack("a2m")?,
            m2m: layer(format!("m2m_{stage}_attn_layer"), Flavour::SelfAttn, false)?,
        })
    }

    /// The context layers (one pass), without m2m.
    fn context(&self, m: Tensor, c: &Context, mode: Mode) -> Result<Tensor> {
        let mut m = m;
        for ((t2m, pl2m), a2m) in self.t2m.iter().zip(&self.pl2m).zip(&self.a2m) {
            m = t2m.forward_bipartite(&c.x_t, &m, c.t2m.1.as_ref(), &c.t2m.0, c.modes, mode)?;
            m = pl2m.forward_bipartite(&c.x_pl, &m, c.pl2m.1.as_ref(), &c.pl2m.0, c.modes, mode)?;
            m = a2m.forward_bipartite(&c.x_a_now, &m, c.a2m.1.as_ref(), &c.a2m.0, c.modes, mode)?;
        }
        Ok(m)
    }

    /// Every context layer's keys and values, [t2m, pl2m, a2m] per layer: the context (sources
    /// and edges) is the same for every pass of a stage, so a stage that runs several passes
    /// computes them once.
    fn keys_values(&self, c: &Context, mode: Mode) -> Result<Vec<[KeysValues; 3]>> {
        self.t2m
            .iter()
            .zip(&self.pl2m)
            .zip(&self.a2m)
            .map(|((t2m, pl2m), a2m)| {
                Ok([
                    t2m.keys_values(&c.x_t, c.t2m.1.as_ref(), &c.t2m.0, mode)?,
                    pl2m.keys_values(&c.x_pl, c.pl2m.1.as_ref(), &c.pl2m.0, mode)?,
                    a2m.keys_values(&c.x_a_now, c.a2m.1.as_ref(), &c.a2m.0, mode)?,
                ])
            })
            .collect()
    }

    /// [`Self::context`] with the keys and values of [`Self::keys_values`].
    fn context_with(
        &self,
        m: Tensor,
        c: &Context,
        kv: &[[KeysValues; 3]],
        mode: Mode,
    ) -> Result<Tensor> {
        let mut m = m;
        for (((t2m, pl2m), a2m), [kt, kp, ka]) in
            self.t2m.iter().zip(&self.pl2m).zip(&self.a2m).zip(kv)
        {
            m = t2m.forward_bipartite_with(kt, &m, &c.t2m.0, c.modes, mode)?;
            m = pl2m.forward_bipartite_with(kp, &m, &c.pl2m.0, c.modes, mode)?;
            m = a2m.forward_bipartite_with(ka, &m, &c.a2m.0, c.modes, mode)?;
        }
        Ok(m)
    }

    fn modes(&self, m: &Tensor, c: &Context, mode: Mode) -> Result<Tensor> {
        self.m2m.forward_self(m, None, &c.m2m, mode)
    }
}

#[derive(Clone, Debug)]
struct HeadingHeads {
    loc_propose: MlpHead,
    conc_propose: MlpHead,
    loc_refine: MlpHead,
    conc_refine: MlpHead,
}

#[derive(Clone, Debug)]
pub struct Decoder {
    mode_emb: Tensor,
    r_t2m_emb: FourierEmbedding,
    r_pl2m_emb: FourierEmbedding,
    r_a2m_emb: FourierEmbedding,
    y_emb: FourierEmbedding,
    traj_emb: Gru,
    traj_emb_h0: Tensor,
    propose: Stage,
    refine: Stage,
    to_loc_propose_pos: MlpHead,
    to_scale_propose_pos: MlpHead,
    to_loc_refine_pos: MlpHead,
    to_scale_refine_pos: MlpHead,
    to_pi: MlpHead,
    heading: Option<HeadingHeads>,
    caip: Option<Caip>,
    modes: usize,
    recurrent_steps: usize,
    future_steps: usize,
    hidden: usize,
}

/// wrap(a) = a − 2π·floor((a + π) / 2π) ∈ [−π, π) (MODEL.md §2.1).
pub fn wrap_angle(a: &Tensor) -> Result<Tensor> {
    let turns = ((a + PI)? / (2.0 * PI))?.floor()?;
    a - (turns * (2.0 * PI))?
}

impl Decoder {
    pub fn new(vb: &VarBuilder, cfg: &Config) -> Result<Self> {
        let d = cfg.hidden_dim;
        let fb = cfg.num_freq_bands;
        let chunk = cfg.steps_per_recurrence();
        let f = cfg.num_future_steps;
        let heading = if cfg.output_head {
            Some(HeadingHeads {
                loc_propose: MlpHead::new(&vb.pp("to_loc_propose_head"), d, d, chunk)?,
                conc_propose: MlpHead::new(&vb.pp("to_conc_propose_head"), d, d, chunk)?,
                loc_refine: MlpHead::new(&vb.pp("to_loc_refine_head"), d, d, f)?,
                conc_refine: MlpHead::new(&vb.pp("to_conc_refine_head"), d, d, f)?,
            })
        } else {
            None
        };
        let caip = match &cfg.caip {
            Some(c) => Some(Caip::new(
                &vb.pp("caip_pl2m"),
                c.hidden,
                c.theta,
                c.tau,
                cfg.pl2m_radius,
            )?),
            None => None,
        };
        Ok(Self {
            mode_emb: vb.pp("mode_emb").get_with_hints(
                (cfg.num_modes, d),
                "weight",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            r_t2m_emb: FourierEmbedding::new(&vb.pp("r_t2m_emb"), 4, d, fb)?,
            r_pl2m_emb: FourierEmbedding::new(&vb.pp("r_pl2m_emb"), 3, d, fb)?,
            r_a2m_emb: FourierEmbedding::new(&vb.pp("r_a2m_emb"), 3, d, fb)?,
            y_emb: FourierEmbedding::new(
                &vb.pp("y_emb"),
                cfg.output_dim + usize::from(cfg.output_head),
                d,
                fb,
            )?,
            traj_emb: Gru::new(&vb.pp("traj_emb"), d, d)?,
            traj_emb_h0: vb.get_with_hints((1, d), "traj_emb_h0", Init::Const(0.0))?,
            propose: Stage::new(vb, cfg, "propose")?,
            refine: Stage::new(vb, cfg, "refine")?,
            to_loc_propose_pos: MlpHead::new(
                &vb.pp("to_loc_propose_pos"),
                d,
                d,
                chunk * cfg.output_dim,
            )?,
            to_scale_propose_pos: MlpHead::new(
                &vb.pp("to_scale_propose_pos"),
                d,
                d,
                chunk * cfg.output_dim,
            )?,
            to_loc_refine_pos: MlpHead::new(&vb.pp("to_loc_refine_pos"), d, d, f * cfg.output_dim)?,
            to_scale_refine_pos: MlpHead::new(
                &vb.pp("to_scale_refine_pos"),
                d,
                d,
                f * cfg.output_dim,
            )?,
            to_pi: MlpHead::new(&vb.pp("to_pi"), d, d, 1)?,
            heading,
            caip,
            modes: cfg.num_modes,
            recurrent_steps: cfg.num_recurrent_steps,
            future_steps: f,
            hidden: d,
        })
    }

    /// `x_a`: [A·H, D] agent-time embeddings.
    ///
    /// Targets do not interact in the decoder (every edge set ends at one target, m2m stays
    /// within one), so in inference with several threads the targets are split into one group
    /// per thread and the groups run side by side: most of the decoder's ops are too small
    /// (targets · K rows) to be split over the threads themselves, and would leave all but one
    /// idle. Each row's arithmetic is the same either way.
    pub fn forward(
        &self,
        inputs: &SceneInputs,
        map: &MapEncoding,
        x_a: &Tensor,
        dev: &Device,
        mode: Mode,
    ) -> Result<DecoderOutput> {
        let a = inputs.features.num_agents();
        let t = inputs.targets.len();
        if let Some(&bad) = inputs.targets.iter().find(|&&i| i as usize >= a) {
            candle_core::bail!("targets: agent {bad} out of range (< {a})");
        }
        let x_a_now = x_a
            .reshape((a, HISTORY_STEPS, self.hidden))?
            .narrow(1, HISTORY_STEPS - 1, 1)?
            .squeeze(1)?
            .contiguous()?;
        let groups = self.groups(inputs, mode);
        if groups < 2 {
            let whole = Targets {
                count: t,
                t2m: Cow::Borrowed(&inputs.t2m),
                pl2m: Cow::Borrowed(&inputs.pl2m),
                a2m: Cow::Borrowed(&inputs.a2m),
            };
            return self.forward_targets(&whole, a, map, x_a, &x_a_now, dev, mode);
        }
        let bounds = self.group_bounds(inputs, groups);
        let outs = (0..groups)
            .into_par_iter()
            .map(|i| {
                let range = bounds[i]..bounds[i + 1];
                let group = Targets {
                    count: range.len(),
                    t2m: Cow::Owned(edges_to(&inputs.t2m, &range)),
                    pl2m: Cow::Owned(edges_to(&inputs.pl2m, &range)),
                    a2m: Cow::Owned(edges_to(&inputs.a2m, &range)),
                };
                // The FLOP count is per thread: each group's is handed back to the caller's.
                let f0 = matmul_flops();
                let out = self.forward_targets(&group, a, map, x_a, &x_a_now, dev, mode)?;
                Ok((out, matmul_flops().saturating_sub(f0)))
            })
            .collect::<Result<Vec<_>>>()?;
        add_matmul_flops(outs.iter().map(|(_, f)| f).sum());
        let outs: Vec<DecoderOutput> = outs.into_iter().map(|(o, _)| o).collect();
        DecoderOutput::cat(&outs)
    }

    /// How many target groups [`Self::forward`] runs side by side: one per thread in inference,
    /// one (the whole scene) in training, on one thread, or for edge sets that the checks of
    /// [`upload`] will refuse (so that the error names them as it does for the whole scene).
    fn groups(&self, inputs: &SceneInputs, mode: Mode) -> usize {
        let t = inputs.targets.len();
        let well_formed = |s: &EdgeSet| {
            s.src.len() == s.dst.len()
                && s.rel.len() == s.len() * s.width
                && s.dst.iter().all(|&d| (d as usize) < t)
        };
        if mode != Mode::Inference
            || ![&inputs.t2m, &inputs.pl2m, &inputs.a2m]
                .into_iter()
                .all(well_formed)
        {
            return 1;
        }
        rayon::current_num_threads().min(t)
    }

    /// Where the target groups of [`Self::forward`] start and end (`groups + 1` bounds, every group
    /// non-empty): consecutive targets in groups of about equal work, each target weighing
    /// [`Self::target_work`] plus its t2m, pl2m and a2m edges. Equal target counts left the group
    /// with more edges, or the odd target, finishing alone (4–5 % more FLOPs in one of two groups
    /// at qcnet size, BENCHMARKS.md §1i).
    fn group_bounds(&self, inputs: &SceneInputs, groups: usize) -> Vec<usize> {
        let t = inputs.targets.len();
        let mut work = vec![self.target_work(); t];
        for set in [&inputs.t2m, &inputs.pl2m, &inputs.a2m] {
            for &d in &set.dst {
                work[d as usize] += 1;
            }
        }
        let total: usize = work.iter().sum();
        let mut bounds = vec![0; groups + 1];
        let (mut i, mut done) = (0, 0);
        for g in 1..groups {
            // Targets up to the one nearest this group's share of the work, leaving at least one
            // target to every group after it.
            let share = total * g / groups;
            while i < t - (groups - g) && done + work[i] / 2 < share {
                done += work[i];
                i += 1;
            }
            if i <= bounds[g - 1] {
                done += work[i];
                i += 1;
            }
            bounds[g] = i;
        }
        bounds[groups] = t;
        bounds
    }

    /// A target's own work in the decoder, in units of one context edge's: per edge a Fourier
    /// embedding of its 3–4 features (≈ 7 D² multiply-adds) and its [k_r | v_r] projection in
    /// each context layer that computes it (2 D² in each of 2·L: propose once, refine once); per
    /// target K query rows through every attention layer (≈ 13 D² each: [q | s | g], the gate,
    /// the output and the 4·D feed-forward; (steps + 1)·(3·L + 1) layers) and through the
    /// trajectory embedding and GRU (≈ 11 D² per future step). At qcnet size this is 409 edges,
    /// against 424 fitted to `lanet bench`'s decoder FLOPs of the two scenes.
    fn target_work(&self) -> usize {
        let layers = self.propose.t2m.len();
        let rows = 11 * self.future_steps + 13 * (self.recurrent_steps + 1) * (3 * layers + 1);
        (self.modes * rows / (7 + 4 * layers)).max(1)
    }

    /// The decoder over one group of targets (their edge sets numbered from 0).
    #[allow(clippy::too_many_arguments)]
    fn forward_targets(
        &self,
        group: &Targets,
        a: usize,
        map: &MapEncoding,
        x_a: &Tensor,
        x_a_now: &Tensor,
        dev: &Device,
        mode: Mode,
    ) -> Result<DecoderOutput> {
        let t = group.count;
        let (k, d, f) = (self.modes, self.hidden, self.future_steps);
        let p = map.num_polygons()?;

        let (t2m, rel) = upload("t2m", &group.t2m, 4, a * HISTORY_STEPS, t, dev)?;
        let r_t2m = embed_rel(&self.r_t2m_emb, &t2m, &rel, &[], mode)?;
        let (t2m, x_t) = read_rows("t2m", t2m, x_a, a * HISTORY_STEPS, dev)?;
        let (pl2m, rel, caip, caip_mean_weight) =
            upload_pruned(self.caip.as_ref(), "pl2m", &group.pl2m, p, t, dev, mode)?;
        let r_pl2m = embed_rel(&self.r_pl2m_emb, &pl2m, &rel, &[], mode)?;
        let (pl2m, x_pl) = read_rows("pl2m", pl2m, &map.x_pl, p, dev)?;
        let (a2m, rel) = upload("a2m", &group.a2m, 3, a, t, dev)?;
        let r_a2m = embed_rel(&self.r_a2m_emb, &a2m, &rel, &[], mode)?;
        let (a2m, x_a_now) = read_rows("a2m", a2m, x_a_now, a, dev)?;
        // m2m: every mode of a target attends to every mode of the same target, itself included.
        let mut src = Vec::with_capacity(t * k * k);
        let mut dst = Vec::with_capacity(t * k * k);
        for i in 0..t as u32 {
            for to in 0..k as u32 {
                for from in 0..k as u32 {
                    src.push(i * k as u32 + from);
                    dst.push(i * k as u32 + to);
                }
            }
        }
        let m2m = Edges::new("m2m", &src, &dst, t * k, t * k, dev)?;
        let ctx = Context {
            x_t,
            x_pl,
            x_a_now,
            t2m: (t2m, r_t2m),
            pl2m: (pl2m, r_pl2m),
            a2m: (a2m, r_a2m),
            m2m,
            modes: k,
        };

        // ---- propose ----
        let mut m = self
            .mode_emb
            .unsqueeze(0)?
            .broadcast_as((t, k, d))?
            .contiguous()?
            .reshape((t * k, d))?;
        let (mut locs, mut scales, mut heads, mut concs) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let propose_kv = if self.recurrent_steps > 1 {
            Some(self.propose.keys_values(&ctx, mode)?)
        } else {
            None
        };
        for _ in 0..self.recurrent_steps {
            m = match &propose_kv {
                Some(kv) => self.propose.context_with(m, &ctx, kv, mode)?,
                None => self.propose.context(m, &ctx, mode)?,
            };
            m = self.propose.modes(&m, &ctx, mode)?;
            locs.push(self.to_loc_propose_pos.forward(&m)?);
            scales.push(self.to_scale_propose_pos.forward(&m)?);
            if let Some(hh) = &self.heading {
                heads.push(hh.loc_propose.forward(&m)?);
                concs.push(hh.conc_propose.forward(&m)?);
            }
        }
        // Chunks along time, then per-step displacements → positions.
        let loc_propose = cumsum(&Tensor::cat(&locs, 1)?.reshape((t * k, f, 2))?, 1, mode)?;
        let scale_propose = (cumsum(
            &(Tensor::cat(&scales, 1)?.reshape((t * k, f, 2))?.elu(1.0)? + 1.0)?,
            1,
            mode,
        )? + 0.1)?;
        let head_propose = if self.heading.is_some() {
            let loc = cumsum(&(Tensor::cat(&heads, 1)?.tanh()? * PI)?, 1, mode)?;
            let conc =
                (cumsum(&(Tensor::cat(&concs, 1)?.elu(1.0)? + 1.0)?, 1, mode)? + 0.02)?.recip()?;
            Some((loc, conc))
        } else {
            None
        };

        // ---- refine ----
        let traj = match &head_propose {
            Some((loc_h, _)) => Tensor::cat(
                &[
                    &loc_propose.detach(),
                    &wrap_angle(&loc_h.detach())?.unsqueeze(2)?,
                ],
                2,
            )?,
            None => loc_propose.detach(),
        };
        let width = traj.dim(2)?;
        let y = self
            .y_emb
            .forward(Some(&traj.reshape((t * k * f, width))?), &[], mode)?
            .reshape((t * k, f, d))?;
        let h0 = self.traj_emb_h0.broadcast_as((t * k, d))?.contiguous()?;
        let m = self.traj_emb.forward(&y, &h0, mode)?;
        let m = self.refine.context(m, &ctx, mode)?;
        let m = self.refine.modes(&m, &ctx, mode)?;
        let loc_refine =
            (self.to_loc_refine_pos.forward(&m)?.reshape((t * k, f, 2))? + loc_propose.detach())?;
        let scale_refine = ((self
            .to_scale_refine_pos
            .forward(&m)?
            .reshape((t * k, f, 2))?
            .elu(1.0)?
            + 1.0)?
            + 0.1)?;
        let pi = self.to_pi.forward(&m)?.reshape((t, k))?;
        let heading = match (&self.heading, head_propose) {
            (Some(hh), Some((loc_p, conc_p))) => {
                let loc_r = ((hh.loc_refine.forward(&m)?.tanh()? * PI)? + loc_p.detach())?;
                let conc_r = ((hh.conc_refine.forward(&m)?.elu(1.0)? + 1.0)? + 0.02)?.recip()?;
                let shape = (t, k, f);
                Some(HeadingOutput {
                    loc_propose_head: loc_p.reshape(shape)?,
                    conc_propose_head: conc_p.reshape(shape)?,
                    loc_refine_head: loc_r.reshape(shape)?,
                    conc_refine_head: conc_r.reshape(shape)?,
                })
            }
            _ => None,
        };
        let shape = (t, k, f, 2);
        Ok(DecoderOutput {
            loc_propose_pos: loc_propose.reshape(shape)?,
            scale_propose_pos: scale_propose.reshape(shape)?,
            loc_refine_pos: loc_refine.reshape(shape)?,
            scale_refine_pos: scale_refine.reshape(shape)?,
            pi,
            heading,
            caip,
            caip_mean_weight,
        })
    }
}

/// Running sums of `x` along `dim` (the propose stage's displacements → positions, its scales and
/// headings). In inference on the CPU a host prefix sum, each sum in step order as torch's
/// `cumsum`; candle's `cumsum`, which training keeps for its gradient, builds an [n, n] triangle
/// and runs a batched matmul against it, one small product per row: ≈ 5 % of the shipped model's
/// decoder (perf, BENCHMARKS.md §1k).
fn cumsum(x: &Tensor, dim: usize, mode: Mode) -> Result<Tensor> {
    if mode != Mode::Inference || !x.device().is_cpu() || x.dtype() != DType::F32 {
        return x.cumsum(dim);
    }
    let dims = x.dims();
    let steps = dims[dim];
    let inner: usize = dims[dim + 1..].iter().product();
    if x.elem_count() == 0 {
        return Ok(x.clone());
    }
    let mut v = x.flatten_all()?.to_vec1::<f32>()?;
    for block in v.chunks_exact_mut(steps * inner) {
        for i in 1..steps {
            let (done, rest) = block.split_at_mut(i * inner);
            for (o, &p) in rest[..inner].iter_mut().zip(&done[(i - 1) * inner..]) {
                *o += p;
            }
        }
    }
    Tensor::from_vec(v, dims, x.device())
}

/// One group of targets for [`Decoder::forward_targets`]: their count and the edge sets that end
/// at them, destinations numbered from 0 (the whole scene's sets borrowed).
struct Targets<'a> {
    count: usize,
    t2m: Cow<'a, EdgeSet>,
    pl2m: Cow<'a, EdgeSet>,
    a2m: Cow<'a, EdgeSet>,
}

/// The edges of `set` that end at targets `range`, in their order, destinations renumbered from
/// `range.start` (the set is well formed: [`Decoder::groups`]).
fn edges_to(set: &EdgeSet, range: &Range<usize>) -> EdgeSet {
    let w = set.width;
    let mut out = EdgeSet {
        width: w,
        ..EdgeSet::default()
    };
    for (e, (&s, &d)) in set.src.iter().zip(&set.dst).enumerate() {
        if range.contains(&(d as usize)) {
            out.src.push(s);
            out.dst.push(d - range.start as u32);
            out.rel.extend_from_slice(&set.rel[e * w..(e + 1) * w]);
        }
    }
    out
}

/// `edges` and their sources `x` [num_src, D] cut to the rows an edge reads
/// ([`Edges::used_sources`]): the decoder's sets read few of theirs (t2m: the targets' own recent
/// steps of every agent's history; pl2m after CAIP: the kept edges' polygons), and every layer
/// projects each source row it gets.
fn read_rows(
    name: &str,
    edges: Edges,
    x: &Tensor,
    num_src: usize,
    dev: &Device,
) -> Result<(Edges, Tensor)> {
    match edges.used_sources(name, num_src, dev)? {
        Some((used, idx)) => Ok((used, x.index_select(&idx, 0)?)),
        None => Ok((edges, x.clone())),
    }
}

impl DecoderOutput {
    /// The outputs of target groups, in order, as one output (inference: no mean CAIP weight).
    fn cat(parts: &[DecoderOutput]) -> Result<Self> {
        let cat = |f: &dyn Fn(&DecoderOutput) -> &Tensor| {
            Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0)
        };
        let heading = match parts
            .iter()
            .map(|p| p.heading.as_ref())
            .collect::<Option<Vec<_>>>()
        {
            Some(hs) => {
                let cat = |f: &dyn Fn(&HeadingOutput) -> &Tensor| {
                    Tensor::cat(&hs.iter().map(|h| f(h)).collect::<Vec<_>>(), 0)
                };
                Some(HeadingOutput {
                    loc_propose_head: cat(&|h| &h.loc_propose_head)?,
                    conc_propose_head: cat(&|h| &h.conc_propose_head)?,
                    loc_refine_head: cat(&|h| &h.loc_refine_head)?,
                    conc_refine_head: cat(&|h| &h.conc_refine_head)?,
                })
            }
            None => None,
        };
        let caip = parts
            .iter()
            .filter_map(|p| p.caip)
            .reduce(|a, b| CaipCounts {
                kept: a.kept + b.kept,
                pruned: a.pruned + b.pruned,
            });
        Ok(Self {
            loc_propose_pos: cat(&|p| &p.loc_propose_pos)?,
            scale_propose_pos: cat(&|p| &p.scale_propose_pos)?,
            loc_refine_pos: cat(&|p| &p.loc_refine_pos)?,
            scale_refine_pos: cat(&|p| &p.scale_refine_pos)?,
            pi: cat(&|p| &p.pi)?,
            heading,
            caip,
            caip_mean_weight: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::max_abs_diff;

    /// The inference prefix sum against candle's `cumsum` (what training runs), along a middle
    /// and the last dimension, and exactly the step-order sums.
    #[test]
    fn cumsum_matches_candle() {
        let dev = Device::Cpu;
        for shape in [vec![7usize, 60, 2], vec![5, 20], vec![3, 1, 4], vec![0, 6]] {
            let x = Tensor::randn(0f32, 2.0, shape.as_slice(), &dev).unwrap();
            let ours = cumsum(&x, 1, Mode::Inference).unwrap();
            let theirs = x.cumsum(1).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            // An empty tensor has no maximum: its shape is all there is to compare.
            if x.elem_count() > 0 {
                let diff = max_abs_diff(&ours, &theirs);
                assert!(diff < 1e-4, "{shape:?}: differs by {diff}");
            }
        }
        let x = Tensor::new(&[[1f32, 10.0], [2.0, 20.0], [3.0, 30.0]], &dev).unwrap();
        let y = cumsum(&x.unsqueeze(0).unwrap(), 1, Mode::Inference).unwrap();
        assert_eq!(
            y.squeeze(0).unwrap().to_vec2::<f32>().unwrap(),
            vec![vec![1.0, 10.0], vec![3.0, 30.0], vec![6.0, 60.0]]
        );
    }
}
