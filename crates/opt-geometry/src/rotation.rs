//! Rotations on the host (nalgebra, `f64`): the 6D representation, quaternions, axis-angle and
//! the geodesic distance.
//!
//! Conventions (docs/conventions.md):
//! - quaternions are `[x, y, z, w]`, scalar last, unit norm, `w ≥ 0` (VGGT's convention);
//! - the 6D representation is `[a, b]` with `y = normalise(b)`, `z = normalise(a × b)`,
//!   `x = y × z`, `R = [x y z]` (columns), as AG-Pose's and OPT-Pose's `Ortho6d2Mat`;
//! - axis-angle is a rotation vector `θ·axis` in radians.
//!
//! The batched, differentiable counterparts live in [`crate::batched`].

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::error::{GeometryError, Result};

/// Smallest vector norm the 6D and quaternion conversions accept.
const MIN_NORM: f64 = 1e-8;

/// How far `RᵀR` may be from the identity (largest entry) for a rotation read from a file:
/// loose enough for rotations stored in single precision or with few decimals, tight enough
/// to refuse a zero, scaled, reflected or garbage matrix.
pub const ROTATION_TOLERANCE: f64 = 0.05;

/// What keeps `r` from being a proper rotation within [`ROTATION_TOLERANCE`] (a non-finite
/// entry, `RᵀR ≠ I`, `det R ≤ 0`), or `None` for a rotation.
pub fn rotation_defect(r: &Matrix3<f64>) -> Option<String> {
    if r.iter().any(|v| !v.is_finite()) {
        return Some("a non-finite entry".into());
    }
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    (off > ROTATION_TOLERANCE || det <= 0.0)
        .then(|| format!("not a rotation matrix (|RᵀR − I| = {off:.3}, det = {det:.3})"))
}

/// Rotation from the 6D representation `[a(3), b(3)]` (docs/conventions.md).
///
/// Fails when `b` is (nearly) zero or `a` is (nearly) parallel to `b`, where the
/// representation does not determine a rotation.
pub fn rotation_from_6d(r6: &[f64; 6]) -> Result<Matrix3<f64>> {
    if let Some(index) = r6.iter().position(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "6D rotation",
            index,
        });
    }
    let a = Vector3::new(r6[0], r6[1], r6[2]);
    let b = Vector3::new(r6[3], r6[4], r6[5]);
    let b_norm = b.norm();
    if b_norm < MIN_NORM {
        return Err(GeometryError::Degenerate {
            reason: "6D rotation: second vector is zero",
        });
    }
    let y = b / b_norm;
    let z = a.cross(&y);
    let z_norm = z.norm();
    if z_norm < MIN_NORM * a.norm().max(1.0) {
        return Err(GeometryError::Degenerate {
            reason: "6D rotation: the two vectors are parallel",
        });
    }
    let z = z / z_norm;
    let x = y.cross(&z);
    Ok(Matrix3::from_columns(&[x, y, z]))
}

/// The 6D representation of a rotation: its first two columns `[x, y]`, the preimage that
/// [`rotation_from_6d`] maps back to the same matrix.
pub fn rotation_to_6d(rotation: &Matrix3<f64>) -> [f64; 6] {
    let x = rotation.column(0);
    let y = rotation.column(1);
    [x[0], x[1], x[2], y[0], y[1], y[2]]
}

/// Unit quaternion `[x, y, z, w]` with `w ≥ 0` of a rotation matrix.
///
/// The input is projected onto SO(3) first, so a slightly non-orthonormal matrix gives the
/// quaternion of its nearest rotation.
pub fn quaternion_from_matrix(rotation: &Matrix3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(rotation));
    standardize([q.i, q.j, q.k, q.w])
}

/// Rotation matrix of a quaternion `[x, y, z, w]`; the quaternion is normalised first.
pub fn matrix_from_quaternion(q_xyzw: &[f64; 4]) -> Result<Matrix3<f64>> {
    if let Some(index) = q_xyzw.iter().position(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "quaternion",
            index,
        });
    }
    let q = nalgebra::Quaternion::new(q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]);
    if q.norm() < MIN_NORM {
        return Err(GeometryError::Degenerate {
            reason: "quaternion has zero norm",
        });
    }
    Ok(*UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .matrix())
}

