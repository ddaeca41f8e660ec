//! Agent encoder (MODEL.md §3.2): agent-time node embeddings from frame-invariant motion features,
//! then per layer temporal (t2t), map → agent (pl2a) and agent → agent (a2a) attention.

use super::attention::{AttentionLayer, Flavour};
use super::caip::{upload_pruned, Caip};
use super::config::Config;
use super::edges::upload;
use super::fourier::FourierEmbedding;
use super::layers::embedding;
use super::map_encoder::{categories, embed_rel, MapEncoding};
use super::CaipCounts;
use super::Mode;
use crate::graph::features::STEPS;
use crate::graph::SceneInputs;
use crate::scene::HISTORY_STEPS;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

/// AV2 agent types (vehicle … unknown).
pub const NUM_AGENT_TYPES: usize = 10;

/// What the agent encoder hands on.
#[derive(Debug)]
pub struct AgentEncoding {
    /// [A·H, D] agent-time embeddings, node `a·H + t`.
    pub x_a: Tensor,
    /// pl2a pruning counts (when CAIP runs on pl2a).
    pub caip: Option<CaipCounts>,
    /// mean CAIP weight over pl2a edges (training).
    pub caip_mean_weight: Option<Tensor>,
}

#[derive(Clone, Debug)]
pub struct AgentEncoder {
    type_a_emb: Embedding,
    x_a_emb: FourierEmbedding,
    r_t_emb: FourierEmbedding,
    r_pl2a_emb: FourierEmbedding,
    r_a2a_emb: FourierEmbedding,
    t_attn_layers: Vec<AttentionLayer>,
    pl2a_attn_layers: Vec<AttentionLayer>,
    a2a_attn_layers: Vec<AttentionLayer>,
    caip: Option<Caip>,
}

/// ang(c, n) of MODEL.md §2.1: signed angle from c to n. The dot product is summed from +0.0 as
/// torch's reduction does: for a zero vector n (a standing agent) the reference gets atan2(±0, +0) = 0,
/// while a plain `c·n` can be −0 and give ±π.
pub fn angle_between(c: [f64; 2], n: [f64; 2]) -> f64 {
    (c[0] * n[1] - c[1] * n[0]).atan2(0.0 + c[0] * n[0] + c[1] * n[1])
}

/// [A·H, 4] node features [|m_t|, ang(h_t, m_t), |v_t|, ang(h_t, v_t)] with m_t = p_t − p_{t−1},
/// m_0 = 0 — from the raw arrays, as the reference (unobserved steps hold zeros; such nodes are never
/// sources, so whatever they compute never reaches a valid node). m_t is formed in f64 from the f64
/// positions: a parked agent moves by millimetres, and the direction of that motion must not depend
/// on where the scene lies (with f32 positions it turned by up to 1e-2 rad under a rigid motion).
pub fn agent_node_features(inputs: &SceneInputs) -> Result<Vec<f32>> {
    let f = &inputs.features;
    let a = f.num_agents();
    for (field, len) in [
        ("agent_position", f.agent_position.len()),
        ("agent_heading", f.agent_heading.len()),
        ("agent_velocity", f.agent_velocity.len()),
        ("agent_valid", f.agent_valid.len()),
    ] {
        if len != a * STEPS {
            candle_core::bail!("features.{field}: {len} entries for {a} agents × {STEPS} steps");
        }
    }
    let mut out = Vec::with_capacity(a * HISTORY_STEPS * 4);
    for i in 0..a {
        for t in 0..HISTORY_STEPS {
            let k = i * STEPS + t;
            let p = f.agent_position[k];
            let m = if t == 0 {
                [0.0, 0.0]
            } else {
                let q = f.agent_position[k - 1];
                [p[0] - q[0], p[1] - q[1]]
            };
            let psi = f.agent_heading[k];
            let h = [psi.cos(), psi.sin()];
            let v = [f.agent_velocity[k][0] as f64, f.agent_velocity[k][1] as f64];
            let vals = [
                m[0].hypot(m[1]),
                angle_between(h, m),
                v[0].hypot(v[1]),
                angle_between(h, v),
            ];
            if vals.iter().any(|x| !x.is_finite()) {
                candle_core::bail!("features: non-finite agent state (agent {i}, step {t})");
            }
            out.extend(vals.iter().map(|&x| x as f32));
        }
    }
    Ok(out)
}

