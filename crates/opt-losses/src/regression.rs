//! VGGT's depth and point-map losses (reference: `compute_depth_loss`, `compute_point_loss`,
//! `regression_loss`, `gradient_loss_multi_scale_wrapper`, `gradient_loss`, `normal_loss`,
//! `point_map_to_normal`, `filter_by_quantile`, `torch_quantile`).
//!
//! Per valid pixel `e = ‖gt − pred‖₂` (over channels); the aleatoric term is
//! `γ·e·c − α·log c` (γ 1, α 0.2); both it and `e` are filtered by the 0.98 quantile before their
//! means; a multi-scale gradient (or surface-normal) term on the whole maps is added unfiltered.

use burn::config::Config;
use burn::tensor::{Bool, Device, Tensor};

use crate::sanitize::{LOSS_HARD_MAX, check_and_fix_inf_nan};
use crate::util::{connected_zero, float_mask, host_flags, index_tensor, norm_last};
use opt_kernels::reduce::Reductions;

/// The spatial term of [`regression_loss`], as the reference's `gradient_loss_fn` string selects
/// it (`"normal"` wins over `"grad"`; `"conf"` anywhere adds the confidence weighting).
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum GradientLoss {
    /// No spatial term (the reference's `None` / `""`).
    None,
    /// Masked finite differences of the error map at 4 scales (`"grad"`).
    Grad,
    /// As `Grad`, each difference weighted `γ·g·c − α·log c` (`"grad+conf"`).
    GradConf,
    /// `1 − cos` between predicted and GT surface normals at 3 scales (`"normal"`).
    Normal,
    /// As `Normal`, confidence weighted (`"normal+conf"`).
    NormalConf,
}

impl GradientLoss {
    /// The term the reference picks for a `gradient_loss_fn` string (`None` → no term).
    pub fn from_reference(name: Option<&str>) -> Self {
        let name = name.unwrap_or("");
        let conf = name.contains("conf");
        if name.contains("normal") {
            if conf {
                GradientLoss::NormalConf
            } else {
                GradientLoss::Normal
            }
        } else if name.contains("grad") {
            if conf {
                GradientLoss::GradConf
            } else {
                GradientLoss::Grad
            }
        } else {
            GradientLoss::None
        }
    }

    fn uses_conf(self) -> bool {
        matches!(self, GradientLoss::GradConf | GradientLoss::NormalConf)
    }
}

/// Settings of [`depth_loss`] / [`point_loss`] (VGGT `default.yaml`: γ 1, α 0.2, quantile
/// 0.98, `"grad"` for depth and for OPT-Pose's point config).
#[derive(Config, Debug)]
pub struct RegressionLossConfig {
    /// Weight of the error inside the aleatoric term.
    #[config(default = 1.0)]
    pub gamma: f64,
    /// Weight of `−log c`.
    #[config(default = 0.2)]
    pub alpha: f64,
    /// Spatial term.
    #[config(default = "GradientLoss::Grad")]
    pub gradient: GradientLoss,
    /// Quantile of the outlier filter; `≤ 0` disables it (the reference's `valid_range = -1`).
    #[config(default = 0.98)]
    pub valid_range: f64,
}

/// The terms of a regression loss, each `[1]`. The reference's head total is
/// `(conf + reg + grad) · weight`.
#[derive(Debug, Clone)]
pub struct RegressionLoss {
    /// Mean of the filtered aleatoric term (`loss_conf_*`).
    pub conf: Tensor<1>,
    /// Mean of the filtered error (`loss_reg_*`).
    pub reg: Tensor<1>,
    /// Spatial term (`loss_grad_*`), zero when disabled or undefined.
    pub grad: Tensor<1>,
    /// Valid pixels the terms were computed on (0 when skipped for having fewer than
    /// [`MIN_VALID_PIXELS`]).
    pub valid_pixels: usize,
}

impl RegressionLoss {
    /// `conf + reg + grad`.
    pub fn sum(&self) -> Tensor<1> {
        self.conf.clone() + self.reg.clone() + self.grad.clone()
    }
}

/// Fewest valid pixels for which the depth and point losses are computed at all (below, every
/// term is a zero connected to the prediction).
pub const MIN_VALID_PIXELS: usize = 100;

/// Fewest elements for which the quantile filter is applied (and that must survive it).
pub const QUANTILE_MIN_ELEMENTS: usize = 1000;

