//! What a run will allocate, checked before anything is: an estimate of a training step's memory
//! from the configuration's sizes (the model's parameters and optimizer state, the activations
//! the backward keeps, the batches in flight, the sample index, the rendered synthetic scenes
//! the run keeps), refused with the estimate and the key that dominates it when it exceeds the
//! memory the process may use — `run.max_memory`, else the least of the machine's available
//! memory, the cgroup's limit and the address-space limit (docs/training.md, "On a shared
//! cluster"). The worker threads are bounded by the machine's cores.
//!
//! The estimate is an order of magnitude, calibrated against measured peaks (the table in
//! docs/training.md): it exists to turn `memory allocation of N bytes failed` (an abort no
//! handler can catch) into an error naming the key, not to plan a run to the megabyte.

use burn::module::Module;
use burn::tensor::Device;
use opt_model::opt_pose::{GeometricEncoderKind, OptPoseConfig};
use opt_model::vggt::VggtConfig;

use crate::config::{SyntheticSection, TrainConfig};
use crate::error::TrainError;

/// Bytes of an `f32`.
const F32: f64 = 4.0;
/// Floats the backward keeps per token and channel of one transformer block (the normed input,
/// q/k/v, the attention output and projection, the MLP's hidden layer before and after GELU,
/// two residuals): 3 + 1 + 1 + 2·4 + 2 + 2.
const FLOATS_PER_TOKEN_CHANNEL: f64 = 17.0;
/// Floats kept per pixel and fusion channel by a DPT head (projections, four fusion stages and
/// the output convolutions at the crop's resolution).
const FLOATS_PER_DPT_PIXEL_CHANNEL: f64 = 12.0;
/// Floats kept per sampled point and feature channel by the object branch (projections,
/// fusion, NOCS head, encoder, reconstruction).
const FLOATS_PER_POINT_CHANNEL: f64 = 60.0;
/// Bytes per training sample of the index (the group's frame list, its weight and its place in
/// the epoch's order).
const BYTES_PER_SAMPLE: f64 = 96.0;
/// Bytes per pixel of a rendered synthetic frame (colour, depth, instance mask, NOCS map and
/// the renderer's buffers).
const BYTES_PER_RENDERED_PIXEL: f64 = 48.0;
/// Bytes per pixel of a synthetic frame once rendered and kept (colour 3, depth 4, mask 1, NOCS
/// 12, and the allocator's share: measured 23–24 over 528 scenes at 160×120 and 320×240).
const BYTES_PER_KEPT_PIXEL: f64 = 24.0;
/// Each parameter's weight, gradient, AdamW's two moments and the update's temporary.
const FLOATS_PER_PARAMETER: f64 = 5.0;
/// The process itself: code, thread stacks, the allocator's caches, the validation pass
/// (measured: the quickstart with 16 synthetic scenes peaks at 419 MiB, ~250 of it this).
const PROCESS_BYTES: f64 = 256.0 * 1024.0 * 1024.0;
/// Worker threads allowed per core.
pub const WORKERS_PER_CORE: usize = 4;

/// One part of the estimate: what it is, the configuration keys it grows with, and its bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// What the memory holds.
    pub what: &'static str,
    /// The keys it grows with.
    pub keys: &'static [&'static str],
    /// Bytes.
    pub bytes: f64,
    /// Allocated when the data is built ([`crate::run_data`]), before the trainer starts.
    pub with_the_data: bool,
}

/// The estimated peak memory of a training run, by part.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryEstimate {
    /// The parts, in the order of the data flow.
    pub parts: Vec<Part>,
}

impl MemoryEstimate {
    /// Bytes in total.
    pub fn total(&self) -> f64 {
        self.parts.iter().map(|p| p.bytes).sum()
    }

    /// The largest part.
    pub fn largest(&self) -> Option<&Part> {
        self.parts.iter().max_by(|a, b| a.bytes.total_cmp(&b.bytes))
    }
}

/// The memory a run may use and where the figure comes from.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryBudget {
    /// Bytes.
    pub bytes: u64,
    /// Where the figure comes from (`run.max_memory`, `/proc/meminfo MemAvailable`, ...).
    pub source: String,
    /// The figure is what is free now (the machine's, the cgroup's, the address space's), so
    /// what the process holds already is out of it; `run.max_memory` is a total.
    pub free_now: bool,
}

