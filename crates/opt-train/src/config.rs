//! The training configuration: one TOML file, `--set a.b=v` overrides, validation with errors
//! naming the key, and the resolved file saved in the run folder.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A configuration that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file is missing or unreadable.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// TOML syntax or a key of the wrong type / unknown key.
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    /// A `--set` that is not `key.path=value`.
    #[error("--set '{0}': expected key.path=value")]
    Override(String),
    /// A value outside its range.
    #[error("{origin}: {key}: {message}")]
    Invalid {
        origin: String,
        key: String,
        message: String,
    },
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
    /// Floating-point precision of training: `f32` (the only one available, see
    /// docs/training.md).
    #[serde(default = "default_precision")]
    pub precision: String,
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
    #[serde(default = "default_stage")]
    pub stage: String,
    /// Multi-process runs: compare a hash of the parameters across ranks every N steps
    /// (0 = never); a rank whose replica diverged stops the run, named.
    #[serde(default = "default_check_replicas_every")]
    pub check_replicas_every: usize,
}

fn default_stage() -> String {
    "full".into()
}
fn default_collective_timeout_s() -> f64 {
    1800.0
}
fn default_check_replicas_every() -> usize {
    100
}

fn default_precision() -> String {
    "f32".into()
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
    pub preset: String,
    /// `point_map` (the paper) or `sensor_depth` (AG-Pose: sensor points, per-frame metric poses).
    #[serde(default = "default_point_source")]
    pub point_source: String,
    /// One pooled pose per sample (the paper); must be false with `sensor_depth`.
    #[serde(default)]
    pub multi_view_pose: Option<bool>,
    /// Keypoints M (preset default when absent).
    #[serde(default)]
    pub num_keypoints: Option<usize>,
    /// The geometric point encoder: `sonata` (the paper's) or `pointnet2` (AG-Pose's); the
    /// preset's when absent (paper: sonata, tiny: pointnet2).
    #[serde(default)]
    pub geometric_encoder: Option<String>,
    /// How Sonata's features reach the points of frames ≥ 1: `reference` (OPT-Pose's
    /// arithmetic, what the official checkpoints were trained with) or `per_frame` (correct);
    /// the preset's when absent (paper: reference, tiny: per_frame).
    #[serde(default)]
    pub sonata_point_lookup: Option<String>,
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

fn default_point_source() -> String {
    "point_map".into()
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

/// A dataset on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSection {
    /// `nocs-real`, `nocs-camera`, `synthetic`, `housecat6d`, `rope`, `sope`, `bop`.
    pub format: String,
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
    /// Validation samples per evaluation.
    #[serde(default = "default_eval_samples")]
    pub eval_samples: usize,
}

fn default_workers() -> usize {
    2
}
fn default_true() -> bool {
    true
}
fn default_eval_samples() -> usize {
    16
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
    #[serde(default = "w5")]
    pub camera: f64,
    /// Depth.
    #[serde(default = "w1")]
    pub depth: f64,
    /// Point map.
    #[serde(default = "w1")]
    pub point: f64,
    /// NOCS.
    #[serde(default = "w2")]
    pub nocs: f64,
    /// Keypoint regularisers (× (5·diversity + 2·coverage)).
    #[serde(default = "w04")]
    pub keypoint: f64,
    /// Reconstruction Chamfer.
    #[serde(default = "w10")]
    pub reconstruction: f64,
    /// Pose.
    #[serde(default = "w1")]
    pub pose: f64,
    /// InfoNCE.
    #[serde(default = "w1")]
    pub infonce: f64,
    /// Absolute scale (RGB-D).
    #[serde(default = "w1")]
    pub absolute_scale: f64,
    /// Relative log-scale (RGB).
    #[serde(default = "w1")]
    pub relative_scale: f64,
    /// Soft-min temperature of the symmetry-aware rotation loss. The reference's 0.05 (its
    /// default; the HouseCat6D config does not set it) gives symmetric objects a constant
    /// rotation term with no gradient (docs/training.md); 0 takes the hard minimum.
    #[serde(default = "default_tau")]
    pub pose_soft_min_temperature: f64,
    /// The pixels the depth and point-map losses read: `crop` (every crop pixel with sensor
    /// depth, the reference's `depth > 0`) or `object` (only the object mask's). The ground
    /// truth is normalised over the crop either way.
    #[serde(default = "default_geometry_pixels")]
    pub geometry_pixels: String,
    /// The pose term's rotation distance: `frobenius` (‖R̂ − R‖_F, the reference's HouseCat6D
    /// config; its gradient vanishes at a 180° error) or `geodesic` (the angle).
    #[serde(default = "default_rotation_distance")]
    pub rotation_distance: String,
}

fn default_rotation_distance() -> String {
    "frobenius".into()
}

fn default_geometry_pixels() -> String {
    "crop".into()
}

fn default_tau() -> f64 {
    0.05
}

fn w1() -> f64 {
    1.0
}
fn w2() -> f64 {
    2.0
}
fn w5() -> f64 {
    5.0
}
fn w04() -> f64 {
    0.4
}
fn w10() -> f64 {
    10.0
}

impl Default for LossSection {
    fn default() -> Self {
        toml::from_str("").expect("every field has a default")
    }
}

/// The whole training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Run control.
    pub run: RunConfig,
    /// Model.
    pub model: ModelSection,
    /// Data.
    pub data: DataSection,
    /// Optimizer.
    #[serde(default)]
    pub optim: OptimSection,
    /// Losses.
    #[serde(default)]
    pub loss: LossSection,
}

