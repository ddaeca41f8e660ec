//! Flags that several subcommands share, defined once so that they read the same everywhere
//! (`tests/cli_help.rs` walks every subcommand's `--help` for them):
//! - `--threads N`: compute threads of a forward (train, eval, render, bench; `lanet serve`'s is per
//!   model worker, in `ServeConfig`);
//! - `--synthetic N` with `--seed S`: N synthetic scenes of seeds S, S + 1, … (eval, loadtest,
//!   record, synth);
//! - `--json`: JSON on stdout instead of text, `--json-out FILE`: the same JSON also into a file;
//! - durations with their unit (`lanet::duration`), `--addr` / `LANET_ADDR` for the server's address
//!   (`lanet::client::connect::Connect`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use lanet::scene::av2;

/// `--threads`: how many threads a forward (and training's backward) runs on.
#[derive(Clone, Debug, clap::Args)]
pub struct Threads {
    /// Compute threads (default: $RAYON_NUM_THREADS, else all cores). Always set explicitly
    /// because candle re-reads the CPU count on every matmul otherwise (ARCHITECTURE.md,
    /// engineering notes).
    #[arg(long = "threads", value_name = "N")]
    pub threads: Option<usize>,
}

impl Threads {
    /// Sets RAYON_NUM_THREADS for this process before any compute starts; the thread count.
    pub fn set(&self) -> anyhow::Result<usize> {
        let n = match self.threads {
            Some(n) => n,
            None => match std::env::var("RAYON_NUM_THREADS") {
                Ok(v) => v
                    .parse()
                    .with_context(|| format!("RAYON_NUM_THREADS={v:?} is not a number"))?,
                Err(_) => std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1),
            },
        };
        if n == 0 {
            anyhow::bail!("--threads must be positive");
        }
        // Single-threaded at this point: nothing else reads the environment concurrently.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        Ok(n)
    }
}

/// The scenario folders a path names: itself when it holds a scenario, else its sub-folders (a
/// dataset split such as `<root>/val`), sorted.
pub fn scenario_dirs(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if !path.is_dir() {
        anyhow::bail!(
            "{}: not a folder (a scenario folder or a folder of them)",
            path.display()
        );
    }
    if av2::scenario_files(path).is_ok() {
        return Ok(vec![path.to_path_buf()]);
    }
    let dirs = av2::Dataset::open(path, "")?.dirs().to_vec();
    if dirs.is_empty() {
        anyhow::bail!(
            "{}: neither a scenario folder (scenario_<id>.parquet + log_map_archive_<id>.json) nor a \
             folder of them",
            path.display()
        );
    }
    Ok(dirs)
}

/// `LANET_*` variables that were renamed: one still set would otherwise be ignored without a word.
const RENAMED_VARIABLES: [(&str, &str); 9] = [
    ("LANET_HEALTH_ADDR", "LANET_ADDR"),
    ("LANET_PREDICT_ADDR", "LANET_ADDR"),
    ("LANET_LOADTEST_ADDR", "LANET_ADDR"),
    (
        "LANET_IDLE_TIMEOUT_S",
        "LANET_IDLE_TIMEOUT (with a unit: 120s)",
    ),
    ("LANET_MAX_WAIT_MS", "LANET_MAX_WAIT (with a unit: 1ms)"),
    (
        "LANET_REQUEST_TIMEOUT_S",
        "LANET_REQUEST_TIMEOUT (with a unit: 30s)",
    ),
    ("LANET_DRAIN_GRACE_S", "LANET_DRAIN_GRACE (with a unit: 5s)"),
    (
        "LANET_DRAIN_TIMEOUT_S",
        "LANET_DRAIN_TIMEOUT (with a unit: 30s)",
    ),
    ("LANET_THREADS_PER_WORKER", "LANET_THREADS"),
];

/// Refuses to start while a renamed variable is still set.
pub fn refuse_renamed_variables() -> anyhow::Result<()> {
    for (old, new) in RENAMED_VARIABLES {
        if std::env::var_os(old).is_some() {
            anyhow::bail!("{old} is no longer read: it is now {new}");
        }
    }
    Ok(())
}
