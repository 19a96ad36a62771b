//! The sections of a training configuration, each with its defaults.

use std::path::PathBuf;

use opt_data::crop::Background;
use opt_losses::{
    InfoNceBlockConfig, KeypointLossConfig, ObjectiveConfig, ReconstructionLossConfig,
    RotationDistance,
};
use opt_model::opt_pose::{GeometricEncoderKind, OptPoseConfig, PointSource};
use opt_model::sonata::PointLookup;
use serde::{Deserialize, Serialize};

/// What a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The whole model (the paper's training).
    #[default]
    Full,
    /// The geometry pretraining stage: VGGT alone (aggregator, camera, depth and point-map
    /// heads) on its own terms.
    Geometry,
}

/// Floating-point precision of training (docs/training.md#mixed-precision).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// Everything in 32-bit floats.
    #[default]
    F32,
    /// Mixed: the routed matrix products (`opt_kernels::autocast`) in bfloat16, parameters,
    /// gradients, optimizer and the rest in float32. A GPU backend with bfloat16 (CUDA).
    Bf16,
    /// Mixed: the routed matrix products in float16 with dynamic loss scaling
    /// (`crate::loss_scale`), the rest in float32. A GPU backend with float16.
    F16,
}

impl Precision {
    /// The compute type of the routed products (`None`: float32 throughout).
    pub fn compute_dtype(self) -> Option<burn::tensor::FloatDType> {
        match self {
            Precision::F32 => None,
            Precision::Bf16 => Some(burn::tensor::FloatDType::BF16),
            Precision::F16 => Some(burn::tensor::FloatDType::F16),
        }
    }

    /// Whether the objective is loss-scaled (float16's narrow exponent range).
    pub fn scales_the_loss(self) -> bool {
        self == Precision::F16
    }

    /// The name in the configuration file.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }
}

/// The model preset a run starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelPreset {
    /// [`OptPoseConfig::tiny`]: tests and the CPU quickstart.
    Tiny,
    /// [`OptPoseConfig::small`]: the tiny VGGT with a wider object branch.
    Small,
    /// [`OptPoseConfig::paper`]: VGGT-1B, Sonata base and the reference heads.
    Paper,
}

impl ModelPreset {
    /// The preset's model configuration.
    pub fn config(self) -> OptPoseConfig {
        match self {
            ModelPreset::Tiny => OptPoseConfig::tiny(),
            ModelPreset::Small => OptPoseConfig::small(),
            ModelPreset::Paper => OptPoseConfig::paper(),
        }
    }
}

/// The pixels VGGT's depth and point-map terms are computed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeometryPixels {
    /// Every valid pixel of the crop (the reference).
    #[default]
    Crop,
    /// The object's pixels only.
    Object,
}

/// The rotation distance of the pose term, as the configuration names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationDistanceKind {
    /// `‖R̂ − R‖_F` (the reference).
    #[default]
    Frobenius,
    /// The geodesic angle.
    Geodesic,
}

impl From<RotationDistanceKind> for RotationDistance {
    fn from(kind: RotationDistanceKind) -> Self {
        match kind {
            RotationDistanceKind::Frobenius => RotationDistance::Frobenius,
            RotationDistanceKind::Geodesic => RotationDistance::Geodesic,
        }
    }
}

/// The signal that, besides SIGTERM and SIGINT, makes a run save a checkpoint and stop
/// (`run.save_on_signal`; a Slurm job's `--signal=USR1@120`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum SaveSignal {
    /// SIGUSR1 (the usual choice of Slurm jobs and Lightning).
    #[default]
    #[serde(rename = "SIGUSR1")]
    Usr1,
    /// SIGUSR2.
    #[serde(rename = "SIGUSR2")]
    Usr2,
    /// SIGHUP (the terminal went away).
    #[serde(rename = "SIGHUP")]
    Hup,
    /// SIGXCPU (a CPU-time limit, as some schedulers send).
    #[serde(rename = "SIGXCPU")]
    Xcpu,
    /// None: only SIGTERM and SIGINT.
    #[serde(rename = "none")]
    None,
}

