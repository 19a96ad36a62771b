//! The absolute object-pose loss (reference: `compute_pose_loss`,
//! `symmetry_aware_rotation_loss`, `_continuous_axis_max_trace`, `_trace_to_distance`,
//! `_geodesic_rotation_loss`).
//!
//! Rotation: `min_k d(R_pred, R_gt·S_k)` over the discrete symmetry group (a soft-min with
//! temperature τ, or the hard min for τ = 0), with the maximum over a continuous axis taken
//! analytically; translation and size: mean L2 after rescaling the predictions by the
//! normalisation scale.

use std::collections::BTreeMap;

use burn::config::Config;
use burn::tensor::{Device, Tensor, TensorData};
use opt_geometry::SymmetryCodes;

use crate::sanitize::check_and_fix_inf_nan;
use crate::util::{index_tensor, logsumexp_rows, norm_last};
use opt_kernels::reduce::Reductions;

/// How a rotation difference becomes a distance.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum RotationDistance {
    /// `acos(clamp((tr − 1)/2, −1 + 1e-7, 1 − 1e-7))`, radians.
    Geodesic,
    /// `‖R_pred − R_gt‖_F = sqrt(max(6 − 2·tr, 1e-12))` (directly `‖·‖_F` without symmetry).
    Frobenius,
}

/// Settings of [`pose_loss`]: the HouseCat6D config (Frobenius, weights R 1 / t 0.3 / s 0.3,
/// multi-view aggregation on; τ left at the reference's 0.05).
#[derive(Config, Debug)]
pub struct PoseLossConfig {
    /// Weight of the rotation term.
    #[config(default = 1.0)]
    pub rotation_weight: f64,
    /// Weight of the translation term.
    #[config(default = 0.3)]
    pub translation_weight: f64,
    /// Weight of the size term.
    #[config(default = 0.3)]
    pub size_weight: f64,
    /// Rotation distance.
    #[config(default = "RotationDistance::Frobenius")]
    pub rotation_distance: RotationDistance,
    /// Soft-min temperature over the symmetry candidates; 0 takes the hard minimum.
    #[config(default = 0.05)]
    pub soft_min_temperature: f64,
    /// The prediction is one pooled pose (canonical → frame 0): supervise frame 0 only.
    #[config(default = true)]
    pub multi_view_aggregation: bool,
}

/// The terms of [`pose_loss`], each `[1]` and each passed through `check_and_fix_inf_nan`.
#[derive(Debug, Clone)]
pub struct PoseLoss {
    /// `w_R·R + w_t·t + w_s·s` (`loss_abs_pose`).
    pub total: Tensor<1>,
    /// Rotation term (`loss_pose_R`).
    pub rotation: Tensor<1>,
    /// Translation term (`loss_pose_t`).
    pub translation: Tensor<1>,
    /// Size term (`loss_pose_s`).
    pub size: Tensor<1>,
}

/// Symmetry codes of `rows` samples from per-object (`len = rows / per_object`) or per-sample
/// (`len = rows`) codes.
///
/// # Panics
/// If the length is neither.
pub fn codes_per_row(
    codes: &[SymmetryCodes],
    rows: usize,
    per_object: usize,
) -> Vec<SymmetryCodes> {
    if codes.len() == rows {
        codes.to_vec()
    } else if codes.len() * per_object == rows {
        codes
            .iter()
            .flat_map(|c| std::iter::repeat_n(*c, per_object))
            .collect()
    } else {
        panic!(
            "symmetry codes: {} entries for {rows} samples ({per_object} per object)",
            codes.len()
        )
    }
}

/// `tr(A)` of `[N, K, 3, 3]` → `[N, K]`.
fn trace4(a: Tensor<4>) -> Tensor<2> {
    let [n, k, _, _] = a.dims();
    let device = a.device();
    let eye = Tensor::<2>::eye(3, &device)
        .reshape([1, 1, 3, 3])
        .expand([n, k, 3, 3]);
    (a * eye).sum_over(3).sum_over(2).reshape([n, k])
}

/// Entry `(i, j)` of `[N, K, 3, 3]` → `[N, K]`.
fn entry(a: &Tensor<4>, i: usize, j: usize) -> Tensor<2> {
    let [n, k, _, _] = a.dims();
    a.clone().narrow(2, i, 1).narrow(3, j, 1).reshape([n, k])
}

