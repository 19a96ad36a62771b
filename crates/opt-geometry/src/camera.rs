//! Pinhole cameras on the host: intrinsics, VGGT's pose encoding, back-projection of depth maps
//! and surface normals.
//!
//! Conventions (docs/conventions.md): OpenCV camera frame (x right, y down, z forward);
//! extrinsics are camera-from-world; pixel `(u, v)` is column `u`, row `v`, with integer
//! coordinates at pixel centres as VGGT's `depth_to_cam_coords_points` uses them; image buffers
//! are row-major, index `v · width + u`.

use nalgebra::{Matrix3, Vector3};

use crate::error::{GeometryError, Result};
use crate::rotation::{matrix_from_quaternion, quaternion_from_matrix};
use crate::transform::Se3;

/// Image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ImageSize {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

impl ImageSize {
    /// A size from rows and columns.
    pub fn new(height: usize, width: usize) -> Self {
        Self { height, width }
    }

    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.height * self.width
    }
}

/// Pinhole intrinsics `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` (pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Intrinsics {
    /// Intrinsics with positive, finite focal lengths and a finite principal point.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self> {
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(GeometryError::InvalidCamera {
                reason: format!("focal lengths must be positive and finite, got fx={fx}, fy={fy}"),
            });
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(GeometryError::InvalidCamera {
                reason: format!("principal point must be finite, got ({cx}, {cy})"),
            });
        }
        Ok(Self { fx, fy, cx, cy })
    }

    /// Reads a 3×3 K, which must have zero skew and last row `[0, 0, 1]`.
    pub fn from_matrix(k: &Matrix3<f64>) -> Result<Self> {
        if k[(0, 1)] != 0.0
            || k[(1, 0)] != 0.0
            || k[(2, 0)] != 0.0
            || k[(2, 1)] != 0.0
            || k[(2, 2)] != 1.0
        {
            return Err(GeometryError::InvalidCamera {
                reason: format!("K must be [[fx,0,cx],[0,fy,cy],[0,0,1]], got {k:?}"),
            });
        }
        Self::new(k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)])
    }

    /// The 3×3 matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Intrinsics with the principal point at the image centre `(W/2, H/2)` and the given
    /// fields of view (radians) — VGGT's decoding.
    pub fn from_fov(fov_h: f64, fov_w: f64, image: ImageSize) -> Result<Self> {
        let fy = (image.height as f64 / 2.0) / (fov_h / 2.0).tan();
        let fx = (image.width as f64 / 2.0) / (fov_w / 2.0).tan();
        Self::new(fx, fy, image.width as f64 / 2.0, image.height as f64 / 2.0)
    }

    /// Vertical and horizontal fields of view `(fov_h, fov_w)` in radians for an image size:
    /// `fov_h = 2 atan((H/2)/fy)`, `fov_w = 2 atan((W/2)/fx)`.
    pub fn fov(&self, image: ImageSize) -> (f64, f64) {
        (
            2.0 * ((image.height as f64 / 2.0) / self.fy).atan(),
            2.0 * ((image.width as f64 / 2.0) / self.fx).atan(),
        )
    }

    /// Pixel of a camera-frame point, `None` behind or on the camera plane.
    pub fn project(&self, point: &Vector3<f64>) -> Option<(f64, f64)> {
        (point.z > 0.0).then(|| {
            (
                self.fx * point.x / point.z + self.cx,
                self.fy * point.y / point.z + self.cy,
            )
        })
    }

    /// Camera-frame point of pixel `(u, v)` at depth `z` (metres along the optical axis).
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }
}

/// VGGT's 9-number camera encoding `[t(3), q_xyzw(4), fov_h, fov_w]` ("absT_quaR_FoV").
pub type PoseEncoding = [f64; 9];

/// Encodes camera-from-world extrinsics and intrinsics for an image size.
pub fn encode_pose(extrinsics: &Se3, intrinsics: &Intrinsics, image: ImageSize) -> PoseEncoding {
    let q = quaternion_from_matrix(&extrinsics.rotation);
    let (fov_h, fov_w) = intrinsics.fov(image);
    let t = extrinsics.translation;
    [t.x, t.y, t.z, q[0], q[1], q[2], q[3], fov_h, fov_w]
}

/// Decodes a pose encoding: extrinsics and intrinsics with the principal point at the image
/// centre.
pub fn decode_pose(encoding: &PoseEncoding, image: ImageSize) -> Result<(Se3, Intrinsics)> {
    if let Some(index) = encoding.iter().position(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "pose encoding",
            index,
        });
    }
    let rotation = matrix_from_quaternion(&[encoding[3], encoding[4], encoding[5], encoding[6]])?;
    let translation = Vector3::new(encoding[0], encoding[1], encoding[2]);
    let (fov_h, fov_w) = (encoding[7], encoding[8]);
    let fov_ok = |f: f64| f > 0.0 && f < std::f64::consts::PI;
    if !fov_ok(fov_h) || !fov_ok(fov_w) {
        return Err(GeometryError::InvalidCamera {
            reason: format!("fields of view must lie in (0, π), got fov_h={fov_h}, fov_w={fov_w}"),
        });
    }
    Ok((
        Se3::new(rotation, translation),
        Intrinsics::from_fov(fov_h, fov_w, image)?,
    ))
}

