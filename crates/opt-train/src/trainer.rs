//! The training loop: data → OPT-Pose → the paper's objective → AdamW per parameter group
//! (warm-up + cosine, clipping by the joint norm of each module group) with a NaN guard, periodic validation
//! with pose metrics, metrics.jsonl, and atomic, resumable checkpoints.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::data::dataloader::batcher::Batcher;
use burn::module::{Module, ParamId};
use burn::optim::{AdamWConfig, ModuleOptimizer, OptimizerRecord};
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::{Device, Tensor};
use nalgebra::{Matrix3, Vector3};
use opt_data::crop::{Augmentations, CropConfig};
use opt_data::pipeline::{
    BadDataPolicy, ConcatSource, FrameSource, MultiViewDataset, MultiViewItem, OptPoseBatch,
    OptPoseBatcher, Prefetcher, SyntheticSource, group_consecutive,
};
use opt_data::synth::SynthConfig;
use opt_eval::{PoseAccuracy, rotation_error_deg, translation_error_cm};
use opt_geometry::{ImageSize, SymmetryCodes};
use opt_losses::{
    AbsoluteScaleLossConfig, CameraLossConfig, GatheredLatents, GradientLoss, InfoNceBlockConfig,
    KeypointLossConfig, NocsLossConfig, Objective, ObjectiveConfig, PoseLossConfig,
    ReconstructionLossConfig, RegressionLossConfig, RelativeScaleLossConfig, RotationDistance,
    absolute_scale_loss, camera_loss, depth_loss, infonce_block, keypoint_losses, nocs_loss,
    point_loss, pose_loss, reconstruction_loss, relative_scale_loss, valid_camera_batches,
};
use opt_model::opt_pose::{
    ForwardMode, GeometricEncoderKind, OptPose, OptPoseConfig, OptPoseInput, OptPoseOutput,
    PointSource,
};
use opt_model::sonata::PointLookup;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::clipping::ClipGroups;
use crate::data_parallel::{StepGradients, step_gradients};
use crate::geometry_metrics::GeometryAccuracy;
use crate::tensorboard::{EventWriter, scalars_of_line};
use thiserror::Error;

use crate::config::TrainConfig;
use crate::schedule::WarmupCosine;

/// Why a run stopped.
#[derive(Debug, Error)]
pub enum TrainError {
    /// Bad data under the fail-fast policy, or a source that cannot be opened.
    #[error(transparent)]
    Data(#[from] opt_data::formats::DataError),
    /// A file of the run folder.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// Too many consecutive non-finite losses.
    #[error("{0} consecutive steps had a non-finite loss (last at step {1}); stopping")]
    Diverged(usize, usize),
    /// A configuration that does not build a model or a dataset.
    #[error("{0}")]
    Setup(String),
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// The model a configuration describes.
pub fn model_config(config: &TrainConfig) -> Result<OptPoseConfig, TrainError> {
    let mut m = match config.model.preset.as_str() {
        "paper" => OptPoseConfig::paper(),
        _ => OptPoseConfig::tiny(),
    };
    m.point_source = match config.model.point_source.as_str() {
        "sensor_depth" => PointSource::SensorDepth,
        _ => PointSource::PointMap,
    };
    m.pose.multi_view_aggregation = config
        .model
        .multi_view_pose
        .unwrap_or(m.point_source == PointSource::PointMap);
    if let Some(k) = config.model.num_keypoints {
        m.num_keypoints = k;
    }
    match config.model.geometric_encoder.as_deref() {
        Some("sonata") => m.geometric_encoder = GeometricEncoderKind::Sonata,
        Some("pointnet2") => m.geometric_encoder = GeometricEncoderKind::Pointnet2,
        _ => {}
    }
    match config.model.sonata_point_lookup.as_deref() {
        Some("reference") => m.sonata_point_lookup = PointLookup::Reference,
        Some("per_frame") => m.sonata_point_lookup = PointLookup::PerFrame,
        _ => {}
    }
    if m.point_source == PointSource::SensorDepth {
        // Per-frame metric poses: the embedding stays per frame as well.
        m.cross_frame_z_obj = config.model.multi_view_pose.unwrap_or(false);
    }
    m.validate().map_err(TrainError::Setup)?;
    Ok(m)
}

/// Parameter ids of the head group (paths matching a head pattern) and of the rest.
pub fn optimizer_groups(
    model: &OptPose,
    patterns: &[String],
) -> Result<(Vec<ParamId>, Vec<ParamId>), TrainError> {
    let regexes: Vec<burn::module::ParamGroup> = patterns
        .iter()
        .map(|p| {
            burn::module::ParamGroup::from_regex(p)
                .map_err(|e| TrainError::Setup(format!("optim.head_patterns: {e:?}")))
        })
        .collect::<Result<_, _>>()?;
    let (mut heads, mut rest) = (Vec::new(), Vec::new());
    for (id, path) in crate::clipping::param_paths(model) {
        if regexes.iter().any(|g| g.matches(&id, Some(&path))) {
            heads.push(id);
        } else {
            rest.push(id);
        }
    }
    Ok((heads, rest))
}

/// The state a checkpoint restores besides the weights and optimizers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoopState {
    /// Optimizer steps done.
    pub step: usize,
    /// Data epoch.
    pub epoch: u64,
    /// Samples of the epoch's order consumed.
    pub position: usize,
    /// Consecutive non-finite steps.
    pub bad_steps: usize,
}

/// A run's data: training samples (with their mixing order) and held-out validation samples.
pub struct RunData {
    train: Arc<MultiViewDataset>,
    weights: Vec<f64>,
    val: Option<Arc<MultiViewDataset>>,
}

impl RunData {
    /// The held-out samples (validation splits and synthetic validation scenes), if any.
    pub fn validation(&self) -> Option<&Arc<MultiViewDataset>> {
        self.val.as_ref()
    }

