//! `opt export`: a training checkpoint as a reference-named `.safetensors` state dict (or as a
//! Burnpack record).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::Device;
use clap::Args;
use opt_train::load_model;

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Checkpoint folder (`RUN_DIR/checkpoints/step_XXXXXXXX`), a run folder (its last
    /// checkpoint), or a reference state dict (`.pt`, `.pth`, `.safetensors`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// With a reference state dict: the run configuration whose `[model]` describes it (the
    /// paper's, configs/housecat6d.toml, when omitted).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output file: `.safetensors` (reference PyTorch key names and layouts) or `.bpk` (Burn's
    /// own record).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: ExportArgs, device: &Device) -> Result<()> {
    let (_, _, model) = load_model(&args.checkpoint, args.config.as_deref(), device)?;
    let dir = &args.checkpoint;
    match args.out.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => model
            .save_reference(&args.out)
            .with_context(|| format!("exporting {}", args.out.display()))?,
        Some("bpk") => {
            let tmp = args.out.with_extension("bpk.tmp");
            let written = model
                .save_into(&mut BurnpackStore::from_file(&tmp).overwrite(true))
                .with_context(|| {
                    format!(
                        "cannot write {} (through {})",
                        args.out.display(),
                        tmp.display()
                    )
                })
                .and_then(|()| {
                    std::fs::rename(&tmp, &args.out).with_context(|| {
                        format!("cannot move {} onto {}", tmp.display(), args.out.display())
                    })
                });
            if written.is_err() {
                let _ = std::fs::remove_file(&tmp);
            }
            written?;
        }
        _ => bail!(
            "{}: give a .safetensors (reference key names) or .bpk (Burn record) file name",
            args.out.display()
        ),
    }
    println!(
        "{} ({} parameters) -> {}",
        dir.display(),
        model.num_params(),
        args.out.display()
    );
    Ok(())
}