/// A number of bytes as the configuration writes it: an integer, or a string with a unit
/// (`"24GiB"`, `"500MB"`, `"1.5T"`; K/M/G/T are powers of 1024, KB/MB/GB/TB of 1000).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(transparent)]
pub struct ByteSize(pub u64);

impl std::str::FromStr for ByteSize {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let t = text.trim();
        let split = t
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(t.len());
        let (number, unit) = t.split_at(split);
        let value: f64 = number
            .parse()
            .map_err(|_| format!("'{text}' is not a size such as \"24GiB\" or \"500MB\""))?;
        let scale: f64 = match unit.trim().to_ascii_lowercase().as_str() {
            "" | "b" => 1.0,
            "k" | "kib" => 1024.0,
            "m" | "mib" => 1024f64.powi(2),
            "g" | "gib" => 1024f64.powi(3),
            "t" | "tib" => 1024f64.powi(4),
            "kb" => 1e3,
            "mb" => 1e6,
            "gb" => 1e9,
            "tb" => 1e12,
            other => {
                return Err(format!(
                    "'{text}': unknown unit '{other}' (B, KiB, MiB, GiB, TiB, KB, MB, GB, TB)"
                ));
            }
        };
        let bytes = value * scale;
        if !(bytes >= 1.0 && bytes < u64::MAX as f64) {
            return Err(format!("'{text}' is not a size between 1 byte and 16 EiB"));
        }
        Ok(ByteSize(bytes as u64))
    }
}

