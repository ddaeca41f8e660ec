//! Loader of the QCNet parity fixture's `inputs.safetensors` (`tests/data/qcnet-golden/`, the
//! reference's preprocessed AV2 scene) into [`SceneFeatures`], so that the golden test feeds the
//! model exactly what the reference saw.

use crate::graph::features::STEPS;
use crate::graph::SceneFeatures;
use candle_core::Result;
use std::collections::HashMap;
use std::path::Path;

/// The fixture's tensors as raw (dtype, shape, little-endian bytes); candle cannot read BOOL.
struct Raw {
    file: String,
    tensors: HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>,
}

impl Raw {
    fn get(&self, name: &str) -> Result<&(safetensors::Dtype, Vec<usize>, Vec<u8>)> {
        self.tensors
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: missing tensor {name}", self.file)))
    }

    fn shape(&self, name: &str) -> Result<&[usize]> {
        Ok(&self.get(name)?.1)
    }

    fn f32s(&self, name: &str) -> Result<Vec<f32>> {
        match self.get(name)? {
            (safetensors::Dtype::F32, _, b) => Ok(b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()),
            (d, _, _) => candle_core::bail!("{}: {name} is {d:?}, expected F32", self.file),
        }
    }

    fn u8s(&self, name: &str) -> Result<Vec<u8>> {
        match self.get(name)? {
            (safetensors::Dtype::U8 | safetensors::Dtype::BOOL, _, b) => Ok(b.clone()),
            (d, _, _) => candle_core::bail!("{}: {name} is {d:?}, expected U8 or BOOL", self.file),
        }
    }

    fn i64s(&self, name: &str) -> Result<Vec<i64>> {
        match self.get(name)? {
            (safetensors::Dtype::I64, _, b) => Ok(b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()),
            (d, _, _) => candle_core::bail!("{}: {name} is {d:?}, expected I64", self.file),
        }
    }

    /// [n, w] positions (w ≥ 2) → xy pairs.
    fn xy(&self, name: &str) -> Result<Vec<[f32; 2]>> {
        let w = self.shape(name)?.last().copied().unwrap_or(0);
        if w < 2 {
            candle_core::bail!("{}: {name} has fewer than 2 coordinates", self.file);
        }
        Ok(self
            .f32s(name)?
            .chunks_exact(w)
            .map(|c| [c[0], c[1]])
            .collect())
    }

    /// [`f32s`](Self::f32s) widened to f64, the type of the feature headings.
    fn f64s(&self, name: &str) -> Result<Vec<f64>> {
        Ok(self.f32s(name)?.into_iter().map(f64::from).collect())
    }

    /// [`xy`](Self::xy) widened to f64, the type of the feature positions.
    fn positions(&self, name: &str) -> Result<Vec<[f64; 2]>> {
        Ok(self
            .xy(name)?
            .into_iter()
            .map(|[x, y]| [x as f64, y as f64])
            .collect())
    }

    /// A [2, n] edge index as its two rows.
    fn edge_index(&self, name: &str) -> Result<(Vec<i64>, Vec<i64>)> {
        let shape = self.shape(name)?;
        if shape.len() != 2 || shape[0] != 2 {
            candle_core::bail!("{}: {name} must be [2, n], got {shape:?}", self.file);
        }
        let mut v = self.i64s(name)?;
        let second = v.split_off(shape[1]);
        Ok((v, second))
    }
}

fn read_raw(path: &Path) -> Result<Raw> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| candle_core::Error::Msg(format!("{file}: {e}")))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| candle_core::Error::Msg(format!("{file}: {e}")))?;
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            (
                name,
                (view.dtype(), view.shape().to_vec(), view.data().to_vec()),
            )
        })
        .collect();
    Ok(Raw { file, tensors })
}