/// Applies `key.path=value` overrides to a TOML tree (the value is parsed as TOML, falling back
/// to a string).
pub fn apply_overrides(
    mut root: toml::Value,
    overrides: &[String],
) -> Result<toml::Value, ConfigError> {
    for item in overrides {
        let (key, value) = item
            .split_once('=')
            .ok_or_else(|| ConfigError::Override(item.clone()))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|t| t.get("v").cloned())
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parts: Vec<&str> = key.split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(ConfigError::Override(item.clone()));
        }
        let mut node = &mut root;
        for p in &parts[..parts.len() - 1] {
            let table = node
                .as_table_mut()
                .ok_or_else(|| ConfigError::Override(item.clone()))?;
            node = table
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        }
        node.as_table_mut()
            .ok_or_else(|| ConfigError::Override(item.clone()))?
            .insert(parts[parts.len() - 1].to_string(), value);
    }
    Ok(root)
}

impl TrainConfig {
    /// Parses TOML text with overrides; `origin` names the source in errors.
    pub fn from_toml_str(
        text: &str,
        origin: &str,
        overrides: &[String],
    ) -> Result<Self, ConfigError> {
        let tree: toml::Value = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        let tree = apply_overrides(tree, overrides)?;
        let mut config: TrainConfig =
            tree.try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: origin.to_string(),
                    message: e.to_string(),
                })?;
        if let Some(file @ VggtSizes::File(_)) = &config.model.vggt {
            let sizes = file.resolve().map_err(|e| ConfigError::Invalid {
                origin: origin.to_string(),
                key: "model.vggt".into(),
                message: e.to_string(),
            })?;
            config.model.vggt = Some(VggtSizes::Sizes(sizes));
        }
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads a TOML file with overrides.
    pub fn from_file(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string(), overrides)
    }

    /// Optimizer steps of the run: `run.steps`, or `run.epochs` passes over
    /// `samples_per_epoch` training samples in batches of `run.batch_size`.
    pub fn total_steps(&self, samples_per_epoch: usize) -> usize {
        if self.run.steps > 0 {
            self.run.steps
        } else {
            (self.run.epochs * samples_per_epoch.div_ceil(self.run.batch_size)).max(1)
        }
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration serialises")
    }

    /// Checks ranges, naming the key.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, message: &str| {
            Err(ConfigError::Invalid {
                origin: origin.to_string(),
                key: key.to_string(),
                message: message.to_string(),
            })
        };
        if (self.run.steps == 0) == (self.run.epochs == 0) {
            return bad(
                "run.steps",
                "give exactly one of run.steps and run.epochs (at least 1)",
            );
        }
        if let Some(VggtSizes::Sizes(sizes)) = &self.model.vggt
            && let Err(message) = sizes.validate()
        {
            return bad("model.vggt", &message);
        }
        let non_negative = |x: f64| x >= 0.0;
        if !non_negative(self.optim.clip_norm)
            || self.optim.clip.iter().any(|c| !non_negative(c.max_norm))
        {
            return bad(
                "optim.clip_norm",
                "maximal norms must be ≥ 0 (0 = no clipping)",
            );
        }
        if self.run.precision != "f32" {
            return bad(
                "run.precision",
                "only \"f32\" is available: Burn 0.22 has no mixed-precision autocast, and \
                 training in bf16/f16 needs f32 master weights and loss scaling, which opt-train \
                 does not implement (docs/training.md)",
            );
        }
        if self.run.batch_size == 0 {
            return bad("run.batch_size", "must be at least 1");
        }
        if let Some(shards) = self.run.shards
            && (shards == 0 || shards > self.run.batch_size)
        {
            return bad(
                "run.shards",
                "must be between 1 and run.batch_size (every shard holds at least one sample)",
            );
        }
        if !matches!(self.run.stage.as_str(), "full" | "geometry") {
            return bad("run.stage", "must be 'full' or 'geometry'");
        }
        if self.run.collective_timeout_s.is_nan() || self.run.collective_timeout_s <= 0.0 {
            return bad("run.collective_timeout_s", "must be > 0 seconds");
        }
        if self.data.views == 0 {
            return bad("data.views", "must be at least 1");
        }
        if let Some([min, max]) = self.data.train_views
            && (min == 0 || max < min)
        {
            return bad(
                "data.train_views",
                "must be [min, max] with 1 <= min <= max",
            );
        }
        if self.data.points == 0 {
            return bad("data.points", "must be at least 1");
        }
        if self.data.image_size == 0 || !self.data.image_size.is_multiple_of(14) {
            return bad(
                "data.image_size",
                "must be a positive multiple of the patch size 14",
            );
        }
        if !matches!(self.model.preset.as_str(), "tiny" | "small" | "paper") {
            return bad("model.preset", "must be 'tiny', 'small' or 'paper'");
        }
        if !matches!(
            self.model.point_source.as_str(),
            "point_map" | "sensor_depth"
        ) {
            return bad(
                "model.point_source",
                "must be 'point_map' or 'sensor_depth'",
            );
        }
        if !matches!(
            self.loss.rotation_distance.as_str(),
            "frobenius" | "geodesic"
        ) {
            return bad(
                "loss.rotation_distance",
                "must be 'frobenius' or 'geodesic'",
            );
        }
        if !matches!(self.loss.geometry_pixels.as_str(), "crop" | "object") {
            return bad("loss.geometry_pixels", "must be 'crop' or 'object'");
        }
        if let Some(g) = &self.model.geometric_encoder
            && !matches!(g.as_str(), "sonata" | "pointnet2")
        {
            return bad("model.geometric_encoder", "must be 'sonata' or 'pointnet2'");
        }
        if let Some(l) = &self.model.sonata_point_lookup
            && !matches!(l.as_str(), "reference" | "per_frame")
        {
            return bad(
                "model.sonata_point_lookup",
                "must be 'reference' or 'per_frame'",
            );
        }
        if self.model.point_source == "sensor_depth" && self.model.multi_view_pose == Some(true) {
            return bad(
                "model.multi_view_pose",
                "must be false with point_source = 'sensor_depth' (per-frame points)",
            );
        }
        if let Some(synthetic) = &self.data.synthetic
            && let Some(f) = synthetic
                .families
                .iter()
                .find(|f| opt_data::synth::Family::from_name(f).is_none())
        {
            return bad(
                "data.synthetic.families",
                &format!("unknown family '{f}' (known: bottle, bowl, camera, can, laptop, mug)"),
            );
        }
        if let Some(synthetic) = &self.data.synthetic
            && !synthetic.train_family_weights.is_empty()
        {
            let families = if synthetic.families.is_empty() {
                opt_data::synth::Family::CATEGORIES.len()
            } else {
                synthetic.families.len()
            };
            let w = &synthetic.train_family_weights;
            if w.len() != families
                || w.iter().any(|x| !x.is_finite() || *x < 0.0)
                || w.iter().sum::<f64>() <= 0.0
            {
                return bad(
                    "data.synthetic.train_family_weights",
                    &format!("needs one weight ≥ 0 per family ({families}), not all 0; got {w:?}"),
                );
            }
        }
        if let Some(synthetic) = &self.data.synthetic {
            for (key, v) in [
                ("data.synthetic.width", synthetic.width),
                ("data.synthetic.height", synthetic.height),
            ] {
                if v < MIN_SYNTHETIC_SIDE {
                    return bad(
                        key,
                        &format!("must be at least {MIN_SYNTHETIC_SIDE} pixels, got {v}"),
                    );
                }
            }
            if synthetic.train_scenes == 0 {
                return bad("data.synthetic.train_scenes", "must be at least 1");
            }
            if let Some(turn) = synthetic.view_turn_deg
                && !(0.0..=180.0).contains(&turn)
            {
                return bad(
                    "data.synthetic.view_turn_deg",
                    &format!("must be within 0–180 degrees, got {turn}"),
                );
            }
        }
        if self.data.synthetic.is_none() && self.data.sources.is_empty() {
            return bad(
                "data",
                "needs [data.synthetic] or at least one [[data.sources]]",
            );
        }
        for (i, s) in self.data.sources.iter().enumerate() {
            if !matches!(
                s.format.as_str(),
                "nocs-real" | "nocs-camera" | "synthetic" | "housecat6d" | "rope" | "sope" | "bop"
            ) {
                return bad(&format!("data.sources[{i}].format"), "unknown format");
            }
            if s.weight.is_nan() || s.weight < 0.0 {
                return bad(
                    &format!("data.sources[{i}].weight"),
                    "must be ≥ 0 (0 = validation only)",
                );
            }
            if s.weight == 0.0 && s.val_split.is_none() {
                return bad(
                    &format!("data.sources[{i}].weight"),
                    "0 (validation only) needs a val_split",
                );
            }
        }
        if self.data.synthetic.is_none() && self.data.sources.iter().all(|s| s.weight == 0.0) {
            return bad(
                "data.sources",
                "no training data: add a source with a weight > 0",
            );
        }
        if !(0.0..1.0).contains(&self.optim.warmup) {
            return bad("optim.warmup", "must be in [0, 1)");
        }
        for (key, v) in [
            ("optim.heads_lr", self.optim.heads_lr),
            ("optim.backbone_lr", self.optim.backbone_lr),
        ] {
            if v.is_nan() || v < 0.0 {
                return bad(key, "must be non-negative");
            }
        }
        // Every float key: finite; loss weights and optimizer values not negative (a negative
        // weight would silently turn its term into a reward; a temperature of 0 is the hard
        // minimum).
        let mut floats = Vec::new();
        float_leaves(
            "",
            &toml::Value::try_from(self).expect("the configuration serialises"),
            &mut floats,
        );
        for (key, v) in floats {
            if !v.is_finite() {
                return bad(&key, &format!("must be a finite number, got {v}"));
            }
            if (key.starts_with("loss.") || key.starts_with("optim.")) && v < 0.0 {
                return bad(&key, "must not be negative");
            }
        }
        for p in &self.optim.head_patterns {
            if regex_ok(p).is_err() {
                return bad(
                    "optim.head_patterns",
                    &format!("'{p}' is not a regular expression"),
                );
            }
        }
        Ok(())
    }
}