impl<'de> Deserialize<'de> for ByteSize {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Written {
            Bytes(u64),
            Text(String),
        }
        match Written::deserialize(deserializer)? {
            Written::Bytes(0) => Err(serde::de::Error::custom("a size of 0 bytes")),
            Written::Bytes(b) => Ok(ByteSize(b)),
            Written::Text(t) => t.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// Run control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run folder (checkpoints, metrics, the resolved config).
    pub output_dir: PathBuf,
    /// Seed of data order, augmentation, pixels and the keypoint augmentation.
    #[serde(default)]
    pub seed: u64,
    /// Optimizer steps (give this or `epochs`).
    #[serde(default)]
    pub steps: usize,
    /// Passes over the training samples (give this or `steps`).
    #[serde(default)]
    pub epochs: usize,
    /// Floating-point precision of training: `f32`, or mixed `bf16` / `f16` on a GPU backend
    /// (docs/training.md#mixed-precision).
    #[serde(default)]
    pub precision: Precision,
    /// Samples per step.
    pub batch_size: usize,
    /// Log every N steps (metrics.jsonl).
    #[serde(default = "default_log_every")]
    pub log_every: usize,
    /// Validate every N steps (0 = only at the end).
    #[serde(default)]
    pub eval_every: usize,
    /// Checkpoint every N steps (0 = only at the end).
    #[serde(default)]
    pub checkpoint_every: usize,
    /// Checkpoints kept (older ones are deleted).
    #[serde(default = "default_keep_last")]
    pub keep_last: usize,
    /// Stop after this many consecutive non-finite losses (each such step is skipped).
    #[serde(default = "default_max_bad_steps")]
    pub max_bad_steps: usize,
    /// The pieces the global batch is split into for the loss — the reference's DDP, one per
    /// GPU: each shard's loss is over its own samples (loss normalisation, BatchNorm
    /// statistics) and its InfoNCE sees the other shards' latents as constants. A multiple of
    /// the number of ranks; default (absent): one per rank. Fixing it makes a run's numbers
    /// independent of how many ranks compute it (docs/training.md).
    #[serde(default)]
    pub shards: Option<usize>,
    /// Multi-process runs: a rank that waits longer than this for the others in a collective
    /// (a rank died or hangs) stops the job with an error. Covers rank 0's validation.
    #[serde(default = "default_collective_timeout_s")]
    pub collective_timeout_s: f64,
    /// What the run trains: `full` (the whole model on the paper's objective) or `geometry`
    /// (the geometry pretraining stage: VGGT alone — aggregator, camera, depth and point-map
    /// heads — on the camera, depth and point-map terms; the object branch does not run).
    #[serde(default)]
    pub stage: Stage,
    /// Multi-process runs: compare a hash of the parameters across ranks every N steps
    /// (0 = never); a rank whose replica diverged stops the run, named.
    #[serde(default = "default_check_replicas_every")]
    pub check_replicas_every: usize,
    /// Besides SIGTERM and SIGINT, the signal on which the run finishes its step, writes a
    /// checkpoint and exits with code 75 (`SIGUSR1`, `SIGUSR2`, `SIGHUP`, `SIGXCPU` or `none`).
    #[serde(default)]
    pub save_on_signal: SaveSignal,
    /// The memory the run may use (`"24GiB"`, `"500MB"` or bytes); absent: the least of the
    /// machine's available memory, the cgroup's limit and `ulimit -v`. A run whose estimated
    /// peak exceeds it is refused before anything is allocated (docs/training.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_memory: Option<ByteSize>,
}

fn default_collective_timeout_s() -> f64 {
    1800.0
}
fn default_check_replicas_every() -> usize {
    100
}

fn default_log_every() -> usize {
    10
}
fn default_keep_last() -> usize {
    3
}
fn default_max_bad_steps() -> usize {
    5
}

/// Model choice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `tiny` (tests and the CPU quickstart), `small` (the tiny VGGT with a wider object branch)
    /// or `paper` (VGGT-1B and the reference heads).
    pub preset: ModelPreset,
    /// `point_map` (the paper) or `sensor_depth` (AG-Pose: sensor points, per-frame metric poses).
    #[serde(default)]
    pub point_source: PointSource,
    /// One pooled pose per sample (the paper); must be false with `sensor_depth`.
    #[serde(default)]
    pub multi_view_pose: Option<bool>,
    /// Keypoints M (preset default when absent).
    #[serde(default)]
    pub num_keypoints: Option<usize>,
    /// The geometric point encoder: `sonata` (the paper's) or `pointnet2` (AG-Pose's); the
    /// preset's when absent (paper: sonata, tiny: pointnet2).
    #[serde(default)]
    pub geometric_encoder: Option<GeometricEncoderKind>,
    /// How Sonata's features reach the points of frames ≥ 1: `reference` (OPT-Pose's
    /// arithmetic, what the official checkpoints were trained with) or `per_frame` (correct);
    /// the preset's when absent (paper: reference, tiny: per_frame).
    #[serde(default)]
    pub sonata_point_lookup: Option<PointLookup>,
    /// The reference's keypoint augmentation in training (the pose head reads perturbed
    /// keypoint positions: ±20° per axis, ±2 cm, ×[0.8, 1.2]); on when absent.
    #[serde(default)]
    pub keypoint_augmentation: Option<bool>,
    /// Modules to freeze (see `opt_model::opt_pose::FREEZABLE`).
    #[serde(default)]
    pub freeze: Vec<String>,
    /// Initial weights: an opt-pose checkpoint folder, a run folder (its last checkpoint), a
    /// `.bpk`, or a reference `.safetensors`/`.pt`.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Heads re-initialised after loading `init` (fine-tuning on a new dataset).
    #[serde(default)]
    pub reinit: Vec<String>,
    /// The VGGT backbone's sizes instead of the preset's (a wider or deeper backbone to
    /// pretrain from scratch): the path of a model-config TOML (`configs/models/vggt-1b.toml`'s
    /// format), read when the configuration is loaded, or the sizes themselves — what the run
    /// folder's config.toml records, so a run and its checkpoints do not depend on that file.
    #[serde(default)]
    pub vggt: Option<VggtSizes>,
    /// The aggregator layers the NOCS visual extractor reads (the reference's
    /// `nocs_kwargs.intermediate_layer_idx`); the depth head's when absent.
    #[serde(default)]
    pub visual_layer_idx: Option<[usize; 4]>,
    /// The NOCS visual extractor's projection widths (`nocs_kwargs.out_channels`); the depth
    /// head's when absent.
    #[serde(default)]
    pub visual_out_channels: Option<[usize; 4]>,
}

