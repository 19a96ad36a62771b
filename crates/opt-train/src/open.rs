//! Opening what a run or an evaluation reads: the datasets of a configuration
//! (`[[data.sources]]`, docs/datasets.md) and the model of a checkpoint or of a reference state
//! dict. The CLI's `train`, `eval`, `infer` and `export` share these.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::Device;
use opt_data::formats::{
    BopScene, HouseCat6dDataset, NocsDataset, NocsSource, Omni6dPoseDataset, OmniSubset,
};
use opt_data::pipeline::{BopScenes, FrameSource};
use opt_model::checkpoint::{CheckpointError, LoadMode};
use opt_model::object::RelScaleHeadConfig;
use opt_model::opt_pose::{OptPose, OptPoseConfig};

use crate::checkpoint::{list_checkpoints, load_weights, verify_checkpoint_files};
use crate::config::{DataFormat, SourceSection, TrainConfig};
use crate::error::TrainError;
use crate::plan::model_config;

/// The run configuration a reference state dict is read with when none is given: the paper's
/// HouseCat6D setting (the official `abs_pose_housecat.pt`).
pub const PAPER_CONFIG: &str = include_str!("../../../configs/housecat6d.toml");

/// Opens a dataset of the configuration (`[[data.sources]]`) for `split`: the opener of
/// `opt train` and `opt eval`.
pub fn open_configured(
    source: &SourceSection,
    split: &str,
) -> Result<Arc<dyn FrameSource>, TrainError> {
    open_source(
        source.format,
        &source.root,
        split,
        source.object_meta.as_deref(),
    )
}

/// Opens split `split` of a dataset of `format` under `root`; `object_meta` is Omni6DPose's
/// object metadata (default: `ROOT/../Meta/…`).
pub fn open_source(
    format: DataFormat,
    root: &Path,
    split: &str,
    object_meta: Option<&Path>,
) -> Result<Arc<dyn FrameSource>, TrainError> {
    let fail = |e: &dyn std::fmt::Display| {
        TrainError::Setup(format!("cannot open {} as {format:?}: {e}", root.display()))
    };
    let nocs = |source: NocsSource| -> Result<Arc<dyn FrameSource>, TrainError> {
        Ok(Arc::new(
            NocsDataset::open(root, source, split).map_err(|e| fail(&e))?,
        ))
    };
    match format {
        DataFormat::NocsReal => nocs(NocsSource::Real),
        DataFormat::NocsCamera => nocs(NocsSource::Camera),
        DataFormat::Synthetic => nocs(NocsSource::Synthetic),
        DataFormat::Housecat6d => {
            // The release keeps each split in its own folder (`train/`, `test/`, `val/`); a root
            // without split folders is read as one split.
            let dir = root.join(split);
            let dir = if dir.is_dir() {
                dir
            } else {
                root.to_path_buf()
            };
            Ok(Arc::new(
                HouseCat6dDataset::open(&dir).map_err(|e| fail(&e))?,
            ))
        }
        DataFormat::Rope | DataFormat::Sope => {
            let (subset, name) = match format {
                DataFormat::Rope => (OmniSubset::Rope, "real_obj_meta.json"),
                _ => (OmniSubset::Sope, "obj_meta.json"),
            };
            let meta = match object_meta {
                Some(p) => p.to_path_buf(),
                None => root.parent().unwrap_or(root).join("Meta").join(name),
            };
            Ok(Arc::new(
                Omni6dPoseDataset::open(root, subset, &meta).map_err(|e| fail(&e))?,
            ))
        }
        DataFormat::Bop => {
            let split_dir = root.join(split);
            let mut scenes: Vec<PathBuf> = std::fs::read_dir(&split_dir)
                .map_err(|e| fail(&format!("cannot list {}: {e}", split_dir.display())))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("scene_gt.json").is_file())
                .collect();
            scenes.sort();
            let models = root.join("models");
            let scenes = scenes
                .iter()
                .map(|s| BopScene::open(s, &models))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| fail(&e))?;
            Ok(Arc::new(BopScenes(scenes)))
        }
    }
}

/// The checkpoint folder meant by `path`: itself, or the last checkpoint of a run folder.
pub fn checkpoint_dir(path: &Path) -> Result<PathBuf, TrainError> {
    if path.join("model.bpk").is_file() {
        return Ok(path.to_path_buf());
    }
    list_checkpoints(path).pop().ok_or_else(|| TrainError::Io {
        path: path.to_path_buf(),
        message: "neither a checkpoint folder (no model.bpk) nor a run folder with checkpoints"
            .into(),
    })
}

/// Whether `path` is a reference state-dict file rather than an opt-pose checkpoint.
pub fn is_reference_file(path: &Path) -> bool {
    path.is_file()
        && matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("pt" | "pth" | "bin" | "safetensors")
        )
}

/// The configuration a checkpoint was trained with: its own `config.toml`, else its run's.
pub fn checkpoint_config(dir: &Path) -> Result<TrainConfig, TrainError> {
    let own = dir.join("config.toml");
    let path = if own.is_file() {
        verify_checkpoint_files(dir, &["config.toml"])?;
        own
    } else {
        dir.parent()
            .and_then(Path::parent)
            .map(|run| run.join("config.toml"))
            .filter(|p| p.is_file())
            .ok_or_else(|| TrainError::Io {
                path: dir.to_path_buf(),
                message: "no config.toml next to the checkpoint".into(),
            })?
    };
    TrainConfig::from_file(&path, &[]).map_err(|e| TrainError::Setup(e.to_string()))
}

/// The model of `checkpoint` and the run configuration it goes with: an opt-pose checkpoint or
/// run folder with its own configuration, or a reference state dict (`.pt`, `.safetensors`, the
/// reference's key names) loaded strictly into the model that `config` (else
/// [`PAPER_CONFIG`]) describes — with the relative-scale head added when the file has one (the
/// evaluation script's constructor).
pub fn load_model(
    checkpoint: &Path,
    config: Option<&Path>,
    device: &Device,
) -> Result<(TrainConfig, OptPoseConfig, OptPose), TrainError> {
    if !is_reference_file(checkpoint) {
        let dir = checkpoint_dir(checkpoint)?;
        let config = checkpoint_config(&dir)?;
        let mcfg = model_config(&config)?;
        let mut model = mcfg.init(device);
        load_weights(&mut model, &dir)?;
        return Ok((config, mcfg, model));
    }
    let config = match config {
        Some(path) => TrainConfig::from_file(path, &[]),
        None => TrainConfig::from_toml_str(PAPER_CONFIG, "configs/housecat6d.toml", &[]),
    }
    .map_err(|e| TrainError::Setup(e.to_string()))?;
    let mut mcfg = model_config(&config)?;
    let mut model = mcfg.init(device);
    let refused = |e: CheckpointError| {
        TrainError::Setup(format!(
            "{}: the model of the run configuration does not take it: {e}",
            checkpoint.display()
        ))
    };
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
                .map_err(|e| {
                    TrainError::Setup(format!(
                        "{} has a relative-scale head of other sizes: {e}",
                        checkpoint.display()
                    ))
                })?;
        }
        Err(e) => return Err(refused(e)),
    }
    Ok((config, mcfg, model))
}
