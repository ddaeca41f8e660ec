//! Host edge lists (`graph::EdgeSet`) → tensors, with the checks that keep a malformed input from
//! reaching candle's indexing (which would panic or read garbage): every index in range, `rel` of the
//! expected width.

use crate::graph::EdgeSet;
use candle_core::{Device, Result, Tensor};
use std::sync::Arc;

/// One edge set on the device: `src[e] → dst[e]`, `num_dst` destination nodes, and host copies of
/// the indices (the segment softmax groups by `dst`, the gather-add and CAIP's subsets read `src`).
#[derive(Clone, Debug)]
pub struct Edges {
    pub src: Tensor,
    pub dst: Tensor,
    /// Host copies of the indices: the kernels and CAIP's subsetting read them on the host, and
    /// reading `src` back from the tensor on every layer call was a copy per call.
    pub src_host: Arc<[u32]>,
    pub dst_host: Vec<u32>,
    pub num_dst: usize,
    /// Additive attention-logit bias per edge, [E] (CAIP's log w).
    pub bias: Option<Tensor>,
    /// Multiplier of each edge's value, [E] (CAIP's w): gives w an absolute meaning that the
    /// shift-invariant softmax bias alone lacks (see `caip`).
    pub gate: Option<Tensor>,
}

impl Edges {
    pub fn len(&self) -> usize {
        self.dst_host.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dst_host.is_empty()
    }

    /// From plain index lists; `name` is used in error messages.
    pub fn new(
        name: &str,
        src: &[u32],
        dst: &[u32],
        num_src: usize,
        num_dst: usize,
        dev: &Device,
    ) -> Result<Self> {
        check_indices(name, src, dst, num_src, num_dst)?;
        Ok(Self {
            src: Tensor::from_slice(src, src.len(), dev)?,
            dst: Tensor::from_slice(dst, dst.len(), dev)?,
            src_host: Arc::from(src),
            dst_host: dst.to_vec(),
            num_dst,
            bias: None,
            gate: None,
        })
    }

    /// The same edges over only the sources they read, and those sources' indices (ascending):
    /// `None` when every source is read (or there are no edges). An attention layer projects every
    /// source row it is given; with the rows selected first it projects only the ones an edge
    /// reads — the same per-row arithmetic, so the same result.
    pub fn used_sources(
        &self,
        name: &str,
        num_src: usize,
        dev: &Device,
    ) -> Result<Option<(Self, Tensor)>> {
        if self.is_empty() {
            return Ok(None);
        }
        let mut renumber = vec![u32::MAX; num_src];
        for &s in self.src_host.iter() {
            match renumber.get_mut(s as usize) {
                Some(slot) => *slot = 0,
                None => candle_core::bail!(
                    "edge set {name}: source index {s} out of range (< {num_src})"
                ),
            }
        }
        let mut used = Vec::new();
        for (s, slot) in renumber.iter_mut().enumerate() {
            if *slot == 0 {
                *slot = used.len() as u32;
                used.push(s as u32);
            }
        }
        if used.len() == num_src {
            return Ok(None);
        }
        let src: Vec<u32> = self
            .src_host
            .iter()
            .map(|&s| renumber[s as usize])
            .collect();
        let edges = Self {
            bias: self.bias.clone(),
            gate: self.gate.clone(),
            ..Self::new(name, &src, &self.dst_host, used.len(), self.num_dst, dev)?
        };
        Ok(Some((edges, Tensor::from_slice(&used, used.len(), dev)?)))
    }

    /// The edges whose positions are listed in `keep` (in that order).
    pub fn subset(&self, name: &str, keep: &[u32], num_src: usize, dev: &Device) -> Result<Self> {
        let s: Vec<u32> = keep.iter().map(|&e| self.src_host[e as usize]).collect();
        let d: Vec<u32> = keep.iter().map(|&e| self.dst_host[e as usize]).collect();
        Self::new(name, &s, &d, num_src, self.num_dst, dev)
    }
}

/// Checks an [`EdgeSet`] against its node counts and expected feature width without uploading
/// it: what [`upload`] refuses, this refuses with the same message (CAIP checks a whole candidate
/// set so, then uploads only the edges it keeps).
pub fn check(
    name: &str,
    set: &EdgeSet,
    width: usize,
    num_src: usize,
    num_dst: usize,
) -> Result<()> {
    check_features(name, set, width)?;
    check_indices(name, &set.src, &set.dst, num_src, num_dst)
}

/// The feature checks of [`upload`]: the width, the length, every value finite.
fn check_features(name: &str, set: &EdgeSet, width: usize) -> Result<()> {
    if set.width != width && !set.is_empty() {
        candle_core::bail!(
            "edge set {name}: feature width {} (expected {width})",
            set.width
        );
    }
    if set.rel.len() != set.len() * width {
        candle_core::bail!(
            "edge set {name}: {} features for {} edges of width {width}",
            set.rel.len(),
            set.len()
        );
    }
    if let Some(i) = set.rel.iter().position(|v| !v.is_finite()) {
        candle_core::bail!(
            "edge set {name}: non-finite feature at edge {}",
            i / width.max(1)
        );
    }
    Ok(())
}

/// The index checks of [`Edges::new`].
fn check_indices(
    name: &str,
    src: &[u32],
    dst: &[u32],
    num_src: usize,
    num_dst: usize,
) -> Result<()> {
    if src.len() != dst.len() {
        candle_core::bail!(
            "edge set {name}: {} sources but {} destinations",
            src.len(),
            dst.len()
        );
    }
    if let Some(&s) = src.iter().find(|&&s| s as usize >= num_src) {
        candle_core::bail!("edge set {name}: source index {s} out of range (< {num_src})");
    }
    if let Some(&d) = dst.iter().find(|&&d| d as usize >= num_dst) {
        candle_core::bail!("edge set {name}: destination index {d} out of range (< {num_dst})");
    }
    Ok(())
}

/// Checks an [`EdgeSet`] against its node counts and expected feature width ([`check`]) and uploads
/// it: (edges, rel [E, width]).
pub fn upload(
    name: &str,
    set: &EdgeSet,
    width: usize,
    num_src: usize,
    num_dst: usize,
    dev: &Device,
) -> Result<(Edges, Tensor)> {
    check_features(name, set, width)?;
    let edges = Edges::new(name, &set.src, &set.dst, num_src, num_dst, dev)?;
    let rel = Tensor::from_slice(&set.rel, (set.len(), width), dev)?;
    Ok((edges, rel))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn used_sources_renumbers_onto_the_rows_read() {
        let dev = Device::Cpu;
        let e = Edges::new("t", &[5, 2, 5, 7], &[0, 0, 1, 1], 9, 2, &dev).unwrap();
        let (used, idx) = e.used_sources("t", 9, &dev).unwrap().unwrap();
        assert_eq!(idx.to_vec1::<u32>().unwrap(), vec![2, 5, 7]);
        assert_eq!(&used.src_host[..], &[1, 0, 1, 2]);
        assert_eq!(used.dst_host, vec![0, 0, 1, 1]);
        assert_eq!(used.src.to_vec1::<u32>().unwrap(), vec![1, 0, 1, 2]);
        // Every source read, or no edges: nothing to cut.
        let all = Edges::new("t", &[1, 0, 1], &[0, 1, 1], 2, 2, &dev).unwrap();
        assert!(all.used_sources("t", 2, &dev).unwrap().is_none());
        let none = Edges::new("t", &[], &[], 4, 2, &dev).unwrap();
        assert!(none.used_sources("t", 4, &dev).unwrap().is_none());
    }
}