    /// Training samples per epoch.
    pub fn train_samples(&self) -> usize {
        self.weights.len()
    }
}

fn synthetic(config: &TrainConfig, scenes: usize, seed: u64) -> Option<Arc<dyn FrameSource>> {
    let s = config.data.synthetic.as_ref()?;
    let mut synth = SynthConfig {
        size: ImageSize::new(s.height, s.width),
        views: config.data.views,
        distractors: s.distractors,
        ..SynthConfig::default()
    };
    if !s.families.is_empty() {
        // Validated with the configuration.
        synth.families = s
            .families
            .iter()
            .filter_map(|f| opt_data::synth::Family::from_name(f))
            .collect();
    }
    Some(Arc::new(SyntheticSource::new(synth, scenes, seed)))
}

/// Opens a configured dataset on disk for a split.
pub type SourceOpener =
    dyn Fn(&crate::config::SourceSection, &str) -> Result<Arc<dyn FrameSource>, TrainError>;

/// A frame source with the name of its split.
pub type NamedSource = (Arc<dyn FrameSource>, String);

/// The held-out sources of a configuration, each with its split's name: the synthetic
/// validation scenes (`val`) and every source's `val_split`.
pub fn validation_sources(
    config: &TrainConfig,
    open_source: &SourceOpener,
) -> Result<Vec<NamedSource>, TrainError> {
    let mut out = Vec::new();
    if let Some(s) = &config.data.synthetic
        && s.val_scenes > 0
    {
        out.push((
            synthetic(config, s.val_scenes, config.run.seed + 1_000_000)
                .expect("synthetic section"),
            "val".to_string(),
        ));
    }
    for src in &config.data.sources {
        if let Some(v) = &src.val_split {
            out.push((open_source(src, v)?, v.clone()));
        }
    }
    Ok(out)
}

/// Builds the datasets of a configuration (`open_source` opens a dataset on disk).
pub fn run_data(config: &TrainConfig, open_source: &SourceOpener) -> Result<RunData, TrainError> {
    let mut sources: Vec<(Arc<dyn FrameSource>, f64)> = Vec::new();
    if let Some(s) = &config.data.synthetic {
        sources.push((
            synthetic(config, s.train_scenes, config.run.seed).expect("synthetic section"),
            1.0,
        ));
    }
    for src in &config.data.sources {
        // Weight 0: a validation-only source.
        if src.weight > 0.0 {
            sources.push((open_source(src, &src.split)?, src.weight));
        }
    }
    let val_sources: Vec<Arc<dyn FrameSource>> = validation_sources(config, open_source)?
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    let crop = CropConfig {
        size: config.data.image_size,
        ..CropConfig::default()
    };
    let concat = ConcatSource::new(sources.iter().map(|(s, _)| s.clone()).collect());
    let groups = group_consecutive(&concat, config.data.views)?;
    if groups.is_empty() {
        return Err(TrainError::Setup(format!(
            "the training data has no group of {} views of one object",
            config.data.views
        )));
    }
    let weights: Vec<f64> = groups
        .iter()
        .map(|g| sources[concat.locate(g.frames[0]).0].1)
        .collect();
    let aug = config.data.augment.then(Augmentations::default);
    let train = Arc::new(MultiViewDataset::new(
        Arc::new(concat),
        groups,
        crop.clone(),
        config.data.points,
        aug,
        config.run.seed,
    ));
    let val = if val_sources.is_empty() {
        None
    } else {
        let concat = ConcatSource::new(val_sources);
        let mut groups = group_consecutive(&concat, config.data.views)?;
        groups.truncate(config.data.eval_samples.max(1));
        Some(Arc::new(MultiViewDataset::new(
            Arc::new(concat),
            groups,
            crop,
            config.data.points,
            None,
            config.run.seed + 7,
        )))
    };
    Ok(RunData {
        train,
        weights,
        val,
    })
}

/// The sample order of an epoch: `len` draws in proportion to the weights (a plain shuffle when
/// every weight is equal), deterministic in (seed, epoch).
pub fn epoch_order(weights: &[f64], seed: u64, epoch: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xE90C_5EED ^ epoch.wrapping_mul(0x9E37_79B9));
    if weights.iter().all(|w| (*w - weights[0]).abs() < 1e-12) {
        let mut order: Vec<usize> = (0..weights.len()).collect();
        order.shuffle(&mut rng);
        return order;
    }
    let total: f64 = weights.iter().sum();
    (0..weights.len())
        .map(|_| {
            let mut x = rng.random::<f64>() * total;
            weights
                .iter()
                .position(|w| {
                    x -= w;
                    x <= 0.0
                })
                .unwrap_or(weights.len() - 1)
        })
        .collect()
}

