//! VGGT's camera loss (reference: `compute_camera_loss` + `camera_loss_single`).

use burn::config::Config;
use burn::tensor::{Bool, Int, Tensor, TensorData};
use opt_geometry::ImageSize;
use opt_geometry::batched::pose_encoding_from_cameras;

use crate::absolute_scale::RegressionKind;
use crate::sanitize::check_and_fix_inf_nan;
use opt_kernels::reduce::Reductions;

/// Weights of [`camera_loss`] (VGGT defaults; the HouseCat6D config scales the result by 5.0
/// in the combined objective).
#[derive(Config, Debug)]
pub struct CameraLossConfig {
    /// Stage weight base: stage `i` of `n` weighs `gamma^(n−1−i)`.
    #[config(default = 0.6)]
    pub gamma: f64,
    /// Weight of the translation term.
    #[config(default = 1.0)]
    pub weight_trans: f64,
    /// Weight of the quaternion term.
    #[config(default = 1.0)]
    pub weight_rot: f64,
    /// Weight of the field-of-view term.
    #[config(default = 0.5)]
    pub weight_focal: f64,
    /// L1 per component, or L2 norm per component group.
    #[config(default = "RegressionKind::L1")]
    pub kind: RegressionKind,
}

/// The terms of [`camera_loss`], each a `[1]` tensor.
#[derive(Debug, Clone)]
pub struct CameraLoss {
    /// `weight_trans·T + weight_rot·R + weight_focal·FL`.
    pub total: Tensor<1>,
    /// Translation term (stage-weighted, divided by the number of stages).
    pub translation: Tensor<1>,
    /// Quaternion term.
    pub rotation: Tensor<1>,
    /// Field-of-view term.
    pub focal: Tensor<1>,
}

/// Frames with enough valid points, as the reference decides it: batch element `b` counts when
/// its **first** frame has more than 100 valid pixels (`point_masks[:, 0].sum() > 100`), and then
/// all its frames count. `point_masks`: `[B, S, H, W]`.
pub fn valid_camera_batches(point_masks: Tensor<4, Bool>) -> Vec<bool> {
    let [b, _, h, w] = point_masks.dims();
    let first: Tensor<4, Int> = point_masks.narrow(1, 0, 1).int();
    let counts = first
        .reshape([b, h * w])
        .sum_dim(1)
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .expect("integer counts");
    counts.iter().map(|c| *c > 100).collect()
}

fn stage_terms(pred: Tensor<3>, gt: Tensor<3>, kind: RegressionKind) -> [Tensor<1>; 3] {
    let part = |t: &Tensor<3>, start: usize, len: usize| t.clone().narrow(2, start, len);
    let diff = |start: usize, len: usize| -> Tensor<3> {
        let d = part(&pred, start, len) - part(&gt, start, len);
        match kind {
            RegressionKind::L1 => d.abs(),
            RegressionKind::L2 => d.square().sum_over(2).sqrt(),
        }
    };
    let t = check_and_fix_inf_nan(diff(0, 3))
        .clamp_max(100.0)
        .mean_all();
    let r = check_and_fix_inf_nan(diff(3, 4)).mean_all();
    let f = check_and_fix_inf_nan(diff(7, 2)).mean_all();
    [t, r, f]
}

