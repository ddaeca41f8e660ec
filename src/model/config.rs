//! Hyper-parameters of the model (MODEL.md §8) plus the LANet switches (MODEL.md §10–§13), serialised as
//! JSON beside the weights.

use crate::graph::{GraphConfig, HeadingRepair, MapStyle, Targets};
use serde::{Deserialize, Serialize};

/// Context-Aware Interaction Pruning (MODEL.md §12).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaipConfig {
    /// Initial pruning threshold θ on the score s ∈ (0, 1): an edge is kept when s < θ.
    pub theta: f32,
    /// Initial temperature τ of the soft weight w = σ((θ − s)/τ).
    pub tau: f32,
    /// Weight λ of the sparsity term λ·mean(w) in the training loss.
    pub lambda: f32,
    /// Also prune the encoder's polygon → agent-time edges (pl2a), not only the decoder's pl2m.
    pub on_pl2a: bool,
    /// Hidden width of the scoring MLP.
    pub hidden: usize,
}

/// LANet point → point kNN attention before pt2pl (MODEL.md §11).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pt2ptConfig {
    /// Neighbours per point.
    pub k: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub map_style: MapStyle,
    /// Spatial dimension of inputs and outputs (only 2 is supported, as in the AV2 config).
    pub input_dim: usize,
    pub output_dim: usize,
    pub hidden_dim: usize,
    pub num_freq_bands: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub dropout: f32,
    pub num_map_layers: usize,
    pub num_agent_layers: usize,
    pub num_dec_layers: usize,
    pub num_recurrent_steps: usize,
    pub num_modes: usize,
    pub num_historical_steps: usize,
    pub num_future_steps: usize,
    pub pl2pl_radius: f32,
    /// t2t edges connect steps s < t ≤ s + time_span.
    pub time_span: usize,
    pub pl2a_radius: f32,
    pub a2a_radius: f32,
    pub num_t2m_steps: usize,
    pub pl2m_radius: f32,
    pub a2m_radius: f32,
    /// Cap on neighbours per query node in radius searches (reference: 300).
    pub max_neighbors: usize,
    /// LANet pt2pt attention; `None` = off (QCNet).
    pub pt2pt: Option<Pt2ptConfig>,
    /// CAIP; `None` = off (QCNet).
    pub caip: Option<CaipConfig>,
    /// Heading head (per-step heading + von Mises concentration).
    pub output_head: bool,
    /// Headings that disagree with the agent's motion replaced by its direction before any feature
    /// is computed (MODEL.md §1.3); `None` = the reported headings (QCNet).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_repair: Option<HeadingRepair>,
}

/// The reference constructor arguments as saved in `qcnet-golden/config.json`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QcnetArgs {
    #[allow(dead_code)] // read so that a config of another dataset is refused below
    dataset: String,
    input_dim: usize,
    hidden_dim: usize,
    output_dim: usize,
    output_head: bool,
    num_historical_steps: usize,
    num_future_steps: usize,
    num_modes: usize,
    num_recurrent_steps: usize,
    num_freq_bands: usize,
    num_map_layers: usize,
    num_agent_layers: usize,
    num_dec_layers: usize,
    num_heads: usize,
    head_dim: usize,
    dropout: f32,
    pl2pl_radius: f32,
    time_span: Option<usize>,
    pl2a_radius: f32,
    a2a_radius: f32,
    num_t2m_steps: Option<usize>,
    pl2m_radius: f32,
    a2m_radius: f32,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: String,
        source: serde_json::Error,
    },
    #[error("config field `{field}`: {msg}")]
    Invalid { field: &'static str, msg: String },
}

fn invalid(field: &'static str, msg: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        msg: msg.into(),
    }
}

impl Config {
    /// Exactly the spec's QCNet AV2 model (7,660,673 parameters): LANet additions and heading head off.
    pub fn qcnet() -> Self {
        Self {
            map_style: MapStyle::Qcnet,
            input_dim: 2,
            output_dim: 2,
            hidden_dim: 128,
            num_freq_bands: 64,
            num_heads: 8,
            head_dim: 16,
            dropout: 0.1,
            num_map_layers: 1,
            num_agent_layers: 2,
            num_dec_layers: 2,
            num_recurrent_steps: 3,
            num_modes: 6,
            num_historical_steps: crate::scene::HISTORY_STEPS,
            num_future_steps: crate::scene::FUTURE_STEPS,
            pl2pl_radius: 150.0,
            time_span: 10,
            pl2a_radius: 50.0,
            a2a_radius: 50.0,
            num_t2m_steps: 30,
            pl2m_radius: 150.0,
            a2m_radius: 150.0,
            max_neighbors: 300,
            pt2pt: None,
            caip: None,
            output_head: false,
            heading_repair: None,
        }
    }