/// The `q`-quantile of `values` as the reference's `torch_quantile(interpolation="nearest")`
/// picks it: the `k`-th smallest value with `k = round(q·(n−1)) + 1`, where `round` is Python's
/// (ties to even: `0.98·1025 = 1004.5` gives 1004). `None` for an empty slice.
pub fn quantile_nearest(values: &[f32], q: f64) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let k = (q * (values.len() - 1) as f64).round_ties_even() as usize;
    let mut sorted = values.to_vec();
    sorted.sort_by(f32::total_cmp);
    Some(sorted[k.min(sorted.len() - 1)])
}

/// The reference's `filter_by_quantile` on a 1-D loss vector: unchanged when it has at most
/// `min_elements` entries; otherwise clamped to `hard_max` and reduced to the entries strictly
/// below the (detached) `valid_range` quantile — but only if more than `min_elements` survive.
///
/// The reference randomly subsamples vectors of more than 10⁸ entries first; no batch here comes
/// near that (518² pixels × 24 frames ≈ 6.4·10⁶), so the subsampling is not reproduced.
pub fn filter_by_quantile(
    x: Tensor<1>,
    valid_range: f64,
    min_elements: usize,
    hard_max: f64,
) -> Tensor<1> {
    let n = x.dims()[0];
    if n <= min_elements {
        return x;
    }
    let x = x.clamp_max(hard_max);
    let host = x
        .clone()
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("loss values");
    let threshold = quantile_nearest(&host, valid_range)
        .expect("non-empty")
        .min(hard_max as f32);
    let keep: Vec<usize> = (0..n).filter(|&i| host[i] < threshold).collect();
    if keep.len() > min_elements {
        let device = x.device();
        x.select(0, index_tensor(&keep, &device))
    } else {
        x
    }
}

/// Confidence-weighted regression of `pred` against `gt` (`[B, S, H, W, C]`) at the pixels of
/// `mask` (`[B, S, H, W]`), with confidences `conf` (`[B, S, H, W]`, positive).
pub fn regression_loss(
    pred: Tensor<5>,
    gt: Tensor<5>,
    mask: Tensor<4, Bool>,
    conf: Tensor<4>,
    config: &RegressionLossConfig,
) -> RegressionLoss {
    let [b, s, h, w, c] = pred.dims();
    let device = pred.device();
    let flags = host_flags(mask);
    let valid: Vec<usize> = (0..flags.len()).filter(|&i| flags[i]).collect();

    let grad = match config.gradient {
        GradientLoss::None => Tensor::zeros([1], &device),
        kind => {
            let scales = match kind {
                GradientLoss::Normal | GradientLoss::NormalConf => 3,
                _ => 4,
            };
            let conf = kind
                .uses_conf()
                .then(|| conf.clone().reshape([b * s, h, w]));
            multi_scale_gradient_loss(
                pred.clone().reshape([b * s, h, w, c]),
                gt.clone().reshape([b * s, h, w, c]),
                &flags,
                conf,
                kind,
                scales,
                config,
            )
        }
    };

    if valid.is_empty() {
        let zero = connected_zero(&pred);
        return RegressionLoss {
            conf: zero.clone(),
            reg: zero,
            grad,
            valid_pixels: 0,
        };
    }
    let index = index_tensor(&valid, &device);
    let pred_v = pred
        .clone()
        .reshape([b * s * h * w, c])
        .select(0, index.clone());
    let gt_v = gt.reshape([b * s * h * w, c]).select(0, index.clone());
    let conf_v = conf.reshape([b * s * h * w]).select(0, index);
    let n = valid.len();
    let err = check_and_fix_inf_nan(norm_last(gt_v - pred_v).reshape([n]));
    let aleatoric = check_and_fix_inf_nan(
        err.clone() * conf_v.clone() * config.gamma - conf_v.log() * config.alpha,
    );

    let reduce = |x: Tensor<1>| {
        let x = if config.valid_range > 0.0 {
            filter_by_quantile(x, config.valid_range, QUANTILE_MIN_ELEMENTS, LOSS_HARD_MAX)
        } else {
            x
        };
        check_and_fix_inf_nan(x).mean_all()
    };
    RegressionLoss {
        conf: reduce(aleatoric),
        reg: reduce(err),
        grad,
        valid_pixels: n,
    }
}

