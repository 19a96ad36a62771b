//! `opt export`: a training checkpoint as a reference-named `.safetensors` state dict (or as a
//! Burnpack record).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::Device;
use clap::Args;
use opt_train::{TrainConfig, load_weights, model_config};

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Checkpoint folder (`RUN_DIR/checkpoints/step_XXXXXXXX`) or a run folder (its last
    /// checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output file: `.safetensors` (reference PyTorch key names and layouts) or `.bpk` (Burn's
    /// own record).
    #[arg(long)]
    out: PathBuf,
}

/// The checkpoint folder meant by `path`: itself, or the last checkpoint of a run folder.
pub fn checkpoint_dir(path: &Path) -> Result<PathBuf> {
    if path.join("model.bpk").is_file() {
        return Ok(path.to_path_buf());
    }
    if let Some(last) = opt_train::list_checkpoints(path).pop() {
        return Ok(last);
    }
    bail!(
        "{}: neither a checkpoint folder (no model.bpk) nor a run folder with checkpoints",
        path.display()
    )
}

/// The configuration a checkpoint was trained with: its own `config.toml`, else its run's.
pub fn checkpoint_config(dir: &Path) -> Result<TrainConfig> {
    let own = dir.join("config.toml");
    let path = if own.is_file() {
        own
    } else {
        dir.parent()
            .and_then(Path::parent)
            .map(|run| run.join("config.toml"))
            .filter(|p| p.is_file())
            .with_context(|| format!("{}: no config.toml next to the checkpoint", dir.display()))?
    };
    Ok(TrainConfig::from_file(&path, &[])?)
}

pub fn run(args: ExportArgs, device: &Device) -> Result<()> {
    let dir = checkpoint_dir(&args.checkpoint)?;
    let config = checkpoint_config(&dir)?;
    let mut model = model_config(&config)?.init(device);
    load_weights(&mut model, &dir)?;
    match args.out.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => model
            .save_reference(&args.out)
            .with_context(|| format!("exporting {}", args.out.display()))?,
        Some("bpk") => {
            let tmp = args.out.with_extension("bpk.tmp");
            model
                .save_into(&mut BurnpackStore::from_file(&tmp).overwrite(true))
                .with_context(|| format!("writing {}", tmp.display()))?;
            std::fs::rename(&tmp, &args.out)
                .with_context(|| format!("moving {} into place", tmp.display()))?;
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
