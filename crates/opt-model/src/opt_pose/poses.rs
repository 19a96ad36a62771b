//! Poses from an [`OptPoseOutput`], solved on the host: the absolute SA(3) pose of every
//! frame, the evaluation script's final poses, the metric scale, and the relative SE(3) pose
//! between views by the paper's two-step Umeyama.

use burn::tensor::Tensor;
use nalgebra::{Matrix3, Vector3};
use opt_geometry::batched::{depth_to_camera_points, homogeneous};
use opt_geometry::{
    CanonicalFit, CanonicalRelative, CanonicalView, GeometryError, RelativePose, RelativeRansac,
    Sa3, SymmetryCodes, ViewCorrespondences, canonical_relative_pose, two_step_relative_pose,
    two_step_relative_pose_ransac,
};
use opt_kernels::reduce::Reductions;

use super::OptPoseOutput;
use crate::object::gather_pixels;

use opt_kernels::host::values_f64 as host_f64;

/// The two-step relative pose frame 0 → s of every sample from the point map `pm` and the
/// camera-frame depth points `cam` (`[B, S, N, 3]`) of the same pixels, weighted by `conf`
/// (`[B, S, N]`), on the pixels `keep` marks (`[B·S·N]`, all when `None`); each tensor is read
/// to the host once.
fn two_step_per_frame(
    pm: Tensor<4>,
    cam: Tensor<4>,
    conf: Tensor<3>,
    keep: Option<&[bool]>,
    solve: impl Fn(
        ViewCorrespondences<'_>,
        ViewCorrespondences<'_>,
    ) -> Result<RelativePose, GeometryError>,
) -> Vec<Vec<Result<RelativePose, GeometryError>>> {
    let [b, s, n, _] = pm.dims();
    let (pm, cam, conf) = (host_f64(pm), host_f64(cam), host_f64(conf));
    let view = |i: usize, f: usize| {
        let base = (i * s + f) * n;
        let point = |v: &[f64], p: usize| Vector3::new(v[p * 3], v[p * 3 + 1], v[p * 3 + 2]);
        let pixels: Vec<usize> = (base..base + n)
            .filter(|&p| keep.is_none_or(|k| k[p]))
            .collect();
        (
            pixels.iter().map(|&p| point(&pm, p)).collect::<Vec<_>>(),
            pixels.iter().map(|&p| point(&cam, p)).collect::<Vec<_>>(),
            pixels.iter().map(|&p| conf[p]).collect::<Vec<_>>(),
        )
    };
    (0..b)
        .map(|i| {
            let (pm0, d0, w0) = view(i, 0);
            (1..s)
                .map(|f| {
                    let (pmq, dq, wq) = view(i, f);
                    solve(
                        ViewCorrespondences {
                            point_map: &pm0,
                            depth_points: &d0,
                            weights: Some(&w0),
                        },
                        ViewCorrespondences {
                            point_map: &pmq,
                            depth_points: &dq,
                            weights: Some(&wq),
                        },
                    )
                })
                .collect()
        })
        .collect()
}

impl OptPoseOutput {
    /// The HouseCat6D evaluation script's final pose of every frame (`test_abs_housecat6d.py`):
    /// the pose head's rotation with the absolute-scale head's translation and size —
    /// `pred_RTs` = `[[R·‖size‖, t], [0 0 0 1]]` `[B, S, 4, 4]` and `pred_scales` =
    /// `size / ‖size‖` `[B, S, 3]`. `None` without the absolute-scale head's output.
    pub fn test_script_poses(&self) -> Option<(Tensor<4>, Tensor<3>)> {
        let abs = self.absolute_scale.as_ref()?;
        let (t, size) = (abs.translation.clone(), abs.size.clone());
        let [b, s, _] = t.dims();
        let norm = size.clone().square().sum_over(2).sqrt(); // [B, S, 1]
        let rs = self.object.pose.rotation.clone()
            * norm.clone().reshape([b, s, 1, 1]).expand([b, s, 3, 3]);
        Some((homogeneous(rs, t), size / norm.expand([b, s, 3])))
    }