/// VGGT's depth loss: `pred_depth` `[B, S, H, W, 1]`, `depth_conf` `[B, S, H, W]` against
/// `gt_depths` `[B, S, H, W]` (sanitised: NaN/∞ → 0, clamp ±100) at `point_masks`. With fewer
/// than [`MIN_VALID_PIXELS`] valid pixels every term is a connected zero.
pub fn depth_loss(
    pred_depth: Tensor<5>,
    depth_conf: Tensor<4>,
    gt_depths: Tensor<4>,
    point_masks: Tensor<4, Bool>,
    config: &RegressionLossConfig,
) -> RegressionLoss {
    let gt = check_and_fix_inf_nan(gt_depths).unsqueeze_dim::<5>(4);
    guarded(pred_depth, gt, point_masks, depth_conf, config)
}

/// VGGT's point-map loss: `pred_points` `[B, S, H, W, 3]`, `points_conf` `[B, S, H, W]` against
/// `gt_points` `[B, S, H, W, 3]` (sanitised) at `point_masks`; same guard as [`depth_loss`].
pub fn point_loss(
    pred_points: Tensor<5>,
    points_conf: Tensor<4>,
    gt_points: Tensor<5>,
    point_masks: Tensor<4, Bool>,
    config: &RegressionLossConfig,
) -> RegressionLoss {
    let gt = check_and_fix_inf_nan(gt_points);
    guarded(pred_points, gt, point_masks, points_conf, config)
}

fn guarded(
    pred: Tensor<5>,
    gt: Tensor<5>,
    mask: Tensor<4, Bool>,
    conf: Tensor<4>,
    config: &RegressionLossConfig,
) -> RegressionLoss {
    let count: usize = host_flags(mask.clone()).iter().filter(|f| **f).count();
    if count < MIN_VALID_PIXELS {
        let zero = connected_zero(&pred);
        return RegressionLoss {
            conf: zero.clone(),
            reg: zero.clone(),
            grad: zero,
            valid_pixels: 0,
        };
    }
    regression_loss(pred, gt, mask, conf, config)
}

/// Rows/columns `0, step, 2·step, …` of a `[N, H, W, C]` map.
fn subsample<const D: usize>(x: Tensor<D>, step: usize) -> Tensor<D> {
    if step == 1 {
        return x;
    }
    let device = x.device();
    let dims = x.dims();
    let rows: Vec<usize> = (0..dims[1]).step_by(step).collect();
    let cols: Vec<usize> = (0..dims[2]).step_by(step).collect();
    x.select(1, index_tensor(&rows, &device))
        .select(2, index_tensor(&cols, &device))
}

fn subsample_flags(flags: &[bool], [n, h, w]: [usize; 3], step: usize) -> (Vec<bool>, [usize; 3]) {
    let rows: Vec<usize> = (0..h).step_by(step).collect();
    let cols: Vec<usize> = (0..w).step_by(step).collect();
    let mut out = Vec::with_capacity(n * rows.len() * cols.len());
    for i in 0..n {
        for &r in &rows {
            for &c in &cols {
                out.push(flags[(i * h + r) * w + c]);
            }
        }
    }
    (out, [n, rows.len(), cols.len()])
}

/// Sum over `scales` scales (steps 1, 2, 4, …) of the spatial term, divided by `scales`.
fn multi_scale_gradient_loss(
    pred: Tensor<4>,
    gt: Tensor<4>,
    flags: &[bool],
    conf: Option<Tensor<3>>,
    kind: GradientLoss,
    scales: u32,
    config: &RegressionLossConfig,
) -> Tensor<1> {
    let [n, h, w, _] = pred.dims();
    let device = pred.device();
    let mut total: Option<Tensor<1>> = None;
    for scale in 0..scales {
        let step = 1usize << scale;
        let (mask, shape) = subsample_flags(flags, [n, h, w], step);
        let p = subsample(pred.clone(), step);
        let g = subsample(gt.clone(), step);
        let c = conf.clone().map(|c| subsample(c, step));
        let term = match kind {
            GradientLoss::Grad | GradientLoss::GradConf => {
                gradient_loss(p, g, &mask, shape, c, config, &device)
            }
            _ => normal_loss(p, g, &mask, shape, c, config, &device),
        };
        total = Some(match total {
            None => term,
            Some(t) => t + term,
        });
    }
    total.expect("at least one scale") / scales as f64
}