/// The model input of a batch.
pub fn model_input(batch: &OptPoseBatch) -> OptPoseInput {
    let mut input = OptPoseInput::new(batch.images.clone());
    input.masks = Some(batch.masks.clone());
    input.choose = Some(batch.choose.clone());
    input.sensor_depth = Some(batch.depth.clone());
    input.intrinsics = Some(batch.intrinsics.clone());
    input.nocs_map = batch.nocs.clone();
    input.crop_boxes = Some(batch.crop_boxes.clone());
    input
}

/// The paper's objective on one batch.
pub fn objective(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    config: &TrainConfig,
    point_source: PointSource,
    multi_view: bool,
) -> Objective {
    objective_with(out, batch, config, point_source, multi_view, None)
}

/// [`objective`] with the InfoNCE term over latents gathered from every device (data-parallel
/// training; `None` = this batch only).
pub fn objective_with(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    config: &TrainConfig,
    point_source: PointSource,
    multi_view: bool,
    gathered: Option<GatheredLatents>,
) -> Objective {
    let w = &config.loss;
    let [_, _, _, h, wd] = batch.images.dims();
    let mult = ObjectiveConfig::new()
        .with_camera(w.camera)
        .with_depth(w.depth)
        .with_point(w.point)
        .with_nocs(w.nocs)
        .with_pose(w.pose)
        .with_absolute_scale(w.absolute_scale)
        .with_relative_scale(w.relative_scale);
    let mut objective = Objective::new();
    // VGGT's ground-truth normalisation (relative to view 0, divided by the mean point norm).
    let (norm, valid) = crate::geometry_metrics::normalised_ground_truth(batch);
    let loss_pixels = match w.geometry_pixels.as_str() {
        "object" => valid
            .clone()
            .bool_and(batch.masks.clone().greater_elem(0.5)),
        _ => valid.clone(),
    };
    if w.camera > 0.0 {
        let valid_b = valid_camera_batches(valid.clone());
        objective.camera(
            camera_loss(
                &out.pose_enc,
                &valid_b,
                norm.extrinsics.clone(),
                batch.intrinsics.clone(),
                ImageSize::new(h, wd),
                &CameraLossConfig::new(),
            ),
            &mult,
        );
    }
    if w.depth > 0.0 {
        objective.depth(
            depth_loss(
                out.depth.clone(),
                out.depth_conf.clone(),
                norm.depths.clone(),
                loss_pixels.clone(),
                &RegressionLossConfig::new(),
            ),
            &mult,
        );
    }
    if w.point > 0.0 {
        objective.point(
            point_loss(
                out.world_points.clone(),
                out.world_points_conf.clone(),
                norm.world_points.clone(),
                loss_pixels.clone(),
                &RegressionLossConfig::new().with_gradient(GradientLoss::Grad),
            ),
            &mult,
        );
    }
    if w.nocs > 0.0
        && let Some(gt) = &out.kpt_nocs_gt
    {
        objective.nocs(
            nocs_loss(
                out.nocs.clone(),
                gt.clone(),
                Some(&batch.symmetry),
                &NocsLossConfig::new(),
            ),
            &mult,
        );
    }
    let points_c =
        out.branch_points.clone() - out.center_pm.clone().expand(out.branch_points.dims());
    if w.keypoint > 0.0 {
        objective.keypoints(keypoint_losses(
            out.keypoints_centred.clone(),
            points_c,
            batch.sizes.clone(),
            &KeypointLossConfig::new().with_keypoint_weight(w.keypoint),
        ));
    }
    if w.reconstruction > 0.0 {
        objective.reconstruction(reconstruction_loss(
            out.recon_model.clone(),
            out.recon_delta.clone(),
            out.branch_points.clone(),
            &ReconstructionLossConfig::new().with_weight(w.reconstruction),
        ));
    }
    if w.pose > 0.0 {
        let scale = (point_source == PointSource::PointMap).then(|| norm.scale.clone());
        objective.pose(
            pose_loss(
                out.pose.rotation.clone(),
                out.pose.translation.clone(),
                out.pose.size.clone(),
                batch.abs_extrinsics.clone(),
                batch.sizes.clone(),
                scale,
                Some(&batch.symmetry),
                &PoseLossConfig::new()
                    .with_rotation_distance(RotationDistance::Frobenius)
                    .with_soft_min_temperature(w.pose_soft_min_temperature)
                    .with_multi_view_aggregation(multi_view),
            ),
            &mult,
        );
    }
    if w.infonce > 0.0 {
        objective.infonce(infonce_block(
            out.z_obj.clone(),
            Some(&batch.seq_ids),
            Some(&batch.categories),
            gathered,
            &InfoNceBlockConfig::new().with_weight(w.infonce),
        ));
    }
    if w.absolute_scale > 0.0
        && let (Some(t_abs), Some(s_abs)) = (&out.abs_translation, &out.abs_size)
    {
        let gt_pose = batch.abs_extrinsics.clone();
        objective.absolute_scale(
            absolute_scale_loss(
                t_abs.clone(),
                s_abs.clone(),
                gt_pose,
                batch.sizes.clone(),
                &AbsoluteScaleLossConfig::new(),
            ),
            &mult,
        );
    }
    if w.relative_scale > 0.0
        && let Some(log_s) = &out.log_scale_rgb
    {
        objective.relative_scale(
            relative_scale_loss(
                log_s.clone(),
                norm.scale.clone(),
                &RelativeScaleLossConfig::new(),
            ),
            &mult,
        );
    }
    objective
}

