//! The absolute-scale loss of the RGB-D head (reference: `compute_absolute_scale_loss`).

use burn::config::Config;
use burn::tensor::Tensor;

use crate::sanitize::check_and_fix_inf_nan;
use opt_kernels::reduce::Reductions;

/// Elementwise regression penalty.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum RegressionKind {
    /// Mean absolute error (`F.l1_loss`), the reference configuration.
    L1,
    /// Mean squared error (`F.mse_loss`).
    L2,
}

/// Weights of [`absolute_scale_loss`] (HouseCat6D config: L1, 1.0, 1.0).
#[derive(Config, Debug)]
pub struct AbsoluteScaleLossConfig {
    /// Weight of the translation term.
    #[config(default = 1.0)]
    pub t_weight: f64,
    /// Weight of the size term.
    #[config(default = 1.0)]
    pub s_weight: f64,
    /// Penalty.
    #[config(default = "RegressionKind::L1")]
    pub kind: RegressionKind,
}

/// The terms of [`absolute_scale_loss`], each a `[1]` tensor.
#[derive(Debug, Clone)]
pub struct AbsoluteScaleLoss {
    /// `t_weight · translation + s_weight · size`, guarded.
    pub total: Tensor<1>,
    /// Mean penalty on the metric translation (metres).
    pub translation: Tensor<1>,
    /// Mean penalty on the metric per-axis size (metres).
    pub size: Tensor<1>,
}

fn penalty<const D: usize>(pred: Tensor<D>, target: Tensor<D>, kind: RegressionKind) -> Tensor<1> {
    let diff = pred - target;
    match kind {
        RegressionKind::L1 => diff.abs().mean_all(),
        RegressionKind::L2 => diff.square().mean_all(),
    }
}

/// Metric translation and size from sensor depth against ground truth.
///
/// - `pred_translation`, `pred_size`: `[B, S, 3]` (metres);
/// - `gt_pose`: `[B, S, 4, 4]` or `[B, S, 3, 4]` object-to-camera poses, whose last column is the
///   metric translation;
/// - `gt_size`: `[B, S, 3]` metric sizes.
///
/// Each term is a mean over all elements, guarded by [`check_and_fix_inf_nan`], as is the total.
pub fn absolute_scale_loss(
    pred_translation: Tensor<3>,
    pred_size: Tensor<3>,
    gt_pose: Tensor<4>,
    gt_size: Tensor<3>,
    config: &AbsoluteScaleLossConfig,
) -> AbsoluteScaleLoss {
    let [b, s, _, _] = gt_pose.dims();
    let gt_translation = gt_pose.narrow(2, 0, 3).narrow(3, 3, 1).reshape([b, s, 3]);
    let translation = check_and_fix_inf_nan(penalty(pred_translation, gt_translation, config.kind));
    let size = check_and_fix_inf_nan(penalty(pred_size, gt_size, config.kind));
    let total = check_and_fix_inf_nan(
        translation.clone() * config.t_weight + size.clone() * config.s_weight,
    );
    AbsoluteScaleLoss {
        total,
        translation,
        size,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    #[test]
    fn hand_computed_l1_and_l2() {
        let device = Device::flex();
        let mut pose = vec![0.0f32; 16];
        pose[3] = 1.0; // t = (1, 2, 3)
        pose[7] = 2.0;
        pose[11] = 3.0;
        pose[15] = 1.0;
        let gt_pose = Tensor::<4>::from_data(TensorData::new(pose, [1, 1, 4, 4]), &device);
        let pred_t =
            Tensor::<3>::from_data(TensorData::new(vec![1.5f32, 2.0, 2.0], [1, 1, 3]), &device);
        let pred_s =
            Tensor::<3>::from_data(TensorData::new(vec![0.1f32, 0.2, 0.3], [1, 1, 3]), &device);
        let gt_s =
            Tensor::<3>::from_data(TensorData::new(vec![0.1f32, 0.2, 0.6], [1, 1, 3]), &device);
        let get = |t: Tensor<1>| t.into_scalar::<f32>();
        let l1 = absolute_scale_loss(
            pred_t.clone(),
            pred_s.clone(),
            gt_pose.clone(),
            gt_s.clone(),
            &AbsoluteScaleLossConfig::new(),
        );
        assert!((get(l1.translation) - 0.5).abs() < 1e-6); // (0.5 + 0 + 1) / 3
        assert!((get(l1.size) - 0.1).abs() < 1e-6);
        assert!((get(l1.total) - 0.6).abs() < 1e-6);
        let config = AbsoluteScaleLossConfig::new()
            .with_kind(RegressionKind::L2)
            .with_s_weight(2.0);
        let l2 = absolute_scale_loss(pred_t, pred_s, gt_pose, gt_s, &config);
        assert!((get(l2.translation) - 1.25 / 3.0).abs() < 1e-6);
        assert!((get(l2.total) - (1.25 / 3.0 + 2.0 * 0.03)).abs() < 1e-6);
    }
}