/// The reference's `gradient_loss` on `[N, h, w, C]` maps: masked error differences along x and
/// y between valid neighbours, clamped at 100, summed and divided by the channel-expanded count
/// of valid pixels (0 when there are none).
fn gradient_loss(
    pred: Tensor<4>,
    gt: Tensor<4>,
    mask: &[bool],
    [n, h, w]: [usize; 3],
    conf: Option<Tensor<3>>,
    config: &RegressionLossConfig,
    device: &Device,
) -> Tensor<1> {
    let c = pred.dims()[3];
    let count = mask.iter().filter(|m| **m).count() * c;
    if count == 0 {
        return Tensor::zeros([1], device);
    }
    let m = float_mask(mask, [n, h, w], device)
        .unsqueeze_dim::<4>(3)
        .expand([n, h, w, c]);
    let diff = m.clone() * (pred - gt);
    let conf = conf.map(|conf| conf.unsqueeze_dim::<4>(3).expand([n, h, w, c]));
    // Differences along `dim` (2 = x, 1 = y) between valid neighbours, summed.
    let along = |dim: usize, len: usize| -> Option<Tensor<1>> {
        if len < 2 {
            return None;
        }
        let g = (diff.clone().narrow(dim, 1, len - 1) - diff.clone().narrow(dim, 0, len - 1)).abs()
            * (m.clone().narrow(dim, 1, len - 1) * m.clone().narrow(dim, 0, len - 1));
        let g = g.clamp_max(100.0);
        let g = match &conf {
            Some(conf) => {
                let cd = conf.clone().narrow(dim, 1, len - 1);
                g * cd.clone() * config.gamma - cd.log() * config.alpha
            }
            None => g,
        };
        Some(g.sum())
    };
    let sum = match (along(2, w), along(1, h)) {
        (Some(x), Some(y)) => x + y,
        (Some(x), None) | (None, Some(x)) => x,
        (None, None) => return Tensor::zeros([1], device),
    };
    sum / count as f64
}

/// Fewest valid normals for which [`normal_loss`] is defined.
const MIN_VALID_NORMALS: usize = 10;

/// The reference's `point_map_to_normal`: for every pixel of `[N, h, w, 3]` the four normals
/// `up×left`, `left×down`, `down×right`, `right×up` of the zero-padded neighbourhood,
/// L2-normalised (eps 1e-8), stacked `[4, N, h, w, 3]`, and their validity (centre and both
/// neighbours valid) as host flags in the same order.
fn point_map_normals(
    points: Tensor<4>,
    mask: &[bool],
    [n, h, w]: [usize; 3],
) -> (Tensor<5>, Vec<bool>) {
    let device = points.device();
    let zeros_row = Tensor::<4>::zeros([n, 1, w, 3], &device);
    let zeros_col = Tensor::<4>::zeros([n, h, 1, 3], &device);
    let shift_down = |p: &Tensor<4>| {
        // value at (i, j) = p(i − 1, j): the "up" neighbour.
        Tensor::cat(vec![zeros_row.clone(), p.clone().narrow(1, 0, h - 1)], 1)
    };
    let shift_up =
        |p: &Tensor<4>| Tensor::cat(vec![p.clone().narrow(1, 1, h - 1), zeros_row.clone()], 1);
    let shift_right =
        |p: &Tensor<4>| Tensor::cat(vec![zeros_col.clone(), p.clone().narrow(2, 0, w - 1)], 2);
    let shift_left =
        |p: &Tensor<4>| Tensor::cat(vec![p.clone().narrow(2, 1, w - 1), zeros_col.clone()], 2);
    let center = points.clone();
    let up = if h > 1 {
        shift_down(&points) - center.clone()
    } else {
        -center.clone()
    };
    let down = if h > 1 {
        shift_up(&points) - center.clone()
    } else {
        -center.clone()
    };
    let left = if w > 1 {
        shift_right(&points) - center.clone()
    } else {
        -center.clone()
    };
    let right = if w > 1 {
        shift_left(&points) - center.clone()
    } else {
        -center
    };
    let normals = [
        cross(up.clone(), left.clone()),
        cross(left, down.clone()),
        cross(down, right.clone()),
        cross(right, up),
    ]
    .map(|v| {
        let norm = norm_last(v.clone()).clamp_min(1e-8);
        v / norm
    });
    let normals = Tensor::stack::<5>(normals.to_vec(), 0);

    let at = |i: usize, r: isize, c: isize| -> bool {
        r >= 0
            && c >= 0
            && (r as usize) < h
            && (c as usize) < w
            && mask[(i * h + r as usize) * w + c as usize]
    };
    // Neighbour offsets (row, col) of each of the four normals.
    let pairs: [((isize, isize), (isize, isize)); 4] = [
        ((-1, 0), (0, -1)),
        ((0, -1), (1, 0)),
        ((1, 0), (0, 1)),
        ((0, 1), (-1, 0)),
    ];
    let mut valid = Vec::with_capacity(4 * n * h * w);
    for (a, b) in pairs {
        for i in 0..n {
            for r in 0..h as isize {
                for c in 0..w as isize {
                    valid.push(at(i, r, c) && at(i, r + a.0, c + a.1) && at(i, r + b.0, c + b.1));
                }
            }
        }
    }
    (normals, valid)
}