impl AgentEncoder {
    pub fn new(vb: &VarBuilder, cfg: &Config) -> Result<Self> {
        let d = cfg.hidden_dim;
        let fb = cfg.num_freq_bands;
        let layers = |prefix: &str, flavour| -> Result<Vec<AttentionLayer>> {
            (0..cfg.num_agent_layers)
                .map(|i| {
                    AttentionLayer::new(
                        &vb.pp(format!("{prefix}.{i}")),
                        d,
                        cfg.num_heads,
                        cfg.head_dim,
                        cfg.dropout,
                        flavour,
                        true,
                    )
                })
                .collect()
        };
        let caip = match &cfg.caip {
            Some(c) if c.on_pl2a => Some(Caip::new(
                &vb.pp("caip_pl2a"),
                c.hidden,
                c.theta,
                c.tau,
                cfg.pl2a_radius,
            )?),
            _ => None,
        };
        Ok(Self {
            type_a_emb: embedding(&vb.pp("type_a_emb"), NUM_AGENT_TYPES, d)?,
            x_a_emb: FourierEmbedding::new(&vb.pp("x_a_emb"), 4, d, fb)?,
            r_t_emb: FourierEmbedding::new(&vb.pp("r_t_emb"), 4, d, fb)?,
            r_pl2a_emb: FourierEmbedding::new(&vb.pp("r_pl2a_emb"), 3, d, fb)?,
            r_a2a_emb: FourierEmbedding::new(&vb.pp("r_a2a_emb"), 3, d, fb)?,
            t_attn_layers: layers("t_attn_layers", Flavour::SelfAttn)?,
            pl2a_attn_layers: layers("pl2a_attn_layers", Flavour::Bipartite)?,
            a2a_attn_layers: layers("a2a_attn_layers", Flavour::SelfAttn)?,
            caip,
        })
    }

    pub fn forward(
        &self,
        inputs: &SceneInputs,
        map: &MapEncoding,
        dev: &Device,
        mode: Mode,
    ) -> Result<AgentEncoding> {
        let f = &inputs.features;
        let a = f.num_agents();
        let n = a * HISTORY_STEPS;
        let p = map.num_polygons()?;
        if p != f.num_polygons() {
            candle_core::bail!(
                "map encoding has {p} polygons but the inputs have {}",
                f.num_polygons()
            );
        }
        let feats = Tensor::from_vec(agent_node_features(inputs)?, (n, 4), dev)?;
        // One type per agent, repeated over its H steps (node a·H + t).
        let types: Vec<u8> = f
            .agent_type
            .iter()
            .flat_map(|&t| std::iter::repeat_n(t, HISTORY_STEPS))
            .collect();
        let type_emb = self.type_a_emb.forward(&categories(
            "features.agent_type",
            &types,
            NUM_AGENT_TYPES,
            dev,
        )?)?;
        let mut x_a = self.x_a_emb.forward(Some(&feats), &[&type_emb], mode)?;

        let (t2t, rel) = upload("t2t", &inputs.t2t, 4, n, n, dev)?;
        let r_t = embed_rel(&self.r_t_emb, &t2t, &rel, &[], mode)?;
        let (pl2a, rel, caip, caip_mean_weight) =
            upload_pruned(self.caip.as_ref(), "pl2a", &inputs.pl2a, p, n, dev, mode)?;
        let r_pl2a = embed_rel(&self.r_pl2a_emb, &pl2a, &rel, &[], mode)?;
        let (a2a, rel) = upload("a2a", &inputs.a2a, 3, n, n, dev)?;
        let r_a2a = embed_rel(&self.r_a2a_emb, &a2a, &rel, &[], mode)?;

        for ((t_layer, pl2a_layer), a2a_layer) in self
            .t_attn_layers
            .iter()
            .zip(&self.pl2a_attn_layers)
            .zip(&self.a2a_attn_layers)
        {
            x_a = t_layer.forward_self(&x_a, r_t.as_ref(), &t2t, mode)?;
            x_a = pl2a_layer.forward_bipartite(&map.x_pl, &x_a, r_pl2a.as_ref(), &pl2a, 1, mode)?;
            x_a = a2a_layer.forward_self(&x_a, r_a2a.as_ref(), &a2a, mode)?;
        }
        Ok(AgentEncoding {
            x_a,
            caip,
            caip_mean_weight,
        })
    }
}
