//! Model benchmarks: VGGT, Sonata and the whole OPT-Pose model, forward and forward + backward.

use std::time::Instant;

use anyhow::{Context, Result, ensure};
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{median_seconds, peak_memory_mib};

#[derive(Args, Debug)]
pub struct VggtBenchArgs {
    /// Model sizes: a TOML model config; the VGGT-1B preset when omitted.
    #[arg(long)]
    model_config: Option<std::path::PathBuf>,
    /// Frames per sample.
    #[arg(long, default_value_t = 2)]
    frames: usize,
    /// Square image size (multiple of 14).
    #[arg(long, default_value_t = 518)]
    size: usize,
    /// Timed runs (after one warm-up run).
    #[arg(long, default_value_t = 1)]
    runs: usize,
    /// Also time forward+backward through the aggregator (on an autodiff device).
    #[arg(long)]
    backward: bool,
}

#[derive(Args, Debug)]
pub struct SonataBenchArgs {
    /// `tiny` (3 stages, 16–32 channels) or `base` (the paper's, 108 M parameters).
    #[arg(long, default_value = "base")]
    size: String,
    /// Frames (each its own batch element).
    #[arg(long, default_value_t = 4)]
    frames: usize,
    /// Points per frame K.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    /// Timed runs (after one warm-up run).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

#[derive(Args, Debug)]
pub struct ModelBenchArgs {
    /// Frames per sample.
    #[arg(long, default_value_t = 2)]
    frames: usize,
    /// Square image size (multiple of 14).
    #[arg(long, default_value_t = 112)]
    size: usize,
    /// Pixels sampled per frame K.
    #[arg(long, default_value_t = 256)]
    points: usize,
    /// Timed runs (after one warm-up run).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

pub(super) fn vggt(args: VggtBenchArgs, device: &Device) -> Result<()> {
    use opt_model::vggt::VggtConfig;
    let config = match &args.model_config {
        Some(path) => VggtConfig::from_toml_file(path)?,
        None => VggtConfig::vggt_1b(),
    };
    ensure!(
        args.size.is_multiple_of(config.patch_size),
        "--size must be a multiple of {}",
        config.patch_size
    );
    ensure!(
        args.frames > 0 && args.runs > 0,
        "--frames and --runs must be at least 1"
    );
    let start = Instant::now();
    let model = config.init(device);
    let init_s = start.elapsed().as_secs_f64();
    let shape = [1, args.frames, 3, args.size, args.size];
    let images = Tensor::<5>::random(shape, Distribution::Uniform(0.0, 1.0), device);
    let forward = median_seconds(1, args.runs, |_| {
        let out = model.forward(images.clone());
        let checksum =
            out.depth.sum().into_scalar::<f32>() + out.world_points.sum().into_scalar::<f32>();
        ensure!(checksum.is_finite(), "non-finite VGGT output");
        Ok(())
    })?;
    println!(
        "vggt forward: device {device:?}, embed {} depth {}, {} frames of {}x{}: median {:.2} s/forward (model init {:.1} s), peak memory {:.0} MiB",
        config.embed_dim,
        config.depth,
        args.frames,
        args.size,
        args.size,
        forward,
        init_s,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    if args.backward {
        let ad = device.clone().autodiff();
        let aggregator = config.aggregator().init(&ad);
        let images = Tensor::<5>::random(shape, Distribution::Uniform(0.0, 1.0), &ad);
        let step = median_seconds(1, args.runs, |_| {
            let layers = aggregator.forward(images.clone());
            let loss = layers.last().cloned().expect("layers").square().mean();
            let grads = loss.backward();
            let g = aggregator
                .camera_token
                .grad(&grads)
                .context("no gradient reached the camera token")?;
            ensure!(
                g.abs().sum().into_scalar::<f32>().is_finite(),
                "non-finite gradient"
            );
            Ok(())
        })?;
        println!(
            "aggregator forward+backward: {} frames of {}x{}: median {:.2} s/step, peak memory {:.0} MiB",
            args.frames,
            args.size,
            args.size,
            step,
            peak_memory_mib().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

/// Points on the surface of a 12 × 8 × 10 cm box-like object 0.6 m away, with colours and
/// normals: about one point per 4 mm voxel, as an object crop's K samples give.
fn object_cloud(k: usize, rng: &mut ChaCha8Rng) -> opt_model::sonata::FrameCloud {
    let half = [0.06f32, 0.04, 0.05];
    let mut cloud = opt_model::sonata::FrameCloud::default();
    for _ in 0..k {
        let face = rng.random_range(0..6usize);
        let axis = face / 2;
        let sign = if face % 2 == 0 { -1.0 } else { 1.0 };
        let mut p = [0f32; 3];
        let mut n = [0f32; 3];
        for (a, v) in p.iter_mut().enumerate() {
            *v = if a == axis {
                sign * half[a]
            } else {
                rng.random_range(-half[a]..half[a])
            };
        }
        n[axis] = sign;
        p[2] += 0.6;
        cloud.coord.push(p);
        cloud.color.push([rng.random(), rng.random(), rng.random()]);
        cloud.normal.push(n);
    }
    cloud
}

pub(super) fn sonata(args: SonataBenchArgs, device: &Device) -> Result<()> {
    use opt_model::sonata::{OrderShuffle, PointLookup, SonataConfig, VoxelPick};
    let config = match args.size.as_str() {
        "tiny" => SonataConfig::tiny(),
        "base" => SonataConfig::base(),
        other => anyhow::bail!("--size must be 'tiny' or 'base', not '{other}'"),
    };
    ensure!(
        args.frames > 0 && args.runs > 0 && args.points > 0,
        "--frames, --runs and --points must be at least 1"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let frames: Vec<_> = (0..args.frames)
        .map(|_| object_cloud(args.points, &mut rng))
        .collect();
    let host = {
        let start = Instant::now();
        let sampled = opt_model::sonata::grid_sample::grid_sample(
            &frames,
            config.grid_size,
            VoxelPick::Seeded(0),
        )?;
        let t = start.elapsed().as_secs_f64();
        println!(
            "{} frames × {} points → {} voxels; transform {:.1} ms",
            args.frames,
            args.points,
            sampled.num_voxels(),
            t * 1e3
        );
        t
    };
    let run = |device: &Device, backward: bool| -> Result<f64> {
        let model = config.init(device);
        median_seconds(1, args.runs, |run| {
            let out = model.forward(
                &frames,
                VoxelPick::Seeded(run as u64),
                OrderShuffle::Seeded(run as u64),
                false,
            )?;
            let loss = out.point_features(PointLookup::PerFrame).square().mean();
            if backward {
                let grads = loss.backward();
                let g = model.enc[0].blocks[0]
                    .cpe
                    .conv
                    .weight
                    .val()
                    .grad(&grads)
                    .context("no gradient reached the first convolution")?;
                ensure!(
                    g.abs().sum().into_scalar::<f32>().is_finite(),
                    "non-finite gradient"
                );
            } else {
                ensure!(loss.into_scalar::<f32>().is_finite(), "non-finite output");
            }
            Ok(())
        })
    };
    let forward = run(device, false)?;
    let step = run(&device.clone().autodiff(), true)?;
    println!(
        "sonata ({}, {} channels out) on {device:?}: {} frames × K = {}: forward {:.3} s, forward+backward {:.3} s (median of {}; the host transform is {:.1} ms of each), peak memory {:.0} MiB",
        args.size,
        config.out_channels(),
        args.frames,
        args.points,
        forward,
        step,
        args.runs,
        host * 1e3,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}

pub(super) fn model(args: ModelBenchArgs, device: &Device) -> Result<()> {
    use opt_model::opt_pose::{ForwardMode, OptPoseConfig, OptPoseInput};
    let config = OptPoseConfig::tiny();
    ensure!(
        args.size.is_multiple_of(config.vggt.patch_size),
        "--size must be a multiple of {}",
        config.vggt.patch_size
    );
    ensure!(
        args.frames > 0 && args.runs > 0 && args.points > 0,
        "--frames, --runs and --points must be at least 1"
    );
    let shape = [1, args.frames, 3, args.size, args.size];
    let run = |device: &Device, backward: bool| -> Result<f64> {
        let model = config.init(device);
        // Drawn before the timing, as the loader would have them ready.
        let inputs: Vec<OptPoseInput> = (0..=args.runs)
            .map(|_| {
                let mut input = OptPoseInput::new(Tensor::<5>::random(
                    shape,
                    Distribution::Uniform(0.0, 1.0),
                    device,
                ));
                input.num_points = args.points;
                input.sensor_depth = Some(Tensor::random(
                    [1, args.frames, args.size, args.size],
                    Distribution::Uniform(0.5, 1.0),
                    device,
                ));
                input
            })
            .collect();
        median_seconds(1, args.runs, |run| {
            let input = inputs[run].clone();
            let mode = if backward {
                ForwardMode::Train { seed: run as u64 }
            } else {
                ForwardMode::Eval { seed: 0 }
            };
            let out = model.forward(input, mode);
            let loss = out.object.nocs.mean()
                + out.object.pose.translation.mean()
                + out.object.reconstruction.model.mean()
                + out.geometry.depth.mean();
            if backward {
                let grads = loss.backward();
                ensure!(
                    super::pose_head_gradient(&model, &grads)?.is_finite(),
                    "non-finite gradient"
                );
            } else {
                ensure!(loss.into_scalar::<f32>().is_finite(), "non-finite output");
            }
            Ok(())
        })
    };
    let forward = run(device, false)?;
    let step = run(&device.clone().autodiff(), true)?;
    println!(
        "opt-pose (tiny preset) on {device:?}: {} frames of {}x{}, K = {}: forward {:.3} s, forward+backward {:.3} s (median of {}), peak memory {:.0} MiB",
        args.frames,
        args.size,
        args.size,
        args.points,
        forward,
        step,
        args.runs,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}