/// Per-frame absolute poses `[B·S]` (sample-major) with per-axis sizes: the pose head's
/// per-frame metric poses with sensor-depth points; with point-map points the frame-0 pose
/// carried to every frame by the predicted cameras, in metres where a metric scale is
/// predicted (normalised units otherwise).
pub fn predicted_sa3(out: &OptPoseOutput, point_source: PointSource) -> Vec<opt_geometry::Sa3> {
    let host = |t: Tensor<3>| -> Vec<f64> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 tensor")
            .into_iter()
            .map(f64::from)
            .collect()
    };
    match point_source {
        PointSource::SensorDepth => {
            let [b, s, _, _] = out.pose.rotation.dims();
            let r = host(out.pose.rotation.clone().flatten::<3>(2, 3));
            let t = host(out.pose.translation.clone());
            let z = host(out.pose.size.clone());
            (0..b * s)
                .map(|i| opt_geometry::Sa3 {
                    rotation: Matrix3::from_fn(|a, c| r[i * 9 + a * 3 + c]),
                    translation: Vector3::new(t[i * 3], t[i * 3 + 1], t[i * 3 + 2]),
                    size: Vector3::new(z[i * 3], z[i * 3 + 1], z[i * 3 + 2]),
                })
                .collect()
        }
        PointSource::PointMap => {
            let scale = out.metric_scale();
            out.absolute_poses(scale.as_deref())
                .into_iter()
                .flatten()
                .collect()
        }
    }
}

/// Per-frame (rotation, translation) of [`predicted_sa3`].
pub fn predicted_poses(
    out: &OptPoseOutput,
    point_source: PointSource,
) -> Vec<(Matrix3<f64>, Vector3<f64>)> {
    predicted_sa3(out, point_source)
        .into_iter()
        .map(|p| (p.rotation, p.translation))
        .collect()
}

/// Pose errors of every view against the batch's ground truth.
pub fn pose_accuracy(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    point_source: PointSource,
    acc: &mut PoseAccuracy,
) {
    let gt = batch
        .abs_extrinsics
        .clone()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("poses");
    for (i, (r, t)) in predicted_poses(out, point_source).into_iter().enumerate() {
        let g = &gt[i * 12..i * 12 + 12];
        let rg = Matrix3::new(g[0], g[1], g[2], g[4], g[5], g[6], g[8], g[9], g[10]).cast::<f64>();
        let tg = Vector3::new(g[3], g[7], g[11]).cast::<f64>();
        let y_sym = batch.symmetry[i] == SymmetryCodes::CONTINUOUS_Y;
        acc.add(
            rotation_error_deg(&r, &rg, y_sym),
            translation_error_cm(&t, &tg),
        );
    }
}

/// Validation: pose accuracy of the model on the held-out samples (evaluation mode).
pub fn evaluate(
    model: &OptPose,
    val: &MultiViewDataset,
    batch_size: usize,
    point_source: PointSource,
    device: &Device,
) -> Result<(PoseAccuracy, GeometryAccuracy, Vec<String>), TrainError> {
    let mut acc = PoseAccuracy::new();
    let mut geometry = GeometryAccuracy::default();
    let mut skipped = Vec::new();
    let mut items: Vec<MultiViewItem> = Vec::new();
    let mut flush = |items: &mut Vec<MultiViewItem>, acc: &mut PoseAccuracy| {
        if items.is_empty() {
            return;
        }
        let batch = OptPoseBatcher.batch(std::mem::take(items), device);
        let out = model.forward(model_input(&batch), ForwardMode::Eval { seed: 0 });
        pose_accuracy(&out, &batch, point_source, acc);
        let (norm, valid) = crate::geometry_metrics::normalised_ground_truth(&batch);
        let [b, s, h, w, _] = out.depth.dims();
        geometry.depth.add(
            out.depth.clone().reshape([b, s, h, w]),
            norm.depths,
            valid,
            batch.masks.clone(),
        );
        geometry
            .camera
            .add(out.extrinsics.clone(), norm.extrinsics.clone());
    };
    for i in 0..val.len() {
        match val.get(i, 0) {
            Ok(item) => items.push(item),
            Err(e) => {
                skipped.push(e.to_string());
                continue;
            }
        }
        if items.len() == batch_size {
            flush(&mut items, &mut acc);
        }
    }
    flush(&mut items, &mut acc);
    Ok((acc, geometry, skipped))
}

