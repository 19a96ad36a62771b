//! `opt bench`: micro-benchmarks whose numbers go into docs/benchmarks.md.

use std::time::Instant;

use anyhow::{Context, Result, ensure};
use burn::tensor::{Device, Distribution, Tensor};
use clap::{Args, Subcommand};
use nalgebra::Vector3;
use opt_data::synth::{SynthConfig, generate_sample};
use opt_geometry::{ImageSize, Sim3, rotation::matrix_from_axis_angle, umeyama_batched};
use opt_model::layers::BlockConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Forward + backward of VGGT-style transformer blocks (q/k norm, LayerScale) on the device.
    Block(BlockArgs),
    /// Batched weighted Umeyama Sim(3) fits on the host.
    Umeyama(UmeyamaArgs),
    /// Synthetic frames per second on one thread (rendering only, no disk).
    Synth(SynthBenchArgs),
    /// VGGT forward (aggregator + heads), optionally the aggregator's forward+backward.
    Vggt(VggtBenchArgs),
    /// The data pipeline on synthetic scenes written to disk: samples per second (read, crop,
    /// sample, augment, batch).
    Data(DataBenchArgs),
    /// The whole OPT-Pose model (tiny preset): forward, and forward+backward of a loss on every
    /// output, timing the object branch separately.
    Model(ModelBenchArgs),
    /// The evaluation protocols on random inputs: NOCS mAP, Omni6DPose, BOP VSD/MSSD/MSPD and
    /// the reference-RANSAC relative pose.
    Metrics(MetricsBenchArgs),
    /// The Sonata point encoder: forward and forward+backward on object-sized point clouds
    /// (the paper's K = 1024 points × 4 frames by default), tiny or base sizes.
    Sonata(SonataBenchArgs),
    /// Float32 matrix product `[m, k] · [k, n]` on the device (GFLOP/s; the context for every
    /// other figure: the linears and attention are matrix products).
    Matmul(MatmulArgs),
}

#[derive(Args, Debug)]
pub struct MatmulArgs {
    /// Rows of the left operand.
    #[arg(long, default_value_t = 2048)]
    m: usize,
    /// Inner dimension.
    #[arg(long, default_value_t = 2048)]
    k: usize,
    /// Columns of the right operand.
    #[arg(long, default_value_t = 2048)]
    n: usize,
    /// Timed products (after two warm-up products).
    #[arg(long, default_value_t = 5)]
    reps: usize,
}

#[derive(Args, Debug)]
pub struct MetricsBenchArgs {
    /// NOCS result images (5 objects each, 6 classes).
    #[arg(long, default_value_t = 200)]
    images: usize,
    /// Omni6DPose matched pairs.
    #[arg(long, default_value_t = 500)]
    pairs: usize,
    /// BOP pose pairs scored with VSD on a 640×480 query.
    #[arg(long, default_value_t = 20)]
    bop_pairs: usize,
    /// Object pixels per view of the RANSAC relative pose.
    #[arg(long, default_value_t = 4000)]
    ransac_points: usize,
}

#[derive(Args, Debug)]
pub struct DataBenchArgs {
    /// Scenes to write (each with --views frames).
    #[arg(long, default_value_t = 8)]
    scenes: usize,
    /// Views per sample.
    #[arg(long, default_value_t = 2)]
    views: usize,
    /// Crop side.
    #[arg(long, default_value_t = 518)]
    size: usize,
    /// Pixels per view.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    /// Loader threads.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Samples per batch.
    #[arg(long, default_value_t = 2)]
    batch: usize,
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
pub struct SynthBenchArgs {
    /// Frames to render.
    #[arg(long, default_value_t = 50)]
    frames: usize,
    /// Image width.
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// Image height.
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Objects per frame (the target plus distractors).
    #[arg(long, default_value_t = 3)]
    objects: usize,
}

#[derive(Args, Debug)]
pub struct BlockArgs {
    /// Model width.
    #[arg(long, default_value_t = 512)]
    dim: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 8)]
    heads: usize,
    /// Tokens per sequence.
    #[arg(long, default_value_t = 1024)]
    tokens: usize,
    /// Sequences per batch.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Stacked blocks.
    #[arg(long, default_value_t = 2)]
    blocks: usize,
    /// Timed steps (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    steps: usize,
}

