//! Validation of the geometry the backbone predicts, next to the pose metrics: depth AbsRel and
//! δ < 1.25 against the ground truth in the units the depth loss uses (VGGT's normalisation:
//! relative to view 0, divided by the mean point norm), over the loss's valid pixels (every crop
//! pixel with sensor depth) and over the object's pixels alone; and the cameras of views ≥ 1
//! relative to view 0 (rotation angle, translation in the same normalised units).

use burn::tensor::{Bool, Tensor};
use opt_data::pipeline::OptPoseBatch;
use opt_eval::median;
use opt_kernels::host::values_f64 as host;
use opt_losses::{NormalizedGroundTruth, normalize_vggt_ground_truth};

/// The ground truth the geometry losses compare with, and its valid pixels (`depth > 0`)
/// `[B, S, H, W]`.
pub fn normalised_ground_truth(batch: &OptPoseBatch) -> (NormalizedGroundTruth, Tensor<4, Bool>) {
    let [b, s, _, h, w] = batch.images.dims();
    let valid = batch.depth.clone().greater_elem(0.0);
    let cam = opt_geometry::batched::depth_to_camera_points(
        batch.depth.clone(),
        batch.intrinsics.clone(),
    );
    let ext = batch.extrinsics.clone();
    let r = ext.clone().narrow(3, 0, 3);
    let t = ext.clone().narrow(3, 3, 1);
    let flat = cam.clone().reshape([b, s, h * w, 3]);
    // world (= camera 0) = Rᵀ (p − t).
    let world = (flat - t.swap_dims(2, 3).expand([b, s, h * w, 3]))
        .matmul(r)
        .reshape([b, s, h, w, 3]);
    let norm =
        normalize_vggt_ground_truth(ext, cam, world, batch.depth.clone(), valid.clone(), true);
    (norm, valid)
}

/// Running depth accuracy over validation batches.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DepthAccuracy {
    abs_rel: f64,
    within: f64,
    pixels: f64,
    object_abs_rel: f64,
    object_pixels: f64,
    aligned_abs_rel: f64,
    view_aligned_abs_rel: f64,
    object_aligned_abs_rel: f64,
}

