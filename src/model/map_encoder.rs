//! Map encoder (MODEL.md §3.1, MODEL.md §11): point and polygon embeddings, LANet's point → point
//! kNN self-attention, point → polygon and polygon → polygon attention. Depends on the map alone, so
//! its output [`MapEncoding`] can be computed once per map and passed to later forwards.

use super::attention::{AttentionLayer, Flavour};
use super::config::Config;
use super::edges::{upload, Edges};
use super::fourier::FourierEmbedding;
use super::layers::embedding;
use super::Mode;
use crate::graph::SceneInputs;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

/// QCNet polygon types (VEHICLE, BIKE, BUS, PEDESTRIAN), is_intersection values, point sides, LANet
/// element kinds.
pub const NUM_POLYGON_TYPES: usize = 4;
pub const NUM_INTERSECTION: usize = 3;
pub const NUM_SIDES: usize = 3;
pub const NUM_KINDS: usize = 4;

/// The map encoder's output for one map (polygon set).
#[derive(Clone, Debug)]
pub struct MapEncoding {
    /// [P, D] polygon embeddings.
    pub x_pl: Tensor,
    /// [Q, D] point embeddings as fed to the last pt2pl layer (kept for inspection and parity tests).
    pub x_pt: Tensor,
}

impl MapEncoding {
    pub fn num_polygons(&self) -> Result<usize> {
        self.x_pl.dim(0)
    }
}

#[derive(Clone, Debug)]
pub struct MapEncoder {
    type_pt_emb: Embedding,
    side_pt_emb: Embedding,
    kind_pt_emb: Option<Embedding>,
    type_pl_emb: Embedding,
    int_pl_emb: Embedding,
    kind_pl_emb: Option<Embedding>,
    type_pl2pl_emb: Embedding,
    x_pt_emb: FourierEmbedding,
    x_pl_emb: FourierEmbedding,
    r_pt2pl_emb: FourierEmbedding,
    r_pl2pl_emb: FourierEmbedding,
    r_pt2pt_emb: Option<FourierEmbedding>,
    pt2pt_layers: Vec<AttentionLayer>,
    pt2pl_layers: Vec<AttentionLayer>,
    pl2pl_layers: Vec<AttentionLayer>,
    num_point_types: usize,
    num_pl2pl_types: usize,
}

/// Categorical values → u32 index tensor, refusing values outside the vocabulary.
pub(crate) fn categories(field: &str, v: &[u8], n: usize, dev: &Device) -> Result<Tensor> {
    if let Some(&bad) = v.iter().find(|&&x| x as usize >= n) {
        candle_core::bail!("{field}: value {bad} outside the vocabulary of {n}");
    }
    let idx: Vec<u32> = v.iter().map(|&x| x as u32).collect();
    Tensor::from_vec(idx, v.len(), dev)
}