/// `max_θ tr(R·R_axis(θ)) = sqrt(C² + S² + 1e-12) + fixed` for `[N, K, 3, 3]`.
fn continuous_axis_max_trace(r: Tensor<4>, axis: usize) -> Tensor<2> {
    let (c, s, fixed) = match axis {
        0 => (
            entry(&r, 1, 1) + entry(&r, 2, 2),
            entry(&r, 2, 1) - entry(&r, 1, 2),
            entry(&r, 0, 0),
        ),
        1 => (
            entry(&r, 0, 0) + entry(&r, 2, 2),
            entry(&r, 2, 0) - entry(&r, 0, 2),
            entry(&r, 1, 1),
        ),
        _ => (
            entry(&r, 0, 0) + entry(&r, 1, 1),
            entry(&r, 1, 0) - entry(&r, 0, 1),
            entry(&r, 2, 2),
        ),
    };
    (c.square() + s.square() + 1e-12).sqrt() + fixed
}

/// Distance from a trace of `R_predᵀ·R_gt` (any shape).
fn trace_to_distance<const D: usize>(tr: Tensor<D>, kind: RotationDistance) -> Tensor<D> {
    match kind {
        RotationDistance::Geodesic => ((tr - 1.0) / 2.0).clamp(-1.0 + 1e-7, 1.0 - 1e-7).acos(),
        RotationDistance::Frobenius => (tr * -2.0 + 6.0).clamp_min(1e-12).sqrt(),
    }
}

/// A `[K, 3, 3]` tensor of rotations.
fn rotations_tensor(group: &[[[f32; 3]; 3]], device: &Device) -> Tensor<3> {
    let flat: Vec<f32> = group.iter().flatten().flatten().copied().collect();
    Tensor::from_data(TensorData::new(flat, [group.len(), 3, 3]), device)
}

/// Per-sample symmetry-aware rotation distances `[N]` between `r_pred` and `r_gt` (`[N, 3, 3]`),
/// one [`SymmetryCodes`] per sample:
/// - no symmetry: `d(tr(R_predᵀ R_gt))`;
/// - two or more continuous axes: 0 (a constant; nothing to supervise);
/// - otherwise, candidates `R_gt·S_k` over the discrete group, the trace replaced by its
///   analytic maximum over one continuous axis, then the soft-min
///   `−τ·max(logsumexp(−d_k/τ), 1e-6)` (τ > 0; note the clamp sits on the logsumexp, so a sample
///   whose `Σ exp(−d_k/τ) ≤ 1` gets the constant `−τ·1e-6` — the reference's behaviour) or the
///   hard minimum (τ = 0).
pub fn symmetric_rotation_distances(
    r_pred: Tensor<3>,
    r_gt: Tensor<3>,
    codes: &[SymmetryCodes],
    kind: RotationDistance,
    soft_min_temperature: f64,
) -> Tensor<1> {
    let n = r_pred.dims()[0];
    assert_eq!(codes.len(), n, "one symmetry code per rotation");
    let device = r_pred.device();
    let mut groups: BTreeMap<SymmetryCodes, Vec<usize>> = BTreeMap::new();
    for (i, c) in codes.iter().enumerate() {
        groups.entry(*c).or_default().push(i);
    }
    let mut order = Vec::with_capacity(n);
    let mut parts = Vec::new();
    for (code, rows) in groups {
        let m = rows.len();
        let index = index_tensor(&rows, &device);
        let rp = r_pred.clone().select(0, index.clone());
        let rg = r_gt.clone().select(0, index);
        let continuous = code.continuous_axes();
        let dist = if code.is_asymmetric() {
            let diff = rp.swap_dims(1, 2).matmul(rg).reshape([m, 1, 3, 3]);
            trace_to_distance(trace4(diff), kind).reshape([m])
        } else if continuous.len() >= 2 {
            Tensor::zeros([m], &device)
        } else {
            let group = code.discrete_group_f32();
            let k = group.len();
            let s = rotations_tensor(&group, &device)
                .unsqueeze_dim::<4>(0)
                .expand([m, k, 3, 3]);
            let rg_k = rg.unsqueeze_dim::<4>(1).expand([m, k, 3, 3]).matmul(s);
            let diff = rp
                .swap_dims(1, 2)
                .unsqueeze_dim::<4>(1)
                .expand([m, k, 3, 3])
                .matmul(rg_k);
            let tr = match continuous.first() {
                None => trace4(diff),
                Some(&axis) => continuous_axis_max_trace(diff, axis),
            };
            let d = trace_to_distance(tr, kind);
            if soft_min_temperature > 0.0 {
                let tau = soft_min_temperature;
                logsumexp_rows(d / -tau, None).clamp_min(1e-6) * -tau
            } else {
                d.min_dim(1).reshape([m])
            }
        };
        order.extend(rows);
        parts.push(dist);
    }
    let stacked = Tensor::cat(parts, 0);
    let mut inverse = vec![0usize; n];
    for (pos, row) in order.iter().enumerate() {
        inverse[*row] = pos;
    }
    stacked.select(0, index_tensor(&inverse, &device))
}

