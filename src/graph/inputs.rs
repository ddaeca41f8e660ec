//! Model inputs of one scene (or of a batch of scenes): the features plus every neighbour list with its
//! relative geometry, computed on the host (candle has no atan2, and graph building runs outside the
//! model thread). The model turns these arrays into tensors and never looks at absolute positions.

use std::sync::Arc;

use super::{MapInputs, SceneFeatures};

/// One directed edge set: edge `e` carries a message from `src[e]` to `dst[e]`, described by
/// `rel[e * width .. (e + 1) * width]` (distances, angles in the destination's frame, heading
/// differences, time offsets — see the field docs of [`SceneInputs`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EdgeSet {
    pub src: Vec<u32>,
    pub dst: Vec<u32>,
    pub rel: Vec<f32>,
    pub width: usize,
}

impl EdgeSet {
    /// The edge sets `parts` one after the other (each `width` features an edge).
    pub fn concat(mut parts: Vec<EdgeSet>, width: usize) -> EdgeSet {
        if parts.len() == 1 {
            let mut out = parts.pop().unwrap_or_default();
            out.width = width;
            return out;
        }
        // Sized once: growing the first part would reallocate it, and copy it, as it grows.
        let edges: usize = parts.iter().map(EdgeSet::len).sum();
        let mut out = EdgeSet {
            width,
            src: Vec::with_capacity(edges),
            dst: Vec::with_capacity(edges),
            rel: Vec::with_capacity(edges * width),
        };
        for part in parts {
            debug_assert!(part.is_empty() || part.width == width);
            out.src.extend(part.src);
            out.dst.extend(part.dst);
            out.rel.extend(part.rel);
        }
        out
    }

    pub fn len(&self) -> usize {
        self.src.len()
    }

    pub fn is_empty(&self) -> bool {
        self.src.is_empty()
    }

    /// Bytes of its arrays.
    pub fn heap_bytes(&self) -> usize {
        size_of_val(&self.src[..]) + size_of_val(&self.dst[..]) + size_of_val(&self.rel[..])
    }
}

/// Everything the model consumes for one scene or one collated batch.
///
/// Node sets: points `Q`, polygons `P`, agents `A`, agent-time nodes `A·H` (index `a * H + t`,
/// H = 50 history steps), decoder targets (agents listed in `targets`, indexed by position in it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneInputs {
    pub features: SceneFeatures,
    /// Agents that are decoded (QCNet: any predict-mask step; serving: the requested agents).
    pub targets: Vec<u32>,
    /// The map's edge sets (pt2pl, pl2pl with its types, pt2pt). Shared, not copied: a served map's
    /// are built once and every scene on it holds the same ones ([`MapGraph`](super::MapGraph)), and a
    /// batch of one scene holds that scene's.
    pub map: Arc<MapInputs>,
    /// agent-time → agent-time within one agent; rel = [distance, angle, heading diff, time offset].
    pub t2t: EdgeSet,
    /// polygon → agent-time; rel = [distance, angle, heading diff].
    pub pl2a: EdgeSet,
    /// agent-time → agent-time at the same step; rel = [distance, angle, heading diff].
    pub a2a: EdgeSet,
    /// agent-time → target (own history window); rel = [distance, angle, heading diff, time offset].
    pub t2m: EdgeSet,
    /// polygon → target; rel = [distance, angle, heading diff].
    pub pl2m: EdgeSet,
    /// agent → target at the current step; rel = [distance, angle, heading diff].
    pub a2m: EdgeSet,
}

impl SceneInputs {
    /// Bytes of its arrays (what a prepared scene holds while it waits for the model). Every field is
    /// named, so a new one cannot be forgotten here.
    pub fn heap_bytes(&self) -> usize {
        let SceneInputs {
            features,
            targets,
            map,
            t2t,
            pl2a,
            a2a,
            t2m,
            pl2m,
            a2m,
        } = self;
        // The map's share counts in full although a served map's is shared with its cache entry:
        // the entry may be evicted while the scene waits, and then the scene alone holds it.
        features.heap_bytes()
            + size_of_val(&targets[..])
            + map.heap_bytes()
            + [t2t, pl2a, a2a, t2m, pl2m, a2m]
                .iter()
                .map(|e| e.heap_bytes())
                .sum::<usize>()
    }
}
