//! `opt bench train-step`: whole optimizer steps of a training configuration — data loading,
//! forward, losses, backward, clipping, AdamW — through the trainer itself, with the time of
//! each part (`opt_kernels::profile`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use burn::tensor::Device;
use clap::Args;
use opt_kernels::profile;
use opt_train::{SingleProcess, Start, TrainConfig, Trainer, open_configured, run_data};

use super::{median, peak_memory_mib};

#[derive(Args, Debug)]
pub struct TrainStepArgs {
    /// The training configuration (the quickstart's by default; `configs/quickstart-object.toml`
    /// is the second stage's, its backbone frozen).
    #[arg(long, default_value = "configs/quickstart.toml")]
    config: PathBuf,
    /// Override a configuration key (`--set run.batch_size=8`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Timed steps.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Untimed steps first (buffers, caches, the loader's first samples).
    #[arg(long, default_value_t = 3)]
    warmup: usize,
}

pub(super) fn train_step(args: TrainStepArgs, device: &Device) -> Result<()> {
    ensure!(args.steps > 0, "--steps must be at least 1");
    let mut config = TrainConfig::from_file(&args.config, &args.overrides)?;
    let dir = tempfile::tempdir().context("cannot create a temporary run folder")?;
    config.run.output_dir = dir.path().join("run");
    config.run.steps = args.warmup + args.steps;
    config.run.epochs = 0;
    config.run.eval_every = 0;
    config.run.checkpoint_every = 0;
    // Steps only: no held-out data is read.
    if let Some(synthetic) = &mut config.data.synthetic {
        synthetic.val_scenes = 0;
    }
    for source in &mut config.data.sources {
        source.val_split = None;
    }
    let data = run_data(&config, &open_configured).context("cannot prepare the data")?;
    let device = device.clone().autodiff();
    let mut quiet = |_: &serde_json::Value| {};
    let mut trainer = Trainer::new(
        &config,
        &device,
        Start::New,
        data,
        &SingleProcess,
        &mut quiet,
    )?;
    for _ in 0..args.warmup {
        trainer.step()?;
    }
    profile::take();
    profile::enable(true);
    let mut times = Vec::with_capacity(args.steps);
    for _ in 0..args.steps {
        let start = Instant::now();
        let stepped = trainer.step();
        times.push(start.elapsed().as_secs_f64());
        if let Err(e) = stepped {
            profile::enable(false);
            return Err(e.into());
        }
    }
    profile::enable(false);
    let parts = profile::take();
    let total: f64 = times.iter().sum();
    println!(
        "train step: {} on {device:?}, batch {} × {} views, K {}, {}² crops: median {:.3} s/step, \
         mean {:.3} ({} steps after {}), peak memory {:.0} MiB",
        args.config.display(),
        config.run.batch_size,
        config.data.views,
        config.data.points,
        config.data.image_size,
        median(times.clone()),
        total / args.steps as f64,
        args.steps,
        args.warmup,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    print!("{}", breakdown(&parts, total, args.steps));
    Ok(())
}

/// The parts' seconds per step and shares of the timed steps' `total` seconds, then what no
/// part covers (the step's bookkeeping and logging).
fn breakdown(parts: &[(&'static str, f64, u64)], total: f64, steps: usize) -> String {
    let per_step = |s: f64| s / steps as f64;
    let share = |s: f64| 100.0 * s / total.max(1e-12);
    let mut out = format!("{:<38}{:>10}{:>9}\n", "part", "s/step", "share");
    for (name, seconds, _) in parts {
        out += &format!(
            "{name:<38}{:>10.4}{:>8.1}%\n",
            per_step(*seconds),
            share(*seconds)
        );
    }
    let rest = total - parts.iter().map(|p| p.1).sum::<f64>();
    out += &format!(
        "{:<38}{:>10.4}{:>8.1}%\n",
        "rest (bookkeeping, logging)",
        per_step(rest),
        share(rest)
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_breakdown_accounts_for_the_whole_step() {
        let table = breakdown(&[("forward", 3.0, 10), ("backward", 5.0, 10)], 10.0, 10);
        let rows: Vec<Vec<&str>> = table
            .lines()
            .map(|l| l.split_whitespace().collect())
            .collect();
        assert_eq!(rows[1], ["forward", "0.3000", "30.0%"]);
        assert_eq!(rows[2], ["backward", "0.5000", "50.0%"]);
        assert_eq!(rows[3][rows[3].len() - 2..], ["0.2000", "20.0%"]);
    }
}