/// When a check runs, which decides what of the estimate is still to come.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Moment {
    /// Before [`crate::run_data`]: nothing of the run is allocated (the CLI's check).
    BeforeTheData,
    /// After it (the trainer's check): the parts allocated with the data are held already, so a
    /// budget of what is free now no longer has them to give.
    AfterTheData,
}

/// `1.5 GiB`.
pub fn human(bytes: f64) -> String {
    const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut value = bytes;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if value.is_finite() {
        format!("{value:.1} {}", UNITS[unit])
    } else {
        "more than 2⁶⁴ bytes".into()
    }
}

/// The estimate for `config`, whose model is `model` (its parameter count read from the lazy
/// parameters' shapes: nothing is allocated).
pub fn estimate(config: &TrainConfig, model: &OptPoseConfig, parameters: usize) -> MemoryEstimate {
    let sizes = StepSizes::of(config);
    let mut parts = vec![
        Part {
            what: "the process itself (code, threads, allocator caches, validation)",
            keys: &[],
            bytes: PROCESS_BYTES,
            with_the_data: false,
        },
        Part {
            what: "parameters, gradients and AdamW state",
            keys: &["model.preset", "model.vggt", "model.num_keypoints"],
            bytes: parameters as f64 * FLOATS_PER_PARAMETER * F32,
            with_the_data: false,
        },
        Part {
            what: "batches in flight (crops of every view)",
            keys: &[
                "data.workers",
                "run.batch_size",
                "data.views",
                "data.image_size",
            ],
            bytes: sizes.in_flight * sizes.frames * sizes.pixels * 8.0 * F32,
            with_the_data: false,
        },
    ];
    parts.extend(backbone_parts(&model.vggt, &sizes));
    parts.extend(object_parts(config, model, &sizes));
    if let Some(s) = &config.data.synthetic {
        parts.extend(synthetic_parts(s, &sizes, config.data.views));
    }
    MemoryEstimate { parts }
}

/// The sizes of one step the estimate scales with.
struct StepSizes {
    batch: f64,
    /// The most views a batch has.
    views: f64,
    /// `batch × views`.
    frames: f64,
    /// Crop pixels per frame.
    pixels: f64,
    /// The crop's side.
    side: f64,
    /// Batches being prepared or held at once (`data.workers` + 2).
    in_flight: f64,
}

impl StepSizes {
    fn of(config: &TrainConfig) -> Self {
        let data = &config.data;
        let batch = config.run.batch_size as f64;
        let views = data.train_views.map_or(data.views, |[_, max]| max) as f64;
        let side = data.image_size as f64;
        StepSizes {
            batch,
            views,
            frames: batch * views,
            pixels: side * side,
            side,
            in_flight: (data.workers + 2) as f64,
        }
    }
}

/// VGGT's activations: tokens, both attentions' scores, the camera head's iterations and the
/// dense heads.
fn backbone_parts(v: &VggtConfig, sizes: &StepSizes) -> [Part; 5] {
    let &StepSizes {
        batch,
        views,
        frames,
        pixels,
        side,
        ..
    } = sizes;
    let tokens = (side / v.patch_size as f64).powi(2) + 1.0 + v.num_register_tokens as f64;
    let blocks = (2 * v.depth + v.dino_depth) as f64;
    let heads = v.num_heads as f64;
    [
        Part {
            what: "VGGT's token activations",
            keys: &["run.batch_size", "data.views", "data.image_size"],
            bytes: frames * tokens * v.embed_dim as f64 * blocks * FLOATS_PER_TOKEN_CHANNEL * F32,
            with_the_data: false,
        },
        Part {
            what: "VGGT's frame-attention scores",
            keys: &["run.batch_size", "data.views", "data.image_size"],
            bytes: (v.depth + v.dino_depth) as f64 * frames * heads * tokens * tokens * 2.0 * F32,
            with_the_data: false,
        },
        Part {
            what: "VGGT's global-attention scores",
            keys: &["run.batch_size", "data.views", "data.image_size"],
            bytes: v.depth as f64 * batch * heads * (views * tokens).powi(2) * 2.0 * F32,
            with_the_data: false,
        },
        Part {
            what: "the camera head's refinement iterations",
            keys: &["run.batch_size", "data.views", "model.vggt"],
            bytes: frames
                * 2.0
                * v.embed_dim as f64
                * (v.camera_trunk_depth * v.camera_iterations) as f64
                * FLOATS_PER_TOKEN_CHANNEL
                * F32,
            with_the_data: false,
        },
        Part {
            what: "the depth and point-map heads",
            keys: &["run.batch_size", "data.views", "data.image_size"],
            bytes: 2.0
                * frames
                * v.dpt_features as f64
                * pixels
                * FLOATS_PER_DPT_PIXEL_CHANNEL
                * F32,
            with_the_data: false,
        },
    ]
}

