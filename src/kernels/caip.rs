//! CAIP's edge scorer for inference (MODEL.md §12): s = σ(fc2(relu(fc1(x)))) for every candidate
//! edge, x = [distance / radius, cos/sin bearing, cos/sin heading difference, heading alignment],
//! in one pass over the host copy of the edge features.
//!
//! Why: the composed scorer (`model::caip::Caip::scores`, which training keeps for its gradients)
//! runs about twelve ops over every candidate edge (three slices, four trigonometric maps, a
//! `cat`, two Linears, a ReLU, a sigmoid), each writing an [E, ·] tensor on one thread; on the
//! shipped model it cost about a tenth of a forward, a large part of what pruning saves.
//! Here the features of a block of edges are computed vectorised across the edges (the branch-free
//! [`cos_sin`]), then the two-layer scorer hidden unit by hidden unit, with the edges in the vector lanes.
//! The result agrees with the composed scorer to f32 rounding (`model::caip::tests`).

use super::fourier::cos_sin;
use super::math::sigmoid;
use super::parallel::par_row_blocks;
use super::simd::avx2_dispatch;

/// Width of the scorer's input.
pub const INPUTS: usize = 6;

/// Host copies of the scorer's weights.
#[derive(Debug)]
pub struct Scorer {
    pub hidden: usize,
    /// fc1's weight transposed, [INPUTS, hidden] (the hidden units contiguous), and its bias.
    pub w1t: Vec<f32>,
    pub b1: Vec<f32>,
    /// fc2's weight [hidden] and bias.
    pub w2: Vec<f32>,
    pub b2: f32,
    /// 1 / the edge set's radius (the composed path's `dist / radius` is this product too).
    pub inv_radius: f32,
}

/// Edges per block: their features stay in L1.
const BLOCK: usize = 64;

avx2_dispatch! {
    /// The scores of the edges whose features [distance, bearing, heading difference] are
    /// `rel` (3 per edge), into `out` (one per edge, all written).
    fn score_rows(p: &Scorer, rel: &[f32], out: &mut [f32]) {
        let mut x = [[0f32; BLOCK]; INPUTS];
        let mut logit = [0f32; BLOCK];
        for (rel, out) in rel.chunks(3 * BLOCK).zip(out.chunks_mut(BLOCK)) {
            let m = out.len();
            // Features, one column per input so that every loop runs across the edges.
            for (e, r) in rel.chunks_exact(3).enumerate() {
                let (cb, sb) = cos_sin(r[1]);
                let (ch, sh) = cos_sin(r[2]);
                x[0][e] = r[0] * p.inv_radius;
                x[1][e] = cb;
                x[2][e] = sb;
                x[3][e] = ch;
                x[4][e] = sh;
                x[5][e] = ch;
            }
            // Hidden unit by hidden unit, across the edges: relu(b1 + W1 x) · w2, summed.
            let logit = &mut logit[..m];
            logit.fill(p.b2);
            for j in 0..p.hidden {
                let w = |i: usize| p.w1t[i * p.hidden + j];
                let (w0, w1, w2, w3, w4, w5) = (w(0), w(1), w(2), w(3), w(4), w(5));
                let (b, v) = (p.b1[j], p.w2[j]);
                for (e, l) in logit.iter_mut().enumerate() {
                    let h = b
                        + w0 * x[0][e]
                        + w1 * x[1][e]
                        + w2 * x[2][e]
                        + w3 * x[3][e]
                        + w4 * x[4][e]
                        + w5 * x[5][e];
                    *l += h.max(0.0) * v;
                }
            }
            for (o, &l) in out.iter_mut().zip(logit.iter()) {
                *o = sigmoid(l);
            }
        }
    }
}

/// s ∈ (0, 1) for every edge of `rel` ([E, 3] row-major: distance, bearing, heading difference).
pub fn scores(p: &Scorer, rel: &[f32]) -> Vec<f32> {
    let n = rel.len() / 3;
    let mut out = vec![0f32; n];
    par_row_blocks(&mut out, 1, |first, block| {
        score_rows(p, &rel[3 * first..3 * (first + block.len())], block)
    });
    out
}
