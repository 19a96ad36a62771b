//! Batched geometry on Burn tensors, for what the model and the losses differentiate.
//!
//! Every function takes tensors on any device and works under autodiff. Each follows the
//! reference implementation it replaces operation for operation (named per function), so that
//! outputs match the PyTorch code to float32 round-off. Host-side (`f64`, nalgebra) versions of
//! the same conventions are in [`crate::rotation`] and [`crate::camera`].

use burn::tensor::{Int, Tensor};

use crate::camera::ImageSize;
use opt_kernels::reduce::Reductions;

/// Norm floor of the 6D normalisation (AG-Pose / OPT-Pose `normalize_vector`).
const SIX_D_EPS: f32 = 1e-8;

fn normalize_last(v: Tensor<2>) -> Tensor<2> {
    let norm = v.clone().square().sum_over(1).sqrt().clamp_min(SIX_D_EPS);
    v / norm
}

/// Rotations from the 6D representation, exactly as OPT-Pose's `Ortho6d2Mat(a, b)`:
/// `y = b/max(‖b‖, 1e-8)`, `z = normalise(a × y)`, `x = y × z`, `R = [x y z]` (columns).
///
/// `r6`: `[N, 6]` = `[a(3), b(3)]`. Returns `[N, 3, 3]`.
pub fn rotation_6d_to_matrix(r6: Tensor<2>) -> Tensor<3> {
    let a = r6.clone().narrow(1, 0, 3);
    let b = r6.narrow(1, 3, 3);
    let y = normalize_last(b);
    let z = normalize_last(a.cross(y.clone(), 1));
    let x = y.clone().cross(z.clone(), 1);
    Tensor::stack(vec![x, y, z], 2)
}

/// The 6D representation `[x, y]` (first two columns) of rotations `[N, 3, 3]` → `[N, 6]`.
pub fn matrix_to_rotation_6d(rotation: Tensor<3>) -> Tensor<2> {
    let [n, _, _] = rotation.dims();
    let x = rotation.clone().narrow(2, 0, 1).reshape([n, 3]);
    let y = rotation.narrow(2, 1, 1).reshape([n, 3]);
    Tensor::cat(vec![x, y], 1)
}

/// Rotation matrices of quaternions `[N, 4]` (`x, y, z, w`), as VGGT's `quat_to_mat`
/// (which does not require unit norm: `2/‖q‖²` scales the products). Returns `[N, 3, 3]`.
pub fn quaternion_to_matrix(q: Tensor<2>) -> Tensor<3> {
    let [n, _] = q.dims();
    let c = |k: usize| q.clone().narrow(1, k, 1);
    let (i, j, k, r) = (c(0), c(1), c(2), c(3));
    let two_s = q.clone().square().sum_over(1).recip().mul_scalar(2.0);
    let one = || Tensor::ones_like(&two_s);
    let entries = vec![
        one() - two_s.clone() * (j.clone() * j.clone() + k.clone() * k.clone()),
        two_s.clone() * (i.clone() * j.clone() - k.clone() * r.clone()),
        two_s.clone() * (i.clone() * k.clone() + j.clone() * r.clone()),
        two_s.clone() * (i.clone() * j.clone() + k.clone() * r.clone()),
        one() - two_s.clone() * (i.clone() * i.clone() + k.clone() * k.clone()),
        two_s.clone() * (j.clone() * k.clone() - i.clone() * r.clone()),
        two_s.clone() * (i.clone() * k.clone() - j.clone() * r.clone()),
        two_s.clone() * (j.clone() * k.clone() + i.clone() * r.clone()),
        one() - two_s * (i.clone() * i + j.clone() * j),
    ];
    Tensor::cat(entries, 1).reshape([n, 3, 3])
}

/// `sqrt(max(0, x))` with a zero gradient where `x ≤ 0` (PyTorch3D's `_sqrt_positive_part`).
fn sqrt_positive_part(x: Tensor<2>) -> Tensor<2> {
    let non_positive = x.clone().lower_equal_elem(0.0);
    x.mask_fill(non_positive.clone(), 1.0)
        .sqrt()
        .mask_fill(non_positive, 0.0)
}