/// `model.vggt`: a model-config file, or the sizes read from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum VggtSizes {
    /// A model-config TOML (paths relative to the working directory, as every path here).
    File(PathBuf),
    /// The sizes.
    Sizes(opt_model::vggt::VggtConfig),
}

impl VggtSizes {
    /// The sizes, read from the file for [`VggtSizes::File`] (a configuration loaded with
    /// [`TrainConfig::from_toml_str`] holds [`VggtSizes::Sizes`] already).
    pub fn resolve(
        &self,
    ) -> Result<opt_model::vggt::VggtConfig, opt_model::vggt::ModelConfigError> {
        match self {
            Self::File(path) => opt_model::vggt::VggtConfig::from_toml_file(path),
            Self::Sizes(sizes) => Ok(sizes.clone()),
        }
    }
}

/// Synthetic scenes generated on the fly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticSection {
    /// Training scenes.
    pub train_scenes: usize,
    /// Held-out validation scenes (other seeds).
    pub val_scenes: usize,
    /// Rendered width.
    #[serde(default = "default_width")]
    pub width: usize,
    /// Rendered height.
    #[serde(default = "default_height")]
    pub height: usize,
    /// Distractor objects per scene.
    #[serde(default)]
    pub distractors: usize,
    /// Object families to draw from (NOCS class names); all six when empty.
    #[serde(default)]
    pub families: Vec<String>,
    /// How often the *training* scenes draw each family, relative to the others (one weight per
    /// entry of `families`, or per class in the order bottle, bowl, camera, can, laptop, mug when
    /// `families` is empty); empty: uniform. The validation scenes stay uniform.
    #[serde(default)]
    pub train_family_weights: Vec<f64>,
    /// Largest turn of a view about the object from view 0's, in azimuth (degrees, 0–180), for
    /// the training and validation scenes alike; absent: independent azimuths (pairs turn ~100°).
    #[serde(default)]
    pub view_turn_deg: Option<f64>,
}

fn default_width() -> usize {
    160
}
fn default_height() -> usize {
    120
}

/// The layout of a dataset on disk (`[[data.sources]].format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DataFormat {
    /// NOCS REAL275 (`ROOT/Real/<split>`).
    NocsReal,
    /// NOCS CAMERA25 (`ROOT/CAMERA/<split>`).
    NocsCamera,
    /// Synthetic scenes of `opt synth` (`ROOT/<split>`).
    Synthetic,
    /// HouseCat6D scene folders.
    Housecat6d,
    /// Omni6DPose ROPE (real).
    Rope,
    /// Omni6DPose SOPE (synthetic).
    Sope,
    /// BOP (`ROOT/<split>/<scene>`, `ROOT/models`).
    Bop,
}

/// A dataset on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSection {
    /// `nocs-real`, `nocs-camera`, `synthetic`, `housecat6d`, `rope`, `sope`, `bop`.
    pub format: DataFormat,
    /// Root folder.
    pub root: PathBuf,
    /// Split.
    #[serde(default = "default_split")]
    pub split: String,
    /// Validation split (held out); none = no validation from this source.
    #[serde(default)]
    pub val_split: Option<String>,
    /// Mixing weight (samples are drawn in proportion); 0 = a validation-only source.
    #[serde(default = "default_weight")]
    pub weight: f64,
    /// Omni6DPose object metadata.
    #[serde(default)]
    pub object_meta: Option<PathBuf>,
}

fn default_split() -> String {
    "train".into()
}
fn default_weight() -> f64 {
    1.0
}