/// The reference's `symmetry_aware_rotation_loss`: the mean of
/// [`symmetric_rotation_distances`] over `[B, S]` rotations, `codes` per object (`B`) or per
/// frame (`B·S`).
pub fn symmetry_aware_rotation_loss(
    r_pred: Tensor<4>,
    r_gt: Tensor<4>,
    codes: &[SymmetryCodes],
    kind: RotationDistance,
    soft_min_temperature: f64,
) -> Tensor<1> {
    let [b, s, _, _] = r_pred.dims();
    let codes = codes_per_row(codes, b * s, s);
    symmetric_rotation_distances(
        r_pred.reshape([b * s, 3, 3]),
        r_gt.reshape([b * s, 3, 3]),
        &codes,
        kind,
        soft_min_temperature,
    )
    .mean_all()
}

/// The ground truth [`pose_loss`] compares a prediction with.
#[derive(Debug, Clone)]
pub struct PoseTarget<'a> {
    /// Object → camera `[B, S, 3, 4]`, metres.
    pub abs_extrinsics: Tensor<4>,
    /// Per-axis object sizes `[B, S, 3]`, metres.
    pub sizes: Tensor<3>,
    /// VGGT's normalisation scale `[B]`: the predicted translation and size are in the
    /// normalised frame and are multiplied by it first; `None` when they are in metres.
    pub avg_scale: Option<Tensor<1>>,
    /// Symmetry codes (per object or per frame) for the symmetry-aware rotation term; `None`
    /// uses the plain distance.
    pub symmetry: Option<&'a [SymmetryCodes]>,
}