/// The object branch's activations: the points through the point encoder, and the keypoints'
/// attention over them.
fn object_parts(config: &TrainConfig, model: &OptPoseConfig, sizes: &StepSizes) -> [Part; 2] {
    let frames = sizes.frames;
    let points = config.data.points as f64;
    let keypoints = model.num_keypoints as f64;
    let feature = model.feature_dim as f64;
    let encoder_width = match model.geometric_encoder {
        GeometricEncoderKind::Sonata => {
            let s = &model.sonata;
            s.enc_channels
                .iter()
                .zip(&s.enc_depths)
                .map(|(c, d)| (c * d) as f64)
                .sum::<f64>()
        }
        GeometricEncoderKind::Pointnet2 => model
            .geometric
            .sa_mlps
            .iter()
            .chain(&model.geometric.fp_mlps)
            .flatten()
            .map(|c| *c as f64)
            .sum::<f64>(),
    };
    [
        Part {
            what: "the object branch's points",
            keys: &["run.batch_size", "data.views", "data.points"],
            bytes: frames * points * (feature * FLOATS_PER_POINT_CHANNEL + encoder_width) * F32,
            with_the_data: false,
        },
        Part {
            what: "the keypoints' attention over the points",
            keys: &[
                "run.batch_size",
                "data.views",
                "model.num_keypoints",
                "data.points",
            ],
            bytes: frames * keypoints * points * model.num_heads as f64 * 2.0 * F32
                + frames * keypoints * feature * FLOATS_PER_POINT_CHANNEL * F32,
            with_the_data: false,
        },
    ]
}

/// The synthetic data: its sample index, the scenes it renders once and keeps for the run
/// (`SyntheticSource`: every training scene at the most training views, every validation scene
/// at `data.views`) and the frames being rendered.
fn synthetic_parts(s: &SyntheticSection, sizes: &StepSizes, val_views: usize) -> [Part; 3] {
    let scenes = (s.train_scenes + s.val_scenes) as f64;
    let objects = 1.0 + s.distractors as f64;
    let pixels = s.width as f64 * s.height as f64;
    let kept_frames = s.train_scenes as f64 * sizes.views + s.val_scenes as f64 * val_views as f64;
    [
        Part {
            what: "the index of the synthetic samples",
            keys: &[
                "data.synthetic.train_scenes",
                "data.synthetic.val_scenes",
                "data.synthetic.distractors",
            ],
            bytes: scenes * objects * BYTES_PER_SAMPLE,
            with_the_data: true,
        },
        Part {
            what: "the rendered synthetic scenes the run keeps",
            keys: &[
                "data.synthetic.train_scenes",
                "data.synthetic.val_scenes",
                "data.views",
                "data.synthetic.width",
                "data.synthetic.height",
            ],
            bytes: kept_frames * pixels * BYTES_PER_KEPT_PIXEL,
            with_the_data: true,
        },
        Part {
            what: "synthetic frames being rendered",
            keys: &[
                "data.workers",
                "data.synthetic.width",
                "data.synthetic.height",
            ],
            bytes: sizes.in_flight * sizes.views * pixels * BYTES_PER_RENDERED_PIXEL,
            with_the_data: false,
        },
    ]
}

/// The first line of `/proc/meminfo`-style `text` named `key`, in bytes (the file says kB).
fn meminfo_bytes(text: &str, key: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(key))?;
    let kib: u64 = line[key.len()..]
        .trim_start_matches(':')
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    Some(kib.saturating_mul(1024))
}

