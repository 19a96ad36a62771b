//! The sparse keypoint NOCS loss (reference: `compute_nocs_loss`, `SmoothL1Dis`,
//! `_smooth_l1_per_point`, `_compute_analytical_nocs_gt`, `_generate_symmetry_group_for_nocs`,
//! `_project_nocs_to_invariant_continuous`, `_project_nocs_to_radial`).
//!
//! Per keypoint, smooth-L1 (β 0.1, summed over coordinates) between predicted and ground-truth
//! NOCS; for symmetric objects the minimum over the equivalent ground truths `gt·S_k` (row
//! vectors), comparing only the invariants of continuous axes.

use std::collections::BTreeMap;

use burn::config::Config;
use burn::tensor::{Int, Tensor, TensorData};
use opt_geometry::SymmetryCodes;

use crate::pose::codes_per_row;
use crate::sanitize::check_and_fix_inf_nan;
use crate::util::index_tensor;
use opt_kernels::reduce::Reductions;

/// Settings of [`nocs_loss`] (HouseCat6D: β 0.1, symmetry-aware; the objective weighs it 2.0).
#[derive(Config, Debug)]
pub struct NocsLossConfig {
    /// Smooth-L1 threshold β.
    #[config(default = 0.1)]
    pub smooth_l1_threshold: f64,
    /// Take the minimum over symmetry equivalents when codes are given.
    #[config(default = true)]
    pub symmetry_aware: bool,
}

/// The result of [`nocs_loss`].
#[derive(Debug, Clone)]
pub struct NocsLoss {
    /// Mean over samples (`loss_reg_nocs`), `[1]`. The reference's `loss_conf_nocs` and
    /// `loss_grad_nocs` are constant zeros and are not represented.
    pub reg: Tensor<1>,
    /// Per sample (`B·S`, row `b·S + s`): mean over keypoints.
    pub per_sample: Tensor<1>,
}

/// Per-coordinate smooth L1 summed over the last dimension: `|d| > β → |d| − β/2`, else
/// `d²/(2β)` (strict `>`). `[..., C]` → `[...]` with the last dimension kept (size 1).
fn smooth_l1_sum<const D: usize>(a: Tensor<D>, b: Tensor<D>, beta: f64) -> Tensor<D> {
    let diff = (a - b).abs();
    let higher = diff.clone() - beta / 2.0;
    let less = diff.clone().square() / (2.0 * beta);
    less.mask_where(diff.greater_elem(beta), higher)
        .sum_over(D - 1)
}

/// `sqrt(Σ_{axes} p² + 1e-8)` over the chosen coordinates of `[..., 3]` (last dim kept).
fn radius<const D: usize>(p: &Tensor<D>, axes: &[usize]) -> Tensor<D> {
    let mut sum: Option<Tensor<D>> = None;
    for &a in axes {
        let sq = p.clone().narrow(D - 1, a, 1).square();
        sum = Some(match sum {
            None => sq,
            Some(s) => s + sq,
        });
    }
    (sum.expect("at least one axis") + 1e-8).sqrt()
}

/// The coordinates compared for an object with `continuous` axes: `(r⊥, h)` for one axis,
/// `r` for two or more, the point itself otherwise.
fn invariants<const D: usize>(p: Tensor<D>, continuous: &[usize]) -> Tensor<D> {
    match continuous {
        [] => p,
        [axis] => {
            let others: Vec<usize> = (0..3).filter(|a| a != axis).collect();
            Tensor::cat(vec![radius(&p, &others), p.narrow(D - 1, *axis, 1)], D - 1)
        }
        _ => radius(&p, &[0, 1, 2]),
    }
}

