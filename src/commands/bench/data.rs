//! Data benchmarks: the synthetic renderer and the loading pipeline.

use std::time::Instant;

use anyhow::{Result, ensure};
use burn::tensor::Device;
use clap::Args;
use opt_data::synth::{SynthConfig, generate_sample};
use opt_geometry::ImageSize;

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

pub(super) fn synth(args: SynthBenchArgs) -> Result<()> {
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

pub(super) fn data(args: DataBenchArgs, device: &Device) -> Result<()> {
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
