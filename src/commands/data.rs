//! `opt data`: inspect datasets on disk.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use opt_data::formats::{
    BopScene, HouseCat6dDataset, NocsDataset, NocsSource, Omni6dPoseDataset, OmniSubset,
};
use opt_data::pipeline::{BopScenes, FrameSource};
use opt_train::TrainError;
use opt_train::config::{DataFormat, SourceSection};

#[derive(Subcommand, Debug)]
pub enum DataCommand {
    /// Load every frame of a dataset: counts per class, frames, objects, and every bad file.
    Check(CheckArgs),
}

/// `--format`: a dataset format as the configuration names it (`nocs-real`, …).
fn parse_format(text: &str) -> Result<DataFormat, String> {
    serde_json::from_value(serde_json::Value::String(text.to_string())).map_err(|e| e.to_string())
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// Dataset format: nocs-real, nocs-camera, synthetic, housecat6d, rope, sope or bop.
    #[arg(long, value_parser = parse_format)]
    format: DataFormat,
    /// Dataset root.
    #[arg(long)]
    root: PathBuf,
    /// Split (NOCS: test/train/val; BOP: test/train; synthetic: the folder name).
    #[arg(long, default_value = "test")]
    split: String,
    /// Omni6DPose object metadata file (default: ROOT/../Meta/obj_meta.json, or
    /// real_obj_meta.json for ROPE).
    #[arg(long)]
    object_meta: Option<PathBuf>,
}

pub fn run(command: DataCommand) -> Result<()> {
    match command {
        DataCommand::Check(args) => check(args),
    }
}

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
    .map_err(|e| TrainError::Setup(format!("{e:#}")))
}

/// Opens a dataset of `format` under `root`.
pub fn open_source(
    format: DataFormat,
    root: &Path,
    split: &str,
    object_meta: Option<&Path>,
) -> Result<Arc<dyn FrameSource>> {
    let ctx = || format!("cannot open {} as {format:?}", root.display());
    Ok(match format {
        DataFormat::NocsReal => {
            Arc::new(NocsDataset::open(root, NocsSource::Real, split).with_context(ctx)?)
        }
        DataFormat::NocsCamera => {
            Arc::new(NocsDataset::open(root, NocsSource::Camera, split).with_context(ctx)?)
        }
        DataFormat::Synthetic => {
            Arc::new(NocsDataset::open(root, NocsSource::Synthetic, split).with_context(ctx)?)
        }
        DataFormat::Housecat6d => {
            // The release keeps each split in its own folder (`train/`, `test/`, `val/`); a root
            // without split folders is read as one split.
            let dir = root.join(split);
            let dir = if dir.is_dir() {
                dir
            } else {
                root.to_path_buf()
            };
            Arc::new(HouseCat6dDataset::open(&dir).with_context(ctx)?)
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
            Arc::new(Omni6dPoseDataset::open(root, subset, &meta).with_context(ctx)?)
        }
        DataFormat::Bop => {
            let split_dir = root.join(split);
            let mut scenes: Vec<PathBuf> = std::fs::read_dir(&split_dir)
                .with_context(|| format!("cannot list {}", split_dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("scene_gt.json").is_file())
                .collect();
            scenes.sort();
            let models = root.join("models");
            let scenes = scenes
                .iter()
                .map(|s| BopScene::open(s, &models))
                .collect::<Result<Vec<_>, _>>()
                .with_context(ctx)?;
            Arc::new(BopScenes(scenes))
        }
    })
}

fn check(args: CheckArgs) -> Result<()> {
    let source = open_source(
        args.format,
        &args.root,
        &args.split,
        args.object_meta.as_deref(),
    )?;
    let mut per_class: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let mut objects = 0;
    let mut bad = Vec::new();
    let mut frames = 0;
    for i in 0..source.len() {
        match source.load(i) {
            Ok(frame) => {
                frames += 1;
                for o in &frame.objects {
                    objects += 1;
                    let entry = per_class.entry(o.class_name.clone()).or_default();
                    entry.0 += 1;
                    if frame.instances.contains(&o.instance_id) {
                        entry.1 += 1;
                    }
                }
            }
            Err(e) => bad.push(e.to_string()),
        }
    }
    println!(
        "{} ({}): {} frames loaded, {} objects",
        args.root.display(),
        source.name(),
        frames,
        objects
    );
    println!("{:<24} {:>8} {:>8}", "class", "objects", "visible");
    for (class, (n, visible)) in &per_class {
        println!("{class:<24} {n:>8} {visible:>8}");
    }
    if bad.is_empty() {
        println!("no bad file");
        Ok(())
    } else {
        for e in &bad {
            println!("bad: {e}");
        }
        bail!(
            "{} of {} frames could not be loaded",
            bad.len(),
            source.len()
        )
    }
}
