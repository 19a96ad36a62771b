//! `opt bench`: micro-benchmarks whose numbers go into docs/benchmarks.md. Each case lives in
//! the file of what it measures; they share the timing harness below (warm-up, median, peak
//! memory).

mod data;
mod geometry;
mod kernels;
mod metrics;
mod model;
mod object_heads;
mod train_step;

use std::time::Instant;

use anyhow::Result;
use burn::tensor::Device;
use clap::Subcommand;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Forward + backward of VGGT-style transformer blocks (q/k norm, LayerScale) on the device.
    Block(kernels::BlockArgs),
    /// Batched weighted Umeyama Sim(3) fits on the host.
    Umeyama(geometry::UmeyamaArgs),
    /// Synthetic frames per second on one thread (rendering only, no disk).
    Synth(data::SynthBenchArgs),
    /// VGGT forward (aggregator + heads), optionally the aggregator's forward+backward.
    Vggt(model::VggtBenchArgs),
    /// The data pipeline on synthetic scenes written to disk: samples per second (read, crop,
    /// sample, augment, batch).
    Data(data::DataBenchArgs),
    /// The whole OPT-Pose model (tiny preset): forward, and forward+backward of a loss on every
    /// output, timing the object branch separately.
    Model(model::ModelBenchArgs),
    /// The evaluation protocols on random inputs: NOCS mAP, Omni6DPose, BOP VSD/MSSD/MSPD and
    /// the reference-RANSAC relative pose.
    Metrics(metrics::MetricsBenchArgs),
    /// The Sonata point encoder: forward and forward+backward on object-sized point clouds
    /// (the paper's K = 1024 points × 4 frames by default), tiny or base sizes.
    Sonata(model::SonataBenchArgs),
    /// The object branch alone at the paper's widths (M = 128, D = 256): keypoints, fusion,
    /// cross-frame attention, object embedding, NOCS, pose head and reconstructor, forward and
    /// forward+backward (the case `scripts/bench/object_bench.py` runs in PyTorch).
    ObjectHeads(object_heads::ObjectHeadsArgs),
    /// Whole optimizer steps of a training configuration (the quickstart's by default) through
    /// the trainer, with each part's time: data loading, forward (backbone, points, point
    /// encoder, object heads), losses, backward, clipping, AdamW.
    TrainStep(train_step::TrainStepArgs),
    /// Float32 matrix product `[m, k] · [k, n]` on the device (GFLOP/s; the context for every
    /// other figure: the linears and attention are matrix products).
    Matmul(kernels::MatmulArgs),
}

pub fn run(command: BenchCommand, device: &Device) -> Result<()> {
    match command {
        BenchCommand::Block(args) => kernels::block(args, device),
        BenchCommand::Umeyama(args) => geometry::umeyama(args),
        BenchCommand::Synth(args) => data::synth(args),
        BenchCommand::Vggt(args) => model::vggt(args, device),
        BenchCommand::Model(args) => model::model(args, device),
        BenchCommand::Data(args) => data::data(args, device),
        BenchCommand::Metrics(args) => metrics::metrics(args),
        BenchCommand::Matmul(args) => kernels::matmul(args, device),
        BenchCommand::Sonata(args) => model::sonata(args, device),
        BenchCommand::ObjectHeads(args) => object_heads::object_heads(args, device),
        BenchCommand::TrainStep(args) => train_step::train_step(args, device),
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// The median wall time, in seconds, of `reps` calls of `step` after `warmup` untimed ones;
/// `step` gets the call's index (0 for the first warm-up call).
fn median_seconds(
    warmup: usize,
    reps: usize,
    mut step: impl FnMut(usize) -> Result<()>,
) -> Result<f64> {
    let mut times = Vec::with_capacity(reps);
    for i in 0..warmup + reps {
        let start = Instant::now();
        step(i)?;
        if i >= warmup {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    Ok(median(times))
}

/// Peak resident memory of this process (Linux `VmHWM`), in MiB.
fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// The sum of |∂loss/∂w| over the pose head's last translation layer: that a backward reached
/// the object branch's end, and finitely.
fn pose_head_gradient(
    model: &opt_model::opt_pose::OptPose,
    grads: &burn::tensor::Gradients,
) -> Result<f32> {
    use anyhow::Context;
    let g = model
        .pose_head
        .translation_estimator
        .l_4
        .weight
        .val()
        .grad(grads)
        .context("no gradient reached the pose head")?;
    Ok(g.abs().sum().into_scalar::<f32>())
}