/// Quaternions `[N, 4]` (`x, y, z, w`, `w ≥ 0`) of rotation matrices `[N, 3, 3]`, as VGGT's
/// `mat_to_quat` (PyTorch3D's algorithm: the best-conditioned of four candidates, chosen by the
/// largest `|q_i|`, then the sign standardised).
pub fn matrix_to_quaternion(rotation: Tensor<3>) -> Tensor<2> {
    let [n, _, _] = rotation.dims();
    let flat = rotation.reshape([n, 9]);
    let m = |k: usize| flat.clone().narrow(1, k, 1);
    let (m00, m01, m02) = (m(0), m(1), m(2));
    let (m10, m11, m12) = (m(3), m(4), m(5));
    let (m20, m21, m22) = (m(6), m(7), m(8));
    let one = Tensor::ones_like(&m00);
    let q_abs = sqrt_positive_part(Tensor::cat(
        vec![
            one.clone() + m00.clone() + m11.clone() + m22.clone(),
            one.clone() + m00.clone() - m11.clone() - m22.clone(),
            one.clone() - m00.clone() + m11.clone() - m22.clone(),
            one - m00 - m11 + m22,
        ],
        1,
    ));
    let qa = |k: usize| q_abs.clone().narrow(1, k, 1);
    // Rows: candidates computed from r, i, j, k respectively; columns: (r, i, j, k).
    let rows = [
        [
            qa(0).square(),
            m21.clone() - m12.clone(),
            m02.clone() - m20.clone(),
            m10.clone() - m01.clone(),
        ],
        [
            m21.clone() - m12.clone(),
            qa(1).square(),
            m10.clone() + m01.clone(),
            m02.clone() + m20.clone(),
        ],
        [
            m02.clone() - m20.clone(),
            m10.clone() + m01.clone(),
            qa(2).square(),
            m12.clone() + m21.clone(),
        ],
        [m10 - m01, m20 + m02, m21 + m12, qa(3).square()],
    ];
    let by_rijk: Vec<Tensor<2>> = rows
        .into_iter()
        .map(|row| Tensor::cat(row.to_vec(), 1))
        .collect();
    let by_rijk: Tensor<3> = Tensor::stack(by_rijk, 1); // [N, 4 candidates, 4 components]
    let denom = q_abs
        .clone()
        .clamp_min(0.1)
        .mul_scalar(2.0)
        .unsqueeze_dim::<3>(2);
    let candidates = by_rijk / denom;
    let best: Tensor<3, Int> = q_abs.argmax(1).unsqueeze_dim::<3>(2).repeat_dim(2, 4);
    let rijk = candidates.gather(1, best).reshape([n, 4]);
    let xyzw = Tensor::cat(vec![rijk.clone().narrow(1, 1, 3), rijk.narrow(1, 0, 1)], 1);
    let negative_w = xyzw
        .clone()
        .narrow(1, 3, 1)
        .lower_elem(0.0)
        .repeat_dim(1, 4);
    xyzw.clone().mask_where(negative_w, xyzw.neg())
}