/// Data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Views per sample S (validation and evaluation always use this many).
    pub views: usize,
    /// Training only, `[min, max]`: each batch draws its view count uniformly from
    /// `min..=max` (the reference's 2–4 views per sample), the same for every sample of the
    /// batch and on every rank (a function of the run's seed and the step, so a resumed run
    /// draws the same). The training groups hold `max` frames and a batch keeps the first S.
    /// Unset: every batch has `views`.
    #[serde(default)]
    pub train_views: Option<[usize; 2]>,
    /// Pixels per view K.
    pub points: usize,
    /// Crop side (a multiple of the patch size, 14).
    pub image_size: usize,
    /// The crop window's side is the object box's longer side × (1 + `crop_padding`)
    /// (default 0.2, the reference's).
    #[serde(default = "default_crop_padding")]
    pub crop_padding: f64,
    /// `masked` (OPT's input: the model sees the object alone, its mask token elsewhere) or
    /// `kept` (the whole crop, no mask token: geometry pretraining on the context the views
    /// share). Validation and `opt eval` / `opt infer` crop as the run was trained.
    #[serde(default)]
    pub background: Background,
    /// Loader threads.
    #[serde(default = "default_workers")]
    pub workers: usize,
    /// Colour jitter and depth noise.
    #[serde(default = "default_true")]
    pub augment: bool,
    /// Skip bad samples (counted) instead of stopping.
    #[serde(default = "default_true")]
    pub skip_bad: bool,
    /// Synthetic scenes.
    #[serde(default)]
    pub synthetic: Option<SyntheticSection>,
    /// Datasets on disk.
    #[serde(default)]
    pub sources: Vec<SourceSection>,
    /// Validation samples per evaluation (default 128).
    #[serde(default = "default_eval_samples")]
    pub eval_samples: usize,
}

fn default_workers() -> usize {
    2
}
fn default_crop_padding() -> f64 {
    opt_data::crop::CropConfig::default().padding
}
fn default_true() -> bool {
    true
}
/// 128 samples of two views are 256 scored objects (`opt_eval::class_accuracy::RESOLVING_OBJECTS`).
fn default_eval_samples() -> usize {
    128
}

/// Optimizer groups (docs/design.md §6: heads 5e-4 / 1e-2, the rest 5e-7 / 0.05).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimSection {
    /// Module-path patterns (regular expressions) of the head group.
    #[serde(default = "default_head_patterns")]
    pub head_patterns: Vec<String>,
    /// Peak learning rate of the heads.
    #[serde(default = "default_heads_lr")]
    pub heads_lr: f64,
    /// Weight decay of the heads.
    #[serde(default = "default_heads_wd")]
    pub heads_weight_decay: f64,
    /// Peak learning rate of the rest (the backbone).
    #[serde(default = "default_backbone_lr")]
    pub backbone_lr: f64,
    /// Weight decay of the rest.
    #[serde(default = "default_backbone_wd")]
    pub backbone_weight_decay: f64,
    /// Warm-up fraction of the steps (linear from peak/100), then cosine to peak/100.
    #[serde(default = "default_warmup")]
    pub warmup: f64,
    /// Gradient clipping: maximal joint norm of the gradients of each top-level module
    /// (`aggregator`, `camera_head`, ...) not matched by `clip` (0 = off).
    #[serde(default = "default_clip")]
    pub clip_norm: f64,
    /// Clipping groups with their own maximal norm, `[[optim.clip]] pattern = "^camera_head"
    /// max_norm = 0.5` (the reference clips camera and point at 0.5, NOCS and pose at 2.0).
    #[serde(default)]
    pub clip: Vec<ClipSection>,
}

/// One gradient-clipping group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipSection {
    /// Module-path pattern (regular expression) of the group.
    pub pattern: String,
    /// Maximal joint norm of the group's gradients (0 = off).
    pub max_norm: f64,
}