impl DepthAccuracy {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds predicted depths `[B, S, H, W]` against the ground truth `[B, S, H, W]` (same
    /// units) at the valid pixels, and at the valid pixels inside `object` (> 0.5).
    pub fn add(
        &mut self,
        pred: Tensor<4>,
        gt: Tensor<4>,
        valid: Tensor<4, Bool>,
        object: Tensor<4>,
    ) {
        let valid = valid.bool_and(gt.clone().greater_elem(0.0));
        let on_object = valid.clone().bool_and(object.greater_elem(0.5));
        // One host copy of the depths serves both median alignments.
        let [_, s, h, w] = pred.dims();
        let (p, g) = (host(pred.clone()), host(gt.clone()));
        let per_sample = s * h * w;
        let valid_host = host_bool(valid.clone());
        self.aligned_abs_rel += median_aligned_abs_rel(&p, &g, &valid_host, per_sample);
        self.view_aligned_abs_rel += median_aligned_abs_rel(&p, &g, &valid_host, h * w);
        self.object_aligned_abs_rel +=
            median_aligned_abs_rel(&p, &g, &host_bool(on_object.clone()), per_sample);
        let weight = valid.float();
        let object = on_object.float();
        let safe_gt = gt.clone().clamp_min(1e-12);
        let rel = (pred.clone() - gt).abs() / safe_gt.clone();
        let ratio = (pred.clone() / safe_gt.clone()).max_pair(safe_gt / pred.clamp_min(1e-12));
        let within = ratio.lower_elem(1.25).float();
        let sum = |x: Tensor<4>| x.sum().into_scalar::<f32>() as f64;
        self.abs_rel += sum(rel.clone() * weight.clone());
        self.within += sum(within * weight.clone());
        self.pixels += sum(weight);
        self.object_abs_rel += sum(rel * object.clone());
        self.object_pixels += sum(object);
    }

    /// Pixels counted.
    pub fn pixels(&self) -> usize {
        self.pixels as usize
    }

    /// `depth_abs_rel` (mean |d̂ − d| / d), `depth_delta_1.25` (% of pixels with
    /// max(d̂/d, d/d̂) < 1.25), `depth_abs_rel_object` (AbsRel on the object's pixels), and
    /// `depth_abs_rel_aligned` / `depth_abs_rel_object_aligned`, the same after each sample's
    /// median scale over the crop's / the object's pixels, and `depth_abs_rel_view_aligned`,
    /// after each view's own median scale over its crop (the monocular protocol: what is left
    /// once the distance of every view is granted, which an object-centred crop resized to the
    /// model's size hides); empty when no pixel was counted.
    pub fn summary(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        if self.pixels > 0.0 {
            out.push(("depth_abs_rel".into(), self.abs_rel / self.pixels));
            out.push(("depth_delta_1.25".into(), 100.0 * self.within / self.pixels));
            out.push((
                "depth_abs_rel_aligned".into(),
                self.aligned_abs_rel / self.pixels,
            ));
            out.push((
                "depth_abs_rel_view_aligned".into(),
                self.view_aligned_abs_rel / self.pixels,
            ));
        }
        if self.object_pixels > 0.0 {
            out.push((
                "depth_abs_rel_object".into(),
                self.object_abs_rel / self.object_pixels,
            ));
            out.push((
                "depth_abs_rel_object_aligned".into(),
                self.object_aligned_abs_rel / self.object_pixels,
            ));
        }
        out
    }
}

/// Σ |s·d̂ − d| / d over the valid pixels of each sample, with the sample's median scale
/// s = median(d) / median(d̂) (the scale-ambiguous depth protocol of DUSt3R-style evaluations):
/// what is left of the error once the normalisation's overall scale is granted. Non-finite or
/// non-positive predictions count as an error of 1.
///
/// `p`, `g` and `valid` are the batch's host values, `per_sample` of them per sample.
fn median_aligned_abs_rel(p: &[f64], g: &[f64], valid: &[bool], per_sample: usize) -> f64 {
    let b = p.len() / per_sample;
    let mut total = 0.0;
    for i in 0..b {
        let pixels: Vec<usize> = (i * per_sample..(i + 1) * per_sample)
            .filter(|&j| valid[j])
            .collect();
        let finite: Vec<usize> = pixels
            .iter()
            .copied()
            .filter(|&j| p[j].is_finite() && p[j] > 0.0)
            .collect();
        if finite.is_empty() {
            total += pixels.len() as f64;
            continue;
        }
        let scale = median(finite.iter().map(|&j| g[j]).collect())
            / median(finite.iter().map(|&j| p[j]).collect());
        total += (pixels.len() - finite.len()) as f64;
        total += finite
            .iter()
            .map(|&j| (scale * p[j] - g[j]).abs() / g[j])
            .sum::<f64>();
    }
    total
}

/// A mask's values on the host.
fn host_bool<const D: usize>(t: Tensor<D, Bool>) -> Vec<bool> {
    t.into_data()
        .convert::<bool>()
        .try_to_vec::<bool>()
        .expect("bool data")
}

/// The validation's geometry accumulators.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GeometryAccuracy {
    pub depth: DepthAccuracy,
    pub camera: CameraAccuracy,
    pub points: PointAccuracy,
}

impl GeometryAccuracy {
    /// Every accumulator's summary.
    pub fn summary(&self) -> Vec<(String, f64)> {
        let mut out = self.depth.summary();
        out.extend(self.camera.summary());
        out.extend(self.points.summary());
        out
    }
}

/// Running point-map accuracy: the mean distance between predicted and ground-truth points
/// (view 0's frame, the normalised units, so relative to the scene's mean point distance) over
/// the valid pixels, after aligning each sample's prediction by the scale s that minimises
/// Σ‖s·p − g‖² (the least-squares scale of a scale-ambiguous reconstruction), and without it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointAccuracy {
    aligned: f64,
    raw: f64,
    pixels: f64,
}

