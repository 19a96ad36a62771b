//! Stage 5: scale. RGB-D: the absolute-scale head on the sensor-depth points gives a metric
//! translation and size, and from them the scale of the normalised prediction. RGB: the
//! relative-scale head's per-frame log-scale.

use burn::tensor::{Bool, Tensor};
use opt_geometry::batched::depth_to_camera_points;
use opt_kernels::reduce::Reductions;
use rand_chacha::ChaCha8Rng;

use super::augmentation::Augmentation;
use super::{
    AbsoluteScale, BranchPoints, ObjectPrediction, OptPose, OptPoseInput, PointFeatures,
    RelativeScale,
};
use crate::object::{AbsoluteScaleHead, gather_pixels, scale_from_absolute};
use crate::vggt::VggtOutput;

impl OptPose {
    /// The absolute-scale head, when the model has it and the input has sensor depth. `augment`
    /// (training) perturbs the head's points as the reference does and maps its outputs back.
    pub(super) fn absolute_scale(
        &self,
        input: &OptPoseInput,
        geometry: &VggtOutput,
        points: &BranchPoints,
        features: &PointFeatures,
        object: &ObjectPrediction,
        augment: Option<&mut ChaCha8Rng>,
    ) -> Option<AbsoluteScale> {
        let (head, sensor) = (
            self.absolute_scale_head.as_ref()?,
            input.sensor_depth.as_ref()?,
        );
        let [b, s, k, _] = points.colors.dims();
        let bs = b * s;
        let training = augment.is_some();
        let sensor_points = gather_pixels(
            depth_to_camera_points(sensor.clone(), geometry.intrinsics.clone()),
            points.choose.clone(),
        );
        // A frame is valid when one of its sampled sensor points is finite (the reference's
        // `abs_valid_mask`). The points of an invalid frame are zeroed so that its (discarded)
        // computation stays finite.
        let valid = sensor_points
            .clone()
            .is_finite()
            .int()
            .sum_dim(3)
            .equal_elem(3)
            .any_dim(2)
            .reshape([b, s]);
        let invalid = valid.clone().bool_not();
        let finite = sensor_points.clone().mask_fill(
            invalid.clone().reshape([b, s, 1, 1]).expand([b, s, k, 3]),
            0.0,
        );
        let centre = finite.clone().mean_over(2); // [B, S, 1, 3]
        let centred = (finite - centre.clone().expand([b, s, k, 3])).reshape([bs, k, 3]);
        let visual = features.rgb_local.clone().detach().swap_dims(1, 2);
        let z_obj = object
            .z_obj
            .clone()
            .reshape([bs, self.feature_width()])
            .detach();
        let (t_off, size) = head_outputs(head, &centred, &visual, &z_obj, augment);
        // An invalid frame's values are NaN, as the reference computes them from its non-finite
        // points (here they were zeroed for the computation).
        let nan_rows =
            |x: Tensor<2>| x.mask_fill(invalid.clone().reshape([bs, 1]).expand([bs, 3]), f32::NAN);
        let (head_translation, head_size) = (nan_rows(t_off.clone()), nan_rows(size.clone()));
        let t = t_off + centre.reshape([bs, 3]);
        let (mut translation, mut size) = (t.reshape([b, s, 3]), size.reshape([b, s, 3]));
        if !training {
            let nan = invalid.clone().reshape([b, s, 1]).expand([b, s, 3]);
            translation = translation.mask_fill(nan.clone(), f32::NAN);
            size = size.mask_fill(nan, f32::NAN);
        }
        let derived_scale = self.derived_scale(&translation, &size, object, &valid, training);
        Some(AbsoluteScale {
            sensor_points,
            centred: centred.mask_fill(invalid.reshape([bs, 1, 1]).expand([bs, k, 3]), f32::NAN),
            visual,
            z_obj,
            head_translation,
            head_size,
            translation,
            size,
            valid,
            derived_scale,
        })
    }

    /// The metric scale of the normalised prediction `[B, S]` from the absolute head's
    /// translation and size (frame 0's with multi-view aggregation); at evaluation the mean
    /// over the sample's valid frames with a finite scale, broadcast to its frames, 1 where
    /// there is none.
    fn derived_scale(
        &self,
        translation: &Tensor<3>,
        size: &Tensor<3>,
        object: &ObjectPrediction,
        valid: &Tensor<2, Bool>,
        training: bool,
    ) -> Tensor<2> {
        let [b, s, _] = translation.dims();
        let multi_view = self.pose_head.multi_view() && s > 1;
        let pick = |x: Tensor<3>| if multi_view { x.narrow(1, 0, 1) } else { x };
        let derived = scale_from_absolute(
            pick(translation.clone()),
            pick(size.clone()),
            pick(object.pose.translation.clone()),
            pick(object.pose.size.clone()),
        );
        let derived = if multi_view {
            derived.expand([b, s])
        } else {
            derived
        };
        if training {
            return derived;
        }
        let usable = valid.clone().bool_and(derived.clone().is_finite());
        let weight = usable.clone().float();
        let sum = derived.mask_fill(usable.bool_not(), 0.0).sum_over(1);
        let count = weight.sum_over(1);
        let mean = (sum / count.clone().clamp_min(1.0)).mask_fill(count.equal_elem(0.0), 1.0);
        mean.expand([b, s])
    }

