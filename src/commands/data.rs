//! `opt data`: inspect datasets on disk.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use opt_train::config::DataFormat;
use opt_train::open_source;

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
