//! The reference's guard against non-finite losses.

use burn::tensor::Tensor;

/// Largest magnitude a loss term may take after the guard (the reference's `hard_max`).
pub const LOSS_HARD_MAX: f64 = 100.0;

/// OPT-Pose/VGGT `check_and_fix_inf_nan`: NaN and ±∞ become 0, then everything is clamped to
/// `[−100, 100]`. Applied to every loss term, so one bad frame cannot poison a step.
pub fn check_and_fix_inf_nan<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let bad = x.clone().is_nan().bool_or(x.clone().is_inf());
    x.mask_fill(bad, 0.0).clamp(-LOSS_HARD_MAX, LOSS_HARD_MAX)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    #[test]
    fn replaces_non_finite_and_clamps() {
        let device = Device::flex();
        let x = Tensor::<1>::from_floats([f32::NAN, f32::INFINITY, -250.0, 3.5], &device);
        let y = check_and_fix_inf_nan(x)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(y, vec![0.0, 0.0, -100.0, 3.5]);
    }
}
