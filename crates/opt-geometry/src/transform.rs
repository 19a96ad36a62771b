//! Rigid, similarity and anisotropic-similarity transforms (host side, `f64`).
//!
//! - [`Se3`]: `x ↦ R x + t` (camera extrinsics, relative poses).
//! - [`Sim3`]: `x ↦ s R x + t` (a pose with isotropic scale; VGGT point-map calibration).
//! - [`Sa3`]: `C ↦ R diag(size) C + t`, the category-level object pose of docs/conventions.md that maps
//!   NOCS coordinates `C ∈ [−0.5, 0.5]³` to camera metres.
//!
//! SE(3) and Sim(3) are groups: they compose and invert. SA(3) is not closed under
//! composition, but a rigid or similarity change of frame applied on the left keeps it an SA(3)
//! (`Sim3 * Sa3 → Sa3`), which is how an object pose moves from one camera to another.

use std::ops::Mul;

use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::error::{GeometryError, Result};
use crate::rotation::check_rotation;

/// Orthonormality tolerance used when a transform is read from a 4×4 matrix.
pub const MATRIX_TOLERANCE: f64 = 1e-5;

/// A rigid transform `x ↦ R x + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Se3 {
    /// Rotation (orthonormal, det +1).
    pub rotation: Matrix3<f64>,
    /// Translation (metres).
    pub translation: Vector3<f64>,
}

/// A similarity transform `x ↦ s R x + t` with `s > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Rotation (orthonormal, det +1).
    pub rotation: Matrix3<f64>,
    /// Translation (metres).
    pub translation: Vector3<f64>,
    /// Isotropic scale (> 0).
    pub scale: f64,
}

/// A category-level object pose `C ↦ R diag(size) C + t` (NOCS to camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sa3 {
    /// Rotation of the canonical frame in the camera frame.
    pub rotation: Matrix3<f64>,
    /// Object centre in the camera frame (metres).
    pub translation: Vector3<f64>,
    /// Per-axis size (metres): the canonical box `[−0.5, 0.5]³` scaled by it is the object's
    /// tight box.
    pub size: Vector3<f64>,
}

fn homogeneous(linear: &Matrix3<f64>, translation: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(linear);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(translation);
    m
}

fn split_homogeneous(kind: &'static str, m: &Matrix4<f64>) -> Result<(Matrix3<f64>, Vector3<f64>)> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::InvalidTransform {
            kind,
            reason: "non-finite entry".into(),
        });
    }
    let bottom = m.fixed_view::<1, 4>(3, 0);
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-9 {
        return Err(GeometryError::InvalidTransform {
            kind,
            reason: format!("bottom row is {bottom:?}, expected [0, 0, 0, 1]"),
        });
    }
    Ok((
        m.fixed_view::<3, 3>(0, 0).into_owned(),
        m.fixed_view::<3, 1>(0, 3).into_owned(),
    ))
}

impl Se3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// A transform from its parts (the rotation is trusted to be a rotation).
    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// `R x + t`.
    pub fn apply(&self, point: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * point + self.translation
    }

    /// The inverse `x ↦ Rᵀ (x − t)`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        Self {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    /// `self ∘ other`: apply `other` first.
    pub fn compose(&self, other: &Self) -> Self {
        Self {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// The 4×4 homogeneous matrix.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        homogeneous(&self.rotation, &self.translation)
    }

    /// The 3×4 matrix `[R | t]` (VGGT's extrinsics layout).
    pub fn to_matrix3x4(&self) -> nalgebra::Matrix3x4<f64> {
        self.to_matrix4().fixed_view::<3, 4>(0, 0).into_owned()
    }

    /// Reads a 4×4 matrix, checking that its block is a rotation.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self> {
        let (linear, translation) = split_homogeneous("SE(3)", m)?;
        check_rotation(&linear, MATRIX_TOLERANCE).map_err(|e| GeometryError::InvalidTransform {
            kind: "SE(3)",
            reason: e.to_string(),
        })?;
        Ok(Self::new(linear, translation))
    }

    /// As a similarity with scale 1.
    pub fn to_sim3(&self) -> Sim3 {
        Sim3::new(self.rotation, self.translation, 1.0)
    }
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self::new(Matrix3::identity(), Vector3::zeros(), 1.0)
    }

    /// A transform from its parts.
    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>, scale: f64) -> Self {
        Self {
            rotation,
            translation,
            scale,
        }
    }

    /// `s R x + t`.
    pub fn apply(&self, point: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * point) + self.translation
    }

    /// The inverse `x ↦ Rᵀ (x − t) / s`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        let inv_s = 1.0 / self.scale;
        Self::new(rt, -(rt * self.translation) * inv_s, inv_s)
    }

    /// `self ∘ other`: apply `other` first.
    pub fn compose(&self, other: &Self) -> Self {
        Self::new(
            self.rotation * other.rotation,
            self.scale * (self.rotation * other.translation) + self.translation,
            self.scale * other.scale,
        )
    }

    /// The 4×4 homogeneous matrix `[[sR, t], [0, 1]]`.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        homogeneous(&(self.rotation * self.scale), &self.translation)
    }

    /// Reads `[[sR, t], [0, 1]]`: `s = ∛det(sR)` (as the NOCS evaluation does), then checks that
    /// `sR / s` is a rotation.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self> {
        let (linear, translation) = split_homogeneous("Sim(3)", m)?;
        let det = linear.determinant();
        if det <= 0.0 {
            return Err(GeometryError::InvalidTransform {
                kind: "Sim(3)",
                reason: format!("determinant {det:.3e} is not positive"),
            });
        }
        let scale = det.cbrt();
        let rotation = linear / scale;
        check_rotation(&rotation, MATRIX_TOLERANCE).map_err(|e| {
            GeometryError::InvalidTransform {
                kind: "Sim(3)",
                reason: e.to_string(),
            }
        })?;
        Ok(Self::new(rotation, translation, scale))
    }

    /// The rigid part, dropping the scale.
    pub fn rigid(&self) -> Se3 {
        Se3::new(self.rotation, self.translation)
    }

    /// As an SA(3) with equal sizes.
    pub fn to_sa3(&self) -> Sa3 {
        Sa3::new(self.rotation, self.translation, Vector3::repeat(self.scale))
    }
}