impl PointAccuracy {
    /// Adds predicted point maps `[B, S, H, W, 3]` against the ground truth (same shape) at the
    /// valid pixels `[B, S, H, W]`.
    pub fn add(&mut self, pred: Tensor<5>, gt: Tensor<5>, valid: Tensor<4, Bool>) {
        let [b, s, h, w, _] = pred.dims();
        let (p, g) = (host(pred), host(gt));
        let valid = host_bool(valid);
        let per_sample = s * h * w;
        for i in 0..b {
            let pixels: Vec<usize> = (i * per_sample..(i + 1) * per_sample)
                .filter(|&j| {
                    valid[j] && (0..3).all(|c| p[3 * j + c].is_finite() && g[3 * j + c].is_finite())
                })
                .collect();
            if pixels.is_empty() {
                continue;
            }
            let dot = |a: &[f64], b: &[f64]| -> f64 {
                pixels
                    .iter()
                    .map(|&j| (0..3).map(|c| a[3 * j + c] * b[3 * j + c]).sum::<f64>())
                    .sum()
            };
            let pp = dot(&p, &p);
            let scale = if pp > 0.0 { dot(&p, &g) / pp } else { 0.0 };
            for &j in &pixels {
                let dist = |k: f64| {
                    (0..3)
                        .map(|c| (k * p[3 * j + c] - g[3 * j + c]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                };
                self.aligned += dist(scale);
                self.raw += dist(1.0);
            }
            self.pixels += pixels.len() as f64;
        }
    }

    /// `point_error_aligned` and `point_error` (normalised units); empty when no pixel was
    /// counted.
    pub fn summary(&self) -> Vec<(String, f64)> {
        if self.pixels == 0.0 {
            return Vec::new();
        }
        vec![
            ("point_error_aligned".into(), self.aligned / self.pixels),
            ("point_error".into(), self.raw / self.pixels),
        ]
    }
}

/// Running camera accuracy of the views after the first, relative to view 0.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraAccuracy {
    rotation_deg: f64,
    translation: f64,
    views: usize,
}

impl CameraAccuracy {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds predicted and ground-truth camera-from-view-0 extrinsics `[B, S, 3, 4]` (the same
    /// units); view 0 of every sample is skipped (the identity on both sides).
    pub fn add(&mut self, pred: Tensor<4>, gt: Tensor<4>) {
        let [b, s, _, _] = pred.dims();
        let (p, g) = (host(pred), host(gt));
        for i in 0..b {
            for v in 1..s {
                let at = |m: &[f64], r: usize, c: usize| m[((i * s + v) * 3 + r) * 4 + c];
                let rp = nalgebra::Matrix3::from_fn(|r, c| at(&p, r, c));
                let rg = nalgebra::Matrix3::from_fn(|r, c| at(&g, r, c));
                let tp = nalgebra::Vector3::from_fn(|r, _| at(&p, r, 3));
                let tg = nalgebra::Vector3::from_fn(|r, _| at(&g, r, 3));
                let angle = opt_geometry::geodesic_angle(&rp, &rg).to_degrees();
                let dist = (tp - tg).norm();
                if angle.is_finite() && dist.is_finite() {
                    self.rotation_deg += angle;
                    self.translation += dist;
                    self.views += 1;
                }
            }
        }
    }

    /// `camera_rot_deg` and `camera_trans` (normalised units), means over the views counted;
    /// empty when none was (single-view samples).
    pub fn summary(&self) -> Vec<(String, f64)> {
        if self.views == 0 {
            return Vec::new();
        }
        let n = self.views as f64;
        vec![
            ("camera_rot_deg".into(), self.rotation_deg / n),
            ("camera_trans".into(), self.translation / n),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn summary(acc: &DepthAccuracy) -> std::collections::BTreeMap<String, f64> {
        acc.summary().into_iter().collect()
    }

    #[test]
    fn abs_rel_and_delta_of_scaled_predictions() {
        let device = Device::flex();
        let gt = Tensor::<4>::random([1, 2, 4, 5], Distribution::Uniform(0.5, 1.5), &device);
        let valid = gt.clone().greater_elem(0.0);
        // The object is the left half of every frame.
        let object = Tensor::<4>::ones([1, 2, 4, 2], &device);
        let object = Tensor::cat(vec![object, Tensor::zeros([1, 2, 4, 3], &device)], 3);
        for (scale, abs_rel, delta) in [(1.0, 0.0, 100.0), (1.1, 0.1, 100.0), (1.3, 0.3, 0.0)] {
            let mut acc = DepthAccuracy::new();
            acc.add(
                gt.clone() * scale,
                gt.clone(),
                valid.clone(),
                object.clone(),
            );
            let s = summary(&acc);
            assert!((s["depth_abs_rel"] - abs_rel).abs() < 1e-5, "{s:?}");
            assert!((s["depth_abs_rel_object"] - abs_rel).abs() < 1e-5, "{s:?}");
            assert!((s["depth_delta_1.25"] - delta).abs() < 1e-9, "{s:?}");
            // A uniformly scaled prediction is exact once the sample's scale is granted.
            assert!(s["depth_abs_rel_aligned"].abs() < 1e-6, "{s:?}");
            assert!(s["depth_abs_rel_view_aligned"].abs() < 1e-6, "{s:?}");
            assert!(s["depth_abs_rel_object_aligned"].abs() < 1e-6, "{s:?}");
            assert_eq!(acc.pixels(), 40);
        }
        // The object 20 % too far against an exact background: the crop's median scale cannot
        // undo that, the object's own can.
        let mut acc = DepthAccuracy::new();
        let pred = gt.clone() * (object.clone() * 0.2 + 1.0);
        acc.add(pred, gt.clone(), valid.clone(), object.clone());
        let s = summary(&acc);
        assert!((s["depth_abs_rel_object"] - 0.2).abs() < 1e-5, "{s:?}");
        assert!(s["depth_abs_rel_object_aligned"].abs() < 1e-6, "{s:?}");
        assert!(s["depth_abs_rel_aligned"] > 0.05, "{s:?}");
        // View 1 20 % too far, view 0 exact: one scale per sample cannot undo that, one per
        // view can.
        let mut acc = DepthAccuracy::new();
        let view_one = Tensor::cat(
            vec![
                Tensor::<4>::zeros([1, 1, 4, 5], &device),
                Tensor::<4>::ones([1, 1, 4, 5], &device),
            ],
            1,
        );
        acc.add(gt.clone() * (view_one * 0.2 + 1.0), gt, valid, object);
        let s = summary(&acc);
        assert!((s["depth_abs_rel"] - 0.1).abs() < 1e-5, "{s:?}");
        assert!(s["depth_abs_rel_aligned"] > 0.05, "{s:?}");
        assert!(s["depth_abs_rel_view_aligned"].abs() < 1e-6, "{s:?}");
    }

    #[test]
    fn camera_errors_of_the_views_after_the_first() {
        let device = Device::flex();
        let angle = 10f64.to_radians();
        let (c, sn) = (angle.cos() as f32, angle.sin() as f32);
        // View 1 of the prediction is turned 10° about z and shifted by 0.5 from the truth.
        let gt = Tensor::<4>::from_floats(
            [[
                [
                    [1.0, 0.0, 0.0, 0.0],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                ],
                [
                    [1.0, 0.0, 0.0, 1.0],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                ],
            ]],
            &device,
        );
        let pred = Tensor::<4>::from_floats(
            [[
                [
                    [1.0, 0.0, 0.0, 0.0],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                ],
                [[c, -sn, 0.0, 1.5], [sn, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            ]],
            &device,
        );
        let mut acc = CameraAccuracy::new();
        acc.add(pred, gt.clone());
        let s: std::collections::BTreeMap<String, f64> = acc.summary().into_iter().collect();
        assert!((s["camera_rot_deg"] - 10.0).abs() < 1e-4, "{s:?}");
        assert!((s["camera_trans"] - 0.5).abs() < 1e-6, "{s:?}");
        let mut single = CameraAccuracy::new();
        single.add(gt.clone().narrow(1, 0, 1), gt.narrow(1, 0, 1));
        assert!(single.summary().is_empty());
    }

    #[test]
    fn the_point_error_is_aligned_by_the_least_squares_scale() {
        let device = Device::flex();
        // Two pixels of one sample: the prediction is the ground truth at half scale, plus a
        // third pixel that is not valid.
        let gt = Tensor::<1>::from_floats([2.0, 0.0, 0.0, 0.0, 4.0, 0.0, 9.0, 9.0, 9.0], &device)
            .reshape([1, 1, 1, 3, 3]);
        let pred = gt.clone() * 0.5;
        let valid = Tensor::<1, Bool>::from_bool(
            burn::tensor::TensorData::from([true, true, false]),
            &device,
        )
        .reshape([1, 1, 1, 3]);
        let mut acc = PointAccuracy::default();
        acc.add(pred, gt, valid);
        let s: std::collections::BTreeMap<String, f64> = acc.summary().into_iter().collect();
        assert!(s["point_error_aligned"].abs() < 1e-9, "{s:?}");
        // Unaligned: half of each valid point's norm, (1 + 2) / 2.
        assert!((s["point_error"] - 1.5).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn the_aligned_abs_rel_takes_each_samples_median_scale() {
        let device = Device::flex();
        // Sample 0 is predicted at twice the scale, sample 1 at half, except that one of sample
        // 1's three valid pixels is 50 % too deep after that scale; sample 1's fourth pixel is
        // not valid.
        let gt = Tensor::<4>::from_floats(
            [[[[1.0, 2.0], [3.0, 4.0]]], [[[1.0, 2.0], [4.0, 5.0]]]],
            &device,
        );
        let pred = Tensor::<4>::from_floats(
            [[[[2.0, 4.0], [6.0, 8.0]]], [[[0.5, 1.0], [3.0, 0.0]]]],
            &device,
        );
        let valid = Tensor::<4>::from_floats(
            [[[[1.0, 1.0], [1.0, 1.0]]], [[[1.0, 1.0], [1.0, 0.0]]]],
            &device,
        )
        .greater_elem(0.5);
        let mut acc = DepthAccuracy::new();
        acc.add(pred, gt, valid, Tensor::zeros([2, 1, 2, 2], &device));
        let s = summary(&acc);
        // Sample 1: medians 2 and 1, scale 2: errors 0, 0 and |6 − 4| / 4 over 7 pixels.
        assert!(
            (s["depth_abs_rel_aligned"] - 0.5 / 7.0).abs() < 1e-9,
            "{s:?}"
        );
        assert!(s["depth_abs_rel"] > 0.4, "{s:?}");
    }

    #[test]
    fn invalid_pixels_do_not_count() {
        let device = Device::flex();
        let gt = Tensor::<4>::ones([1, 1, 2, 2], &device);
        let pred = Tensor::<4>::from_floats([[[[1.0, 2.0], [1.0, 1.0]]]], &device);
        let valid =
            Tensor::<4>::from_floats([[[[1.0, 0.0], [1.0, 1.0]]]], &device).greater_elem(0.5);
        let mut acc = DepthAccuracy::new();
        acc.add(pred, gt, valid, Tensor::zeros([1, 1, 2, 2], &device));
        let s = summary(&acc);
        assert_eq!(s["depth_abs_rel"], 0.0);
        assert!(!s.contains_key("depth_abs_rel_object"));
        assert_eq!(acc.pixels(), 3);
        assert!(DepthAccuracy::new().summary().is_empty());
    }
}