/// Geodesic angle (radians) between rotations `[N, 3, 3]`: `arccos(clip((tr(R₁R₂ᵀ) − 1)/2))`.
/// Returns `[N]`. The gradient of `arccos` diverges at 0: losses that train towards identical
/// rotations use a Frobenius form instead.
pub fn geodesic_angle(r1: Tensor<3>, r2: Tensor<3>) -> Tensor<1> {
    let [n, _, _] = r1.dims();
    let trace = (r1 * r2).reshape([n, 9]).sum_over(1).reshape([n]);
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// VGGT's `extri_intri_to_pose_encoding` ("absT_quaR_FoV"): extrinsics `[B, S, 3, 4]`
/// (camera-from-world) and intrinsics `[B, S, 3, 3]` to `[B, S, 9]` =
/// `[t, q_xyzw, fov_h, fov_w]`.
pub fn pose_encoding_from_cameras(
    extrinsics: Tensor<4>,
    intrinsics: Tensor<4>,
    image: ImageSize,
) -> Tensor<3> {
    let [b, s, _, _] = extrinsics.dims();
    let rotation = extrinsics.clone().narrow(3, 0, 3).reshape([b * s, 3, 3]);
    let translation = extrinsics.narrow(3, 3, 1).reshape([b, s, 3]);
    let quat = matrix_to_quaternion(rotation).reshape([b, s, 4]);
    let k = intrinsics.reshape([b, s, 9]);
    let fx = k.clone().narrow(2, 0, 1);
    let fy = k.narrow(2, 4, 1);
    let fov_h = fy
        .recip()
        .mul_scalar(image.height as f64 / 2.0)
        .atan()
        .mul_scalar(2.0);
    let fov_w = fx
        .recip()
        .mul_scalar(image.width as f64 / 2.0)
        .atan()
        .mul_scalar(2.0);
    Tensor::cat(vec![translation, quat, fov_h, fov_w], 2)
}

/// VGGT's `pose_encoding_to_extri_intri`: `[B, S, 9]` to extrinsics `[B, S, 3, 4]` and
/// intrinsics `[B, S, 3, 3]` with the principal point at `(W/2, H/2)`.
pub fn cameras_from_pose_encoding(encoding: Tensor<3>, image: ImageSize) -> (Tensor<4>, Tensor<4>) {
    let [b, s, _] = encoding.dims();
    let translation = encoding.clone().narrow(2, 0, 3).reshape([b, s, 3, 1]);
    let quat = encoding.clone().narrow(2, 3, 4).reshape([b * s, 4]);
    let rotation = quaternion_to_matrix(quat).reshape([b, s, 3, 3]);
    let extrinsics = Tensor::cat(vec![rotation, translation], 3);
    let fov_h = encoding.clone().narrow(2, 7, 1);
    let fov_w = encoding.narrow(2, 8, 1);
    let fy = fov_h
        .div_scalar(2.0)
        .tan()
        .recip()
        .mul_scalar(image.height as f64 / 2.0);
    let fx = fov_w
        .div_scalar(2.0)
        .tan()
        .recip()
        .mul_scalar(image.width as f64 / 2.0);
    let zero = Tensor::zeros_like(&fx);
    let one = Tensor::ones_like(&fx);
    let cx = Tensor::full_like(&fx, image.width as f64 / 2.0);
    let cy = Tensor::full_like(&fx, image.height as f64 / 2.0);
    let intrinsics = Tensor::cat(
        vec![
            fx,
            zero.clone(),
            cx,
            zero.clone(),
            fy,
            cy,
            zero.clone(),
            zero,
            one,
        ],
        2,
    )
    .reshape([b, s, 3, 3]);
    (extrinsics, intrinsics)
}

/// The 4×4 homogeneous matrices `[[A, t], [0 0 0 1]]` `[B, S, 4, 4]` of linear parts `A`
/// `[B, S, 3, 3]` (for an SA(3) pose `R·s`) and translations `t` `[B, S, 3]`.
pub fn homogeneous(linear: Tensor<4>, translation: Tensor<3>) -> Tensor<4> {
    let [b, s, _, _] = linear.dims();
    let device = linear.device();
    let top = Tensor::cat(vec![linear, translation.unsqueeze_dim::<4>(3)], 3);
    let bottom = Tensor::<1>::from_floats([0.0, 0.0, 0.0, 1.0], &device)
        .reshape([1, 1, 1, 4])
        .expand([b, s, 1, 4]);
    Tensor::cat(vec![top, bottom], 2)
}

/// Back-projects depth maps `[B, S, H, W]` with intrinsics `[B, S, 3, 3]` to camera-frame
/// points `[B, S, H, W, 3]`: `x = (u − cx) z / fx`, `y = (v − cy) z / fy` (VGGT's
/// `depth_to_cam_coords_points`, OPT-Pose's `depth_to_cam_points_dense`).
pub fn depth_to_camera_points(depth: Tensor<4>, intrinsics: Tensor<4>) -> Tensor<5> {
    let [b, s, h, w] = depth.dims();
    let device = depth.device();
    let k = intrinsics.reshape([b, s, 9]);
    let entry = |i: usize| k.clone().narrow(2, i, 1).reshape([b, s, 1, 1]);
    let (fx, cx, fy, cy) = (entry(0), entry(2), entry(4), entry(5));
    let u = Tensor::<1, Int>::arange(0..w as i64, &device)
        .float()
        .reshape([1, 1, 1, w]);
    let v = Tensor::<1, Int>::arange(0..h as i64, &device)
        .float()
        .reshape([1, 1, h, 1]);
    let x = (u - cx) * depth.clone() / fx;
    let y = (v - cy) * depth.clone() / fy;
    Tensor::stack(vec![x, y, depth], 4)
}

/// Unit normals `[B, S, H, W, 3]` of camera-frame point maps `[B, S, H, W, 3]`, exactly as
/// OPT-Pose's `normals_from_cam_points_dense(·, flip_to_camera=True)`: forward differences with
/// the right/bottom border reflected, `n = (P − P_down) × (P − P_right)`, normalised with a
/// floor of 1e-8, flipped to face the camera. Needs `H, W ≥ 2`.
pub fn normals_from_camera_points(points: Tensor<5>) -> Tensor<5> {
    let [_, _, h, w, _] = points.dims();
    assert!(
        h >= 2 && w >= 2,
        "normals need point maps of at least 2×2, got {h}×{w}"
    );
    let eps = 1e-8;
    // Reflect padding by one: the value past the last column is column w − 2.
    let right = Tensor::cat(
        vec![
            points.clone().narrow(3, 1, w - 1),
            points.clone().narrow(3, w - 2, 1),
        ],
        3,
    );
    let down = Tensor::cat(
        vec![
            points.clone().narrow(2, 1, h - 1),
            points.clone().narrow(2, h - 2, 1),
        ],
        2,
    );
    let d_ver = points.clone() - right;
    let d_hor = points.clone() - down;
    let n = d_hor.cross(d_ver, 4);
    let n = n.clone() / n.square().sum_over(4).sqrt().clamp_min(eps);
    let view_dir = points.clone().neg() / points.square().sum_over(4).sqrt().clamp_min(eps);
    let flip = (n.clone() * view_dir).sum_over(4).lower_elem(0.0).float();
    n * (flip.mul_scalar(-2.0) + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Intrinsics, back_project_depth, encode_pose, normals_from_point_map};
    use crate::rotation::{self, matrix_from_axis_angle};
    use crate::transform::Se3;
    use burn::tensor::{Device, TensorData};
    use nalgebra::{Matrix3, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn device() -> Device {
        Device::flex()
    }

    fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn random_rotations(n: usize, seed: u64) -> Vec<Matrix3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out: Vec<Matrix3<f64>> = (0..n)
            .map(|_| {
                let v = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                matrix_from_axis_angle(
                    &(v.normalize() * rng.random_range(0.0..std::f64::consts::PI)),
                )
            })
            .collect();
        // The four branches of the candidate choice: identity and 180° about each axis.
        out.push(Matrix3::identity());
        for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
            out.push(matrix_from_axis_angle(&(axis * std::f64::consts::PI)));
        }
        out
    }

    fn rotations_tensor(rs: &[Matrix3<f64>]) -> Tensor<3> {
        let data: Vec<f32> = rs
            .iter()
            .flat_map(|r| r.transpose().iter().map(|v| *v as f32).collect::<Vec<_>>())
            .collect();
        Tensor::from_data(TensorData::new(data, [rs.len(), 3, 3]), &device())
    }

    #[test]
    fn six_d_matches_the_host_version() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let r6: Vec<[f64; 6]> = (0..32)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let flat: Vec<f32> = r6.iter().flatten().map(|v| *v as f32).collect();
        let out = to_vec(rotation_6d_to_matrix(Tensor::from_data(
            TensorData::new(flat, [32, 6]),
            &device(),
        )));
        for (i, r) in r6.iter().enumerate() {
            let host = rotation::rotation_from_6d(r).unwrap();
            for row in 0..3 {
                for col in 0..3 {
                    assert!((out[i * 9 + row * 3 + col] as f64 - host[(row, col)]).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn six_d_of_a_matrix_round_trips() {
        let rs = random_rotations(16, 2);
        let back = to_vec(rotation_6d_to_matrix(matrix_to_rotation_6d(
            rotations_tensor(&rs),
        )));
        let orig = to_vec(rotations_tensor(&rs));
        for (a, b) in back.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn quaternions_match_the_host_and_round_trip() {
        let rs = random_rotations(64, 3);
        let q = matrix_to_quaternion(rotations_tensor(&rs));
        let qv = to_vec(q.clone());
        for (i, r) in rs.iter().enumerate() {
            let host = rotation::quaternion_from_matrix(r);
            let dev: [f32; 4] = std::array::from_fn(|k| qv[i * 4 + k]);
            assert!(dev[3] >= 0.0);
            // q and −q coincide when w = 0 (180° rotations): compare up to sign there.
            let same = (0..4).all(|k| (dev[k] as f64 - host[k]).abs() < 1e-5);
            let opposite = (0..4).all(|k| (dev[k] as f64 + host[k]).abs() < 1e-5);
            assert!(
                same || (host[3].abs() < 1e-6 && opposite),
                "{i}: {dev:?} vs {host:?}"
            );
        }
        let back = to_vec(quaternion_to_matrix(q));
        let orig = to_vec(rotations_tensor(&rs));
        for (a, b) in back.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn geodesic_angle_of_known_offsets() {
        let base: Vec<_> = random_rotations(4, 4).into_iter().take(4).collect();
        let offsets = [0.5f64, 10.0, 90.0, 170.0];
        let rotated: Vec<_> = base
            .iter()
            .zip(offsets)
            .map(|(r, deg)| {
                matrix_from_axis_angle(&(Vector3::new(0.0, 0.6, 0.8) * deg.to_radians())) * r
            })
            .collect();
        let angles = to_vec(geodesic_angle(
            rotations_tensor(&rotated),
            rotations_tensor(&base),
        ));
        for (a, deg) in angles.iter().zip(offsets) {
            assert!((a.to_degrees() as f64 - deg).abs() < 0.05, "{a} vs {deg}");
        }
    }

    #[test]
    fn pose_encoding_matches_the_host_and_round_trips() {
        let size = ImageSize::new(280, 518);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (b, s) = (2, 3);
        let mut ext = Vec::new();
        let mut intr = Vec::new();
        let mut host_enc = Vec::new();
        for r in random_rotations(b * s - 4, 5).into_iter().take(b * s) {
            let e = Se3::new(
                r,
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(0.0..2.0),
                ),
            );
            let k = Intrinsics::new(
                rng.random_range(200.0..800.0),
                rng.random_range(200.0..800.0),
                259.0,
                140.0,
            )
            .unwrap();
            ext.extend(e.to_matrix3x4().transpose().iter().map(|v| *v as f32));
            intr.extend(k.matrix().transpose().iter().map(|v| *v as f32));
            host_enc.push(encode_pose(&e, &k, size));
        }
        let ext = Tensor::<4>::from_data(TensorData::new(ext, [b, s, 3, 4]), &device());
        let intr = Tensor::<4>::from_data(TensorData::new(intr, [b, s, 3, 3]), &device());
        let enc = pose_encoding_from_cameras(ext.clone(), intr.clone(), size);
        let ev = to_vec(enc.clone());
        for (i, h) in host_enc.iter().enumerate() {
            for k in 0..9 {
                let d = ev[i * 9 + k] as f64;
                // Quaternion sign is free at w = 0; the chosen test rotations avoid it except
                // the 180° ones, where both agree on w = 0 and may differ in sign.
                assert!(
                    (d - h[k]).abs() < 1e-4 || ((3..7).contains(&k) && h[6].abs() < 1e-6),
                    "{i}/{k}: {d} vs {}",
                    h[k]
                );
            }
        }
        let (ext2, intr2) = cameras_from_pose_encoding(enc, size);
        for (a, b) in to_vec(ext2).iter().zip(to_vec(ext)) {
            assert!((a - b).abs() < 1e-4);
        }
        // The principal point comes back at the image centre.
        for (a, b) in to_vec(intr2).iter().zip(to_vec(intr)) {
            assert!((a - b).abs() < 1e-2, "{a} vs {b}");
        }
    }

    #[test]
    fn back_projection_and_normals_match_the_host() {
        let (h, w) = (6, 8);
        let k = Intrinsics::new(40.0, 45.0, 4.0, 3.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let depth: Vec<f32> = (0..h * w).map(|_| rng.random_range(0.5f32..1.5)).collect();
        let d = Tensor::<4>::from_data(TensorData::new(depth.clone(), [1, 1, h, w]), &device());
        let kt: Vec<f32> = k.matrix().transpose().iter().map(|v| *v as f32).collect();
        let kt = Tensor::<4>::from_data(TensorData::new(kt, [1, 1, 3, 3]), &device());
        let points = depth_to_camera_points(d, kt);
        let pv = to_vec(points.clone());
        let host = back_project_depth(&depth, ImageSize::new(h, w), &k).unwrap();
        for (i, p) in host.points.iter().enumerate() {
            for c in 0..3 {
                assert!((pv[i * 3 + c] - p[c]).abs() < 1e-5);
            }
        }
        let nv = to_vec(normals_from_camera_points(points));
        let host_n = normals_from_point_map(&host).unwrap();
        for (i, n) in host_n.points.iter().enumerate() {
            assert!(host_n.valid[i]);
            for c in 0..3 {
                assert!(
                    (nv[i * 3 + c] - n[c]).abs() < 1e-4,
                    "pixel {i}: {:?} vs {n:?}",
                    &nv[i * 3..i * 3 + 3]
                );
            }
        }
    }
}