/// Writes a checkpoint atomically: everything goes to a temporary folder renamed into place.
fn save_checkpoint(
    dir: &Path,
    model: &OptPose,
    heads: &ModuleOptimizer,
    backbone: &ModuleOptimizer,
    state: &LoopState,
    config_toml: &str,
    keep_last: usize,
) -> Result<PathBuf, TrainError> {
    let root = dir.join("checkpoints");
    std::fs::create_dir_all(&root).map_err(|e| io_err(&root, e))?;
    let final_dir = root.join(format!("step_{:08}", state.step));
    let tmp = root.join(format!(".step_{:08}.tmp", state.step));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    // Burn's `RunningState` (BatchNorm statistics) keeps a forward's newest value pending until
    // the next forward or a `valid()`/`train()` folds it in, and a record reads the folded
    // value: fold it now, or the checkpoint would hold the statistics one update out of date.
    // (The fold is what the next forward would do anyway, so the run itself is unchanged.)
    drop(model.valid());
    let model_path = tmp.join("model.bpk");
    model
        .save_into(&mut BurnpackStore::from_file(&model_path).overwrite(true))
        .map_err(|e| io_err(&model_path, e))?;
    for (name, optim) in [("optim_heads.bin", heads), ("optim_backbone.bin", backbone)] {
        let p = tmp.join(name);
        optim
            .to_record()
            .save(&p)
            .map_err(|e| io_err(&p, format!("{e:?}")))?;
    }
    let p = tmp.join("state.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(state).expect("state serialises"),
    )
    .map_err(|e| io_err(&p, e))?;
    let p = tmp.join("config.toml");
    std::fs::write(&p, config_toml).map_err(|e| io_err(&p, e))?;
    if final_dir.exists() {
        std::fs::remove_dir_all(&final_dir).map_err(|e| io_err(&final_dir, e))?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(|e| io_err(&final_dir, e))?;
    let mut all = list_checkpoints(dir);
    while all.len() > keep_last.max(1) {
        let old = all.remove(0);
        let _ = std::fs::remove_dir_all(&old);
    }
    Ok(final_dir)
}

/// Complete checkpoints of a run, oldest first.
pub fn list_checkpoints(run_dir: &Path) -> Vec<PathBuf> {
    let root = run_dir.join("checkpoints");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .map(|r| {
            r.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("step_"))
                        && p.join("state.json").is_file()
                })
                .collect()
        })
        .unwrap_or_default();
    dirs.sort();
    dirs
}

/// Loads the weights of a checkpoint folder (or a `model.bpk`) into `model`.
pub fn load_weights(model: &mut OptPose, path: &Path) -> Result<(), TrainError> {
    let file = if path.is_dir() {
        path.join("model.bpk")
    } else {
        path.to_path_buf()
    };
    if !file.is_file() {
        return Err(io_err(&file, "no such checkpoint"));
    }
    let result = model
        .load_from(&mut BurnpackStore::from_file(&file))
        .map_err(|e| io_err(&file, e))?;
    if !result.errors.is_empty() {
        return Err(io_err(
            &file,
            format!(
                "{} tensors do not fit the model: {:?}",
                result.errors.len(),
                result.errors
            ),
        ));
    }
    Ok(())
}

/// The files of a run already in `run_dir` (checkpoints, metrics, TensorBoard events, plots;
/// not the configuration, which may be the one a new run starts from): what a new run there
/// would mix with, and what `--overwrite` removes.
pub fn run_files(run_dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(run_dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                matches!(n, "checkpoints" | "metrics.jsonl" | "plots")
                    || n.starts_with("events.out.tfevents.")
            })
        })
        .collect();
    found.sort();
    found
}

/// Every state tensor of an optimizer record belongs to a parameter of the model and has its
/// shape (AdamW's moments do): Burn would otherwise drop a mismatched state silently and train
/// on with fresh moments. The error names the tensor and the parameter.
fn check_optimizer_state(
    file: &Path,
    params: &std::collections::HashMap<u64, (String, Vec<usize>)>,
) -> Result<(), TrainError> {
    let reader = burn_pack::Reader::from_file(file).map_err(|e| io_err(file, format!("{e:?}")))?;
    let tensors = reader
        .into_tensors()
        .map_err(|e| io_err(file, format!("{e:?}")))?;
    for t in &tensors {
        let Some(id) = t.param_id else {
            return Err(io_err(
                file,
                format!("state tensor '{}' has no parameter id", t.name),
            ));
        };
        let Some((path, shape)) = params.get(&id) else {
            return Err(io_err(
                file,
                format!(
                    "state tensor '{}' belongs to parameter {id}, which the model does not \
                     have: an optimizer state of another model",
                    t.name
                ),
            ));
        };
        if t.shape.as_slice() != shape.as_slice() {
            return Err(io_err(
                file,
                format!(
                    "state tensor '{}' has shape {:?}, but its parameter {path} is {shape:?}",
                    t.name,
                    t.shape.as_slice()
                ),
            ));
        }
    }
    Ok(())
}

/// Drops the records a killed run logged after the checkpoint it resumes from (`step` past
/// `resumed_step`; the steps run again) and any torn or unreadable line, so the resumed run's
/// metrics read as the uninterrupted run's. Rewritten atomically; no file is no work.
fn trim_metrics(path: &Path, resumed_step: usize) -> Result<(), TrainError> {
    let Ok(bytes) = std::fs::read(path) else {
        return Ok(());
    };
    let text = String::from_utf8_lossy(&bytes);
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .is_ok_and(|v| v["step"].as_u64().is_none_or(|s| s <= resumed_step as u64))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    if kept.as_bytes() == bytes.as_slice() {
        return Ok(());
    }
    write_atomically(path, kept.as_bytes())
}