/// Flips the sign of a quaternion `[x, y, z, w]` so that `w ≥ 0` (`q` and `−q` are the same
/// rotation).
pub fn standardize(q_xyzw: [f64; 4]) -> [f64; 4] {
    if q_xyzw[3] < 0.0 {
        q_xyzw.map(|v| -v)
    } else {
        q_xyzw
    }
}

/// Rotation matrix of a rotation vector `θ·axis` (radians).
pub fn matrix_from_axis_angle(rotation_vector: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::new(*rotation_vector).matrix()
}

/// Rotation vector `θ·axis` (θ in [0, π]) of a rotation matrix.
pub fn axis_angle_from_matrix(rotation: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix(rotation).scaled_axis()
}

/// Geodesic angle between two rotations, in radians, in [0, π]:
/// the angle of `R₁ R₂ᵀ`.
///
/// Computed as `atan2(‖vee(R − Rᵀ)‖/2, (tr R − 1)/2)`, which stays accurate near 0 and π where
/// `arccos` of the trace loses precision. (The evaluation protocols that specify `arccos` with
/// clipping implement that formula themselves, in opt-eval.)
pub fn geodesic_angle(r1: &Matrix3<f64>, r2: &Matrix3<f64>) -> f64 {
    let r = r1 * r2.transpose();
    let cos = (r.trace() - 1.0) / 2.0;
    let sin = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    )
    .norm()
        / 2.0;
    sin.atan2(cos)
}

/// Checks that a matrix is a rotation: orthonormal within `tolerance` (max abs entry of
/// `RᵀR − I`) and with determinant +1.
pub fn check_rotation(rotation: &Matrix3<f64>, tolerance: f64) -> Result<()> {
    if rotation.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::InvalidTransform {
            kind: "rotation",
            reason: "non-finite entry".into(),
        });
    }
    let err = (rotation.transpose() * rotation - Matrix3::identity())
        .abs()
        .max();
    if err > tolerance {
        return Err(GeometryError::InvalidTransform {
            kind: "rotation",
            reason: format!("not orthonormal (max |RᵀR − I| = {err:.3e})"),
        });
    }
    if rotation.determinant() < 0.0 {
        return Err(GeometryError::InvalidTransform {
            kind: "rotation",
            reason: "determinant is −1 (a reflection)".into(),
        });
    }
    Ok(())
}

