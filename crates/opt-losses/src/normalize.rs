//! VGGT's ground-truth normalisation (reference: `normalize_camera_extrinsics_and_points_batch`):
//! every camera and point expressed relative to the first camera, then optionally divided by
//! the mean distance of the valid points.

use burn::tensor::{Bool, Tensor};
use opt_kernels::reduce::Reductions;

/// Normalised ground truth of [`normalize_vggt_ground_truth`].
#[derive(Debug, Clone)]
pub struct NormalizedGroundTruth {
    /// Extrinsics relative to camera 0, `[B, S, 3, 4]` (camera 0 becomes `[I | 0]`).
    pub extrinsics: Tensor<4>,
    /// Camera-frame points `[B, S, H, W, 3]` (divided by the scale).
    pub cam_points: Tensor<5>,
    /// Points in camera 0's frame `[B, S, H, W, 3]` (divided by the scale).
    pub world_points: Tensor<5>,
    /// Depths `[B, S, H, W]` (divided by the scale).
    pub depths: Tensor<4>,
    /// The per-sample scale `[B]` (ones when not scaling).
    pub scale: Tensor<1>,
}

fn zero_non_finite<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let bad = x.clone().is_nan().bool_or(x.clone().is_inf());
    x.mask_fill(bad, 0.0)
}

/// Expresses a batch of ground-truth cameras and points relative to each sample's first camera:
/// `E'ᵢ = Eᵢ · E₀⁻¹`, world points mapped by `E₀`. With `scale_by_points`, the translations,
/// points and depths are divided by `clamp(Σ‖p‖·mask / (Σ mask + 1e-3), 1e-6, 1e6)` over all
/// frames of the sample, and NaN/∞ become 0 (the reference's `check_and_fix_inf_nan` without a
/// clamp); without it, camera points and depths are returned unchanged.
///
/// `extrinsics` `[B, S, 3, 4]` (camera-from-world), `cam_points` and `world_points`
/// `[B, S, H, W, 3]`, `depths` `[B, S, H, W]`, `point_masks` `[B, S, H, W]`.
pub fn normalize_vggt_ground_truth(
    extrinsics: Tensor<4>,
    cam_points: Tensor<5>,
    world_points: Tensor<5>,
    depths: Tensor<4>,
    point_masks: Tensor<4, Bool>,
    scale_by_points: bool,
) -> NormalizedGroundTruth {
    let [b, s, _, _] = extrinsics.dims();
    let [_, _, h, w, _] = world_points.dims();
    let rotation = extrinsics.clone().narrow(3, 0, 3);
    let translation = extrinsics.narrow(3, 3, 1);
    let r0_t = rotation.clone().narrow(1, 0, 1).swap_dims(2, 3); // [B, 1, 3, 3]
    let t0 = translation.clone().narrow(1, 0, 1); // [B, 1, 3, 1]
    let new_rotation = rotation.matmul(r0_t.clone().expand([b, s, 3, 3]));
    let new_translation =
        translation - new_rotation.clone().matmul(t0.clone().expand([b, s, 3, 1]));
    let flat = world_points.reshape([b, s * h * w, 3]);
    let r0_t3 = r0_t.reshape([b, 3, 3]);
    let world = (flat.matmul(r0_t3) + t0.reshape([b, 1, 3])).reshape([b, s, h, w, 3]);
    let device = depths.device();
    if !scale_by_points {
        return NormalizedGroundTruth {
            extrinsics: Tensor::cat(vec![new_rotation, new_translation], 3),
            cam_points,
            world_points: world,
            depths,
            scale: Tensor::ones([b], &device),
        };
    }
    let mask = point_masks.float();
    let norms = world
        .clone()
        .square()
        .sum_over(4)
        .sqrt()
        .reshape([b, s, h, w]);
    let total = (norms * mask.clone())
        .reshape([b, s * h * w])
        .sum_over(1)
        .reshape([b]);
    let count = mask.reshape([b, s * h * w]).sum_over(1).reshape([b]);
    let scale = (total / (count + 1e-3)).clamp(1e-6, 1e6);
    let per_point = || scale.clone().reshape([b, 1, 1, 1, 1]);
    let new_translation = new_translation / scale.clone().reshape([b, 1, 1, 1]);
    NormalizedGroundTruth {
        extrinsics: zero_non_finite(Tensor::cat(vec![new_rotation, new_translation], 3)),
        cam_points: zero_non_finite(cam_points / per_point()),
        world_points: zero_non_finite(world / per_point()),
        depths: zero_non_finite(depths / scale.clone().reshape([b, 1, 1, 1])),
        scale,
    }
}