/// Writes `contents` to a temporary file beside `path` and renames it into place, so a kill
/// leaves either the old file or the new one.
fn write_atomically(path: &Path, contents: &[u8]) -> Result<(), TrainError> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    std::fs::write(&tmp, contents).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// Reads a checkpoint to resume from: its weights into `model`, both optimizer records and the
/// loop state (checked against the run's epoch length, from the data's mixing `weights` and
/// `seed`). Fails naming the file that does not read back.
fn read_checkpoint(
    model: &mut OptPose,
    ckpt: &Path,
    weights: &[f64],
    seed: u64,
) -> Result<(OptimizerRecord, OptimizerRecord, LoopState), TrainError> {
    load_weights(model, ckpt)?;
    let shapes = crate::clipping::param_shapes(model);
    let load = |name: &str| -> Result<OptimizerRecord, TrainError> {
        let p = ckpt.join(name);
        check_optimizer_state(&p, &shapes)?;
        OptimizerRecord::load(&p).map_err(|e| io_err(&p, format!("{e:?}")))
    };
    let (heads, backbone) = (load("optim_heads.bin")?, load("optim_backbone.bin")?);
    let p = ckpt.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| io_err(&p, e))?;
    let state: LoopState = serde_json::from_str(&text).map_err(|e| io_err(&p, e))?;
    let epoch_len = epoch_order(weights, seed, state.epoch).len();
    if state.position > epoch_len {
        return Err(io_err(
            &p,
            format!(
                "position {} is past the end of epoch {} ({epoch_len} samples): not a \
                 checkpoint of this run's data",
                state.position, state.epoch
            ),
        ));
    }
    Ok((heads, backbone, state))
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps done in total (including before a resume).
    pub steps: usize,
    /// Validation at the start (step 0 or the resumed step) and at the end.
    pub first_eval: Option<Vec<(String, f64)>>,
    /// Validation at the end.
    pub last_eval: Option<Vec<(String, f64)>>,
    /// Loss (objective) of every step run here.
    pub losses: Vec<f32>,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
}

/// Trains per `config` on `device` (an autodiff device). With `resume`, continues from the run
/// folder's last checkpoint. `on_log` receives every log line (JSON).
pub fn train(
    config: &TrainConfig,
    device: &Device,
    resume: bool,
    data: RunData,
    on_log: &mut dyn FnMut(&serde_json::Value),
) -> Result<TrainSummary, TrainError> {
    train_on_devices(config, std::slice::from_ref(device), resume, data, on_log)
}

