//! The relative log-scale loss of the RGB-only scale head (reference: `compute_rel_scale_loss`).
//!
//! Per frame, smooth-L1 (β 0.1) in log space between the predicted `log ŝ` and `log s*` of the
//! sample's normalisation scale; frames with a non-finite prediction are excluded; mean over the
//! frames of each sequence, then over sequences. With β → 0 this is `|log ŝ − log s*|`.

use burn::config::Config;
use burn::tensor::Tensor;

use crate::sanitize::check_and_fix_inf_nan;
use opt_kernels::reduce::Reductions;

/// Settings of [`relative_scale_loss`] (reference defaults; the objective weighs it 1.0).
#[derive(Config, Debug)]
pub struct RelativeScaleLossConfig {
    /// Smooth-L1 threshold in log space (0.1 ≈ 10 % scale error); 0 gives plain L1.
    #[config(default = 0.1)]
    pub smooth_l1_beta: f64,
    /// Floor of the ground-truth scale before the logarithm.
    #[config(default = 1e-8)]
    pub eps: f64,
}

/// `log_scale_per_frame` `[B, S]` (predicted `log ŝ`) against the ground-truth scale `avg_scale`
/// `[B]`; `[1]`, sanitised. When no prediction is finite the loss is a constant 0.
pub fn relative_scale_loss(
    log_scale_per_frame: Tensor<2>,
    avg_scale: Tensor<1>,
    config: &RelativeScaleLossConfig,
) -> Tensor<1> {
    let [b, s] = log_scale_per_frame.dims();
    let device = log_scale_per_frame.device();
    let target = check_and_fix_inf_nan(
        avg_scale
            .clamp_min(config.eps)
            .log()
            .reshape([b, 1])
            .expand([b, s]),
    );
    let invalid = log_scale_per_frame
        .clone()
        .is_nan()
        .bool_or(log_scale_per_frame.clone().is_inf());
    let valid = invalid.clone().bool_not().float();
    let valid_any = valid.clone().sum().into_scalar::<f32>() > 0.0;
    if !valid_any {
        return Tensor::zeros([1], &device);
    }
    let prediction = log_scale_per_frame.mask_where(invalid, target.clone());
    let diff = (prediction - target).abs();
    let beta = config.smooth_l1_beta;
    let per_frame = if beta > 0.0 {
        let quadratic = diff.clone().square() * (0.5 / beta);
        let linear = diff.clone() - 0.5 * beta;
        linear.mask_where(diff.lower_elem(beta), quadratic)
    } else {
        diff
    } * valid.clone();
    let counts = valid.sum_over(1).clamp_min(1.0);
    let per_sequence = per_frame.sum_over(1) / counts;
    check_and_fix_inf_nan(per_sequence.mean_all())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn by_hand_with_an_invalid_frame() {
        let device = Device::flex();
        let scale = Tensor::<1>::from_floats([1.0, std::f32::consts::E], &device);
        // Sequence 0: errors 0.05 (quadratic: 0.5·0.05²/0.1 = 0.0125) and 0.5 (linear: 0.45).
        // Sequence 1: target 1; one frame at 1.0 (0), one NaN (excluded).
        let pred = Tensor::<2>::from_floats([[0.05, -0.5], [1.0, f32::NAN]], &device);
        let loss =
            relative_scale_loss(pred, scale, &RelativeScaleLossConfig::new()).into_scalar::<f32>();
        let expected = ((0.0125 + 0.45) / 2.0 + 0.0) / 2.0;
        assert!((loss - expected).abs() < 1e-6, "{loss} vs {expected}");
    }

    #[test]
    fn plain_l1_and_all_invalid() {
        let device = Device::flex();
        let scale = Tensor::<1>::from_floats([2.0], &device);
        let pred = Tensor::<2>::from_floats([[2f32.ln() + 0.3]], &device);
        let l1 = relative_scale_loss(
            pred,
            scale.clone(),
            &RelativeScaleLossConfig::new().with_smooth_l1_beta(0.0),
        );
        assert!((l1.into_scalar::<f32>() - 0.3).abs() < 1e-6);
        let nan = Tensor::<2>::from_floats([[f32::NAN]], &device);
        let zero = relative_scale_loss(nan, scale, &RelativeScaleLossConfig::new());
        assert_eq!(zero.into_scalar::<f32>(), 0.0);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let device = Device::flex().autodiff();
        let scale = Tensor::<1>::from_floats([1.5, 0.7], &device);
        let base = [[0.2f32, 0.45], [-0.3, -0.37]];
        let pred = Tensor::<2>::from_floats(base, &device).require_grad();
        let loss =
            relative_scale_loss(pred.clone(), scale.clone(), &RelativeScaleLossConfig::new());
        let grads = loss.backward();
        let g = pred
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let h = 1e-3f32;
        for k in 0..4 {
            let eval = |delta: f32| {
                let mut v = base;
                v[k / 2][k % 2] += delta;
                relative_scale_loss(
                    Tensor::<2>::from_floats(v, &device),
                    scale.clone(),
                    &RelativeScaleLossConfig::new(),
                )
                .into_scalar::<f32>()
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            assert!((fd - g[k]).abs() < 1e-3, "entry {k}: {fd} vs {}", g[k]);
        }
    }
}