fn default_head_patterns() -> Vec<String> {
    [
        "^nocs_head",
        "^pose_head",
        "^visual_geo_fusion",
        "^keypoint_detector",
        "^obj_encoder",
        "^cross_frame_attn",
        "^reconstructor",
        "^visual_projector",
        "^pts_projector",
        "^geometric_encoder",
        "^sonata_backbone",
        "^absolute_scale_head",
        "^rel_scale_head",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}
fn default_heads_lr() -> f64 {
    5e-4
}
fn default_heads_wd() -> f64 {
    1e-2
}
fn default_backbone_lr() -> f64 {
    5e-7
}
fn default_backbone_wd() -> f64 {
    0.05
}
fn default_warmup() -> f64 {
    0.05
}
fn default_clip() -> f64 {
    1.0
}

impl Default for OptimSection {
    fn default() -> Self {
        toml::from_str("").expect("every field has a default")
    }
}

/// Loss multipliers (docs/design.md §5; 0 disables a term).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossSection {
    /// Camera.
    #[serde(default = "default_camera")]
    pub camera: f64,
    /// Depth.
    #[serde(default = "default_depth")]
    pub depth: f64,
    /// Point map.
    #[serde(default = "default_point")]
    pub point: f64,
    /// NOCS.
    #[serde(default = "default_nocs")]
    pub nocs: f64,
    /// Keypoint regularisers (× (5·diversity + 2·coverage)).
    #[serde(default = "default_keypoint")]
    pub keypoint: f64,
    /// Reconstruction Chamfer.
    #[serde(default = "default_reconstruction")]
    pub reconstruction: f64,
    /// Pose.
    #[serde(default = "default_pose")]
    pub pose: f64,
    /// InfoNCE.
    #[serde(default = "default_infonce")]
    pub infonce: f64,
    /// Absolute scale (RGB-D).
    #[serde(default = "default_absolute_scale")]
    pub absolute_scale: f64,
    /// Relative log-scale (RGB).
    #[serde(default = "default_relative_scale")]
    pub relative_scale: f64,
    /// Soft-min temperature of the symmetry-aware rotation loss. The reference's 0.05 (its
    /// default; the HouseCat6D config does not set it) gives symmetric objects a constant
    /// rotation term with no gradient (docs/training.md); 0 takes the hard minimum.
    #[serde(default = "default_tau")]
    pub pose_soft_min_temperature: f64,
    /// The pixels the depth and point-map losses read: `crop` (every crop pixel with sensor
    /// depth, the reference's `depth > 0`) or `object` (only the object mask's). The ground
    /// truth is normalised over the crop either way.
    #[serde(default)]
    pub geometry_pixels: GeometryPixels,
    /// The pose term's rotation distance: `frobenius` (‖R̂ − R‖_F, the reference's HouseCat6D
    /// config; its gradient vanishes at a 180° error) or `geodesic` (the angle).
    #[serde(default)]
    pub rotation_distance: RotationDistanceKind,
}

fn default_tau() -> f64 {
    0.05
}

// The multipliers' defaults are the losses' own (opt-losses: the HouseCat6D configuration).
fn default_camera() -> f64 {
    ObjectiveConfig::new().camera
}
fn default_depth() -> f64 {
    ObjectiveConfig::new().depth
}
fn default_point() -> f64 {
    ObjectiveConfig::new().point
}
fn default_nocs() -> f64 {
    ObjectiveConfig::new().nocs
}
fn default_keypoint() -> f64 {
    KeypointLossConfig::new().keypoint_weight
}
fn default_reconstruction() -> f64 {
    ReconstructionLossConfig::new().weight
}
fn default_pose() -> f64 {
    ObjectiveConfig::new().pose
}
fn default_infonce() -> f64 {
    InfoNceBlockConfig::new().weight
}
fn default_absolute_scale() -> f64 {
    ObjectiveConfig::new().absolute_scale
}
fn default_relative_scale() -> f64 {
    ObjectiveConfig::new().relative_scale
}

impl Default for LossSection {
    fn default() -> Self {
        toml::from_str("").expect("every field has a default")
    }
}