    /// The relative-scale head, when the model has it: per-frame `log ŝ` from the global and
    /// in-mask visual descriptors, the crop metadata and `z_obj`.
    pub(super) fn relative_scale(
        &self,
        input: &OptPoseInput,
        geometry: &VggtOutput,
        features: &PointFeatures,
        object: &ObjectPrediction,
    ) -> Option<RelativeScale> {
        let head = self.rel_scale_head.as_ref()?;
        let [b, s, c, _, _] = features.visual_feats.dims();
        let visual = features.visual_feats.clone().detach();
        let visual_global = visual.clone().mean_over(4).mean_over(3).reshape([b, s, c]);
        let visual_roi = match &input.masks {
            Some(masks) => masked_average_pool(visual, masks.clone()),
            None => visual_global.clone(),
        };
        let metadata = rel_scale_metadata(
            input.crop_boxes.clone(),
            input.masks.clone(),
            geometry.pose_enc_projection.clone(),
            b,
            s,
        );
        let z_obj = object.z_obj.clone().detach();
        let (log_scale, confidence) = head.forward(
            z_obj.clone(),
            visual_global.clone(),
            visual_roi.clone(),
            metadata.clone(),
        );
        Some(RelativeScale {
            z_obj,
            visual_global,
            visual_roi,
            metadata,
            log_scale,
            confidence,
        })
    }
}

/// The head's translation offset and size `[N, 3]` on centred points `[N, K, 3]`; with
/// `augment` (training) on points under the reference's random pose perturbation, its outputs
/// mapped back (`t ← δs·t·δRᵀ + δt`, `size ← δs·size`).
fn head_outputs(
    head: &AbsoluteScaleHead,
    centred: &Tensor<3>,
    visual: &Tensor<3>,
    z_obj: &Tensor<2>,
    augment: Option<&mut ChaCha8Rng>,
) -> (Tensor<2>, Tensor<2>) {
    let Some(rng) = augment else {
        return head.forward(centred.clone(), visual.clone(), z_obj.clone());
    };
    let [bs, k, _] = centred.dims();
    let a = Augmentation::draw(bs, 1, true, rng, &centred.device());
    let perturbed = a
        .apply(centred.clone().reshape([bs, 1, k, 3]))
        .reshape([bs, k, 3]);
    let (t, size) = head.forward(perturbed, visual.clone(), z_obj.clone());
    let sc = a.scale.clone().reshape([bs, 1]);
    let t = (t.reshape([bs, 1, 3]) * sc.clone().reshape([bs, 1, 1]).expand([bs, 1, 3]))
        .matmul(a.rotation.clone().reshape([bs, 3, 3]).swap_dims(1, 2))
        .reshape([bs, 3])
        + a.translation.clone().reshape([bs, 3]);
    (t, size * sc.expand([bs, 3]))
}

/// Mean of features `[B, S, C, H, W]` inside masks `[B, S, H', W']` (bilinearly resized to the
/// feature size when they differ); the plain mean where a mask is empty.
fn masked_average_pool(features: Tensor<5>, masks: Tensor<4>) -> Tensor<3> {
    let [b, s, c, h, w] = features.dims();
    let [_, _, mh, mw] = masks.dims();
    let mask = if (mh, mw) == (h, w) {
        masks
    } else {
        burn::tensor::module::interpolate(
            masks.reshape([b * s, 1, mh, mw]),
            burn::tensor::ops::InterpolateOptions::new(
                burn::tensor::ops::InterpolateMode::Bilinear,
            )
            .with_align_corners(false)
            .with_output_size([h, w]),
        )
        .reshape([b, s, h, w])
    }
    .clamp(0.0, 1.0)
    .unsqueeze_dim::<5>(2);
    let sum = (features.clone() * mask.clone().expand([b, s, c, h, w]))
        .sum_over(4)
        .sum_over(3)
        .reshape([b, s, c]);
    let count = mask.sum_over(4).sum_over(3).reshape([b, s, 1]);
    let pooled = sum / count.clone().clamp_min(1e-6).expand([b, s, c]);
    let global = features.mean_over(4).mean_over(3).reshape([b, s, c]);
    let has = count.greater_elem(1e-6).expand([b, s, c]);
    global.mask_where(has, pooled)
}

/// `[cx, cy, log w, log h, mask ratio, fov_h, fov_w]` per frame `[B, S, 7]` (zeros where
/// unknown), the reference's `_build_rel_scale_metadata`.
fn rel_scale_metadata(
    crop_boxes: Option<Tensor<3>>,
    masks: Option<Tensor<4>>,
    pose_enc: Tensor<3>,
    b: usize,
    s: usize,
) -> Tensor<3> {
    let device = pose_enc.device();
    let crop = crop_boxes.unwrap_or_else(|| Tensor::zeros([b, s, 4], &device));
    let ratio = match masks {
        Some(m) => m.mean_over(3).mean_over(2).reshape([b, s, 1]),
        None => Tensor::zeros([b, s, 1], &device),
    };
    Tensor::cat(vec![crop, ratio, pose_enc.narrow(2, 7, 2)], 2)
}