impl MapEncoder {
    pub fn new(vb: &VarBuilder, cfg: &Config) -> Result<Self> {
        let d = cfg.hidden_dim;
        let fb = cfg.num_freq_bands;
        let attn = |name: String, flavour| {
            AttentionLayer::new(
                &vb.pp(name),
                d,
                cfg.num_heads,
                cfg.head_dim,
                cfg.dropout,
                flavour,
                true,
            )
        };
        let layers = |prefix: &str, flavour| -> Result<Vec<AttentionLayer>> {
            (0..cfg.num_map_layers)
                .map(|i| attn(format!("{prefix}.{i}"), flavour))
                .collect()
        };
        let kind = |name: &str| -> Result<Option<Embedding>> {
            if cfg.uses_kind() {
                Some(embedding(&vb.pp(name), NUM_KINDS, d)).transpose()
            } else {
                Ok(None)
            }
        };
        Ok(Self {
            type_pt_emb: embedding(&vb.pp("type_pt_emb"), cfg.num_point_types(), d)?,
            side_pt_emb: embedding(&vb.pp("side_pt_emb"), NUM_SIDES, d)?,
            kind_pt_emb: kind("kind_pt_emb")?,
            type_pl_emb: embedding(&vb.pp("type_pl_emb"), NUM_POLYGON_TYPES, d)?,
            int_pl_emb: embedding(&vb.pp("int_pl_emb"), NUM_INTERSECTION, d)?,
            kind_pl_emb: kind("kind_pl_emb")?,
            type_pl2pl_emb: embedding(&vb.pp("type_pl2pl_emb"), cfg.num_pl2pl_types(), d)?,
            x_pt_emb: FourierEmbedding::new(&vb.pp("x_pt_emb"), 1, d, fb)?,
            x_pl_emb: FourierEmbedding::new(&vb.pp("x_pl_emb"), 0, d, fb)?,
            r_pt2pl_emb: FourierEmbedding::new(&vb.pp("r_pt2pl_emb"), 3, d, fb)?,
            r_pl2pl_emb: FourierEmbedding::new(&vb.pp("r_pl2pl_emb"), 3, d, fb)?,
            r_pt2pt_emb: match cfg.pt2pt {
                Some(_) => Some(FourierEmbedding::new(&vb.pp("r_pt2pt_emb"), 3, d, fb)?),
                None => None,
            },
            pt2pt_layers: if cfg.pt2pt.is_some() {
                layers("pt2pt_layers", Flavour::SelfAttn)?
            } else {
                Vec::new()
            },
            pt2pl_layers: layers("pt2pl_layers", Flavour::Bipartite)?,
            pl2pl_layers: layers("pl2pl_layers", Flavour::SelfAttn)?,
            num_point_types: cfg.num_point_types(),
            num_pl2pl_types: cfg.num_pl2pl_types(),
        })
    }