/// Symmetry-aware NOCS loss of predicted keypoint NOCS `pred` against `gt` (`[B, S, M, 3]`);
/// `symmetry` per object (`B`) or per frame (`B·S`). The ground truth is sanitised
/// (`check_and_fix_inf_nan`) first, as the reference does in every mode. Without codes (or with
/// `symmetry_aware = false`) it is the plain smooth-L1 mean over all keypoints.
pub fn nocs_loss(
    pred: Tensor<4>,
    gt: Tensor<4>,
    symmetry: Option<&[SymmetryCodes]>,
    config: &NocsLossConfig,
) -> NocsLoss {
    let [b, s, m, _] = pred.dims();
    let rows = b * s;
    let device = pred.device();
    let pred = pred.reshape([rows, m, 3]);
    let gt = check_and_fix_inf_nan(gt.reshape([rows, m, 3]));
    let beta = config.smooth_l1_threshold;
    let codes = match symmetry {
        Some(codes) if config.symmetry_aware => codes_per_row(codes, rows, s),
        _ => {
            let per_point = smooth_l1_sum(pred, gt, beta).reshape([rows, m]);
            let per_sample = per_point.clone().mean_over(1).reshape([rows]);
            return NocsLoss {
                reg: per_point.mean_all(),
                per_sample,
            };
        }
    };
    let mut groups: BTreeMap<SymmetryCodes, Vec<usize>> = BTreeMap::new();
    for (i, c) in codes.iter().enumerate() {
        groups.entry(*c).or_default().push(i);
    }
    let mut order = Vec::with_capacity(rows);
    let mut parts = Vec::new();
    for (code, members) in groups {
        let n = members.len();
        let index = index_tensor(&members, &device);
        let p = pred.clone().select(0, index.clone());
        let g = gt.clone().select(0, index);
        let continuous = code.continuous_axes();
        let p_inv = invariants(p, &continuous);
        let candidates: Vec<Tensor<3>> = code
            .discrete_group_f32()
            .iter()
            .map(|sk| {
                let flat: Vec<f32> = sk.iter().flatten().copied().collect();
                let sk = Tensor::<2>::from_data(TensorData::new(flat, [3, 3]), &device);
                let g_k = g.clone().matmul(sk.unsqueeze_dim::<3>(0).expand([n, 3, 3]));
                smooth_l1_sum(p_inv.clone(), invariants(g_k, &continuous), beta)
            })
            .collect();
        let per_point = Tensor::cat(candidates, 2).min_dim(2).reshape([n, m]);
        parts.push(per_point.mean_over(1).reshape([n]));
        order.extend(members);
    }
    let mut inverse = vec![0usize; rows];
    for (pos, row) in order.iter().enumerate() {
        inverse[*row] = pos;
    }
    let per_sample = Tensor::cat(parts, 0).select(0, index_tensor(&inverse, &device));
    NocsLoss {
        reg: per_sample.clone().mean_all(),
        per_sample,
    }
}

/// Analytical keypoint NOCS ground truth (AG-Pose): `((kpt·avg_scale − t) / (‖size‖₂ + 1e-8))·R`
/// in row-vector form, from keypoints `[B, S, M, 3]` in the normalised frame, `abs_extrinsics`
/// `[B, S, 3, 4]`, `sizes` `[B, S, 3]` and `avg_scale` `[B]`. Not detached: gradients reach the
/// keypoints.
pub fn analytical_nocs_ground_truth(
    keypoints: Tensor<4>,
    abs_extrinsics: Tensor<4>,
    sizes: Tensor<3>,
    avg_scale: Tensor<1>,
) -> Tensor<4> {
    let [b, s, m, _] = keypoints.dims();
    let rotation = abs_extrinsics.clone().narrow(3, 0, 3);
    let translation = abs_extrinsics.narrow(3, 3, 1).reshape([b, s, 1, 3]);
    let norm = sizes.square().sum_over(2).sqrt().reshape([b, s, 1, 1]);
    let metric = keypoints * avg_scale.reshape([b, 1, 1, 1]);
    let centred = (metric - translation.expand([b, s, m, 3])) / (norm + 1e-8);
    centred.matmul(rotation)
}