/// The memory the process may use: `run.max_memory` when set, else the least of what the
/// machine reports (none on a system without `/proc`).
pub fn budget(config: &TrainConfig) -> Option<MemoryBudget> {
    if let Some(bytes) = config.run.max_memory {
        return Some(MemoryBudget {
            bytes: bytes.0,
            source: "run.max_memory".into(),
            free_now: false,
        });
    }
    let mut found: Vec<MemoryBudget> = Vec::new();
    if let Ok(text) = std::fs::read_to_string("/proc/meminfo")
        && let Some(bytes) = meminfo_bytes(&text, "MemAvailable")
    {
        found.push(MemoryBudget {
            bytes,
            source: "the machine's available memory (MemAvailable in /proc/meminfo)".into(),
            free_now: true,
        });
    }
    if let Some(b) = cgroup_budget() {
        found.push(b);
    }
    if let Some(b) = address_space_budget() {
        found.push(b);
    }
    found.into_iter().min_by_key(|b| b.bytes)
}

/// A cgroup v2 limit (`memory.max` less `memory.current`): a Slurm job's `--mem`, a container's.
fn cgroup_budget() -> Option<MemoryBudget> {
    let own = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let path = own.lines().find_map(|l| l.strip_prefix("0::"))?;
    let dir = std::path::Path::new("/sys/fs/cgroup").join(path.trim_start_matches('/'));
    let max: u64 = std::fs::read_to_string(dir.join("memory.max"))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    let current: u64 = std::fs::read_to_string(dir.join("memory.current"))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0);
    Some(MemoryBudget {
        bytes: max.saturating_sub(current),
        source: format!("the cgroup's memory limit ({}/memory.max)", dir.display()),
        free_now: true,
    })
}

/// The address-space limit (`ulimit -v`, a batch system's `vmem`) less what is mapped already.
fn address_space_budget() -> Option<MemoryBudget> {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes the struct it is given.
    if unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut limit) } != 0
        || limit.rlim_cur == libc::RLIM_INFINITY
    {
        return None;
    }
    let mapped = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| meminfo_bytes(&s, "VmSize"))
        .unwrap_or(0);
    // Half of what is left: the allocator and the threads reserve address space well beyond
    // what they touch (measured: an allocation fails under `ulimit -v` while the resident
    // estimate is still below the limit).
    Some(MemoryBudget {
        bytes: limit.rlim_cur.saturating_sub(mapped) / 2,
        source: "half the address space left under its limit (ulimit -v)".into(),
        free_now: true,
    })
}

/// Refuses a run whose estimate exceeds the budget, naming the estimate, its largest part and
/// that part's key; refuses more worker threads than the machine's cores can serve. Returns the
/// estimate and the budget.
pub fn check(
    config: &TrainConfig,
    model: &OptPoseConfig,
    parameters: usize,
    moment: Moment,
) -> Result<(MemoryEstimate, Option<MemoryBudget>), TrainError> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let most = (WORKERS_PER_CORE * cores).max(8);
    if config.data.workers > most {
        return Err(TrainError::Setup(format!(
            "data.workers = {} is more loader threads than this machine's {cores} cores can \
             serve (at most {most}, {WORKERS_PER_CORE} per core)",
            config.data.workers
        )));
    }
    let estimate = estimate(config, model, parameters);
    let budget = budget(config);
    if let Some(b) = &budget
        && to_come(&estimate, b, moment) > b.bytes as f64
    {
        let largest = estimate.largest().expect("the estimate has parts");
        let keys: Vec<String> = largest
            .keys
            .iter()
            .map(|k| format!("{k} = {}", config_value(config, k)))
            .collect();
        return Err(TrainError::Setup(format!(
            "this run needs about {} (estimated; {} alone need {}, growing with {}), but {} \
             allows {}: lower one of those, or set run.max_memory if the estimate is wrong \
             for this machine",
            human(estimate.total()),
            largest.what,
            human(largest.bytes),
            keys.join(", "),
            b.source,
            human(b.bytes as f64),
        )));
    }
    Ok((estimate, budget))
}

/// The bytes of `estimate` that `budget` must still provide at `moment`.
fn to_come(estimate: &MemoryEstimate, budget: &MemoryBudget, moment: Moment) -> f64 {
    let held = moment == Moment::AfterTheData && budget.free_now;
    estimate
        .parts
        .iter()
        .filter(|p| !(held && p.with_the_data))
        .map(|p| p.bytes)
        .sum()
}

