//! `opt synth`: writes synthetic multi-view scenes in the NOCS REAL layout.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use opt_data::synth::{Family, SensorEffects, SynthConfig, generate_sample, write_nocs_scene};
use opt_geometry::ImageSize;

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (created; must be empty unless --overwrite).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenes (one object instance each, seen from --views cameras).
    #[arg(long, default_value_t = 10)]
    scenes: usize,
    /// Views per scene.
    #[arg(long, default_value_t = 2)]
    views: usize,
    /// Base seed; scene i uses a seed derived from (seed, i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width in pixels.
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// Image height in pixels.
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Split folder name inside --out.
    #[arg(long, default_value = "train")]
    split: String,
    /// Distractor boxes per scene.
    #[arg(long, default_value_t = 2)]
    distractors: usize,
    /// Object families to draw from (comma-separated NOCS names); all six by default.
    #[arg(long, value_delimiter = ',', value_parser = parse_family)]
    families: Vec<Family>,
    /// Depth noise at 1 m (m, grows with z²); 0 = exact depth.
    #[arg(long, default_value_t = 0.0)]
    depth_noise: f64,
    /// Drop depth where |cos(normal, ray)| is below this value; 0 = no holes.
    #[arg(long, default_value_t = 0.0)]
    grazing_holes: f64,
    /// Relative brightness/contrast jitter; 0 = none.
    #[arg(long, default_value_t = 0.0)]
    colour_jitter: f64,
    /// Allow writing into a non-empty folder (files of the same names are replaced).
    #[arg(long)]
    overwrite: bool,
}

/// The seed of scene `index` of a run seeded with `seed`.
pub fn scene_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(index as u64)
}

/// `--families`: a NOCS category name.
fn parse_family(name: &str) -> Result<Family, String> {
    Family::from_name(name.trim()).ok_or_else(|| {
        format!("unknown family '{name}' (known: bottle, bowl, camera, can, laptop, mug)")
    })
}

/// `synth.json`: what generated the scenes, with every scene's seed.
fn write_manifest(args: &SynthArgs, config: &SynthConfig) -> Result<()> {
    let manifest = serde_json::json!({
        "generator": "opt synth",
        "version": env!("CARGO_PKG_VERSION"),
        "layout": "NOCS REAL (docs/datasets.md)",
        "split": args.split,
        "scenes": args.scenes,
        "views": args.views,
        "seed": args.seed,
        "width": args.width,
        "height": args.height,
        "distractors": args.distractors,
        "families": config.families.iter().map(|f| f.name()).collect::<Vec<_>>(),
        "sensor": {"depth_noise_at_1m": args.depth_noise, "grazing_cosine": args.grazing_holes, "colour_jitter": args.colour_jitter},
        "scene_seeds": (0..args.scenes).map(|i| scene_seed(args.seed, i)).collect::<Vec<_>>(),
    });
    let manifest_path = args.out.join("synth.json");
    std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("cannot write {}", manifest_path.display()))
}

/// Renders and writes every scene, on all cores, with a progress bar.
fn write_scenes(args: &SynthArgs, config: &SynthConfig) -> Result<()> {
    let bar = ProgressBar::new(args.scenes as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} scenes ({per_sec}, ETA {eta})",
        )
        .expect("valid progress template"),
    );
    let next = AtomicUsize::new(0);
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .min(args.scenes);
    let results: Vec<Result<()>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= args.scenes {
                            return Ok(());
                        }
                        let sample = generate_sample(config, scene_seed(args.seed, i));
                        write_nocs_scene(&args.out, &args.split, i, &sample)?;
                        bar.inc(1);
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a synth worker panicked"))
            .collect()
    });
    bar.finish_and_clear();
    results.into_iter().collect()
}

pub fn run(args: SynthArgs) -> Result<()> {
    ensure!(
        args.scenes > 0 && args.views > 0,
        "--scenes and --views must be at least 1"
    );
    ensure!(
        args.width >= 2 && args.height >= 2,
        "images must be at least 2×2 pixels"
    );
    ensure!(
        args.distractors < 250,
        "at most 249 distractors fit the 8-bit instance mask"
    );
    if args.out.exists() {
        let non_empty = std::fs::read_dir(&args.out)
            .with_context(|| format!("cannot read {}", args.out.display()))?
            .next()
            .is_some();
        if non_empty && !args.overwrite {
            bail!(
                "{} is not empty; pass --overwrite to write into it",
                args.out.display()
            );
        }
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let config = SynthConfig {
        size: ImageSize::new(args.height, args.width),
        views: args.views,
        distractors: args.distractors,
        families: if args.families.is_empty() {
            Family::CATEGORIES.to_vec()
        } else {
            args.families.clone()
        },
        sensor: SensorEffects {
            depth_noise_at_1m: args.depth_noise,
            grazing_cosine: args.grazing_holes,
            colour_jitter: args.colour_jitter,
        },
        ..SynthConfig::default()
    };
    write_manifest(&args, &config)?;
    write_scenes(&args, &config)?;
    println!(
        "wrote {} scenes × {} views ({}×{}) to {}",
        args.scenes,
        args.views,
        args.width,
        args.height,
        args.out.join(&args.split).display()
    );
    Ok(())
}