    /// The metric scale per sample: the derived scale (RGB-D) or `exp(log ŝ)` of frame 0 (RGB),
    /// `None` without either head's output.
    pub fn metric_scale(&self) -> Option<Vec<f64>> {
        let t = match (&self.absolute_scale, &self.relative_scale) {
            (Some(abs), _) => abs.derived_scale.clone(),
            (None, Some(rel)) => rel.log_scale.clone().exp(),
            (None, None) => return None,
        };
        let [b, s] = t.dims();
        let v = t.into_data().convert::<f32>().try_into_vec::<f32>().ok()?;
        Some((0..b).map(|i| v[i * s] as f64).collect())
    }

    /// The absolute SA(3) pose of the object in every frame's camera, `[B][S]`: the pose head's
    /// pose (frame 0) carried to frame s by the predicted camera, `T_s = E_s · T_0`. In metres
    /// when `scale` (per sample, e.g. [`Self::metric_scale`]) is given, otherwise in the
    /// normalised units.
    pub fn absolute_poses(&self, scale: Option<&[f64]>) -> Vec<Vec<Sa3>> {
        let pose = &self.object.pose;
        let [b, s, _, _] = pose.rotation.dims();
        let rot = host_f64(pose.rotation.clone());
        let tr = host_f64(pose.translation.clone());
        let sz = host_f64(pose.size.clone());
        let ext = host_f64(self.geometry.extrinsics.clone());
        let mv = self.pose_frame_zero();
        (0..b)
            .map(|i| {
                let k = scale.map(|v| v[i]).unwrap_or(1.0);
                (0..s)
                    .map(|f| {
                        let src = if mv { i * s } else { i * s + f };
                        let r0 = Matrix3::from_fn(|r, c| rot[src * 9 + r * 3 + c]);
                        let t0 = Vector3::from_fn(|r, _| tr[src * 3 + r]);
                        let size = Vector3::from_fn(|r, _| sz[src * 3 + r] * k);
                        let e = &ext[(i * s + f) * 12..(i * s + f + 1) * 12];
                        let er = Matrix3::from_fn(|r, c| e[r * 4 + c]);
                        let et = Vector3::new(e[3], e[7], e[11]);
                        let (rotation, translation) = if mv {
                            (er * r0, (er * t0 + et) * k)
                        } else {
                            (r0, t0 * k)
                        };
                        Sa3 {
                            rotation,
                            translation,
                            size,
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Whether the pose is one canonical → frame-0 pose repeated over the views.
    fn pose_frame_zero(&self) -> bool {
        let pose = &self.object.pose;
        let [_, s, _, _] = pose.rotation.dims();
        if s < 2 {
            return false;
        }
        let r = pose.rotation.clone();
        let d = (r.clone().narrow(1, 0, 1) - r.narrow(1, 1, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        let t = pose.translation.clone();
        let dt = (t.clone().narrow(1, 0, 1) - t.narrow(1, 1, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        d == 0.0 && dt == 0.0
    }

    /// The relative SE(3) pose of the object from frame 0 to every other frame as the reference
    /// evaluates RGB-D pairs (`test_rel_pose_*.py`): over every object pixel with sensor depth,
    /// the point map → the back-projected **sensor** depth of frame 0 as Sim(3), then the
    /// calibrated point map of frame s → frame s's sensor depth points as SE(3), both with the
    /// reference's RANSAC ([`RelativeRansac`]) and the point-map confidence as weights. Metric
    /// (the sensor's metres). `sensor_depth` and `masks` `[B, S, H, W]`, `intrinsics`
    /// `[B, S, 3, 3]` of the crops. `[B][S − 1]`; an error names the degenerate frame.
    pub fn relative_poses_rgbd(
        &self,
        sensor_depth: Tensor<4>,
        intrinsics: Tensor<4>,
        masks: Tensor<4>,
        ransac: &RelativeRansac,
    ) -> Vec<Vec<Result<RelativePose, GeometryError>>> {
        let [b, s, h, w, _] = self.geometry.world_points.dims();
        let n = h * w;
        let keep: Vec<bool> = host_f64(
            sensor_depth
                .clone()
                .greater_elem(0.0)
                .bool_and(masks.greater_elem(0.5))
                .float(),
        )
        .into_iter()
        .map(|v| v > 0.5)
        .collect();
        two_step_per_frame(
            self.geometry.world_points.clone().reshape([b, s, n, 3]),
            depth_to_camera_points(sensor_depth, intrinsics).reshape([b, s, n, 3]),
            self.geometry.world_points_conf.clone().reshape([b, s, n]),
            Some(&keep),
            |a, q| two_step_relative_pose_ransac(a, q, ransac),
        )
    }

    /// The relative SE(3) pose of the object from frame 0 to every other frame through its
    /// canonical frame (`opt_geometry::canonical`): each view's predicted keypoint NOCS against
    /// the keypoints in that view's camera frame — the keypoint detector's heat map over the
    /// sampled pixels' **sensor** depth points (`sensor_depth` `[B, S, H, W]`, metres;
    /// `intrinsics` `[B, S, 3, 3]` of the crops), pixels without depth left out and each
    /// keypoint weighted by the heat it keeps. `symmetry` (one per sample) makes the relative
    /// rotation the smallest the object's symmetry allows. `[B][S − 1]`; an error names the
    /// degenerate frame.
    pub fn relative_poses_canonical(
        &self,
        sensor_depth: Tensor<4>,
        intrinsics: Tensor<4>,
        symmetry: &[SymmetryCodes],
        fit: CanonicalFit,
    ) -> Vec<Vec<Result<CanonicalRelative, GeometryError>>> {
        let cam = gather_pixels(
            depth_to_camera_points(sensor_depth, intrinsics),
            self.points.choose.clone(),
        );
        let [b, s, m, k] = self.object.heat_map.dims();
        let (cam, heat, nocs) = (
            host_f64(cam),
            host_f64(self.object.heat_map.clone()),
            host_f64(self.object.nocs.clone()),
        );
        let view = |i: usize, f: usize| {
            let frame = i * s + f;
            let points = &cam[frame * k * 3..(frame + 1) * k * 3];
            let valid = |p: usize| points[p * 3 + 2] > 0.0 && points[p * 3 + 2].is_finite();
            let mut camera_points = Vec::with_capacity(m);
            let mut weights = Vec::with_capacity(m);
            for key in 0..m {
                let h = &heat[(frame * m + key) * k..(frame * m + key + 1) * k];
                let (mut sum, mut mass) = (Vector3::zeros(), 0.0);
                for p in (0..k).filter(|&p| valid(p)) {
                    sum += Vector3::new(points[p * 3], points[p * 3 + 1], points[p * 3 + 2]) * h[p];
                    mass += h[p];
                }
                camera_points.push(if mass > 0.0 { sum / mass } else { sum });
                weights.push(mass);
            }
            let c = &nocs[frame * m * 3..(frame + 1) * m * 3];
            let nocs: Vec<Vector3<f64>> = (0..m)
                .map(|key| Vector3::new(c[key * 3], c[key * 3 + 1], c[key * 3 + 2]))
                .collect();
            (nocs, camera_points, weights)
        };
        (0..b)
            .map(|i| {
                let (n0, x0, w0) = view(i, 0);
                let anchor = CanonicalView {
                    nocs: &n0,
                    camera_points: &x0,
                    weights: Some(&w0),
                };
                let codes = symmetry.get(i).copied().unwrap_or(SymmetryCodes::NONE);
                (1..s)
                    .map(|f| {
                        let (nq, xq, wq) = view(i, f);
                        let query = CanonicalView {
                            nocs: &nq,
                            camera_points: &xq,
                            weights: Some(&wq),
                        };
                        canonical_relative_pose(anchor, query, fit, codes)
                    })
                    .collect()
            })
            .collect()
    }

    /// The relative SE(3) pose of the object from frame 0 to every other frame by the paper's
    /// two-step weighted Umeyama (point map → frame-0 depth as Sim(3), then the calibrated
    /// query points → the query's depth as SE(3)), weighted by the point-map confidence, on the
    /// sampled pixels. `[B][S − 1]`; an error names the degenerate frame.
    pub fn relative_poses(&self) -> Vec<Vec<Result<RelativePose, GeometryError>>> {
        let conf = gather_pixels(
            self.geometry
                .world_points_conf
                .clone()
                .unsqueeze_dim::<5>(4),
            self.points.choose.clone(),
        );
        let [b, s, k, _] = conf.dims();
        two_step_per_frame(
            self.points.points_pm.clone(),
            self.points.points_cam.clone(),
            conf.reshape([b, s, k]),
            None,
            two_step_relative_pose,
        )
    }
}
