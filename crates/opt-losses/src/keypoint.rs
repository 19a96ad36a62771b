//! Keypoint regularisers of the object branch (reference: `compute_keypoint_losses`):
//! diversity (keypoints keep apart) and coverage (each keypoint near an observed point).

use burn::config::Config;
use burn::tensor::{Tensor, TensorData};
use opt_kernels::reduce::Reductions;

/// Diversity penalty shape.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum DiversityKind {
    /// `Σ (1 − min(D, thr)/thr) / (M(M−1))` (HouseCat6D config).
    Linear,
    /// `Σ_{i≠j} exp(−D/(thr·scale)) / (M(M−1))`, `scale` from the object sizes.
    Exponential,
}

/// Settings of [`keypoint_losses`] (HouseCat6D: 0.4 × (5 diversity + 2 coverage), thr 0.01,
/// linear, smooth threshold 0.05).
#[derive(Config, Debug)]
pub struct KeypointLossConfig {
    /// Overall weight.
    #[config(default = 0.4)]
    pub keypoint_weight: f64,
    /// Weight of the diversity term.
    #[config(default = 5.0)]
    pub diversity_weight: f64,
    /// Weight of the coverage term.
    #[config(default = 2.0)]
    pub coverage_weight: f64,
    /// Distance below which keypoints repel (m).
    #[config(default = 0.01)]
    pub diversity_threshold: f64,
    /// Penalty shape.
    #[config(default = "DiversityKind::Linear")]
    pub diversity_kind: DiversityKind,
    /// Smooth-L1 threshold of the coverage distance (m).
    #[config(default = 0.05)]
    pub coverage_smooth_threshold: f64,
}

/// The terms of [`keypoint_losses`], each `[1]`.
#[derive(Debug, Clone)]
pub struct KeypointLoss {
    /// `keypoint_weight · (diversity_weight · diversity + coverage_weight · coverage)`.
    pub total: Tensor<1>,
    /// Diversity term.
    pub diversity: Tensor<1>,
    /// Coverage term (the reference's `loss_cd`).
    pub coverage: Tensor<1>,
}

/// Euclidean distances `[N, A, B]` between point sets `[N, A, 3]` and `[N, B, 3]`; entries with
/// `keep = false` are forced to 1 before the square root so they carry a finite (zero) gradient.
fn distances(
    a: Tensor<3>,
    b: Tensor<3>,
    keep: Option<&Tensor<3, burn::tensor::Bool>>,
) -> Tensor<3> {
    let [n, na, _] = a.dims();
    let nb = b.dims()[1];
    let sq = (a.unsqueeze_dim::<4>(2) - b.unsqueeze_dim::<4>(1))
        .square()
        .sum_over(3)
        .reshape([n, na, nb]);
    let sq = match keep {
        Some(keep) => sq.mask_fill(keep.clone().bool_not(), 1.0),
        None => sq,
    };
    // Coincident points (a keypoint on a sampled point once its heat map is sharp) have
    // distance 0: give them torch's zero gradient instead of 0·∞ = NaN.
    let zero = sq.clone().equal_elem(0.0);
    sq.mask_fill(zero.clone(), 1.0).sqrt().mask_fill(zero, 0.0)
}

/// Diversity and coverage of predicted keypoints `[B, S, M, 3]` against the observed points
/// `[B, S, K, 3]`; `sizes` `[B, S, 3]` scale the exponential diversity (read as plain numbers:
/// no gradient flows through them, as in the reference).
pub fn keypoint_losses(
    keypoints: Tensor<4>,
    points: Tensor<4>,
    sizes: Tensor<3>,
    config: &KeypointLossConfig,
) -> KeypointLoss {
    let [b, s, m, _] = keypoints.dims();
    let k = points.dims()[2];
    let device = keypoints.device();
    let kpt = keypoints.reshape([b * s, m, 3]);
    let off_diagonal: Vec<f32> = (0..m * m)
        .map(|i| if i / m == i % m { 0.0 } else { 1.0 })
        .collect();
    let off = Tensor::<3>::from_data(TensorData::new(off_diagonal, [1, m, m]), &device)
        .repeat_dim(0, b * s);
    let keep = off.clone().greater_elem(0.5);
    let d = distances(kpt.clone(), kpt.clone(), Some(&keep));
    let thr = config.diversity_threshold;
    let pairs = (m * (m - 1)) as f64;
    let diversity = match config.diversity_kind {
        DiversityKind::Linear => {
            // Diagonal entries become thr, contributing 1 − thr/thr = 0.
            let clamped = d.mask_fill(keep.bool_not(), thr).clamp_max(thr);
            ((clamped / thr).neg() + 1.0)
                .sum_over(2)
                .sum_over(1)
                .reshape([b * s])
                / pairs
        }
        DiversityKind::Exponential => {
            let sz = sizes
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("float sizes");
            let factors: Vec<f64> = sz
                .chunks(3)
                .map(|c| ((c.iter().sum::<f32>() / 3.0) as f64 / 0.2).clamp(0.5, 5.0))
                .collect();
            let scale = factors.iter().sum::<f64>() / factors.len().max(1) as f64;
            ((d / (-thr * scale)).exp() * off)
                .sum_over(2)
                .sum_over(1)
                .reshape([b * s])
                / pairs
        }
    }
    .mean_all();
    let near = distances(points.reshape([b * s, k, 3]), kpt, None)
        .min_dim(1)
        .reshape([b * s, m]);
    let t = config.coverage_smooth_threshold;
    let small = near.clone().lower_elem(t);
    let coverage = near
        .clone()
        .square()
        .mul_scalar(0.5 / t)
        .mask_where(small.bool_not(), near - t / 2.0)
        .mean_all();
    let total = (diversity.clone() * config.diversity_weight
        + coverage.clone() * config.coverage_weight)
        * config.keypoint_weight;
    KeypointLoss {
        total,
        diversity,
        coverage,
    }
}
