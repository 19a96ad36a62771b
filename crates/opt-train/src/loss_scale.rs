//! Dynamic loss scaling for `run.precision = "f16"`, with PyTorch's `GradScaler` rule and
//! defaults: the objective is multiplied by the scale before the backward, so that small
//! gradients of the float16 products do not flush to zero, and the gradients are divided by it
//! before clipping. A step whose gradients overflow is skipped and halves the scale; 2,000 finite
//! steps in a row double it. bfloat16 has float32's exponent range and needs no scaling.
//!
//! The scale is a power of two (exact in every float type, and the division is exact), kept as
//! its exponent in the checkpoint's `state.json`, so a resumed run scales as the uninterrupted one.

use serde::{Deserialize, Serialize};

/// PyTorch's `init_scale`: 2¹⁶.
pub const INITIAL_LOG2: i32 = 16;
/// PyTorch's `growth_interval`: finite steps in a row before the scale doubles.
pub const GROWTH_INTERVAL: u32 = 2000;
/// The smallest scale backed off to, 2⁻²⁴ (float16's smallest subnormal): gradients that still
/// overflow there are not a scaling matter, and the step counts as a non-finite one.
pub const MIN_LOG2: i32 = -24;
/// The largest scale grown to, 2⁶⁴: far below float32's range, so the scaled objective stays
/// finite.
pub const MAX_LOG2: i32 = 64;

/// The scale of a float16 run: `2^log2`, and the finite steps since it last changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LossScale {
    /// The scale's exponent.
    pub log2: i32,
    /// Finite steps in a row at this scale.
    pub good_steps: u32,
}

impl Default for LossScale {
    fn default() -> Self {
        LossScale {
            log2: INITIAL_LOG2,
            good_steps: 0,
        }
    }
}

impl LossScale {
    /// The factor the objective is multiplied by.
    pub fn factor(&self) -> f32 {
        2f32.powi(self.log2)
    }

    /// After a step with finite gradients: the scale doubles every [`GROWTH_INTERVAL`] of them.
    pub fn after_finite_step(&mut self) {
        self.good_steps += 1;
        if self.good_steps >= GROWTH_INTERVAL {
            self.log2 = (self.log2 + 1).min(MAX_LOG2);
            self.good_steps = 0;
        }
    }

    /// After a step whose gradients overflowed: halves the scale and returns `true`, or returns
    /// `false` (unchanged) when it is already at [`MIN_LOG2`].
    pub fn back_off(&mut self) -> bool {
        self.good_steps = 0;
        if self.log2 <= MIN_LOG2 {
            return false;
        }
        self.log2 -= 1;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_at_pytorchs_scale_and_halves_on_overflow() {
        let mut s = LossScale::default();
        assert_eq!(s.factor(), 65536.0);
        assert!(s.back_off());
        assert_eq!(s.factor(), 32768.0);
        for _ in 0..(INITIAL_LOG2 - 1 - MIN_LOG2) {
            assert!(s.back_off());
        }
        assert_eq!(s.log2, MIN_LOG2);
        assert!(!s.back_off(), "no scale below the floor");
        assert_eq!(s.log2, MIN_LOG2);
    }

    #[test]
    fn doubles_after_the_growth_interval_and_an_overflow_restarts_the_count() {
        let mut s = LossScale::default();
        for _ in 0..GROWTH_INTERVAL - 1 {
            s.after_finite_step();
        }
        assert_eq!(s.log2, INITIAL_LOG2);
        s.back_off();
        for _ in 0..GROWTH_INTERVAL - 1 {
            s.after_finite_step();
        }
        assert_eq!(s.log2, INITIAL_LOG2 - 1);
        s.after_finite_step();
        assert_eq!((s.log2, s.good_steps), (INITIAL_LOG2, 0));
        let mut top = LossScale {
            log2: MAX_LOG2,
            good_steps: GROWTH_INTERVAL - 1,
        };
        top.after_finite_step();
        assert_eq!(top.log2, MAX_LOG2);
    }

    #[test]
    fn the_scale_is_exact_in_float16_range_arithmetic() {
        // A power of two: dividing a scaled gradient by it restores the value bit for bit.
        let s = LossScale::default();
        let g = 1.234_567e-6f32;
        assert_eq!((g * s.factor()) / s.factor(), g);
    }
}