/// Rotation about the y axis by `angle` radians (the symmetry axis of NOCS's symmetric
/// categories).
pub fn rotation_about_y(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn any_rotation() -> impl Strategy<Value = Matrix3<f64>> {
        (
            -1.0f64..1.0,
            -1.0f64..1.0,
            -1.0f64..1.0,
            0.0f64..std::f64::consts::PI,
        )
            .prop_filter_map("axis must be non-zero", |(x, y, z, angle)| {
                let axis = Vector3::new(x, y, z);
                (axis.norm() > 1e-3).then(|| matrix_from_axis_angle(&(axis.normalize() * angle)))
            })
    }

    #[test]
    fn six_d_identity_is_identity() {
        let r = rotation_from_6d(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]).unwrap();
        assert!((r - Matrix3::identity()).abs().max() < 1e-15);
    }

    #[test]
    fn six_d_follows_the_gram_schmidt_of_the_design() {
        // a = (1, 1, 0), b = (0, 2, 0): y = (0, 1, 0), z = normalise(a × y) = (0, 0, 1),
        // x = y × z = (1, 0, 0).
        let r = rotation_from_6d(&[1.0, 1.0, 0.0, 0.0, 2.0, 0.0]).unwrap();
        assert!((r - Matrix3::identity()).abs().max() < 1e-15);
        // b keeps its direction as the y column whatever a is.
        let r = rotation_from_6d(&[0.3, -0.2, 0.9, 1.0, 1.0, 0.0]).unwrap();
        let y = r.column(1);
        assert!((y[0] - 0.5f64.sqrt()).abs() < 1e-12 && (y[1] - 0.5f64.sqrt()).abs() < 1e-12);
        check_rotation(&r, 1e-12).unwrap();
    }

    #[test]
    fn six_d_degenerate_inputs_are_errors() {
        assert!(matches!(
            rotation_from_6d(&[1.0, 0.0, 0.0, 2.0, 0.0, 0.0]),
            Err(GeometryError::Degenerate { .. })
        ));
        assert!(matches!(
            rotation_from_6d(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            Err(GeometryError::Degenerate { .. })
        ));
        assert!(matches!(
            rotation_from_6d(&[f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0]),
            Err(GeometryError::NonFinite { index: 0, .. })
        ));
    }

    #[test]
    fn quaternion_of_known_rotations() {
        // 90° about z: q = (0, 0, sin 45°, cos 45°).
        let r = matrix_from_axis_angle(&Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2));
        let q = quaternion_from_matrix(&r);
        let h = 0.5f64.sqrt();
        assert!((q[2] - h).abs() < 1e-12 && (q[3] - h).abs() < 1e-12);
        assert!(q[0].abs() < 1e-12 && q[1].abs() < 1e-12);
        // 180° about x has w = 0 and picks +x.
        let r = matrix_from_axis_angle(&Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let q = quaternion_from_matrix(&r);
        assert!((q[0].abs() - 1.0).abs() < 1e-12 && q[3].abs() < 1e-12);
    }

    #[test]
    fn zero_quaternion_is_an_error() {
        assert!(matrix_from_quaternion(&[0.0; 4]).is_err());
    }

    #[test]
    fn geodesic_angle_of_known_offsets() {
        let r1 = matrix_from_axis_angle(&Vector3::new(0.1, 0.2, -0.3));
        for deg in [0.0f64, 1e-4, 5.0, 90.0, 179.0, 180.0] {
            let off =
                matrix_from_axis_angle(&(Vector3::new(1.0, 2.0, 2.0) / 3.0 * deg.to_radians()));
            let angle = geodesic_angle(&(off * r1), &r1).to_degrees();
            assert!((angle - deg).abs() < 1e-9, "{deg}: {angle}");
        }
    }

    #[test]
    fn reflections_are_rejected() {
        let m = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(check_rotation(&m, 1e-9).is_err());
        assert!(check_rotation(&(Matrix3::identity() * 1.01), 1e-3).is_err());
    }

    proptest! {
        #[test]
        fn six_d_round_trip(r in any_rotation()) {
            let back = rotation_from_6d(&rotation_to_6d(&r)).unwrap();
            prop_assert!((back - r).abs().max() < 1e-12);
        }

        #[test]
        fn quaternion_round_trip(r in any_rotation()) {
            let q = quaternion_from_matrix(&r);
            prop_assert!(q[3] >= 0.0);
            let n: f64 = q.iter().map(|v| v * v).sum();
            prop_assert!((n - 1.0).abs() < 1e-12);
            let back = matrix_from_quaternion(&q).unwrap();
            prop_assert!((back - r).abs().max() < 1e-12);
        }

        #[test]
        fn axis_angle_round_trip(r in any_rotation()) {
            let v = axis_angle_from_matrix(&r);
            prop_assert!(v.norm() <= std::f64::consts::PI + 1e-12);
            let back = matrix_from_axis_angle(&v);
            prop_assert!((back - r).abs().max() < 1e-9);
        }

        #[test]
        fn geodesic_angle_is_a_metric(a in any_rotation(), b in any_rotation(), c in any_rotation()) {
            let ab = geodesic_angle(&a, &b);
            prop_assert!((ab - geodesic_angle(&b, &a)).abs() < 1e-12);
            prop_assert!(geodesic_angle(&a, &a) < 1e-7);
            prop_assert!(ab <= geodesic_angle(&a, &c) + geodesic_angle(&c, &b) + 1e-9);
            // Left-invariant: the angle does not change when both are rotated.
            prop_assert!((geodesic_angle(&(c * a), &(c * b)) - ab).abs() < 1e-9);
        }
    }
}
