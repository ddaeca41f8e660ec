//! Returning memory when the server goes idle, and keeping it while it serves.
//!
//! Every long-lived serving thread (the model workers, the pool of lone batches, the prepare
//! threads) has its own allocator heap, which grows to the largest batch or scene that thread has
//! run. Returning free pages on a timer (a purge delay) made resident memory follow the last
//! seconds' batch mix under load, and re-faulting the pages cost page faults on every forward
//! (BENCHMARKS.md, Soak). Instead `lanet serve` keeps freed pages while it serves (a long purge
//! delay, `src/main.rs`), and a thread that has had no work for [`IDLE`] hands its free pages back
//! at once ([`release_free_pages`]): no page faults while busy, small when idle. Busy, a heap
//! still steps up when a batch brings tensor sizes it has not met (BENCHMARKS.md, Soak).

use std::time::Duration;

/// How long a serving thread has had no work before it returns its heap's free pages. Long
/// enough that a steady load, however light, does not re-fault its working set on every scene.
pub const IDLE: Duration = Duration::from_secs(2);

/// Returns the free pages of the calling thread's heap (and the allocator's free segments) to the
/// kernel. The binary's allocator is mimalloc (`src/main.rs`); under another global allocator (the
/// library's tests) mimalloc's heap of this thread is empty and this does nothing.
pub fn release_free_pages() {
    // Twice: the first pass frees the thread's empty pages (their spans are then scheduled for a
    // delayed purge), the second purges what the first scheduled, without waiting for the delay.
    for _ in 0..2 {
        // SAFETY: `mi_collect` may be called from any thread at any time; it works on the calling
        // thread's own heap and on the process-wide arenas, which mimalloc locks itself.
        unsafe { libmimalloc_sys::mi_collect(true) };
    }
}
