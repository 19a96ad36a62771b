//! `opt plots`: redraw the PNG curves of a run (also done at the end of every training run).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args, Debug)]
pub struct PlotsArgs {
    /// Run folder (holds metrics.jsonl; the plots go to RUN_DIR/plots).
    run_dir: PathBuf,
}

pub fn run(args: PlotsArgs) -> Result<()> {
    let files = opt_train::plots::write_plots(&args.run_dir)
        .with_context(|| format!("plotting {}", args.run_dir.join("metrics.jsonl").display()))?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}