/// The value of a key the estimate names, as the resolved configuration writes it.
fn config_value(config: &TrainConfig, key: &str) -> String {
    let Ok(value) = toml::Value::try_from(config) else {
        return "?".into();
    };
    match key.split('.').try_fold(&value, |v, part| v.get(part)) {
        None => "(unset)".into(),
        Some(toml::Value::Table(_)) => "(its sizes)".into(),
        Some(v) => v.to_string(),
    }
}

/// [`check`] of the model `config` describes, built lazily on `device`'s host to count its
/// parameters (nothing is allocated): what a caller runs before [`crate::run_data`].
pub fn check_run(
    config: &TrainConfig,
    device: &Device,
) -> Result<(MemoryEstimate, Option<MemoryBudget>), TrainError> {
    let model = crate::model_config(config)?;
    let parameters = model
        .init(&opt_kernels::host::device_for(device))
        .num_params();
    check(config, &model, parameters, Moment::BeforeTheData)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::tests::MINIMAL;

    fn config(overrides: &[&str]) -> TrainConfig {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        TrainConfig::from_toml_str(MINIMAL, "test", &overrides).unwrap()
    }

    fn total(overrides: &[&str]) -> f64 {
        let c = config(overrides);
        let m = crate::model_config(&c).unwrap();
        estimate(&c, &m, 1_000_000).total()
    }

    #[test]
    fn the_estimate_grows_with_every_size() {
        let base = total(&[]);
        assert!(base > 0.0 && base.is_finite());
        for key in [
            "data.image_size=112",
            "data.points=1024",
            "run.batch_size=8",
            "data.views=4",
            "model.num_keypoints=256",
        ] {
            assert!(total(&[key]) > base, "{key}");
        }
    }

    #[test]
    fn a_run_over_the_budget_is_refused_naming_the_key() {
        let c = config(&["data.image_size=14000", "run.max_memory=\"8GiB\""]);
        let m = crate::model_config(&c).unwrap();
        let e = check(&c, &m, 1_000_000, Moment::BeforeTheData)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("data.image_size = 14000")
                && e.contains("run.max_memory")
                && e.contains("8.0 GiB"),
            "{e}"
        );
        let c = config(&["run.max_memory=\"64TiB\""]);
        let m = crate::model_config(&c).unwrap();
        let (estimate, budget) = check(&c, &m, 1_000_000, Moment::BeforeTheData).unwrap();
        assert_eq!(budget.unwrap().bytes, 64 << 40);
        assert!(estimate.total() < (64u64 << 40) as f64);
        let c = config(&["data.workers=100000"]);
        let m = crate::model_config(&c).unwrap();
        let e = check(&c, &m, 1, Moment::BeforeTheData)
            .unwrap_err()
            .to_string();
        assert!(e.contains("data.workers = 100000"), "{e}");
    }

    #[test]
    fn the_kept_scenes_count_before_the_data_and_not_after_it_against_free_memory() {
        let c = config(&[]);
        let m = crate::model_config(&c).unwrap();
        let e = estimate(&c, &m, 1_000_000);
        let kept = e
            .parts
            .iter()
            .find(|p| p.what == "the rendered synthetic scenes the run keeps")
            .expect("a synthetic configuration keeps its scenes");
        let s = c.data.synthetic.as_ref().unwrap();
        let frames = s.train_scenes * c.data.views + s.val_scenes * c.data.views;
        assert_eq!(
            kept.bytes,
            (frames * s.width * s.height) as f64 * BYTES_PER_KEPT_PIXEL
        );
        let free = |free_now| MemoryBudget {
            bytes: 0,
            source: String::new(),
            free_now,
        };
        let all = e.total();
        assert_eq!(to_come(&e, &free(true), Moment::BeforeTheData), all);
        let after = to_come(&e, &free(true), Moment::AfterTheData);
        assert!(after < all - kept.bytes + 1.0, "{after} of {all}");
        // run.max_memory is a total: everything counts, whenever the check runs.
        assert_eq!(to_come(&e, &free(false), Moment::AfterTheData), all);
    }

    #[test]
    fn meminfo_lines_read_in_bytes() {
        let text = "MemTotal:       24000000 kB\nMemAvailable:   1000 kB\n";
        assert_eq!(meminfo_bytes(text, "MemAvailable"), Some(1_024_000));
        assert_eq!(meminfo_bytes(text, "VmSize"), None);
        assert_eq!(human(1536.0 * 1024.0 * 1024.0), "1.5 GiB");
    }
}