    /// QCNet AV2 sizes with LANet's map, pt2pt (k = 16), CAIP on pl2m (θ 0.7, the paper's best) and the
    /// heading head.
    pub fn paper() -> Self {
        Self {
            map_style: MapStyle::Lanet,
            pt2pt: Some(Pt2ptConfig { k: 16 }),
            caip: Some(CaipConfig {
                theta: 0.7,
                tau: 0.1,
                lambda: 0.01,
                on_pl2a: false,
                hidden: 64,
            }),
            output_head: true,
            heading_repair: Some(HeadingRepair::default()),
            ..Self::qcnet()
        }
    }

    /// A LANet model sized for CPU serving and CPU training: every LANet module (boundaries and road
    /// edges, pt2pt, CAIP on pl2a and pl2m, heading head) at hidden 32, one layer per stage, 32
    /// neighbours per query. Picked by measurement (BENCHMARKS.md §1): the earlier guess (hidden 64,
    /// two agent/decoder layers, QCNet radii, 300 neighbours) cost 1.6 s per AV2-size scene and
    /// trained at 0.15 scenes/s on one thread. Per edge, pl2a (one edge per polygon near every agent
    /// at every history step: 2/3 of the agent encoder's edges) is the dominant cost, so its radius is
    /// 20 m, and CAIP removes the learned-irrelevant rest; the decoder keeps 80 m, the distance an
    /// agent covers in 6 s.
    pub fn small() -> Self {
        Self {
            hidden_dim: 32,
            num_heads: 2,
            head_dim: 16,
            num_freq_bands: 8,
            dropout: 0.0,
            num_map_layers: 1,
            num_agent_layers: 1,
            num_dec_layers: 1,
            pl2pl_radius: 50.0,
            time_span: 5,
            pl2a_radius: 20.0,
            a2a_radius: 30.0,
            num_t2m_steps: 10,
            pl2m_radius: 80.0,
            a2m_radius: 80.0,
            max_neighbors: 32,
            pt2pt: Some(Pt2ptConfig { k: 4 }),
            caip: Some(CaipConfig {
                theta: 0.7,
                tau: 0.1,
                lambda: 0.01,
                on_pl2a: true,
                hidden: 16,
            }),
            ..Self::paper()
        }
    }

