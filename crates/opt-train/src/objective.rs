//! The paper's objective on a batch: the model input of a batch and the weighted sum of the
//! geometry, object and contrastive terms (docs/design.md §5).

use opt_data::crop::Background;
use opt_data::pipeline::OptPoseBatch;
use opt_geometry::ImageSize;
use opt_losses::NormalizedGroundTruth;
use opt_losses::{
    AbsoluteScaleLossConfig, CameraLossConfig, GatheredLatents, GradientLoss, InfoNceBlockConfig,
    KeypointLossConfig, NocsLossConfig, Objective, ObjectiveConfig, PoseLoss, PoseLossConfig,
    PoseTarget, ReconstructionLossConfig, RegressionLossConfig, RelativeScaleLossConfig,
    absolute_scale_loss, camera_loss, depth_loss, infonce_block, keypoint_losses, nocs_loss,
    point_loss, pose_loss, reconstruction_loss, relative_scale_loss, valid_camera_batches,
};
use opt_model::opt_pose::{OptPoseInput, OptPoseOutput, PointSource};
use opt_model::vggt::VggtOutput;

use crate::config::{GeometryPixels, TrainConfig};
use crate::plan::RunPlan;

/// The model input of a batch.
pub fn model_input(batch: &OptPoseBatch) -> OptPoseInput {
    let mut input = OptPoseInput::new(batch.images.clone());
    input.masks = Some(batch.masks.clone());
    input.mask_background = batch.background == Background::Masked;
    input.choose = Some(batch.choose.clone());
    input.sensor_depth = Some(batch.depth.clone());
    input.intrinsics = Some(batch.intrinsics.clone());
    input.nocs_map = batch.nocs.clone();
    input.crop_boxes = Some(batch.crop_boxes.clone());
    input
}

/// The paper's objective on one batch.
pub fn objective(out: &OptPoseOutput, batch: &OptPoseBatch, plan: &RunPlan) -> Objective {
    objective_with(out, batch, plan, None)
}

/// The geometry pretraining stage's objective (`run.stage = "geometry"`): VGGT's camera, depth
/// and point-map terms alone, on [`OptPose::forward_geometry`]'s output.
///
/// [`OptPose::forward_geometry`]: opt_model::opt_pose::OptPose::forward_geometry
pub fn geometry_objective(
    geometry: &VggtOutput,
    batch: &OptPoseBatch,
    config: &TrainConfig,
) -> Objective {
    let mut objective = Objective::new();
    geometry_terms(
        &mut objective,
        geometry,
        batch,
        config,
        &multipliers(config),
    );
    objective
}

/// The loss weights of the configuration as the objective's multipliers.
fn multipliers(config: &TrainConfig) -> ObjectiveConfig {
    let w = &config.loss;
    ObjectiveConfig::new()
        .with_camera(w.camera)
        .with_depth(w.depth)
        .with_point(w.point)
        .with_nocs(w.nocs)
        .with_pose(w.pose)
        .with_absolute_scale(w.absolute_scale)
        .with_relative_scale(w.relative_scale)
}

/// Adds the camera, depth and point-map terms; returns the normalised ground truth (the pose
/// and relative-scale terms read its scale).
fn geometry_terms(
    objective: &mut Objective,
    geometry: &VggtOutput,
    batch: &OptPoseBatch,
    config: &TrainConfig,
    mult: &ObjectiveConfig,
) -> NormalizedGroundTruth {
    let w = &config.loss;
    let [_, _, _, h, wd] = batch.images.dims();
    // VGGT's ground-truth normalisation (relative to view 0, divided by the mean point norm).
    let (norm, valid) = crate::geometry_metrics::normalised_ground_truth(batch);
    let loss_pixels = match w.geometry_pixels {
        GeometryPixels::Object => valid
            .clone()
            .bool_and(batch.masks.clone().greater_elem(0.5)),
        GeometryPixels::Crop => valid.clone(),
    };
    if w.camera > 0.0 {
        let valid_b = valid_camera_batches(valid.clone());
        objective.camera(
            camera_loss(
                &geometry.pose_enc,
                &valid_b,
                norm.extrinsics.clone(),
                batch.intrinsics.clone(),
                ImageSize::new(h, wd),
                &CameraLossConfig::new(),
            ),
            mult,
        );
    }
    if w.depth > 0.0 {
        objective.depth(
            depth_loss(
                geometry.depth.clone(),
                geometry.depth_conf.clone(),
                norm.depths.clone(),
                loss_pixels.clone(),
                &RegressionLossConfig::new(),
            ),
            mult,
        );
    }
    if w.point > 0.0 {
        objective.point(
            point_loss(
                geometry.world_points.clone(),
                geometry.world_points_conf.clone(),
                norm.world_points.clone(),
                loss_pixels,
                &RegressionLossConfig::new().with_gradient(GradientLoss::Grad),
            ),
            mult,
        );
    }
    norm
}