/// Reads the fixture inputs. Polygons of type PEDESTRIAN (the crosswalks) get LANet kind 3, the
/// rest kind 0 (lane), as `MapStyle::Qcnet` prescribes; agent ids are the agent indices.
pub fn load_features(path: &Path) -> Result<SceneFeatures> {
    let m = read_raw(path)?;
    let file = m.file.clone();
    let agent_type = m.u8s("agent.type")?;
    let a = agent_type.len();
    let bools = |name: &str| -> Result<Vec<bool>> {
        Ok(m.u8s(name)?.into_iter().map(|b| b != 0).collect())
    };
    let agent_valid = bools("agent.valid_mask")?;
    if agent_valid.len() != a * STEPS {
        candle_core::bail!(
            "{file}: agent.valid_mask has {} entries, expected {a} × {STEPS}",
            agent_valid.len()
        );
    }
    let polygon_type = m.u8s("map_polygon.type")?;
    let p = polygon_type.len();
    let pt2pl = m.edge_index("map_point__to__map_polygon.edge_index")?;
    let pl2pl = m.edge_index("map_polygon__to__map_polygon.edge_index")?;
    let index = |v: i64, n: usize, what: &str| -> Result<u32> {
        if v < 0 || v as usize >= n {
            candle_core::bail!("{file}: {what} index {v} out of range (< {n})");
        }
        Ok(v as u32)
    };
    let point_type = m.u8s("map_point.type")?;
    let q = point_type.len();
    if pt2pl.0.len() != q {
        candle_core::bail!("{file}: map_point__to__map_polygon.edge_index must be [2, {q}]");
    }
    // The model wants point_polygon[q]; the fixture lists (point, polygon) pairs.
    let mut point_polygon = vec![u32::MAX; q];
    for (&pt, &pl) in pt2pl.0.iter().zip(&pt2pl.1) {
        point_polygon[index(pt, q, "point")? as usize] = index(pl, p, "polygon")?;
    }
    if point_polygon.contains(&u32::MAX) {
        candle_core::bail!("{file}: a point has no polygon");
    }
    let mut pl2pl_edges = Vec::with_capacity(pl2pl.0.len());
    for (&s, &d) in pl2pl.0.iter().zip(&pl2pl.1) {
        pl2pl_edges.push([index(s, p, "polygon")?, index(d, p, "polygon")?]);
    }
    // The fixture stores no raw observed flags. Recover them: future steps carry the raw flag in the
    // valid mask; a history step t was observed if it is valid, if t + 1 is valid (the vector rule
    // needs t), or if it holds a non-zero position (unobserved steps are zero-filled).
    let agent_position = m.positions("agent.position")?;
    let hist = crate::scene::HISTORY_STEPS;
    let agent_observed = (0..a * STEPS)
        .map(|k| {
            let t = k % STEPS;
            agent_valid[k]
                || (t + 1 < hist && agent_valid[k + 1])
                || (t < hist && agent_position[k] != [0.0, 0.0])
        })
        .collect();
    Ok(SceneFeatures {
        agent_observed,
        origin: [0.0, 0.0],
        agent_ids: (0..a).map(|i| i.to_string()).collect(),
        agent_category: m.u8s("agent.category")?,
        agent_position,
        agent_heading: m.f64s("agent.heading")?,
        agent_velocity: m.xy("agent.velocity")?,
        agent_valid,
        agent_predict: bools("agent.predict_mask")?,
        agent_type,
        polygon_position: m.positions("map_polygon.position")?,
        polygon_orientation: m.f64s("map_polygon.orientation")?,
        polygon_is_intersection: m.u8s("map_polygon.is_intersection")?,
        polygon_kind: polygon_type
            .iter()
            .map(|&t| if t == 3 { 3 } else { 0 })
            .collect(),
        polygon_element: (0..p as u64).collect(),
        polygon_type,
        point_position: m.positions("map_point.position")?,
        point_orientation: m.f64s("map_point.orientation")?,
        point_magnitude: m.f32s("map_point.magnitude")?,
        point_type,
        point_side: m.u8s("map_point.side")?,
        point_polygon,
        pl2pl_edges,
        pl2pl_type: m.u8s("map_polygon__to__map_polygon.type")?,
    })
}