    /// Reads a config saved by [`Config::save`].
    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: p.clone(),
            source,
        })?;
        let cfg: Self =
            serde_json::from_str(&text).map_err(|source| ConfigError::Json { path: p, source })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn save(&self, path: &std::path::Path) -> Result<(), ConfigError> {
        let p = path.display().to_string();
        let text = serde_json::to_string_pretty(self).map_err(|source| ConfigError::Json {
            path: p.clone(),
            source,
        })?;
        std::fs::write(path, text).map_err(|source| ConfigError::Io { path: p, source })
    }

    /// Reads the reference QCNet constructor arguments (`qcnet-golden/config.json`): a QCNet-style
    /// model (no LANet additions).
    pub fn from_qcnet_json(path: &std::path::Path) -> Result<Self, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: p.clone(),
            source,
        })?;
        let a: QcnetArgs =
            serde_json::from_str(&text).map_err(|source| ConfigError::Json { path: p, source })?;
        if a.dataset != "argoverse_v2" {
            return Err(invalid(
                "dataset",
                format!("only argoverse_v2 is supported, got {:?}", a.dataset),
            ));
        }
        let cfg = Self {
            map_style: MapStyle::Qcnet,
            input_dim: a.input_dim,
            output_dim: a.output_dim,
            hidden_dim: a.hidden_dim,
            num_freq_bands: a.num_freq_bands,
            num_heads: a.num_heads,
            head_dim: a.head_dim,
            dropout: a.dropout,
            num_map_layers: a.num_map_layers,
            num_agent_layers: a.num_agent_layers,
            num_dec_layers: a.num_dec_layers,
            num_recurrent_steps: a.num_recurrent_steps,
            num_modes: a.num_modes,
            num_historical_steps: a.num_historical_steps,
            num_future_steps: a.num_future_steps,
            pl2pl_radius: a.pl2pl_radius,
            // The reference's `None` means "every earlier step".
            time_span: a.time_span.unwrap_or(a.num_historical_steps),
            pl2a_radius: a.pl2a_radius,
            a2a_radius: a.a2a_radius,
            num_t2m_steps: a.num_t2m_steps.unwrap_or(a.num_historical_steps),
            pl2m_radius: a.pl2m_radius,
            a2m_radius: a.a2m_radius,
            max_neighbors: 300,
            pt2pt: None,
            caip: None,
            output_head: a.output_head,
            heading_repair: None,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The graph settings the model was trained with (its radii, caps and pt2pt k), decoding
    /// `targets`: every path from a scene to this model's inputs builds its graph with these.
    pub fn graph_config(&self, targets: Targets) -> GraphConfig {
        GraphConfig {
            pl2pl_radius: self.pl2pl_radius,
            pl2a_radius: self.pl2a_radius,
            a2a_radius: self.a2a_radius,
            pl2m_radius: self.pl2m_radius,
            a2m_radius: self.a2m_radius,
            time_span: self.time_span,
            num_t2m_steps: self.num_t2m_steps,
            max_neighbours: self.max_neighbors,
            pt2pt_k: self.pt2pt.as_ref().map(|p| p.k),
            heading_repair: self.heading_repair.clone(),
            targets,
        }
    }

    /// The name of the preset this configuration equals (`small`, `paper`, `qcnet`), or `custom`.
    pub fn preset_name(&self) -> &'static str {
        [
            ("small", Config::small()),
            ("paper", Config::paper()),
            ("qcnet", Config::qcnet()),
        ]
        .into_iter()
        .find(|(_, preset)| preset == self)
        .map_or("custom", |(name, _)| name)
    }

    /// Checks the combinations the model supports.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.input_dim != 2 || self.output_dim != 2 {
            return Err(invalid(
                "input_dim/output_dim",
                "only 2-D geometry is supported",
            ));
        }
        if self.num_historical_steps != crate::scene::HISTORY_STEPS {
            return Err(invalid(
                "num_historical_steps",
                format!("must be {}", crate::scene::HISTORY_STEPS),
            ));
        }
        if self.num_future_steps != crate::scene::FUTURE_STEPS {
            return Err(invalid(
                "num_future_steps",
                format!("must be {}", crate::scene::FUTURE_STEPS),
            ));
        }
        if self.num_recurrent_steps == 0 || self.num_future_steps % self.num_recurrent_steps != 0 {
            return Err(invalid(
                "num_recurrent_steps",
                "must divide num_future_steps",
            ));
        }
        if self.num_t2m_steps == 0 || self.num_t2m_steps > self.num_historical_steps {
            return Err(invalid(
                "num_t2m_steps",
                "must be in 1..=num_historical_steps",
            ));
        }
        for (field, v) in [
            ("hidden_dim", self.hidden_dim),
            ("num_freq_bands", self.num_freq_bands),
            ("num_heads", self.num_heads),
            ("head_dim", self.head_dim),
            ("num_modes", self.num_modes),
            ("max_neighbors", self.max_neighbors),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be positive"));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(invalid("dropout", "must be in [0, 1)"));
        }
        if let Some(c) = &self.caip {
            let tau_ok = c.tau.is_finite() && c.tau > 0.0;
            let lambda_ok = c.lambda.is_finite() && c.lambda >= 0.0;
            if !tau_ok || !c.theta.is_finite() || !lambda_ok || c.hidden == 0 {
                return Err(invalid(
                    "caip",
                    "needs tau > 0, finite theta, lambda ≥ 0, hidden > 0",
                ));
            }
        }
        if let Some(p) = &self.pt2pt {
            if p.k == 0 {
                return Err(invalid("pt2pt.k", "must be positive"));
            }
        }
        if let Some(r) = &self.heading_repair {
            let speed_ok = r.min_speed.is_finite() && r.min_speed >= 0.0;
            let angle_ok = r.max_angle_deg.is_finite() && (0.0..180.0).contains(&r.max_angle_deg);
            if !speed_ok || !angle_ok {
                return Err(invalid(
                    "heading_repair",
                    "needs min_speed ≥ 0 (m/s) and max_angle_deg in [0, 180)",
                ));
            }
        }
        Ok(())
    }

    /// Width of the attention layers' inner (multi-head) space.
    pub fn inner_dim(&self) -> usize {
        self.num_heads * self.head_dim
    }

    /// Number of future steps each recurrent propose step predicts.
    pub fn steps_per_recurrence(&self) -> usize {
        self.num_future_steps / self.num_recurrent_steps
    }

    /// Point-type vocabulary: QCNet's 17, LANet adds ROAD_EDGE.
    pub fn num_point_types(&self) -> usize {
        match self.map_style {
            MapStyle::Qcnet => 17,
            MapStyle::Lanet => 18,
        }
    }

    /// pl2pl relation vocabulary: QCNet's 5, LANet's 8 (`graph::SceneFeatures::pl2pl_type`).
    pub fn num_pl2pl_types(&self) -> usize {
        match self.map_style {
            MapStyle::Qcnet => 5,
            MapStyle::Lanet => 8,
        }
    }

    /// Whether points and polygons carry LANet's element-kind embedding.
    pub fn uses_kind(&self) -> bool {
        self.map_style == MapStyle::Lanet
    }
}