    pub fn forward(&self, inputs: &SceneInputs, dev: &Device, mode: Mode) -> Result<MapEncoding> {
        let f = &inputs.features;
        let (q, p) = (f.num_points(), f.num_polygons());
        for (field, len) in [
            ("point_position", f.point_position.len()),
            ("point_orientation", f.point_orientation.len()),
            ("point_magnitude", f.point_magnitude.len()),
            ("point_side", f.point_side.len()),
            ("point_polygon", f.point_polygon.len()),
        ] {
            if len != q {
                candle_core::bail!("features.{field}: {len} entries for {q} points");
            }
        }
        for (field, len) in [
            ("polygon_position", f.polygon_position.len()),
            ("polygon_orientation", f.polygon_orientation.len()),
            ("polygon_is_intersection", f.polygon_is_intersection.len()),
            ("polygon_kind", f.polygon_kind.len()),
        ] {
            if len != p {
                candle_core::bail!("features.{field}: {len} entries for {p} polygons");
            }
        }
        if let Some(&bad) = f.point_polygon.iter().find(|&&x| x as usize >= p) {
            candle_core::bail!("features.point_polygon: polygon {bad} out of range (< {p})");
        }
        if let Some(i) = f.point_magnitude.iter().position(|v| !v.is_finite()) {
            candle_core::bail!("features.point_magnitude: non-finite value at point {i}");
        }

        // Node embeddings.
        let mag = Tensor::from_slice(&f.point_magnitude, (q, 1), dev)?;
        let t_pt = self.type_pt_emb.forward(&categories(
            "features.point_type",
            &f.point_type,
            self.num_point_types,
            dev,
        )?)?;
        let s_pt = self.side_pt_emb.forward(&categories(
            "features.point_side",
            &f.point_side,
            NUM_SIDES,
            dev,
        )?)?;
        let t_pl = self.type_pl_emb.forward(&categories(
            "features.polygon_type",
            &f.polygon_type,
            NUM_POLYGON_TYPES,
            dev,
        )?)?;
        let i_pl = self.int_pl_emb.forward(&categories(
            "features.polygon_is_intersection",
            &f.polygon_is_intersection,
            NUM_INTERSECTION,
            dev,
        )?)?;
        let (mut x_pt, mut x_pl) = match (&self.kind_pt_emb, &self.kind_pl_emb) {
            (Some(kpt), Some(kpl)) => {
                let kinds = categories("features.polygon_kind", &f.polygon_kind, NUM_KINDS, dev)?;
                let k_pl = kpl.forward(&kinds)?;
                let pt_kind: Vec<u8> = f
                    .point_polygon
                    .iter()
                    .map(|&pl| f.polygon_kind[pl as usize])
                    .collect();
                let k_pt = kpt.forward(&categories(
                    "features.polygon_kind",
                    &pt_kind,
                    NUM_KINDS,
                    dev,
                )?)?;
                (
                    self.x_pt_emb
                        .forward(Some(&mag), &[&t_pt, &s_pt, &k_pt], mode)?,
                    self.x_pl_emb.forward(None, &[&t_pl, &i_pl, &k_pl], mode)?,
                )
            }
            _ => (
                self.x_pt_emb.forward(Some(&mag), &[&t_pt, &s_pt], mode)?,
                self.x_pl_emb.forward(None, &[&t_pl, &i_pl], mode)?,
            ),
        };

        // Edge sets and their relative embeddings (computed once, shared by all layers).
        let (pt2pl, rel) = upload("pt2pl", &inputs.map.pt2pl, 3, q, p, dev)?;
        let r_pt2pl = embed_rel(&self.r_pt2pl_emb, &pt2pl, &rel, &[], mode)?;
        let (pl2pl, rel) = upload("pl2pl", &inputs.map.pl2pl, 3, p, p, dev)?;
        if inputs.map.pl2pl_type.len() != pl2pl.len() {
            candle_core::bail!(
                "pl2pl_type: {} types for {} edges",
                inputs.map.pl2pl_type.len(),
                pl2pl.len()
            );
        }
        let r_pl2pl = if pl2pl.is_empty() {
            None
        } else {
            let ty = self.type_pl2pl_emb.forward(&categories(
                "pl2pl_type",
                &inputs.map.pl2pl_type,
                self.num_pl2pl_types,
                dev,
            )?)?;
            embed_rel(&self.r_pl2pl_emb, &pl2pl, &rel, &[&ty], mode)?
        };
        let pt2pt = match &self.r_pt2pt_emb {
            Some(emb) => {
                if inputs.map.pt2pt.is_empty() && q > 1 {
                    candle_core::bail!("pt2pt: the model uses point-to-point attention but the inputs have no pt2pt edges");
                }
                let (e, rel) = upload("pt2pt", &inputs.map.pt2pt, 3, q, q, dev)?;
                let r = embed_rel(emb, &e, &rel, &[], mode)?;
                Some((e, r))
            }
            None => None,
        };

        for (i, (pt2pl_layer, pl2pl_layer)) in
            self.pt2pl_layers.iter().zip(&self.pl2pl_layers).enumerate()
        {
            if let (Some((e, r)), Some(layer)) = (&pt2pt, self.pt2pt_layers.get(i)) {
                x_pt = layer.forward_self(&x_pt, r.as_ref(), e, mode)?;
            }
            x_pl =
                pt2pl_layer.forward_bipartite(&x_pt, &x_pl, r_pt2pl.as_ref(), &pt2pl, 1, mode)?;
            x_pl = pl2pl_layer.forward_self(&x_pl, r_pl2pl.as_ref(), &pl2pl, mode)?;
        }
        Ok(MapEncoding { x_pl, x_pt })
    }
}

/// FE of an edge set's relative features; `None` for an empty set (no attention work either).
pub(crate) fn embed_rel(
    emb: &FourierEmbedding,
    edges: &Edges,
    rel: &Tensor,
    cat: &[&Tensor],
    mode: Mode,
) -> Result<Option<Tensor>> {
    if edges.is_empty() {
        Ok(None)
    } else {
        emb.forward(Some(rel), cat, mode).map(Some)
    }
}