/// Camera loss over the camera head's refinement stages.
///
/// - `stages`: predicted encodings `[B, S, 9]` of every iteration, first to last;
/// - `valid`: per batch element, from [`valid_camera_batches`];
/// - `gt_extrinsics` `[B, S, 3, 4]`, `gt_intrinsics` `[B, S, 3, 3]`, encoded for `image` as VGGT does.
///
/// Each term is `Σᵢ gamma^(n−1−i)·termᵢ / n` (divided by the stage count, not the weight sum);
/// with no valid element every term is zero but still connected to the predictions.
pub fn camera_loss(
    stages: &[Tensor<3>],
    valid: &[bool],
    gt_extrinsics: Tensor<4>,
    gt_intrinsics: Tensor<4>,
    image: ImageSize,
    config: &CameraLossConfig,
) -> CameraLoss {
    assert!(
        !stages.is_empty(),
        "the camera loss needs at least one stage"
    );
    let n = stages.len();
    let gt = pose_encoding_from_cameras(gt_extrinsics, gt_intrinsics, image);
    let device = gt.device();
    let keep: Vec<i64> = valid
        .iter()
        .enumerate()
        .filter(|(_, v)| **v)
        .map(|(i, _)| i as i64)
        .collect();
    let index = (!keep.is_empty())
        .then(|| Tensor::<1, Int>::from_data(TensorData::new(keep.clone(), [keep.len()]), &device));
    let mut sums: Option<[Tensor<1>; 3]> = None;
    for (i, pred) in stages.iter().enumerate() {
        let weight = config.gamma.powi((n - 1 - i) as i32);
        let terms = match &index {
            Some(index) => stage_terms(
                pred.clone().select(0, index.clone()),
                gt.clone().select(0, index.clone()),
                config.kind,
            ),
            None => {
                let zero = (pred.clone() * 0.0).mean_all();
                [zero.clone(), zero.clone(), zero]
            }
        };
        let weighted = terms.map(|t| t * weight);
        sums = Some(match sums {
            None => weighted,
            Some([a, b, c]) => {
                let [x, y, z] = weighted;
                [a + x, b + y, c + z]
            }
        });
    }
    let [t, r, f] = sums.expect("at least one stage").map(|s| s / n as f64);
    let total = t.clone() * config.weight_trans
        + r.clone() * config.weight_rot
        + f.clone() * config.weight_focal;
    CameraLoss {
        total,
        translation: t,
        rotation: r,
        focal: f,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn identity_cameras(device: &Device) -> (Tensor<4>, Tensor<4>) {
        let ext = Tensor::<4>::from_data(
            TensorData::new(
                vec![
                    1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
                [1, 1, 3, 4],
            ),
            device,
        );
        let intr = Tensor::<4>::from_data(
            TensorData::new(
                vec![10.0f32, 0.0, 5.0, 0.0, 10.0, 5.0, 0.0, 0.0, 1.0],
                [1, 1, 3, 3],
            ),
            device,
        );
        (ext, intr)
    }

    #[test]
    fn stages_are_weighted_and_divided_by_their_count() {
        let device = Device::flex();
        let (ext, intr) = identity_cameras(&device);
        let image = ImageSize::new(10, 10);
        let gt = pose_encoding_from_cameras(ext.clone(), intr.clone(), image);
        // Stage 0 is off by 1 in every translation component, stage 1 is exact.
        let off = gt.clone()
            + Tensor::<3>::from_data(
                TensorData::new(
                    vec![1.0f32, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                    [1, 1, 9],
                ),
                &device,
            );
        let loss = camera_loss(
            &[off, gt],
            &[true],
            ext,
            intr,
            image,
            &CameraLossConfig::new(),
        );
        // T = (0.6 · 1 + 1 · 0) / 2 = 0.3; R = FL = 0.
        assert!((loss.translation.into_scalar::<f32>() - 0.3).abs() < 1e-6);
        assert!(loss.rotation.into_scalar::<f32>().abs() < 1e-6);
        assert!((loss.total.into_scalar::<f32>() - 0.3).abs() < 1e-6);
    }

    #[test]
    fn no_valid_element_gives_zero() {
        let device = Device::flex();
        let (ext, intr) = identity_cameras(&device);
        let pred = Tensor::<3>::ones([1, 1, 9], &device);
        let loss = camera_loss(
            &[pred],
            &[false],
            ext,
            intr,
            ImageSize::new(10, 10),
            &CameraLossConfig::new(),
        );
        assert_eq!(loss.total.into_scalar::<f32>(), 0.0);
        let masks = Tensor::<4, Bool>::from_bool(
            TensorData::new(vec![true; 2 * 101], [2, 1, 1, 101]),
            &device,
        );
        assert_eq!(valid_camera_batches(masks), vec![true, true]);
        let masks =
            Tensor::<4, Bool>::from_bool(TensorData::new(vec![true; 100], [1, 1, 10, 10]), &device);
        assert_eq!(
            valid_camera_batches(masks),
            vec![false],
            "exactly 100 pixels is not enough (strict >)"
        );
    }
}