/// [`train`] data-parallel over `devices` (autodiff devices of one backend; the first holds
/// the weights, the optimizer and the validation; each step's batch is split across all of
/// them, see [`crate::data_parallel`]).
pub fn train_on_devices(
    config: &TrainConfig,
    devices: &[Device],
    resume: bool,
    data: RunData,
    on_log: &mut dyn FnMut(&serde_json::Value),
) -> Result<TrainSummary, TrainError> {
    let Some(device) = devices.first() else {
        return Err(TrainError::Setup("no device to train on".into()));
    };
    if devices.len() > config.run.batch_size {
        return Err(TrainError::Setup(format!(
            "run.batch_size = {} cannot be split across {} devices: give each at least one sample",
            config.run.batch_size,
            devices.len()
        )));
    }
    let run_dir = config.run.output_dir.clone();
    if !resume && let Some(found) = run_files(&run_dir).first() {
        return Err(io_err(
            &run_dir,
            format!(
                "already holds a run ({} exists): resume it with --resume, start over with \
                 --overwrite, or choose another run.output_dir",
                found.display()
            ),
        ));
    }
    std::fs::create_dir_all(&run_dir).map_err(|e| io_err(&run_dir, e))?;
    let mcfg = model_config(config)?;
    let point_source = mcfg.point_source;
    let multi_view = mcfg.pose.multi_view_aggregation;
    // Initial weights depend on the seed only; each step re-seeds the device (below), so a
    // resumed run draws what the uninterrupted one would have.
    device.seed(config.run.seed);
    let mut model = mcfg.init(device);
    if let Some(init) = &config.model.init {
        if init.is_dir() || init.extension().and_then(|e| e.to_str()) == Some("bpk") {
            load_weights(&mut model, init)?;
        } else {
            model
                .load_reference(init, opt_model::checkpoint::LoadMode::Lenient)
                .map_err(|e| TrainError::Setup(e.to_string()))?;
        }
    }
    if !config.model.reinit.is_empty() {
        let names: Vec<&str> = config.model.reinit.iter().map(String::as_str).collect();
        model = model
            .reinit(&names, mcfg.init(device))
            .map_err(TrainError::Setup)?;
    }
    // Resumed weights keep the parameter ids they were saved with (burn-store restores them), and
    // the optimizer state is keyed by those ids: load before the groups are formed.
    // The newest checkpoint that reads back whole; an unreadable one (a damaged disk, a
    // tampered file) falls back to the one before, and the run says so.
    let mut resumed: Option<(OptimizerRecord, OptimizerRecord, LoopState)> = None;
    if resume {
        let mut unreadable = Vec::new();
        for ckpt in list_checkpoints(&run_dir).into_iter().rev() {
            match read_checkpoint(&mut model, &ckpt, &data.weights, config.run.seed) {
                Ok(parts) => {
                    on_log(&serde_json::json!({
                        "resumed_from": ckpt.display().to_string(),
                        "unreadable_checkpoints": unreadable,
                    }));
                    resumed = Some(parts);
                    break;
                }
                Err(e) => unreadable.push(e.to_string()),
            }
        }
        if resumed.is_none() && !unreadable.is_empty() {
            return Err(TrainError::Setup(format!(
                "no checkpoint of {} can be resumed: {}",
                run_dir.display(),
                unreadable.join("; ")
            )));
        }
    }
    let names: Vec<&str> = config.model.freeze.iter().map(String::as_str).collect();
    model = model.freeze(&names).map_err(TrainError::Setup)?;
    let (head_ids, backbone_ids) = optimizer_groups(&model, &config.optim.head_patterns)?;
    let clip_modules: Vec<(String, f64)> = config
        .optim
        .clip
        .iter()
        .map(|c| (c.pattern.clone(), c.max_norm))
        .collect();
    let clip_groups = ClipGroups::new(&model, &clip_modules, config.optim.clip_norm)
        .map_err(TrainError::Setup)?;
    let mut heads = AdamWConfig::new()
        .with_weight_decay(config.optim.heads_weight_decay as f32)
        .init();
    let mut backbone = AdamWConfig::new()
        .with_weight_decay(config.optim.backbone_weight_decay as f32)
        .init();
    let mut state = LoopState {
        step: 0,
        epoch: 0,
        position: 0,
        bad_steps: 0,
    };
    if let Some((heads_record, backbone_record, loop_state)) = resumed {
        heads = heads.load_record(heads_record);
        backbone = backbone.load_record(backbone_record);
        state = loop_state;
    }
    let steps = config.total_steps(data.train_samples());
    let sched = |peak: f64| {
        WarmupCosine::new(peak / 100.0, peak, peak / 100.0, config.optim.warmup, steps)
            .map_err(|e| TrainError::Setup(e.to_string()))
    };
    let (heads_lr, backbone_lr) = (
        sched(config.optim.heads_lr)?,
        sched(config.optim.backbone_lr)?,
    );
    // The resolved configuration, once the run has started (a resume that fails must not
    // rewrite it), and atomically.
    write_atomically(&run_dir.join("config.toml"), config.to_toml().as_bytes())?;
    let metrics_path = run_dir.join("metrics.jsonl");
    if resume {
        trim_metrics(&metrics_path, state.step)?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| io_err(&metrics_path, e))?;
    let mut events = EventWriter::create(&run_dir).map_err(|e| io_err(&run_dir, e))?;
    let mut log = |line: serde_json::Value| -> Result<(), TrainError> {
        // One write of the whole line: a kill leaves at most a torn last line (which readers
        // skip), never a fragment merged into the next record.
        metrics
            .write_all(format!("{line}\n").as_bytes())
            .map_err(|e| io_err(&metrics_path, e))?;
        if let Some(step) = line["step"].as_u64() {
            events
                .scalars(step, &scalars_of_line(&line))
                .map_err(|e| io_err(events.path(), e))?;
        }
        on_log(&line);
        Ok(())
    };
    let eval = |model: &OptPose,
                step: usize,
                log: &mut dyn FnMut(serde_json::Value) -> Result<(), TrainError>|
     -> Result<Option<Vec<(String, f64)>>, TrainError> {
        let Some(val) = &data.val else {
            return Ok(None);
        };
        let (acc, geometry, skipped) = evaluate(
            &model.clone().valid(),
            val,
            config.run.batch_size,
            point_source,
            &device.clone(),
        )?;
        let mut summary = acc.summary();
        summary.extend(geometry.depth.summary());
        summary.extend(geometry.camera.summary());
        let fields: serde_json::Map<String, serde_json::Value> = summary
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::json!(v)))
            .collect();
        let mut line = serde_json::json!({"step": step, "eval": fields, "objects": acc.len()});
        if let Some(first) = skipped.first() {
            // Unreadable validation samples shrink what the figures average over: say so.
            line["unreadable_samples"] = serde_json::json!(skipped.len());
            line["first_unreadable"] = serde_json::json!(first);
        }
        log(line)?;
        Ok(Some(summary))
    };
    let first_eval = eval(&model, state.step, &mut log)?;
    let policy = if config.data.skip_bad {
        BadDataPolicy::Skip
    } else {
        BadDataPolicy::FailFast
    };
    let mut losses = Vec::new();
    let mut checkpoint = None;
    let started = Instant::now();
    let start_step = state.step;
    let mut order = epoch_order(&data.weights, config.run.seed, state.epoch);
    // Where the current loader's order starts in the epoch's (a resumed loader starts
    // mid-epoch), the samples it delivered, and the bad samples seen over the whole run.
    let mut loader_start = state.position;
    let mut epoch_samples = 0usize;
    let (mut skipped_seen, mut skipped_total, mut first_skipped) = (0usize, 0usize, None);
    let mut loader = Prefetcher::new(
        data.train.clone(),
        order[state.position..].to_vec(),
        state.epoch,
        config.data.workers,
        2 * config.data.workers.max(1),
        policy,
    );
    while state.step < steps {
        let mut items = Vec::with_capacity(config.run.batch_size);
        while items.len() < config.run.batch_size {
            let next = loader.next();
            let skipped = &loader.report().skipped;
            for e in &skipped[skipped_seen..] {
                first_skipped.get_or_insert_with(|| e.clone());
                log(serde_json::json!({"step": state.step, "bad_sample": e}))?;
            }
            skipped_total += skipped.len() - skipped_seen;
            skipped_seen = skipped.len();
            match next {
                Some(item) => {
                    items.push(item?);
                    // Counts skipped samples too, so a resumed loader restarts after them.
                    state.position = loader_start + loader.consumed();
                    epoch_samples += 1;
                }
                None => {
                    if epoch_samples == 0 && loader_start == 0 {
                        return Err(TrainError::Setup(format!(
                            "epoch {} yielded no training sample: all {} were bad ({} \
                             skipped; first: {})",
                            state.epoch,
                            order.len(),
                            skipped.len(),
                            skipped.first().map_or("none", String::as_str)
                        )));
                    }
                    state.epoch += 1;
                    state.position = 0;
                    (loader_start, epoch_samples, skipped_seen) = (0, 0, 0);
                    order = epoch_order(&data.weights, config.run.seed, state.epoch);
                    loader = Prefetcher::new(
                        data.train.clone(),
                        order.clone(),
                        state.epoch,
                        config.data.workers,
                        2 * config.data.workers.max(1),
                        policy,
                    );
                }
            }
        }
        let seed = config.run.seed ^ (state.step as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
        let step = step_gradients(
            &model,
            items,
            devices,
            seed,
            config,
            point_source,
            multi_view,
            (&head_ids, &backbone_ids),
        );
        let (lr_h, lr_b) = (heads_lr.lr(state.step), backbone_lr.lr(state.step));
        let Some(StepGradients {
            heads: mut head_grads,
            backbone: mut backbone_grads,
            objective: value,
            scalars,
        }) = step
        else {
            state.bad_steps += 1;
            log(
                serde_json::json!({"step": state.step, "skipped": "non-finite loss", "consecutive": state.bad_steps}),
            )?;
            if state.bad_steps >= config.run.max_bad_steps {
                return Err(TrainError::Diverged(state.bad_steps, state.step));
            }
            state.step += 1;
            continue;
        };
        state.bad_steps = 0;
        let norms = clip_groups.clip(&model, &mut [&mut head_grads, &mut backbone_grads]);
        if !norms.iter().all(|n| n.is_finite()) {
            state.bad_steps += 1;
            log(
                serde_json::json!({"step": state.step, "skipped": "non-finite gradient", "consecutive": state.bad_steps}),
            )?;
            if state.bad_steps >= config.run.max_bad_steps {
                return Err(TrainError::Diverged(state.bad_steps, state.step));
            }
            state.step += 1;
            continue;
        }
        model = heads.step(lr_h, model, head_grads);
        model = backbone.step(lr_b, model, backbone_grads);
        state.step += 1;
        losses.push(value);
        if state.step.is_multiple_of(config.run.log_every.max(1)) || state.step == steps {
            let mut line = serde_json::Map::new();
            line.insert("step".into(), serde_json::json!(state.step));
            line.insert("lr_heads".into(), serde_json::json!(lr_h));
            line.insert("lr_backbone".into(), serde_json::json!(lr_b));
            let total: f64 = norms.iter().map(|n| n * n).sum();
            line.insert("grad_norm".into(), serde_json::json!(total.sqrt()));
            for (name, n) in clip_groups.names().iter().zip(&norms) {
                let name: String = name
                    .chars()
                    .filter(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                line.insert(format!("grad_norm_{name}"), serde_json::json!(n));
            }
            for (k, v) in scalars {
                line.insert(k, serde_json::json!(v));
            }
            let done = (state.step - start_step) as f64;
            let eta = started.elapsed().as_secs_f64() / done * (steps - state.step) as f64;
            line.insert("eta_s".into(), serde_json::json!(eta));
            log(serde_json::Value::Object(line))?;
        }
        if config.run.eval_every > 0
            && state.step.is_multiple_of(config.run.eval_every)
            && state.step < steps
        {
            eval(&model, state.step, &mut log)?;
        }
        if (config.run.checkpoint_every > 0
            && state.step.is_multiple_of(config.run.checkpoint_every))
            || state.step == steps
        {
            checkpoint = Some(save_checkpoint(
                &run_dir,
                &model,
                &heads,
                &backbone,
                &state,
                &config.to_toml(),
                config.run.keep_last,
            )?);
        }
    }
    let last_eval = eval(&model, state.step, &mut log)?;
    crate::plots::write_plots(&run_dir).map_err(|e| io_err(&run_dir.join("plots"), e))?;
    if skipped_total > 0 {
        log(serde_json::json!({"skipped_samples": skipped_total, "first": first_skipped}))?;
    }
    Ok(TrainSummary {
        steps: state.step,
        first_eval,
        last_eval,
        losses,
        checkpoint,
    })
}
