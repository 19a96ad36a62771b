//! Validation: the predicted poses of a batch, their errors against the ground truth, and the
//! pass over the held-out samples (pose, depth and camera accuracy).

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::Device;
use nalgebra::{Matrix3, Vector3};
use opt_data::pipeline::{MultiViewDataset, MultiViewItem, OptPoseBatch, OptPoseBatcher};
use opt_eval::{ClassPoseAccuracy, PoseAccuracy, rotation_error_deg, translation_error_cm};
use opt_geometry::SymmetryCodes;
use opt_model::opt_pose::{ForwardMode, OptPose, OptPoseOutput, PointSource};

use crate::error::TrainError;
use crate::geometry_metrics::GeometryAccuracy;
use crate::objective::model_input;

/// Per-frame absolute poses `[B·S]` (sample-major) with per-axis sizes: the pose head's
/// per-frame metric poses with sensor-depth points; with point-map points the frame-0 pose
/// carried to every frame by the predicted cameras, in metres where a metric scale is
/// predicted (normalised units otherwise).
pub fn predicted_sa3(out: &OptPoseOutput, point_source: PointSource) -> Vec<opt_geometry::Sa3> {
    let host = opt_kernels::host::values_f64::<3>;
    match point_source {
        PointSource::SensorDepth => {
            let [b, s, _, _] = out.object.pose.rotation.dims();
            let r = host(out.object.pose.rotation.clone().flatten::<3>(2, 3));
            let t = host(out.object.pose.translation.clone());
            let z = host(out.object.pose.size.clone());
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

/// (rotation °, translation cm) error of every view against the batch's ground truth, sample
/// by sample and view 0 first.
pub fn pose_errors(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    point_source: PointSource,
) -> Vec<(f64, f64)> {
    let gt = opt_kernels::host::values_f32(batch.abs_extrinsics.clone());
    predicted_poses(out, point_source)
        .into_iter()
        .enumerate()
        .map(|(i, (r, t))| {
            let g = &gt[i * 12..i * 12 + 12];
            let rg =
                Matrix3::new(g[0], g[1], g[2], g[4], g[5], g[6], g[8], g[9], g[10]).cast::<f64>();
            let tg = Vector3::new(g[3], g[7], g[11]).cast::<f64>();
            let y_sym = batch.symmetry[i] == SymmetryCodes::CONTINUOUS_Y;
            (
                rotation_error_deg(&r, &rg, y_sym),
                translation_error_cm(&t, &tg),
            )
        })
        .collect()
}

/// [`pose_errors`] into one accumulator over every view.
pub fn pose_accuracy(
    out: &OptPoseOutput,
    batch: &OptPoseBatch,
    point_source: PointSource,
    acc: &mut PoseAccuracy,
) {
    for (degrees, centimetres) in pose_errors(out, batch, point_source) {
        acc.add(degrees, centimetres);
    }
}

/// Validation: pose accuracy (not with `geometry_only`: VGGT alone runs) and the geometry
/// accuracy of the model on the held-out samples (evaluation mode: `model` is `valid()`, its
/// parameters off autodiff). The batches go to `device` without autodiff as well, whether or not
/// `device` has it: inputs on the autodiff device beside plain parameters would send every layer
/// to Burn's generic ops instead of the kernels `opt eval` runs (opt_kernels routes a layer by
/// all its operands): a validation ~1.6× slower, in other roundings than `opt eval`'s.
pub fn evaluate(
    model: &OptPose,
    val: &MultiViewDataset,
    batch_size: usize,
    point_source: PointSource,
    geometry_only: bool,
    device: &Device,
) -> Result<(ClassPoseAccuracy, GeometryAccuracy, Vec<String>), TrainError> {
    let mut acc = ClassPoseAccuracy::new();
    let mut geometry = GeometryAccuracy::default();
    let mut skipped = Vec::new();
    let device = &device.clone().inner();
    let mut items: Vec<MultiViewItem> = Vec::new();
    let mut flush = |items: &mut Vec<MultiViewItem>, acc: &mut ClassPoseAccuracy| {
        if items.is_empty() {
            return;
        }
        let items = std::mem::take(items);
        let classes: Vec<String> = items
            .iter()
            .flat_map(|item| vec![item.category.clone(); item.views.len()])
            .collect();
        let batch = OptPoseBatcher.batch(items, device);
        let input = model_input(&batch);
        let out = if geometry_only {
            model.forward_geometry(&input)
        } else {
            let out = model.forward(input, ForwardMode::Eval { seed: 0 });
            for (class, (degrees, centimetres)) in
                classes.iter().zip(pose_errors(&out, &batch, point_source))
            {
                acc.add(class, degrees, centimetres);
            }
            out.geometry
        };
        let (norm, valid) = crate::geometry_metrics::normalised_ground_truth(&batch);
        let [b, s, h, w, _] = out.depth.dims();
        geometry.depth.add(
            out.depth.clone().reshape([b, s, h, w]),
            norm.depths,
            valid.clone(),
            batch.masks.clone(),
        );
        geometry
            .camera
            .add(out.extrinsics.clone(), norm.extrinsics.clone());
        geometry
            .points
            .add(out.world_points, norm.world_points, valid);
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