/// Heat-map keypoint NOCS ground truth: `heat_map.detach() · gather(nocs_map, choose)` with
/// `heat_map` `[B, S, M, K]`, the dense GT NOCS map `[B, S, H, W, 3]` and the sampled pixel
/// indices `choose` `[B, S, K]` (clamped to `[0, H·W − 1]`, as the reference does).
pub fn heatmap_nocs_ground_truth(
    heat_map: Tensor<4>,
    nocs_map: Tensor<5>,
    choose: Tensor<3, Int>,
) -> Tensor<4> {
    let [b, s, m, k] = heat_map.dims();
    let [_, _, h, w, _] = nocs_map.dims();
    let rows = b * s;
    let index = choose
        .reshape([rows, k])
        .clamp(0, (h * w - 1) as i64)
        .unsqueeze_dim::<3>(2)
        .expand([rows, k, 3]);
    let sampled = nocs_map.reshape([rows, h * w, 3]).gather(1, index);
    heat_map
        .detach()
        .reshape([rows, m, k])
        .matmul(sampled)
        .reshape([b, s, m, 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn codes(c: [i64; 3]) -> SymmetryCodes {
        SymmetryCodes::from_codes(c).unwrap()
    }

    fn points(v: Vec<f32>, m: usize, device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(v, [1, 1, m, 3]), device)
    }

    #[test]
    fn smooth_l1_by_hand() {
        let device = Device::flex();
        let pred = points(vec![0.05, 0.0, 0.3], 1, &device);
        let gt = points(vec![0.0, 0.0, 0.0], 1, &device);
        let loss = nocs_loss(pred, gt, None, &NocsLossConfig::new());
        // 0.05²/0.2 + 0 + (0.3 − 0.05) = 0.0125 + 0.25.
        assert!((loss.reg.into_scalar::<f32>() - 0.2625).abs() < 1e-6);
    }

    #[test]
    fn bottle_nocs_rotated_about_its_axis_has_zero_loss() {
        let device = Device::flex();
        let gt = vec![0.1, 0.2, -0.3, -0.25, 0.05, 0.15, 0.3, -0.4, 0.0];
        // Rotate every point by 1.1 rad about y (row vectors: p·Ry).
        let (sn, cs) = 1.1f32.sin_cos();
        let rotated: Vec<f32> = gt
            .chunks(3)
            .flat_map(|p| [p[0] * cs - p[2] * sn, p[1], p[0] * sn + p[2] * cs])
            .collect();
        let pred = points(rotated, 3, &device);
        let gt = points(gt, 3, &device);
        let sym = nocs_loss(
            pred.clone(),
            gt.clone(),
            Some(&[codes([0, 1, 0])]),
            &NocsLossConfig::new(),
        );
        assert!(sym.reg.into_scalar::<f32>() < 1e-6);
        let plain = nocs_loss(pred, gt, Some(&[codes([0, 0, 0])]), &NocsLossConfig::new());
        assert!(plain.reg.into_scalar::<f32>() > 0.01);
    }

    #[test]
    fn two_fold_takes_the_half_turn_equivalent() {
        let device = Device::flex();
        let gt = vec![0.2, 0.1, 0.3];
        // Half turn about y: (x, y, z) → (−x, y, −z).
        let pred = points(vec![-0.2, 0.1, -0.3], 1, &device);
        let loss = nocs_loss(
            pred,
            points(gt, 1, &device),
            Some(&[codes([0, 3, 0])]),
            &NocsLossConfig::new(),
        );
        assert!(loss.reg.into_scalar::<f32>() < 1e-6);
    }

    #[test]
    fn analytical_ground_truth_inverts_the_pose() {
        let device = Device::flex();
        // Identity rotation, t = (0, 0, 1), size (0.3, 0.4, 0) → ‖size‖ = 0.5, avg_scale 2.
        let ext = Tensor::<4>::from_floats(
            [[[
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 1.0],
            ]]],
            &device,
        );
        let sizes = Tensor::<3>::from_floats([[[0.3, 0.4, 0.0]]], &device);
        let kpt = points(vec![0.05, 0.0, 0.5], 1, &device);
        let gt = analytical_nocs_ground_truth(kpt, ext, sizes, Tensor::from_floats([2.0], &device));
        let v = gt.into_data().try_to_vec::<f32>().unwrap();
        // (0.1, 0, 1.0) − (0, 0, 1) = (0.1, 0, 0), / 0.5 = (0.2, 0, 0).
        for (a, b) in v.iter().zip([0.2, 0.0, 0.0]) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }
}