/// Smallest side of a generated synthetic view: below it no object is visible.
pub const MIN_SYNTHETIC_SIDE: usize = 16;

/// The float values of a configuration tree with their dotted keys (`optim.clip[0].max_norm`).
fn float_leaves(prefix: &str, v: &toml::Value, out: &mut Vec<(String, f64)>) {
    match v {
        toml::Value::Float(x) => out.push((prefix.to_string(), *x)),
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                float_leaves(&key, v, out);
            }
        }
        toml::Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                float_leaves(&format!("{prefix}[{i}]"), v, out);
            }
        }
        _ => {}
    }
}

fn regex_ok(p: &str) -> Result<(), ()> {
    burn::module::ParamGroup::from_regex(p)
        .map(|_| ())
        .map_err(|_| ())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The smallest valid configuration (the crate's tests start from it).
    pub(crate) const MINIMAL: &str = r#"
[run]
output_dir = "runs/x"
steps = 10
batch_size = 2
[model]
preset = "tiny"
[data]
views = 2
points = 64
image_size = 56
[data.synthetic]
train_scenes = 4
val_scenes = 2
"#;

    #[test]
    fn defaults_overrides_and_round_trip() {
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "test",
            &["run.steps=20".into(), "optim.heads_lr=1e-3".into()],
        )
        .unwrap();
        assert_eq!(c.run.steps, 20);
        assert_eq!(c.optim.heads_lr, 1e-3);
        assert_eq!(c.loss.nocs, 2.0);
        assert_eq!(c.optim.backbone_weight_decay, 0.05);
        let again = TrainConfig::from_toml_str(&c.to_toml(), "resolved", &[]).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn errors_name_the_key() {
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["data.image_size=50".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cfg.toml") && e.contains("data.image_size"),
            "{e}"
        );
        let e =
            TrainConfig::from_toml_str(&format!("{MINIMAL}\n[loss]\nnoc = 1.0\n"), "cfg.toml", &[])
                .unwrap_err()
                .to_string();
        assert!(e.contains("noc"), "unknown key named: {e}");
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.steps".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.steps"), "{e}");
        let e = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &[
                "model.point_source=\"sensor_depth\"".into(),
                "model.multi_view_pose=true".into(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("model.multi_view_pose"), "{e}");
        let quickstart =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quickstart.toml");
        for weights in [
            "[1.0]",
            "[1.0, 1.0, 1.0, 1.0, 1.0, -1.0]",
            "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        ] {
            let set = format!("data.synthetic.train_family_weights={weights}");
            let e = TrainConfig::from_file(&quickstart, &[set])
                .unwrap_err()
                .to_string();
            assert!(e.contains("data.synthetic.train_family_weights"), "{e}");
        }
        let set = "data.synthetic.train_family_weights=[1.0, 1.0, 3.0, 1.0, 3.0, 3.0]".to_string();
        assert!(TrainConfig::from_file(&quickstart, &[set]).is_ok());
        for turn in ["-1.0", "190.0", "nan"] {
            let set = format!("data.synthetic.view_turn_deg={turn}");
            let e = TrainConfig::from_file(&quickstart, &[set])
                .unwrap_err()
                .to_string();
            assert!(e.contains("data.synthetic.view_turn_deg"), "{e}");
        }
        let set = "data.synthetic.view_turn_deg=30.0".to_string();
        assert!(TrainConfig::from_file(&quickstart, &[set]).is_ok());
        for (key, value) in [
            ("loss.geometry_pixels", "\"mask\""),
            ("loss.rotation_distance", "\"cosine\""),
            ("run.stage", "\"objects\""),
            ("run.shards", "0"),
            ("run.collective_timeout_s", "0"),
            ("model.geometric_encoder", "\"ptv3\""),
            ("model.sonata_point_lookup", "\"local\""),
            ("data.train_views", "[0, 2]"),
            ("data.train_views", "[3, 2]"),
        ] {
            let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[format!("{key}={value}")])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{e}");
        }
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.precision=\"bf16\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.precision") && e.contains("autocast"), "{e}");
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.epochs=2".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.epochs"), "steps and epochs together: {e}");
        let e = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["data.synthetic.families=[\"mug\", \"teapot\"]".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("data.synthetic.families") && e.contains("'teapot'"),
            "{e}"
        );
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["data.synthetic.families=[\"mug\", \"laptop\"]".into()],
        )
        .unwrap();
        assert_eq!(c.data.synthetic.unwrap().families, ["mug", "laptop"]);
    }

    #[test]
    fn epochs_give_the_step_count() {
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["run.steps=0".into(), "run.epochs=3".into()],
        )
        .unwrap();
        let per_epoch = 10usize.div_ceil(c.run.batch_size);
        assert_eq!(c.total_steps(10), 3 * per_epoch);
        let c = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[]).unwrap();
        assert_eq!(c.total_steps(10), c.run.steps);
    }
}
