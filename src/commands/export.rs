//! `opt export`: a training checkpoint as a reference-named `.safetensors` state dict (or as a
//! Burnpack record).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::Device;
use clap::Args;
use opt_model::checkpoint::{CheckpointError, LoadMode};
use opt_model::object::RelScaleHeadConfig;
use opt_model::opt_pose::{OptPose, OptPoseConfig};
use opt_train::{TrainConfig, load_weights, model_config};

/// The run configuration a reference state dict is read with when none is given: the paper's
/// HouseCat6D setting (the official `abs_pose_housecat.pt`).
const PAPER_CONFIG: &str = include_str!("../../configs/housecat6d.toml");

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

/// Whether `path` is a reference state-dict file rather than an opt-pose checkpoint.
pub fn is_reference_file(path: &Path) -> bool {
    path.is_file()
        && matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("pt" | "pth" | "bin" | "safetensors")
        )
}

/// The model of `checkpoint` and the run configuration it goes with: an opt-pose checkpoint or
/// run folder with its own configuration, or a reference state dict (`.pt`, `.safetensors`, the
/// reference's key names) loaded strictly into the model that `config` (else the paper's
/// HouseCat6D configuration) describes — with the relative-scale head added when the file has
/// one (the evaluation script's constructor).
pub fn load_model(
    checkpoint: &Path,
    config: Option<&Path>,
    device: &Device,
) -> Result<(TrainConfig, OptPoseConfig, OptPose)> {
    if !is_reference_file(checkpoint) {
        let dir = checkpoint_dir(checkpoint)?;
        let config = checkpoint_config(&dir)?;
        let mcfg = model_config(&config)?;
        let mut model = mcfg.init(device);
        load_weights(&mut model, &dir)?;
        return Ok((config, mcfg, model));
    }
    let config = match config {
        Some(path) => TrainConfig::from_file(path, &[])?,
        None => TrainConfig::from_toml_str(PAPER_CONFIG, "configs/housecat6d.toml", &[])?,
    };
    let mut mcfg = model_config(&config)?;
    let mut model = mcfg.init(device);
    match model.load_reference(checkpoint, LoadMode::Strict) {
        Ok(_) => {}
        Err(CheckpointError::Mismatch {
            missing,
            unexpected,
            ..
        }) if missing.is_empty()
            && mcfg.relative_scale.is_none()
            && !unexpected.is_empty()
            && unexpected.iter().all(|k| k.starts_with("rel_scale_head.")) =>
        {
            mcfg.relative_scale = Some(RelScaleHeadConfig::new(
                mcfg.feature_dim,
                mcfg.visual_features,
            ));
            model = mcfg.init(device);
            model
                .load_reference(checkpoint, LoadMode::Strict)
                .with_context(|| {
                    format!(
                        "{} has a relative-scale head of other sizes",
                        checkpoint.display()
                    )
                })?;
        }
        Err(e) => return Err(e).context("the model of the run configuration does not take it"),
    }
    Ok((config, mcfg, model))
}

/// The configuration a checkpoint was trained with: its own `config.toml`, else its run's.
pub fn checkpoint_config(dir: &Path) -> Result<TrainConfig> {
    let own = dir.join("config.toml");
    let path = if own.is_file() {
        opt_train::checkpoint::verify_checkpoint_files(dir, &["config.toml"])?;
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
