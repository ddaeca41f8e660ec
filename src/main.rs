//! The `lanet` command line: one binary, one subcommand per job.

mod cli;

use clap::Parser;

// The forward pass allocates and frees many short-lived tensors; mimalloc avoids the page-fault storm of
// the system allocator (ARCHITECTURE.md, engineering notes: 1.5–2.5 × faster forward+backward).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h (the same index in mimalloc v2 and v3).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keep freed pages in the process instead of handing them back to the kernel after mimalloc's
/// default 1 s purge delay. A forward pass frees and re-allocates the same large activations each
/// layer; once purged, every re-touch is a page fault plus the kernel zeroing the page, which was
/// half of the post-kernel profile and made batched forwards super-linear (BENCHMARKS.md §1b: QCNet
/// batch of 8 on the fixture 15.7 s → 4.7 s, 280 k → 2 k minor faults). The cost is that resident
/// memory stays at its high-water mark. `MIMALLOC_PURGE_DELAY` (milliseconds) in the environment
/// takes precedence, e.g. `MIMALLOC_PURGE_DELAY=1000` to return memory to the OS again.
fn keep_freed_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a process-wide allocator option; mimalloc reads it at every purge decision.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

/// The purge delay of `lanet serve` (milliseconds): freed pages a thread has not reused for this
/// long go back to the kernel. Every serving thread's heap (model workers, the lone pool, the
/// prepare threads) grows to the largest batch or scene it has run; with a short delay (5 s before
/// BENCHMARKS.md §2–7g) resident memory followed the last seconds' batch mix under load and every
/// forward re-faulted purged pages (1,700 faults a second), with no delay it never came back. So
/// while the server serves, freed pages are kept (10 minutes: only a heap unused that long under
/// load shrinks), and a thread that has had no work for 2 s returns its free pages at once
/// (`lanet::serve::idle`): flat while busy, small when idle. Purging must stay allowed (a delay ≥
/// 0): mimalloc fixes whether a segment may ever be purged when it allocates the segment.
/// `MIMALLOC_PURGE_DELAY` in the environment takes precedence.
const SERVE_PURGE_DELAY_MS: std::ffi::c_long = 600_000;

/// Sets the purge delay of a long-running server ([`SERVE_PURGE_DELAY_MS`]).
fn purge_unused_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: as in `keep_freed_pages`.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, SERVE_PURGE_DELAY_MS) };
    }
}

/// How long candle's CPU worker threads (only with `CANDLE_NUM_THREADS` > 1, see below) spin for
/// the next op before parking. candle's default (25 k
/// spins) parks them between most of the forward's many small ops, and every unpark is a futex
/// wake-up; 200 k keeps them awake across an op gap: the shipped model on the AV2-size synthetic
/// scene, 2 threads, 3 interleaved pairs of `lanet bench` runs: 110/110/124 ms → 92/93/111 ms.
/// The cost is up to a few milliseconds of spinning after the last op of a forward. An explicit
/// `CANDLE_BARRIER_POOL_SPIN_LIMIT` wins.
const CANDLE_SPIN_LIMIT: &str = "200000";

/// candle's elementwise ops run on a pool of their own (its "barrier pool", sized from
/// `CANDLE_NUM_THREADS`, else RAYON_NUM_THREADS), beside rayon's pool that gemm and the model's
/// kernels use: with 2 threads that is three busy threads on two cores, the barrier pool's worker
/// spinning for the next op while rayon's two run the matmul that follows. One pool is the fix:
/// candle's elementwise ops run on the calling thread (the forward's large ones are fused kernels
/// on rayon's pool). qcnet, 2 threads, side by side: BENCHMARKS.md §1d. An explicit
/// `CANDLE_NUM_THREADS` wins.
const CANDLE_THREADS: &str = "1";

fn main() -> std::process::ExitCode {
    keep_freed_pages();
    // Before any thread exists and before candle's pool reads them on its first op.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", CANDLE_THREADS);
    }
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", CANDLE_SPIN_LIMIT);
    }
    let args = cli::Cli::parse();
    if args.serves() {
        purge_unused_pages();
    }
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // `lanet inspect … | head` closing the pipe early is not an error worth a message.
        Err(err)
            if err.chain().any(|e| {
                e.downcast_ref::<std::io::Error>()
                    .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
            }) =>
        {
            std::process::ExitCode::SUCCESS
        }
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
