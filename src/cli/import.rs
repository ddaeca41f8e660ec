//! `lanet import`: turns weights trained elsewhere into a model folder that `lanet serve`, `lanet
//! eval` and `lanet bench` load.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    source: Source,
}

#[derive(Debug, clap::Subcommand)]
enum Source {
    /// An official QCNet checkpoint (PyTorch Lightning `.ckpt`, e.g. the authors' QCNet_AV2.ckpt):
    /// the model sizes come from its hyper_parameters, the weights from its state_dict, every
    /// tensor checked. Writes DIR/config.json, DIR/model.safetensors and DIR/provenance.json.
    Qcnet(QcnetArgs),
}

#[derive(Debug, clap::Args)]
struct QcnetArgs {
    /// The checkpoint file.
    checkpoint: PathBuf,
    /// The model folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Overwrite a model folder that already holds these files.
    #[arg(long)]
    force: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.source {
        Source::Qcnet(a) => {
            let imported = lanet::import::qcnet::import(&a.checkpoint, &a.out, a.force)?;
            let p = &imported.provenance;
            if !imported.unknown_hyper_parameters.is_empty() {
                eprintln!(
                    "note: hyper-parameters this import does not know, kept in provenance.json \
                     only (every tensor matched the model regardless): {}",
                    imported.unknown_hyper_parameters.join(", ")
                );
            }
            let counter = |name: &str, v: Option<i64>| v.map(|v| format!(", {name} {v}"));
            println!(
                "imported {} (sha256 {}{}{}{}) into {}: {} tensors, {} parameters, preset {}",
                a.checkpoint.display(),
                p.source.sha256,
                counter("epoch", p.epoch).unwrap_or_default(),
                counter("global_step", p.global_step).unwrap_or_default(),
                p.lightning_version
                    .as_ref()
                    .map(|v| format!(", Lightning {v}"))
                    .unwrap_or_default(),
                a.out.display(),
                imported.tensors,
                imported.parameters,
                imported.config.preset_name()
            );
            Ok(())
        }
    }
}