/// The absolute pose loss of `rotation` `[B, S, 3, 3]`, `translation` and `size` `[B, S, 3]`
/// against `target`.
pub fn pose_loss(
    rotation: Tensor<4>,
    translation: Tensor<3>,
    size: Tensor<3>,
    target: PoseTarget<'_>,
    config: &PoseLossConfig,
) -> PoseLoss {
    let PoseTarget {
        abs_extrinsics,
        sizes,
        avg_scale,
        symmetry,
    } = target;
    let [b, s, _, _] = rotation.dims();
    let mut gt_r = abs_extrinsics.clone().narrow(3, 0, 3);
    let mut gt_t = abs_extrinsics.narrow(3, 3, 1).reshape([b, s, 3]);
    let (mut rotation, mut translation, mut size, mut sizes) = (rotation, translation, size, sizes);
    let mut frames = s;
    let mut codes = symmetry.map(|c| codes_per_row(c, b * s, s));
    if config.multi_view_aggregation && s > 1 {
        rotation = rotation.narrow(1, 0, 1);
        translation = translation.narrow(1, 0, 1);
        size = size.narrow(1, 0, 1);
        gt_r = gt_r.narrow(1, 0, 1);
        gt_t = gt_t.narrow(1, 0, 1);
        sizes = sizes.narrow(1, 0, 1);
        codes = codes.map(|c| c.into_iter().step_by(s).collect());
        frames = 1;
    }
    let loss_r = match &codes {
        Some(codes) => symmetric_rotation_distances(
            rotation.reshape([b * frames, 3, 3]),
            gt_r.reshape([b * frames, 3, 3]),
            codes,
            config.rotation_distance,
            config.soft_min_temperature,
        )
        .mean_all(),
        None => match config.rotation_distance {
            RotationDistance::Geodesic => {
                let diff = rotation.swap_dims(2, 3).matmul(gt_r);
                trace_to_distance(trace4(diff), RotationDistance::Geodesic).mean_all()
            }
            RotationDistance::Frobenius => {
                norm_last((rotation - gt_r).reshape([b, frames, 9])).mean_all()
            }
        },
    };
    let (translation, size) = match avg_scale {
        Some(scale) => {
            let scale = scale.reshape([b, 1, 1]);
            (translation * scale.clone(), size * scale)
        }
        None => (translation, size),
    };
    let loss_t = norm_last(translation - gt_t).mean_all();
    let loss_s = norm_last(size - sizes).mean_all();
    let total = loss_r.clone() * config.rotation_weight
        + loss_t.clone() * config.translation_weight
        + loss_s.clone() * config.size_weight;
    PoseLoss {
        total: check_and_fix_inf_nan(total),
        rotation: check_and_fix_inf_nan(loss_r),
        translation: check_and_fix_inf_nan(loss_t),
        size: check_and_fix_inf_nan(loss_s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opt_geometry::rotation::matrix_from_axis_angle;

    fn rot(axis: [f64; 3], angle: f64, device: &Device) -> Tensor<3> {
        let r = matrix_from_axis_angle(&(nalgebra::Vector3::from(axis).normalize() * angle));
        let v: Vec<f32> = (0..9).map(|k| r[(k / 3, k % 3)] as f32).collect();
        Tensor::from_data(TensorData::new(v, [1, 3, 3]), device)
    }

    fn code(c: [i64; 3]) -> SymmetryCodes {
        SymmetryCodes::from_codes(c).unwrap()
    }

    #[test]
    fn bottle_rotated_about_its_axis_has_zero_rotation_loss() {
        let device = Device::flex();
        let gt = rot([0.3, -0.2, 0.9], 0.7, &device);
        // Prediction = GT followed by a spin about the canonical y axis.
        let pred = gt.clone().matmul(rot([0.0, 1.0, 0.0], 1.9, &device));
        for kind in [RotationDistance::Geodesic, RotationDistance::Frobenius] {
            let d = symmetric_rotation_distances(
                pred.clone(),
                gt.clone(),
                &[code([0, 1, 0])],
                kind,
                0.0,
            )
            .into_scalar::<f32>();
            // Frobenius floors at sqrt(1e-12 scale); geodesic at acos(1 − 1e-7).
            assert!(d < 1e-3, "{kind:?}: {d}");
            let plain = symmetric_rotation_distances(
                pred.clone(),
                gt.clone(),
                &[code([0, 0, 0])],
                kind,
                0.0,
            )
            .into_scalar::<f32>();
            assert!(plain > 0.5, "{kind:?}: asymmetric distance {plain}");
        }
    }

    #[test]
    fn discrete_symmetry_picks_the_nearest_equivalent() {
        let device = Device::flex();
        let gt = rot([1.0, 0.0, 0.0], 0.4, &device);
        // A quarter turn about y plus a 0.1 rad error: four-fold symmetry leaves 0.1 rad.
        let pred = gt.clone().matmul(rot(
            [0.0, 1.0, 0.0],
            std::f64::consts::FRAC_PI_2 + 0.1,
            &device,
        ));
        let d = symmetric_rotation_distances(
            pred.clone(),
            gt.clone(),
            &[code([0, 2, 0])],
            RotationDistance::Geodesic,
            0.0,
        )
        .into_scalar::<f32>();
        assert!((d - 0.1).abs() < 1e-4, "{d}");
        // Two-fold symmetry cannot undo a quarter turn.
        let d2 = symmetric_rotation_distances(
            pred,
            gt,
            &[code([0, 3, 0])],
            RotationDistance::Geodesic,
            0.0,
        )
        .into_scalar::<f32>();
        assert!(
            (d2 - (std::f32::consts::FRAC_PI_2 - 0.1)).abs() < 1e-4,
            "{d2}"
        );
    }

    #[test]
    fn soft_min_clamp_and_spherical_symmetry() {
        let device = Device::flex();
        let gt = rot([0.0, 0.0, 1.0], 0.2, &device);
        let pred = rot([0.0, 1.0, 0.0], 0.9, &device);
        // One candidate: Σ exp(−d/τ) < 1, so the clamp gives exactly −τ·1e-6.
        let d = symmetric_rotation_distances(
            pred.clone(),
            gt.clone(),
            &[code([0, 1, 0])],
            RotationDistance::Frobenius,
            0.05,
        )
        .into_scalar::<f32>();
        assert!((d + 0.05e-6).abs() < 1e-12, "{d}");
        let sphere = symmetric_rotation_distances(
            pred,
            gt,
            &[code([1, 1, 0])],
            RotationDistance::Geodesic,
            0.0,
        )
        .into_scalar::<f32>();
        assert_eq!(sphere, 0.0);
    }

    #[test]
    fn pose_loss_by_hand() {
        let device = Device::flex();
        let r = rot([0.0, 0.0, 1.0], 0.0, &device).reshape([1, 1, 3, 3]);
        let ext = Tensor::cat(
            vec![
                r.clone(),
                Tensor::<4>::from_floats([[[[0.0], [0.0], [1.0]]]], &device),
            ],
            3,
        );
        let t = Tensor::<3>::from_floats([[[0.0, 0.3, 0.5]]], &device);
        let size = Tensor::<3>::from_floats([[[0.1, 0.1, 0.1]]], &device);
        let sizes = Tensor::<3>::from_floats([[[0.2, 0.2, 0.2]]], &device);
        let scale = Tensor::<1>::from_floats([2.0], &device);
        let target = PoseTarget {
            abs_extrinsics: ext,
            sizes,
            avg_scale: Some(scale),
            symmetry: None,
        };
        let loss = pose_loss(r, t, size, target, &PoseLossConfig::new());
        // t·2 = (0, 0.6, 1.0) vs (0, 0, 1): 0.6; size·2 = gt: 0; R identical: 0.
        assert!((loss.translation.into_scalar::<f32>() - 0.6).abs() < 1e-6);
        assert!(loss.size.into_scalar::<f32>().abs() < 1e-6);
        assert!(loss.rotation.into_scalar::<f32>().abs() < 1e-6);
        assert!((loss.total.into_scalar::<f32>() - 0.18).abs() < 1e-6);
    }
}