impl Sa3 {
    /// A pose from its parts.
    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>, size: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
            size,
        }
    }

    /// Canonical (NOCS) to camera: `R diag(size) C + t`.
    pub fn apply(&self, canonical: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * canonical.component_mul(&self.size) + self.translation
    }

    /// Camera to canonical: `diag(1/size) Rᵀ (x − t)`. Fails on a zero size.
    pub fn inverse_apply(&self, point: &Vector3<f64>) -> Result<Vector3<f64>> {
        if self.size.iter().any(|s| *s == 0.0 || !s.is_finite()) {
            return Err(GeometryError::Degenerate {
                reason: "SA(3) with a zero or non-finite size is not invertible",
            });
        }
        Ok((self.rotation.transpose() * (point - self.translation)).component_div(&self.size))
    }

    /// The isotropic scale the pose head reports: mean |size|.
    pub fn isotropic_scale(&self) -> f64 {
        self.size.abs().mean()
    }

    /// The 4×4 homogeneous matrix `[[R diag(size), t], [0, 1]]`.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        homogeneous(
            &(self.rotation * Matrix3::from_diagonal(&self.size)),
            &self.translation,
        )
    }

    /// Reads `[[R diag(size), t], [0, 1]]`: sizes are the column norms, `R` the normalised
    /// columns, which must form a rotation.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self> {
        let (linear, translation) = split_homogeneous("SA(3)", m)?;
        let size = Vector3::from_fn(|j, _| linear.column(j).norm());
        if size.iter().any(|s| *s <= 1e-12) {
            return Err(GeometryError::InvalidTransform {
                kind: "SA(3)",
                reason: format!("a column has zero norm (sizes {size:?})"),
            });
        }
        let rotation = linear * Matrix3::from_diagonal(&size.map(|s| 1.0 / s));
        check_rotation(&rotation, MATRIX_TOLERANCE).map_err(|e| {
            GeometryError::InvalidTransform {
                kind: "SA(3)",
                reason: e.to_string(),
            }
        })?;
        Ok(Self::new(rotation, translation, size))
    }

    /// The 8 corners of the object's box in the camera frame, in the order of the canonical
    /// corners `(±½, ±½, ±½)` with x varying slowest.
    pub fn box_corners(&self) -> [Vector3<f64>; 8] {
        std::array::from_fn(|i| {
            let c = Vector3::new(
                if i & 4 == 0 { 0.5 } else { -0.5 },
                if i & 2 == 0 { 0.5 } else { -0.5 },
                if i & 1 == 0 { 0.5 } else { -0.5 },
            );
            self.apply(&c)
        })
    }
}

impl Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

impl Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        self.compose(&rhs)
    }
}

impl Mul<Sa3> for Sim3 {
    type Output = Sa3;
    /// A change of frame of an object pose: `(self ∘ pose)(C) = s R_f (R diag(size) C + t) + t_f`.
    fn mul(self, pose: Sa3) -> Sa3 {
        Sa3::new(
            self.rotation * pose.rotation,
            self.apply(&pose.translation),
            pose.size * self.scale,
        )
    }
}