/// Camera-frame points of an image, with the pixels where they are defined.
#[derive(Debug, Clone, PartialEq)]
pub struct PointMap {
    /// Size of the image.
    pub size: ImageSize,
    /// One point per pixel, row-major (zeros where invalid).
    pub points: Vec<Vector3<f32>>,
    /// Whether the pixel has a point.
    pub valid: Vec<bool>,
}

impl PointMap {
    /// The point of pixel `(u, v)` if it is valid.
    pub fn get(&self, u: usize, v: usize) -> Option<Vector3<f32>> {
        let i = v * self.size.width + u;
        self.valid[i].then(|| self.points[i])
    }
}

/// Back-projects a depth map (metres, row-major `height × width`) to camera-frame points.
/// Pixels with depth ≤ 0 or non-finite depth (missing sensor data) are invalid.
pub fn back_project_depth(
    depth: &[f32],
    size: ImageSize,
    intrinsics: &Intrinsics,
) -> Result<PointMap> {
    if depth.len() != size.pixels() {
        return Err(GeometryError::ShapeMismatch {
            what: "depth map",
            got: depth.len(),
            expected: size.pixels(),
            width: size.width,
            height: size.height,
        });
    }
    let mut points = Vec::with_capacity(depth.len());
    let mut valid = Vec::with_capacity(depth.len());
    for v in 0..size.height {
        for u in 0..size.width {
            let z = depth[v * size.width + u];
            if z.is_finite() && z > 0.0 {
                let p = intrinsics.unproject(u as f64, v as f64, z as f64);
                points.push(p.cast::<f32>());
                valid.push(true);
            } else {
                points.push(Vector3::zeros());
                valid.push(false);
            }
        }
    }
    Ok(PointMap {
        size,
        points,
        valid,
    })
}

