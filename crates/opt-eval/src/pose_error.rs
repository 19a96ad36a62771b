//! Per-object pose errors as the NOCS evaluation computes them (docs/evaluation.md, NOCS `utils.py`
//! `compute_RT_degree_cm_symmetry`) and the degree/centimetre accuracies built on them.

use nalgebra::{Matrix3, Vector3};

/// Rotation error in degrees: for objects symmetric about y (bottle, bowl, can, mug without
/// visible handle, decided by the ground truth), the angle between the rotated y axes
/// `arccos(y₁·y₂ / (‖y₁‖‖y₂‖))`; otherwise `arccos((tr(R₁R₂ᵀ) − 1)/2)`, the argument clipped to
/// [−1, 1].
pub fn rotation_error_deg(pred: &Matrix3<f64>, gt: &Matrix3<f64>, y_symmetric: bool) -> f64 {
    let cos = if y_symmetric {
        let (a, b) = (pred * Vector3::y(), gt * Vector3::y());
        a.dot(&b) / (a.norm() * b.norm())
    } else {
        ((pred * gt.transpose()).trace() - 1.0) / 2.0
    };
    cos.clamp(-1.0, 1.0).acos().to_degrees()
}

/// Translation error in centimetres: `100·‖t₁ − t₂‖` (t in metres).
pub fn translation_error_cm(pred: &Vector3<f64>, gt: &Vector3<f64>) -> f64 {
    100.0 * (pred - gt).norm()
}

/// The degree/centimetre thresholds reported by the NOCS protocol.
pub const DEGREE_CM_THRESHOLDS: [(f64, f64); 4] =
    [(5.0, 2.0), (5.0, 5.0), (10.0, 2.0), (10.0, 5.0)];

/// Accumulates pose errors of matched objects: mean errors and the fraction within each
/// `(degrees, centimetres)` threshold (inclusive, as the reference).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseAccuracy {
    errors: Vec<(f64, f64)>,
}

impl PoseAccuracy {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one object's (rotation °, translation cm) error.
    pub fn add(&mut self, degrees: f64, centimetres: f64) {
        self.errors.push((degrees, centimetres));
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.errors.len()
    }

    /// Whether nothing was added.
    pub fn is_empty(&self) -> bool {
        self.errors.is_empty()
    }

    /// Fraction of objects with `deg ≤ d` and `cm ≤ c`; 0 when empty.
    pub fn within(&self, d: f64, c: f64) -> f64 {
        if self.errors.is_empty() {
            return 0.0;
        }
        self.errors
            .iter()
            .filter(|(x, y)| *x <= d && *y <= c)
            .count() as f64
            / self.errors.len() as f64
    }

    /// Mean rotation error (°) and mean translation error (cm); NaN when empty.
    pub fn mean(&self) -> (f64, f64) {
        let n = self.errors.len() as f64;
        let (a, b) = self
            .errors
            .iter()
            .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
        (a / n, b / n)
    }

    /// Median rotation error (°; the mean of the two middle errors for an even count); NaN when
    /// empty. Unlike the mean it is not moved by a few flipped objects, so the two together
    /// tell a broad error from a bimodal one.
    pub fn median_rotation(&self) -> f64 {
        median(self.errors.iter().map(|(d, _)| *d).collect())
    }

    /// Every figure under stable keys (`rot_deg`, `rot_median_deg`, `trans_cm`, `5deg2cm`,
    /// `5deg5cm`, `10deg2cm`, `10deg5cm`; accuracies in %).
    pub fn summary(&self) -> Vec<(String, f64)> {
        let (r, t) = self.mean();
        let mut out = vec![
            ("rot_deg".to_string(), r),
            ("rot_median_deg".to_string(), self.median_rotation()),
            ("trans_cm".to_string(), t),
        ];
        for (d, c) in DEGREE_CM_THRESHOLDS {
            out.push((format!("{d}deg{c}cm"), 100.0 * self.within(d, c)));
        }
        out
    }
}

/// The median of `values` (the mean of the two middle values for an even count); NaN when empty.
pub fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n.is_multiple_of(2) {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    } else {
        values[n / 2]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn the_median_is_not_moved_by_a_flip() {
        let mut acc = PoseAccuracy::new();
        assert!(acc.median_rotation().is_nan());
        for d in [3.0, 5.0, 178.0] {
            acc.add(d, 1.0);
        }
        assert_eq!(acc.median_rotation(), 5.0);
        assert!((acc.mean().0 - 62.0).abs() < 1e-12);
        acc.add(7.0, 1.0);
        assert_eq!(acc.median_rotation(), 6.0);
    }

    #[test]
    fn known_offsets_and_the_symmetric_rule() {
        let gt = Rotation3::from_euler_angles(0.3, -0.2, 1.0).into_inner();
        let about_y = Rotation3::from_axis_angle(&Vector3::y_axis(), 1.3).into_inner();
        let about_x =
            Rotation3::from_axis_angle(&Vector3::x_axis(), 10f64.to_radians()).into_inner();
        // A spin about the object's y axis is no error for a y-symmetric object.
        assert!(rotation_error_deg(&(gt * about_y), &gt, true) < 1e-6);
        assert!(
            (rotation_error_deg(&(gt * about_y), &gt, false) - 1.3f64.to_degrees()).abs() < 1e-6
        );
        assert!((rotation_error_deg(&(gt * about_x), &gt, false) - 10.0).abs() < 1e-6);
        assert!((rotation_error_deg(&(gt * about_x), &gt, true) - 10.0).abs() < 1e-6);
        assert!(
            (translation_error_cm(&Vector3::new(0.0, 0.03, 0.0), &Vector3::zeros()) - 3.0).abs()
                < 1e-12
        );
        let mut acc = PoseAccuracy::new();
        acc.add(4.0, 1.0);
        acc.add(5.0, 5.0);
        acc.add(12.0, 1.0);
        assert!((acc.within(5.0, 2.0) - 1.0 / 3.0).abs() < 1e-12);
        assert!(
            (acc.within(5.0, 5.0) - 2.0 / 3.0).abs() < 1e-12,
            "thresholds are inclusive"
        );
        assert!((acc.mean().0 - 7.0).abs() < 1e-12);
    }
}