impl Mul<Sa3> for Se3 {
    type Output = Sa3;
    fn mul(self, pose: Sa3) -> Sa3 {
        self.to_sim3() * pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::matrix_from_axis_angle;
    use proptest::prelude::*;

    fn vec3(range: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-range..range, -range..range, -range..range).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    fn rotation() -> impl Strategy<Value = Matrix3<f64>> {
        vec3(3.0).prop_map(|v| matrix_from_axis_angle(&v))
    }

    fn se3() -> impl Strategy<Value = Se3> {
        (rotation(), vec3(2.0)).prop_map(|(r, t)| Se3::new(r, t))
    }

    fn sim3() -> impl Strategy<Value = Sim3> {
        (rotation(), vec3(2.0), 0.05f64..20.0).prop_map(|(r, t, s)| Sim3::new(r, t, s))
    }

    fn sa3() -> impl Strategy<Value = Sa3> {
        (rotation(), vec3(2.0), vec3(1.0)).prop_filter_map("sizes must be positive", |(r, t, s)| {
            let s = s.abs();
            (s.min() > 1e-2).then(|| Sa3::new(r, t, s))
        })
    }

    fn close(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
        (a - b).norm() <= tol * (1.0 + b.norm())
    }

    #[test]
    fn sa3_box_corners_span_the_size() {
        let pose = Sa3::new(
            Matrix3::identity(),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.2, 0.4, 0.6),
        );
        let corners = pose.box_corners();
        let max = corners
            .iter()
            .fold(Vector3::repeat(f64::MIN), |m, c| m.sup(c));
        let min = corners
            .iter()
            .fold(Vector3::repeat(f64::MAX), |m, c| m.inf(c));
        assert!(close(&(max - min), &Vector3::new(0.2, 0.4, 0.6), 1e-12));
        assert!(close(
            &((max + min) / 2.0),
            &Vector3::new(0.0, 0.0, 1.0),
            1e-12
        ));
    }

    #[test]
    fn matrices_that_are_not_members_are_rejected() {
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(Se3::from_matrix4(&m).is_err());
        let shear = Matrix4::new(
            1.0, 0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        );
        assert!(Se3::from_matrix4(&shear).is_err());
        assert!(Sim3::from_matrix4(&shear).is_err());
        assert!(Sa3::from_matrix4(&shear).is_err());
        let reflection = Matrix4::from_diagonal(&nalgebra::Vector4::new(2.0, 2.0, -2.0, 1.0));
        assert!(Sim3::from_matrix4(&reflection).is_err());
        assert!(
            Sa3::from_matrix4(&Matrix4::from_diagonal(&nalgebra::Vector4::new(
                0.0, 1.0, 1.0, 1.0
            )))
            .is_err()
        );
        let mut nan = Matrix4::identity();
        nan[(0, 3)] = f64::NAN;
        assert!(Se3::from_matrix4(&nan).is_err());
    }

    #[test]
    fn zero_size_is_not_invertible() {
        let pose = Sa3::new(
            Matrix3::identity(),
            Vector3::zeros(),
            Vector3::new(1.0, 0.0, 1.0),
        );
        assert!(pose.inverse_apply(&Vector3::zeros()).is_err());
    }

    proptest! {
        #[test]
        fn se3_inverse_and_compose(a in se3(), b in se3(), p in vec3(5.0)) {
            prop_assert!(close(&a.inverse().apply(&a.apply(&p)), &p, 1e-12));
            prop_assert!(close(&(a * b).apply(&p), &a.apply(&b.apply(&p)), 1e-12));
            let m = Se3::from_matrix4(&a.to_matrix4()).unwrap();
            prop_assert!((m.to_matrix4() - a.to_matrix4()).abs().max() < 1e-12);
            let inv = a.to_matrix4().try_inverse().unwrap();
            prop_assert!((a.inverse().to_matrix4() - inv).abs().max() < 1e-9);
        }

        #[test]
        fn sim3_inverse_and_compose(a in sim3(), b in sim3(), p in vec3(5.0)) {
            prop_assert!(close(&a.inverse().apply(&a.apply(&p)), &p, 1e-10));
            prop_assert!(close(&(a * b).apply(&p), &a.apply(&b.apply(&p)), 1e-10));
            let m = Sim3::from_matrix4(&a.to_matrix4()).unwrap();
            prop_assert!((m.scale - a.scale).abs() < 1e-10 * a.scale);
            prop_assert!((m.rotation - a.rotation).abs().max() < 1e-10);
            prop_assert!(close(&m.translation, &a.translation, 1e-12));
        }

        #[test]
        fn sa3_round_trips(pose in sa3(), frame in sim3(), c in vec3(0.5)) {
            let x = pose.apply(&c);
            prop_assert!(close(&pose.inverse_apply(&x).unwrap(), &c, 1e-9));
            let back = Sa3::from_matrix4(&pose.to_matrix4()).unwrap();
            prop_assert!(close(&back.size, &pose.size, 1e-10));
            prop_assert!((back.rotation - pose.rotation).abs().max() < 1e-9);
            let moved = frame * pose;
            prop_assert!(close(&moved.apply(&c), &frame.apply(&pose.apply(&c)), 1e-10));
            // A homogeneous inverse of the 4×4 undoes the pose.
            let inv = pose.to_matrix4().try_inverse().unwrap();
            let h = inv * x.push(1.0);
            prop_assert!(close(&h.xyz(), &c, 1e-9));
        }
    }
}