/// Unit surface normals of a camera-frame point map, facing the camera.
///
/// The same differences as OPT-Pose's `normals_from_cam_points_dense` (and
/// [`crate::batched::normals_from_camera_points`]): `n = (P − P_down) × (P − P_right)`, the
/// neighbour beyond the last row/column reflected (`P_right = P(u − 1)` there), normalised, and
/// flipped so that `n · (−P) ≥ 0`. A normal is invalid where the pixel or a neighbour it uses
/// has no point, or where the cross product vanishes. Images need at least 2×2 pixels.
pub fn normals_from_point_map(map: &PointMap) -> Result<PointMap> {
    let ImageSize { height, width } = map.size;
    if height < 2 || width < 2 {
        return Err(GeometryError::ShapeMismatch {
            what: "point map for normals (needs at least 2×2)",
            got: map.points.len(),
            expected: 4,
            width,
            height,
        });
    }
    let mut points = vec![Vector3::zeros(); map.points.len()];
    let mut valid = vec![false; map.points.len()];
    for v in 0..height {
        for u in 0..width {
            let right = if u + 1 < width { u + 1 } else { u - 1 };
            let down = if v + 1 < height { v + 1 } else { v - 1 };
            let (Some(p), Some(pr), Some(pd)) =
                (map.get(u, v), map.get(right, v), map.get(u, down))
            else {
                continue;
            };
            let n = (p - pd).cross(&(p - pr));
            let norm = n.norm();
            if norm.is_nan() || norm <= 1e-12 {
                continue;
            }
            let mut n = n / norm;
            if n.dot(&(-p)) < 0.0 {
                n = -n;
            }
            points[v * width + u] = n;
            valid[v * width + u] = true;
        }
    }
    Ok(PointMap {
        size: map.size,
        points,
        valid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::matrix_from_axis_angle;
    use proptest::prelude::*;

    #[test]
    fn back_projection_by_hand() {
        // fx=100, fy=200, principal point (1, 2); pixel (3, 0) at 2 m:
        // x = (3−1)·2/100 = 0.04, y = (0−2)·2/200 = −0.02.
        let k = Intrinsics::new(100.0, 200.0, 1.0, 2.0).unwrap();
        let size = ImageSize::new(2, 4);
        let mut depth = vec![0.0f32; 8];
        depth[3] = 2.0;
        depth[4] = f32::NAN;
        let map = back_project_depth(&depth, size, &k).unwrap();
        let p = map.get(3, 0).unwrap();
        assert!((p - Vector3::new(0.04, -0.02, 2.0)).norm() < 1e-7);
        assert_eq!(map.valid.iter().filter(|v| **v).count(), 1);
        assert!(map.get(0, 1).is_none());
        assert!(back_project_depth(&depth[..7], size, &k).is_err());
    }

    #[test]
    fn projection_inverts_back_projection() {
        let k = Intrinsics::new(500.0, 480.0, 320.0, 240.0).unwrap();
        let p = k.unproject(100.5, 37.0, 1.3);
        let (u, v) = k.project(&p).unwrap();
        assert!((u - 100.5).abs() < 1e-9 && (v - 37.0).abs() < 1e-9);
        assert!(k.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn invalid_intrinsics_are_rejected() {
        assert!(Intrinsics::new(0.0, 1.0, 0.0, 0.0).is_err());
        assert!(Intrinsics::new(1.0, f64::NAN, 0.0, 0.0).is_err());
        let mut k = Intrinsics::new(1.0, 1.0, 0.0, 0.0).unwrap().matrix();
        k[(0, 1)] = 0.1;
        assert!(Intrinsics::from_matrix(&k).is_err());
        assert!(
            decode_pose(
                &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0],
                ImageSize::new(10, 10)
            )
            .is_err()
        );
        assert!(decode_pose(&[0.0; 9], ImageSize::new(10, 10)).is_err());
    }

    #[test]
    fn normals_of_a_tilted_plane() {
        // The plane z = 1 + 0.5 x seen by a camera: its normal ∝ (0.5, 0, −1), facing the camera.
        let k = Intrinsics::new(50.0, 50.0, 8.0, 8.0).unwrap();
        let size = ImageSize::new(16, 16);
        let depth: Vec<f32> = (0..256)
            .map(|i| {
                let u = (i % 16) as f64;
                // Ray direction x/z = (u − cx)/fx; on the plane z = 1 + 0.5 z (u − cx)/fx.
                (1.0 / (1.0 - 0.5 * (u - 8.0) / 50.0)) as f32
            })
            .collect();
        let normals =
            normals_from_point_map(&back_project_depth(&depth, size, &k).unwrap()).unwrap();
        let expected = Vector3::new(0.5f32, 0.0, -1.0).normalize();
        for v in 0..16 {
            for u in 0..16 {
                let n = normals.get(u, v).unwrap();
                assert!((n - expected).norm() < 1e-3, "({u}, {v}): {n:?}");
            }
        }
    }

    #[test]
    fn normals_are_invalid_next_to_holes() {
        let k = Intrinsics::new(50.0, 50.0, 2.0, 2.0).unwrap();
        let mut depth = vec![1.0f32; 16];
        depth[5] = 0.0; // pixel (1, 1)
        let normals =
            normals_from_point_map(&back_project_depth(&depth, ImageSize::new(4, 4), &k).unwrap())
                .unwrap();
        assert!(normals.get(1, 1).is_none()); // the hole itself
        assert!(normals.get(0, 1).is_none()); // uses (1, 1) as its right neighbour
        assert!(normals.get(1, 0).is_none()); // uses (1, 1) as its down neighbour
        assert!(normals.get(2, 2).is_some());
    }

    proptest! {
        #[test]
        fn pose_encoding_round_trip(
            rv in (-3.0f64..3.0, -3.0f64..3.0, -3.0f64..3.0),
            t in (-2.0f64..2.0, -2.0f64..2.0, -2.0f64..2.0),
            fx in 50.0f64..2000.0, fy in 50.0f64..2000.0,
            h in 14usize..1000, w in 14usize..1000,
        ) {
            let size = ImageSize::new(h, w);
            let extrinsics = Se3::new(matrix_from_axis_angle(&Vector3::new(rv.0, rv.1, rv.2)), Vector3::new(t.0, t.1, t.2));
            let k = Intrinsics::new(fx, fy, w as f64 / 2.0, h as f64 / 2.0).unwrap();
            let enc = encode_pose(&extrinsics, &k, size);
            prop_assert!(enc[6] >= 0.0);
            let (e2, k2) = decode_pose(&enc, size).unwrap();
            prop_assert!((e2.rotation - extrinsics.rotation).abs().max() < 1e-10);
            prop_assert!((e2.translation - extrinsics.translation).norm() < 1e-12);
            prop_assert!((k2.fx - fx).abs() < 1e-8 * fx && (k2.fy - fy).abs() < 1e-8 * fy);
            prop_assert!((k2.cx - k.cx).abs() < 1e-12 && (k2.cy - k.cy).abs() < 1e-12);
            let enc2 = encode_pose(&e2, &k2, size);
            for i in 0..9 {
                prop_assert!((enc[i] - enc2[i]).abs() < 1e-9);
            }
        }
    }
}
