//! `lanet synth`: write synthetic driving scenes as AV2 scenario folders.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::{av2, Limits};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder; one `<scenario_id>/` folder per scene is written inside it (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenes to generate.
    #[arg(long, value_name = "N", alias = "count", default_value_t = 100)]
    synthetic: u64,
    /// Seed of the first scene; scene i uses seed + i, so any range of a run can be regenerated alone.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Report the tracks through the faulty tracker that training uses (wrong, stale or zero
    /// headings, noisy velocities, gaps) instead of the world's own tracker.
    #[arg(long)]
    tracker_faults: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output folder", args.out.display()))?;
    let config = SynthConfig::default();
    let limits = Limits::default();
    let started = Instant::now();
    for i in 0..args.synthetic {
        let seed = args.seed.wrapping_add(i);
        let mut scene = synth::generate(seed, &config);
        if args.tracker_faults {
            synth::faults::apply(&mut scene, seed, &synth::faults::TrackerFaults::default());
        }
        // The generator must only ever produce valid scenes; a failure here is a bug worth reporting.
        scene
            .validate(&limits)
            .with_context(|| format!("synthetic scene of seed {seed} is invalid"))?;
        let dir = args.out.join(&scene.scenario_id);
        av2::write_scenario(&scene, &dir)
            .with_context(|| format!("{}: cannot write the scenario", dir.display()))?;
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "wrote {} scenes to {} in {:.2} s ({:.0} scenes/s)",
        args.synthetic,
        args.out.display(),
        secs,
        args.synthetic as f64 / secs.max(1e-9)
    );
    Ok(())
}