/// The absolute pose loss of the pose head's prediction; its translation and size are in
/// VGGT's normalised frame when the object branch reads the point map.
fn pose_term(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    plan: &RunPlan,
    norm: &NormalizedGroundTruth,
) -> PoseLoss {
    let w = &plan.config.loss;
    let scale = (plan.point_source() == PointSource::PointMap).then(|| norm.scale.clone());
    pose_loss(
        out.object.pose.rotation.clone(),
        out.object.pose.translation.clone(),
        out.object.pose.size.clone(),
        PoseTarget {
            abs_extrinsics: batch.abs_extrinsics.clone(),
            sizes: batch.sizes.clone(),
            avg_scale: scale,
            symmetry: Some(&batch.symmetry),
        },
        &PoseLossConfig::new()
            .with_rotation_distance(w.rotation_distance.into())
            .with_soft_min_temperature(w.pose_soft_min_temperature)
            .with_multi_view_aggregation(plan.multi_view()),
    )
}

/// The scale heads' terms: the absolute scale (translation and size in metres) and the
/// relative scale (VGGT's normalisation scale), each where its head and weight are on.
fn scale_terms(
    objective: &mut Objective,
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    norm: &NormalizedGroundTruth,
    config: &TrainConfig,
    mult: &ObjectiveConfig,
) {
    let w = &config.loss;
    if w.absolute_scale > 0.0
        && let Some(abs) = &out.absolute_scale
    {
        objective.absolute_scale(
            absolute_scale_loss(
                abs.translation.clone(),
                abs.size.clone(),
                batch.abs_extrinsics.clone(),
                batch.sizes.clone(),
                &AbsoluteScaleLossConfig::new(),
            ),
            mult,
        );
    }
    if w.relative_scale > 0.0
        && let Some(rel) = &out.relative_scale
    {
        objective.relative_scale(
            relative_scale_loss(
                rel.log_scale.clone(),
                norm.scale.clone(),
                &RelativeScaleLossConfig::new(),
            ),
            mult,
        );
    }
}

/// [`objective`] with the InfoNCE term over latents gathered from every device (data-parallel
/// training; `None` = this batch only).
pub fn objective_with(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    plan: &RunPlan,
    gathered: Option<GatheredLatents>,
) -> Objective {
    let config = plan.config;
    let w = &config.loss;
    let mult = multipliers(config);
    let mut objective = Objective::new();
    let norm = geometry_terms(&mut objective, &out.geometry, batch, config, &mult);
    if w.nocs > 0.0
        && let Some(gt) = &out.object.kpt_nocs_gt
    {
        objective.nocs(
            nocs_loss(
                out.object.nocs.clone(),
                gt.clone(),
                Some(&batch.symmetry),
                &NocsLossConfig::new(),
            ),
            &mult,
        );
    }
    let points_c = out.points.branch_points.clone()
        - out
            .points
            .center_pm
            .clone()
            .expand(out.points.branch_points.dims());
    if w.keypoint > 0.0 {
        objective.keypoints(keypoint_losses(
            out.object.keypoints_centred.clone(),
            points_c,
            batch.sizes.clone(),
            &KeypointLossConfig::new().with_keypoint_weight(w.keypoint),
        ));
    }
    if w.reconstruction > 0.0 {
        objective.reconstruction(reconstruction_loss(
            out.object.reconstruction.model.clone(),
            out.object.reconstruction.delta.clone(),
            out.points.branch_points.clone(),
            &ReconstructionLossConfig::new().with_weight(w.reconstruction),
        ));
    }
    if w.pose > 0.0 {
        objective.pose(pose_term(out, batch, plan, &norm), &mult);
    }
    if w.infonce > 0.0 {
        objective.infonce(infonce_block(
            out.object.z_obj.clone(),
            Some(&batch.seq_ids),
            Some(&batch.categories),
            gathered,
            &InfoNceBlockConfig::new().with_weight(w.infonce),
        ));
    }
    scale_terms(&mut objective, out, batch, &norm, config, &mult);
    objective
}
