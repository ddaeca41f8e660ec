//! Row-parallel loops on rayon's current pool, and output buffers filled without a zero-fill first.

use super::packed::MR;
use std::mem::MaybeUninit;

/// Fills `out` (rows of `width`) in parallel: row `i` is `f(i, row)`. Spread over candle's thread
/// count (RAYON_NUM_THREADS) when the tensor is big enough to pay for the dispatch; the custom ops
/// would otherwise be the only single-threaded steps of the forward.
pub fn par_rows<T: Send>(out: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    par_row_blocks(out, width, |first, block| {
        block
            .chunks_exact_mut(width)
            .enumerate()
            .for_each(|(i, r)| f(first + i, r))
    })
}

/// As [`par_rows`], but `f(first_row, block)` gets blocks of consecutive rows (for kernels that
/// vectorise across rows or set up per-block state). Runs on rayon's persistent pool: spawning
/// threads per call cost tens of µs, and an op runs hundreds of times per forward.
pub fn par_row_blocks<T: Send>(out: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let big = out.len() >= 1 << 16;
    par_row_blocks_when(out, width, big, f)
}

/// As [`par_row_blocks`], split over the threads only when `big` (for kernels whose work is not
/// proportional to the size of their output).
pub fn par_row_blocks_when<T: Send>(
    out: &mut [T],
    width: usize,
    big: bool,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    use rayon::prelude::*;
    let width = width.max(1);
    let rows = out.len() / width;
    let threads = rayon::current_num_threads();
    if threads == 1 || !big || rows < 2 {
        f(0, out);
        return;
    }
    // On rayon's current pool (a serving worker's own pool, else the global one sized by
    // RAYON_NUM_THREADS), not candle's barrier pool: with two forwards running at once (model
    // workers sharing one model, or tests in parallel threads) the barrier pool gave batched
    // forecasts metres away from the same scene alone in about one run of five
    // (`tests/properties.rs`), never on rayon. ~8 blocks per thread keep the tail balanced, in
    // whole tiles of the packed matmul's rows (`packed::MR`): the kernels that multiply inside a
    // block (node projections, the GRU's recurrence, the Fourier embedding) ran a 111-row
    // decoder group as 16 blocks of 7 rows, each a 6-row tile and a 1-row tile, and a 1-row tile
    // runs at a fraction of the FMA rate (its two accumulators wait on each FMA's latency): the
    // QCNet decoder at 2 threads took 0.92–0.99 × the time in whole tiles (BENCHMARKS.md §1m).
    // Each row's result is the same whatever the block.
    let block_rows = rows.div_ceil(threads * 8).next_multiple_of(MR);
    out.par_chunks_mut(block_rows * width)
        .enumerate()
        .for_each(|(i, block)| f(i * block_rows, block));
}

/// `rows × width` values whose row `i` is written by `f(i, slots)` (in parallel, as
/// [`par_rows`]), without zero-filling the buffer first: a zero-fill is one more full write of
/// every output, and zeroed allocations were ≈ 20 % of a `lanet-small` forward's instructions
/// (callgrind; matmul outputs included).
///
/// # Safety
/// `f` must initialise every slot of the row it is given.
pub unsafe fn uninit_rows(
    rows: usize,
    width: usize,
    f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    // SAFETY: forwarded to the caller.
    unsafe {
        uninit_row_blocks(rows, width, |first, block| {
            block
                .chunks_exact_mut(width)
                .enumerate()
                .for_each(|(i, r)| f(first + i, r))
        })
    }
}

/// As [`uninit_rows`], with blocks of rows as [`par_row_blocks`].
///
/// # Safety
/// `f` must initialise every slot of the block it is given.
pub unsafe fn uninit_row_blocks(
    rows: usize,
    width: usize,
    f: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    if rows * width == 0 {
        return Vec::new();
    }
    let mut buf = Box::<[f32]>::new_uninit_slice(rows * width);
    par_row_blocks(&mut buf, width, f);
    // SAFETY: `par_row_blocks` passed every row to `f` (the length is a multiple of `width`), and
    // the caller guarantees that `f` wrote all of them.
    unsafe { buf.assume_init() }.into_vec()
}
