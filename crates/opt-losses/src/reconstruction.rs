//! The reconstruction loss of the keypoint reconstructor (reference:
//! `compute_reconstruction_loss` with `ChamferDis`).

use burn::config::Config;
use burn::tensor::Tensor;

use crate::sanitize::check_and_fix_inf_nan;
use crate::util::norm_last;
use opt_kernels::reduce::Reductions;

/// Weights of [`reconstruction_loss`] (HouseCat6D: 10.0 and 1.0).
#[derive(Config, Debug)]
pub struct ReconstructionLossConfig {
    /// Weight of the Chamfer term.
    #[config(default = 10.0)]
    pub weight: f64,
    /// Weight of the offset-norm term.
    #[config(default = 1.0)]
    pub delta_weight: f64,
}

/// The terms of [`reconstruction_loss`], each a `[1]` tensor.
#[derive(Debug, Clone)]
pub struct ReconstructionLoss {
    /// `weight · chamfer + delta_weight · delta`.
    pub total: Tensor<1>,
    /// Chamfer distance between the observed points and the reconstruction.
    pub chamfer: Tensor<1>,
    /// Mean Euclidean norm of the per-point offsets.
    pub delta: Tensor<1>,
}

/// Symmetric Chamfer distance with plain (not squared) Euclidean distances, as the reference's
/// `ChamferDis`: `mean_N(½·mean_K min_P ‖aₖ − bₚ‖ + ½·mean_P min_K ‖aₖ − bₚ‖)`.
/// `a`: `[N, K, 3]`, `b`: `[N, P, 3]`. Computed from explicit differences (exact, `[N, K, P, 3]`
/// memory).
pub fn chamfer_distance(a: Tensor<3>, b: Tensor<3>) -> Tensor<1> {
    let [n, k, _] = a.dims();
    let p = b.dims()[1];
    let diff = a.unsqueeze_dim::<4>(2) - b.unsqueeze_dim::<4>(1); // [N, K, P, 3]
    let d = norm_last(diff).reshape([n, k, p]);
    let a_to_b = d.clone().min_dim(2).reshape([n, k]).mean_over(1);
    let b_to_a = d.min_dim(1).reshape([n, p]).mean_over(1);
    ((a_to_b + b_to_a) * 0.5).mean_all()
}

/// Reconstruction loss (each term guarded by `check_and_fix_inf_nan`): `recon_model` `[B, S, 3, P]` (channel-first, as the head emits it),
/// `recon_delta` `[B, S, P, 3]` and the observed points `[B, S, K, 3]` (the point-map points
/// the reference takes, `pts_3d_pm`).
pub fn reconstruction_loss(
    recon_model: Tensor<4>,
    recon_delta: Tensor<4>,
    points: Tensor<4>,
    config: &ReconstructionLossConfig,
) -> ReconstructionLoss {
    let [b, s, _, p] = recon_model.dims();
    let k = points.dims()[2];
    let recon = recon_model.swap_dims(2, 3).reshape([b * s, p, 3]);
    let chamfer = check_and_fix_inf_nan(chamfer_distance(points.reshape([b * s, k, 3]), recon));
    let delta = check_and_fix_inf_nan(norm_last(recon_delta).mean_all());
    let total = chamfer.clone() * config.weight + delta.clone() * config.delta_weight;
    ReconstructionLoss {
        total,
        chamfer,
        delta,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn chamfer_by_hand() {
        let device = Device::flex();
        // a = {(0,0,0), (2,0,0)}, b = {(0,0,1)}: a→b mins 1 and √5; b→a min 1.
        let a = Tensor::<3>::from_floats([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]], &device);
        let b = Tensor::<3>::from_floats([[[0.0, 0.0, 1.0]]], &device);
        let got = chamfer_distance(a.clone(), b).into_scalar::<f32>();
        let expected = 0.5 * (1.0 + 5f32.sqrt()) / 2.0 + 0.5 * 1.0;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
        assert!(chamfer_distance(a.clone(), a).into_scalar::<f32>().abs() < 1e-6);
    }
}
