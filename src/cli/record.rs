//! `lanet record`: turn scenes (AV2 scenario folders, synthetic seeds) into request files
//! (`<name>.pb`, one binary-protobuf `lanet.v1.SceneRequest` each) that `lanet predict` sends and
//! the integration tests replay (`tests/data/recorded/`).

use std::path::{Path, PathBuf};

use anyhow::Context;
use lanet::client::encode::record_scene;
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::{av2, Limits};
use prost::Message;

use super::args::scenario_dirs;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// AV2 scenario folders, or folders of them; each becomes `av2-<scenario_id>.pb`.
    #[arg(long = "av2", value_name = "DIR")]
    av2: Vec<PathBuf>,
    /// Number of synthetic scenes, seeds `--seed`, `--seed + 1`, …; seed `s` becomes `synth-<s>.pb`.
    #[arg(long, value_name = "N", alias = "synth", default_value_t = 0)]
    synthetic: u64,
    /// First synthetic seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.av2.is_empty() && args.synthetic == 0 {
        anyhow::bail!("nothing to record: give --av2 DIR and/or --synthetic N");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create the output folder", args.out.display()))?;
    let limits = Limits::default();
    let mut written = 0;
    for root in &args.av2 {
        for dir in scenario_dirs(root)? {
            let scene = av2::read_scenario_dir(&dir)?;
            let name = format!("av2-{}", scene.scenario_id);
            let request = record_scene(&scene, &name, &limits)
                .with_context(|| format!("{}: invalid scene", dir.display()))?;
            write(&args.out, &name, &request)?;
            written += 1;
        }
    }
    for i in 0..args.synthetic {
        let seed = args.seed.wrapping_add(i);
        let scene = synth::generate(seed, &SynthConfig::default());
        let name = format!("synth-{seed}");
        let request = record_scene(&scene, &name, &limits)
            .with_context(|| format!("synthetic scene of seed {seed} is invalid"))?;
        write(&args.out, &name, &request)?;
        written += 1;
    }
    println!("wrote {written} request files to {}", args.out.display());
    Ok(())
}

fn write(out: &Path, name: &str, request: &lanet::serve::pb::SceneRequest) -> anyhow::Result<()> {
    let path = out.join(format!("{name}.pb"));
    std::fs::write(&path, request.encode_to_vec())
        .with_context(|| format!("{}: cannot write", path.display()))
}