fn cross(a: Tensor<4>, b: Tensor<4>) -> Tensor<4> {
    let comp = |t: &Tensor<4>, k: usize| t.clone().narrow(3, k, 1);
    let (ax, ay, az) = (comp(&a, 0), comp(&a, 1), comp(&a, 2));
    let (bx, by, bz) = (comp(&b, 0), comp(&b, 1), comp(&b, 2));
    Tensor::cat(
        vec![
            ay.clone() * bz.clone() - az.clone() * by.clone(),
            az * bx.clone() - ax.clone() * bz,
            ax * by - ay * bx,
        ],
        3,
    )
}

/// The reference's `normal_loss`: mean over the normals valid in both maps of
/// `1 − clamp(n̂_pred · n̂_gt, −1 + 1e-8, 1 − 1e-8)` (confidence weighted for `NormalConf`);
/// 0 when fewer than 10 normals are valid.
fn normal_loss(
    pred: Tensor<4>,
    gt: Tensor<4>,
    mask: &[bool],
    shape: [usize; 3],
    conf: Option<Tensor<3>>,
    config: &RegressionLossConfig,
    device: &Device,
) -> Tensor<1> {
    let [n, h, w] = shape;
    let (pred_n, valid) = point_map_normals(pred, mask, shape);
    let (gt_n, _) = point_map_normals(gt, mask, shape);
    // Both maps share the mask, so their validity flags are identical.
    let keep: Vec<usize> = (0..valid.len()).filter(|&i| valid[i]).collect();
    if keep.len() < MIN_VALID_NORMALS {
        return Tensor::zeros([1], device);
    }
    let index = index_tensor(&keep, device);
    let total = 4 * n * h * w;
    let p = pred_n.reshape([total, 3]).select(0, index.clone());
    let g = gt_n.reshape([total, 3]).select(0, index.clone());
    let dot = (p * g).sum_over(1).reshape([keep.len()]);
    let dot = dot.clamp(-1.0 + 1e-8, 1.0 - 1e-8);
    let loss = check_and_fix_inf_nan(dot.neg() + 1.0);
    match conf {
        None => loss.mean_all(),
        Some(conf) => {
            let conf = conf
                .unsqueeze_dim::<4>(0)
                .expand([4, n, h, w])
                .reshape([total])
                .select(0, index);
            (loss * conf.clone() * config.gamma - conf.log() * config.alpha).mean_all()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn quantile_rounds_half_to_even() {
        // n = 1026: 0.98·1025 = 1004.5 → index 1004 (0-based), not 1005.
        let values: Vec<f32> = (0..1026).map(|i| i as f32).collect();
        assert_eq!(quantile_nearest(&values, 0.98), Some(1004.0));
        // n = 5: 0.5·4 = 2 → the median.
        assert_eq!(quantile_nearest(&[5.0, 1.0, 3.0, 2.0, 4.0], 0.5), Some(3.0));
        // 0.5·3 = 1.5 → 2 (even), the third smallest.
        assert_eq!(quantile_nearest(&[4.0, 1.0, 3.0, 2.0], 0.5), Some(3.0));
        assert_eq!(quantile_nearest(&[], 0.5), None);
    }

    #[test]
    fn quantile_filter_keeps_small_vectors_and_drops_outliers() {
        let device = Device::flex();
        let small = Tensor::<1>::from_floats([1.0, 500.0, 2.0], &device);
        assert_eq!(filter_by_quantile(small, 0.98, 1000, 100.0).dims(), [3]);
        let mut v: Vec<f32> = (0..1100).map(|i| i as f32 * 1e-4).collect();
        v[7] = 50.0;
        v[9] = 1e4;
        let x = Tensor::<1>::from_data(TensorData::new(v, [1100]), &device);
        let kept = filter_by_quantile(x, 0.98, 1000, 100.0);
        let kept = kept.into_data().try_to_vec::<f32>().unwrap();
        // k = round(0.98·1099) = 1077: the 1077 smallest values survive (clamped 1e4 → 100).
        assert_eq!(kept.len(), 1077);
        assert!(kept.iter().all(|k| *k < 1.0), "outliers removed");
    }

    #[test]
    fn gradient_term_is_zero_for_a_constant_offset_and_positive_for_a_ramp() {
        let device = Device::flex().autodiff();
        let (b, s, h, w) = (1, 1, 6, 5);
        let gt = Tensor::<5>::ones([b, s, h, w, 1], &device);
        let mask = Tensor::<4>::ones([b, s, h, w], &device).greater_elem(0.5);
        let conf = Tensor::<4>::ones([b, s, h, w], &device);
        let config = RegressionLossConfig::new().with_valid_range(-1.0);
        let loss = regression_loss(
            gt.clone() + 0.5,
            gt.clone(),
            mask.clone(),
            conf.clone(),
            &config,
        );
        assert!(loss.grad.into_scalar::<f32>().abs() < 1e-7);
        // Constant error 0.5: reg = 0.5, conf term = 0.5·1 − 0.2·log 1 = 0.5.
        assert!((loss.reg.into_scalar::<f32>() - 0.5).abs() < 1e-6);
        assert!((loss.conf.into_scalar::<f32>() - 0.5).abs() < 1e-6);
        let ramp: Vec<f32> = (0..h * w).map(|i| (i % w) as f32 * 0.1).collect();
        let ramp = Tensor::<5>::from_data(TensorData::new(ramp, [b, s, h, w, 1]), &device);
        let loss = regression_loss(gt.clone() + ramp, gt, mask, conf, &config);
        // Scale 1: every x-difference is 0.1, (w−1)·h of them over h·w pixels.
        let g = loss.grad.into_scalar::<f32>();
        assert!(g > 0.0, "{g}");
    }

    #[test]
    fn few_valid_pixels_give_connected_zeros() {
        let device = Device::flex().autodiff();
        let pred = Tensor::<5>::ones([1, 1, 4, 4, 1], &device).require_grad();
        let conf = Tensor::<4>::ones([1, 1, 4, 4], &device);
        let gt = Tensor::<4>::zeros([1, 1, 4, 4], &device);
        let mask = Tensor::<4>::ones([1, 1, 4, 4], &device).greater_elem(0.5);
        let loss = depth_loss(pred.clone(), conf, gt, mask, &RegressionLossConfig::new());
        assert_eq!(loss.sum().clone().into_scalar::<f32>(), 0.0);
        let grads = loss.sum().backward();
        let g = pred
            .grad(&grads)
            .expect("connected")
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(g.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn planar_normals_agree_and_tilted_ones_do_not() {
        let device = Device::flex();
        let (h, w) = (5, 5);
        let plane = |tilt: f32| {
            let mut v = Vec::new();
            for r in 0..h {
                for c in 0..w {
                    v.extend([c as f32, r as f32, 3.0 + tilt * c as f32]);
                }
            }
            Tensor::<4>::from_data(TensorData::new(v, [1, h, w, 3]), &device)
        };
        let mask = vec![true; h * w];
        let config = RegressionLossConfig::new();
        let same = normal_loss(
            plane(0.0),
            plane(0.0),
            &mask,
            [1, h, w],
            None,
            &config,
            &device,
        );
        assert!(same.into_scalar::<f32>().abs() < 1e-6);
        let tilted = normal_loss(
            plane(1.0),
            plane(0.0),
            &mask,
            [1, h, w],
            None,
            &config,
            &device,
        );
        // Interior normals differ by 45°: 1 − cos 45° ≈ 0.293 (borders see zero padding).
        assert!(tilted.into_scalar::<f32>() > 0.1);
    }

    #[test]
    fn reference_strings_select_the_term() {
        assert_eq!(GradientLoss::from_reference(None), GradientLoss::None);
        assert_eq!(
            GradientLoss::from_reference(Some("grad")),
            GradientLoss::Grad
        );
        assert_eq!(
            GradientLoss::from_reference(Some("normal")),
            GradientLoss::Normal
        );
        assert_eq!(
            GradientLoss::from_reference(Some("grad+conf")),
            GradientLoss::GradConf
        );
        assert_eq!(
            GradientLoss::from_reference(Some("normal_conf")),
            GradientLoss::NormalConf
        );
    }
}