#[derive(Args, Debug)]
pub struct UmeyamaArgs {
    /// Independent fits.
    #[arg(long, default_value_t = 10_000)]
    fits: usize,
    /// Points per fit.
    #[arg(long, default_value_t = 1024)]
    points: usize,
}

pub fn run(command: BenchCommand, device: &Device) -> Result<()> {
    match command {
        BenchCommand::Block(args) => block(args, device),
        BenchCommand::Umeyama(args) => umeyama(args),
        BenchCommand::Synth(args) => synth(args),
        BenchCommand::Vggt(args) => vggt(args, device),
        BenchCommand::Model(args) => model(args, device),
        BenchCommand::Data(args) => data(args, device),
        BenchCommand::Metrics(args) => metrics(args),
        BenchCommand::Matmul(args) => matmul(args, device),
        BenchCommand::Sonata(args) => sonata(args, device),
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn block(args: BlockArgs, device: &Device) -> Result<()> {
    ensure!(args.steps > 0, "--steps must be at least 1");
    ensure!(
        args.heads > 0 && args.dim.is_multiple_of(args.heads),
        "--dim {} must be divisible by --heads {}",
        args.dim,
        args.heads
    );
    let device = device.clone().autodiff();
    let config = BlockConfig::new(args.dim, args.heads)
        .with_qk_norm(true)
        .with_init_values(Some(0.01));
    let blocks: Vec<_> = (0..args.blocks).map(|_| config.init(&device)).collect();
    let x = Tensor::<3>::random(
        [args.batch, args.tokens, args.dim],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let mut times = Vec::with_capacity(args.steps);
    for step in 0..=args.steps {
        let start = Instant::now();
        let y = blocks.iter().fold(x.clone(), |h, b| b.forward(h));
        let grads = y.square().mean().backward();
        let g = blocks[0]
            .attn
            .qkv
            .weight
            .grad(&grads)
            .context("the first block received no gradient")?;
        let checksum = g.abs().sum().into_scalar::<f32>();
        ensure!(checksum.is_finite(), "non-finite gradient in the benchmark");
        if step > 0 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    // Forward ≈ 2·P·T FLOPs for the linears plus 4·T²·dim for attention; backward ≈ 2× forward.
    let params = 12 * args.dim * args.dim;
    let tokens = args.batch * args.tokens;
    let fwd = 2.0 * params as f64 * tokens as f64
        + 4.0 * args.batch as f64 * (args.tokens * args.tokens * args.dim) as f64;
    let flops = 3.0 * fwd * args.blocks as f64;
    let t = median(times);
    println!(
        "block fwd+bwd: device {device:?}, {} blocks, dim {}, heads {}, batch {} x {} tokens: median {:.1} ms/step, {:.1} GFLOP/s",
        args.blocks,
        args.dim,
        args.heads,
        args.batch,
        args.tokens,
        t * 1e3,
        flops / t / 1e9
    );
    Ok(())
}

fn matmul(args: MatmulArgs, device: &Device) -> Result<()> {
    ensure!(args.reps > 0, "--reps must be at least 1");
    let a = Tensor::<2>::random([args.m, args.k], Distribution::Normal(0.0, 1.0), device);
    let b = Tensor::<2>::random([args.k, args.n], Distribution::Normal(0.0, 1.0), device);
    let mut times = Vec::with_capacity(args.reps);
    for rep in 0..args.reps + 2 {
        let start = Instant::now();
        let c = a.clone().matmul(b.clone());
        // Reading one element waits for the product on asynchronous devices.
        let _ = c.slice([0..1, 0..1]).into_scalar::<f32>();
        if rep >= 2 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    let t = median(times);
    let flops = 2.0 * (args.m * args.k * args.n) as f64;
    println!(
        "matmul {}x{}x{} fp32: device {device:?}: median {:.1} ms, {:.1} GFLOP/s",
        args.m,
        args.k,
        args.n,
        t * 1e3,
        flops / t / 1e9
    );
    Ok(())
}

fn umeyama(args: UmeyamaArgs) -> Result<()> {
    ensure!(
        args.fits > 0 && args.points >= 3,
        "need --fits ≥ 1 and --points ≥ 3"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut source = Vec::with_capacity(args.fits * args.points * 3);
    let mut target = Vec::with_capacity(args.fits * args.points * 3);
    let mut weights = Vec::with_capacity(args.fits * args.points);
    let mut truths = Vec::with_capacity(args.fits);
    for _ in 0..args.fits {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let truth = Sim3::new(
            matrix_from_axis_angle(&axis),
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.5..2.0),
            ),
            rng.random_range(0.1..3.0),
        );
        for _ in 0..args.points {
            let p = Vector3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            );
            let q = truth.apply(&p);
            source.extend(p.iter().map(|v| *v as f32));
            target.extend(q.iter().map(|v| *v as f32));
            weights.push(rng.random_range(0.5f32..1.5));
        }
        truths.push(truth);
    }
    let start = Instant::now();
    let fits = umeyama_batched(&source, &target, Some(&weights), args.points, true)?;
    let elapsed = start.elapsed().as_secs_f64();
    let mut worst = 0.0f64;
    for (fit, truth) in fits.iter().zip(&truths) {
        let fit = fit
            .as_ref()
            .map_err(|e| anyhow::anyhow!("a benchmark fit failed: {e}"))?;
        worst =
            worst.max(opt_geometry::geodesic_angle(&fit.rotation, &truth.rotation).to_degrees());
    }
    println!(
        "umeyama sim3: {} fits x {} points in {:.1} ms ({:.2} µs/fit, {} threads), worst rotation error {:.2e} deg",
        args.fits,
        args.points,
        elapsed * 1e3,
        elapsed * 1e6 / args.fits as f64,
        std::thread::available_parallelism().map_or(1, |t| t.get()),
        worst
    );
    Ok(())
}

fn synth(args: SynthBenchArgs) -> Result<()> {
    ensure!(
        args.frames > 0 && args.objects > 0,
        "need --frames ≥ 1 and --objects ≥ 1"
    );
    let config = SynthConfig {
        size: ImageSize::new(args.height, args.width),
        views: 1,
        distractors: args.objects - 1,
        ..SynthConfig::default()
    };
    let start = Instant::now();
    let mut pixels = 0usize;
    for i in 0..args.frames {
        let sample = generate_sample(&config, i as u64);
        pixels += sample.views[0]
            .objects
            .iter()
            .map(|o| o.visible_pixels)
            .sum::<usize>();
    }
    let elapsed = start.elapsed().as_secs_f64();
    println!(
        "synth: {} frames of {}x{} with {} objects in {:.2} s on one thread: {:.1} frames/s (mean {:.0} object pixels/frame)",
        args.frames,
        args.width,
        args.height,
        args.objects,
        elapsed,
        args.frames as f64 / elapsed,
        pixels as f64 / args.frames as f64
    );
    Ok(())
}

/// Peak resident memory of this process (Linux `VmHWM`), in MiB.
fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn vggt(args: VggtBenchArgs, device: &Device) -> Result<()> {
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
    let mut times = Vec::new();
    for run in 0..=args.runs {
        let start = Instant::now();
        let out = model.forward(images.clone());
        let checksum =
            out.depth.sum().into_scalar::<f32>() + out.world_points.sum().into_scalar::<f32>();
        ensure!(checksum.is_finite(), "non-finite VGGT output");
        if run > 0 || args.runs == 0 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    println!(
        "vggt forward: device {device:?}, embed {} depth {}, {} frames of {}x{}: median {:.2} s/forward (model init {:.1} s), peak memory {:.0} MiB",
        config.embed_dim,
        config.depth,
        args.frames,
        args.size,
        args.size,
        median(times),
        init_s,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    if args.backward {
        let ad = device.clone().autodiff();
        let aggregator = config.aggregator().init(&ad);
        let images = Tensor::<5>::random(shape, Distribution::Uniform(0.0, 1.0), &ad);
        let mut times = Vec::new();
        for run in 0..=args.runs {
            let start = Instant::now();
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
            if run > 0 {
                times.push(start.elapsed().as_secs_f64());
            }
        }
        println!(
            "aggregator forward+backward: {} frames of {}x{}: median {:.2} s/step, peak memory {:.0} MiB",
            args.frames,
            args.size,
            args.size,
            median(times),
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

fn sonata(args: SonataBenchArgs, device: &Device) -> Result<()> {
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
        let mut times = Vec::new();
        for run in 0..=args.runs {
            let start = Instant::now();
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
            if run > 0 {
                times.push(start.elapsed().as_secs_f64());
            }
        }
        Ok(median(times))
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

fn model(args: ModelBenchArgs, device: &Device) -> Result<()> {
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
        let mut times = Vec::new();
        for run in 0..=args.runs {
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
            let start = Instant::now();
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
                let g = model
                    .pose_head
                    .translation_estimator
                    .l_4
                    .weight
                    .val()
                    .grad(&grads)
                    .context("no gradient reached the pose head")?;
                ensure!(
                    g.abs().sum().into_scalar::<f32>().is_finite(),
                    "non-finite gradient"
                );
            } else {
                ensure!(loss.into_scalar::<f32>().is_finite(), "non-finite output");
            }
            if run > 0 {
                times.push(start.elapsed().as_secs_f64());
            }
        }
        Ok(median(times))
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

fn data(args: DataBenchArgs, device: &Device) -> Result<()> {
    use burn::data::dataloader::batcher::Batcher;
    use opt_data::crop::{Augmentations, CropConfig};
    use opt_data::formats::{NocsDataset, NocsSource};
    use opt_data::pipeline::{
        BadDataPolicy, MultiViewDataset, OptPoseBatcher, Prefetcher, group_consecutive,
    };
    use opt_data::synth::write_nocs_scene;
    use std::sync::Arc;
    ensure!(
        args.scenes > 0 && args.views > 0 && args.batch > 0,
        "--scenes, --views and --batch must be at least 1"
    );
    let dir = std::env::temp_dir().join(format!("opt-bench-data-{}", std::process::id()));
    let config = SynthConfig {
        size: ImageSize::new(480, 640),
        views: args.views,
        ..SynthConfig::default()
    };
    for scene in 0..args.scenes {
        write_nocs_scene(
            &dir,
            "bench",
            scene,
            &generate_sample(&config, scene as u64),
        )?;
    }
    let source = Arc::new(NocsDataset::open(&dir, NocsSource::Synthetic, "bench")?);
    let groups = group_consecutive(source.as_ref(), args.views)?;
    let samples = groups.len();
    let set = Arc::new(MultiViewDataset::new(
        source,
        groups,
        CropConfig {
            size: args.size,
            ..CropConfig::default()
        },
        args.points,
        Some(Augmentations::default()),
        0,
    ));
    let start = Instant::now();
    let mut items = Vec::new();
    let mut batches = 0;
    for item in Prefetcher::new(
        set,
        (0..samples).collect(),
        0,
        args.workers,
        2 * args.workers,
        BadDataPolicy::FailFast,
    ) {
        items.push(item?);
        if items.len() == args.batch {
            let batch = OptPoseBatcher.batch(std::mem::take(&mut items), device);
            ensure!(batch.images.dims()[0] == args.batch, "batch size");
            batches += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "data pipeline: {samples} samples of {} views (640x480 → {}², K = {}), {} workers, {batches} batches: {:.1} samples/s ({:.3} s)",
        args.views,
        args.size,
        args.points,
        args.workers,
        samples as f64 / secs,
        secs
    );
    Ok(())
}

fn random_rotation(rng: &mut ChaCha8Rng, max_angle: f64) -> nalgebra::Matrix3<f64> {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    matrix_from_axis_angle(&(axis * rng.random_range(0.0..max_angle)))
}

fn metrics(args: MetricsBenchArgs) -> Result<()> {
    use nalgebra::{Matrix3, Matrix4};
    use opt_eval::nocs::{ImageResult, IouVariant, Protocol, evaluate};
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // NOCS: 5 GT objects per image, predictions a few degrees and centimetres off.
    let images: Vec<ImageResult> = (0..args.images)
        .map(|i| {
            let mut r = ImageResult {
                image_path: format!("image_{i}"),
                ..ImageResult::default()
            };
            for k in 0..5 {
                let class = 1 + ((i + k) % 6) as u32;
                let rot = random_rotation(&mut rng, std::f64::consts::PI);
                let size = Vector3::new(
                    rng.random_range(0.3..0.7),
                    rng.random_range(0.3..0.7),
                    rng.random_range(0.3..0.7),
                );
                let s = rng.random_range(0.1..0.3);
                let t = Vector3::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.2..0.2),
                    rng.random_range(0.5..1.2),
                );
                let rt = |rot: Matrix3<f64>, t: Vector3<f64>| {
                    let mut m = Matrix4::identity();
                    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rot * s));
                    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
                    m
                };
                let noise = random_rotation(&mut rng, 0.15);
                r.gt_class_ids.push(class);
                r.gt_rts.push(rt(rot, t));
                r.gt_scales.push(size);
                r.gt_handle_visibility.push(true);
                r.pred_class_ids.push(class);
                r.pred_scores.push(rng.random_range(0.5..1.0));
                r.pred_rts.push(rt(noise * rot, t + Vector3::repeat(0.01)));
                r.pred_scales.push(size * 1.05);
            }
            r
        })
        .collect();
    let start = Instant::now();
    let report = evaluate(&images, &Protocol::nocs(), IouVariant::Corrected);
    let nocs_s = start.elapsed().as_secs_f64();
    let figures: std::collections::BTreeMap<String, f64> = report.figures().into_iter().collect();
    println!(
        "NOCS mAP: {} images × 5 objects in {:.3} s ({:.2} ms/image); IoU50 {:.1}, 10deg5cm {:.1}",
        args.images,
        nocs_s,
        1e3 * nocs_s / args.images.max(1) as f64,
        figures.get("iou50").copied().unwrap_or(f64::NAN),
        figures.get("10deg5cm").copied().unwrap_or(f64::NAN)
    );

    // Omni6DPose: calibrated rotation + exact oriented-box IoU per pair.
    let symmetries = [[0, 0, 0], [0, 1, 0], [3, 3, 3], [0, 3, 0], [2, 2, 2]];
    let pairs: Vec<opt_eval::omni6dpose::MatchedPair> = (0..args.pairs)
        .map(|i| {
            let rot = random_rotation(&mut rng, std::f64::consts::PI);
            let t = Vector3::new(0.0, 0.0, rng.random_range(0.5..1.2));
            let size = Vector3::new(0.1, 0.15, 0.08);
            opt_eval::omni6dpose::MatchedPair {
                class: format!("class_{}", i % 5),
                symmetry: opt_geometry::SymmetryCodes::from_codes(symmetries[i % 5])
                    .expect("codes"),
                gt: (rot, t, size),
                pred: (random_rotation(&mut rng, 0.2) * rot, t, size * 1.1),
                score: None,
            }
        })
        .collect();
    let start = Instant::now();
    let omni = opt_eval::omni6dpose::evaluate(&pairs);
    let omni_s = start.elapsed().as_secs_f64();
    println!(
        "Omni6DPose: {} pairs in {:.3} s ({:.2} ms/pair); mean IoU {:.1}",
        args.pairs,
        omni_s,
        1e3 * omni_s / args.pairs.max(1) as f64,
        100.0 * omni.mean.iou_mean
    );

    // BOP: a 2 000-vertex sphere-like model, VSD renders both poses at 640×480.
    let (w, h) = (640, 480);
    let k = opt_geometry::Intrinsics::new(600.0, 600.0, 320.0, 240.0)?;
    let (rings, segments) = (40, 50);
    let mut vertices = Vec::new();
    for a in 0..rings {
        for b in 0..segments {
            let (th, ph) = (
                std::f64::consts::PI * (a as f64 + 0.5) / rings as f64,
                2.0 * std::f64::consts::PI * b as f64 / segments as f64,
            );
            vertices.push(Vector3::new(
                60.0 * th.sin() * ph.cos(),
                40.0 * th.cos(),
                50.0 * th.sin() * ph.sin(),
            ));
        }
    }
    let mut faces = Vec::new();
    for a in 0..rings - 1 {
        for b in 0..segments {
            let (i, j) = (a * segments + b, a * segments + (b + 1) % segments);
            let (i2, j2) = (i + segments, j + segments);
            faces.push([i as u32, j as u32, j2 as u32]);
            faces.push([i as u32, j2 as u32, i2 as u32]);
        }
    }
    let info = opt_data::formats::ModelInfo::of_vertices(&vertices);
    let model = opt_data::formats::ObjectModel {
        vertices,
        faces,
        info,
    };
    let gt: opt_eval::bop::Pose = (Matrix3::identity(), Vector3::new(0.0, 0.0, 700.0));
    let depth = opt_eval::bop::render_depth(&model.vertices, &model.faces, &gt, &k, w, h);
    let start = Instant::now();
    let mut ar = 0.0;
    for _ in 0..args.bop_pairs {
        let est = (
            random_rotation(&mut rng, 0.3),
            gt.1 + Vector3::new(rng.random_range(-10.0..10.0), 0.0, 0.0),
        );
        let pair = opt_eval::bop::RelativePair {
            obj_id: 1,
            est,
            gt,
            intrinsics: k,
            image_size: (w, h),
            depth: Some(depth.clone()),
        };
        ar += opt_eval::bop::score_pair(&pair, &model, opt_eval::bop::ORYON_SYM_STEP)
            .ar()
            .unwrap_or(0.0);
    }
    let bop_s = start.elapsed().as_secs_f64();
    println!(
        "BOP (VSD, MSSD, MSPD, ADD(S)) at {w}×{h}, {}-vertex model: {} pairs in {:.3} s ({:.1} ms/pair); AR {:.1}",
        model.vertices.len(),
        args.bop_pairs,
        bop_s,
        1e3 * bop_s / args.bop_pairs.max(1) as f64,
        100.0 * ar / args.bop_pairs.max(1) as f64
    );

    // The reference's RANSAC two-step relative pose on dense object pixels.
    let n = args.ransac_points;
    let cloud = |rng: &mut ChaCha8Rng| -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(0.6..0.8),
                )
            })
            .collect()
    };
    let (a, q) = (cloud(&mut rng), cloud(&mut rng));
    let motion =
        opt_geometry::Se3::new(random_rotation(&mut rng, 0.5), Vector3::new(0.05, 0.0, 0.1));
    let dq: Vec<_> = q.iter().map(|p| motion.apply(p)).collect();
    // Point maps at VGGT-like scale with a little noise, and every third point an outlier, so
    // RANSAC runs all its hypotheses as on a real prediction.
    let pm = |p: &Vector3<f64>, rng: &mut ChaCha8Rng| {
        let outlier = rng.random_range(0..3) == 0;
        p * 0.5
            + Vector3::new(rng.random_range(-1e-3..1e-3), 0.0, 0.0)
            + if outlier {
                Vector3::new(0.1, -0.2, 0.15)
            } else {
                Vector3::zeros()
            }
    };
    let pm_a: Vec<_> = a.iter().map(|p| pm(p, &mut rng)).collect();
    // The query pixels' point map lives in the anchor frame, like the anchor's.
    let pm_q: Vec<_> = q.iter().map(|p| pm(p, &mut rng)).collect();
    let conf = vec![1.0; n];
    let start = Instant::now();
    let fit = opt_geometry::two_step_relative_pose_ransac(
        opt_geometry::ViewCorrespondences {
            point_map: &pm_a,
            depth_points: &a,
            weights: Some(&conf),
        },
        opt_geometry::ViewCorrespondences {
            point_map: &pm_q,
            depth_points: &dq,
            weights: Some(&conf),
        },
        &opt_geometry::RelativeRansac::default(),
    )?;
    let ransac_s = start.elapsed().as_secs_f64();
    println!(
        "relative pose (two-step, reference RANSAC, 300 hypotheses × 2): {n} pixels per view in {:.1} ms; rotation error {:.3}°",
        1e3 * ransac_s,
        opt_geometry::geodesic_angle(&fit.relative.rotation, &motion.rotation).to_degrees()
    );
    Ok(())
}
