//! Learning-rate schedule: linear warm-up, then cosine decay (the reference configs'
//! `fvcore` `CompositeParamScheduler` of a `LinearParamScheduler` and a `CosineParamScheduler`,
//! both with `interval_scaling: rescaled`).

use thiserror::Error;

/// A schedule whose settings are out of range.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScheduleError {
    /// The warm-up fraction is not in `[0, 1)`.
    #[error("warm-up fraction must be in [0, 1), got {0}")]
    WarmupFraction(f64),
    /// Zero training steps.
    #[error("a schedule needs at least one step")]
    NoSteps,
    /// A negative or non-finite learning rate.
    #[error("learning rates must be finite and non-negative, got {0}")]
    LearningRate(f64),
}

/// Linear warm-up from `start_lr` to `peak_lr` over the first `warmup_fraction` of training,
/// then cosine decay from `peak_lr` to `final_lr`.
///
/// With `where = step / total_steps` (fvcore's progress, in `[0, 1)`):
/// - `where < w`: `start + (peak − start) · where / w`;
/// - otherwise, with `τ = (where − w) / (1 − w)`: `final + ½ (peak − final)(1 + cos πτ)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmupCosine {
    start_lr: f64,
    peak_lr: f64,
    final_lr: f64,
    warmup_fraction: f64,
    total_steps: usize,
}

impl WarmupCosine {
    /// A schedule over `total_steps` optimizer steps.
    pub fn new(
        start_lr: f64,
        peak_lr: f64,
        final_lr: f64,
        warmup_fraction: f64,
        total_steps: usize,
    ) -> Result<Self, ScheduleError> {
        if !(0.0..1.0).contains(&warmup_fraction) {
            return Err(ScheduleError::WarmupFraction(warmup_fraction));
        }
        if total_steps == 0 {
            return Err(ScheduleError::NoSteps);
        }
        for lr in [start_lr, peak_lr, final_lr] {
            if !(lr.is_finite() && lr >= 0.0) {
                return Err(ScheduleError::LearningRate(lr));
            }
        }
        Ok(Self {
            start_lr,
            peak_lr,
            final_lr,
            warmup_fraction,
            total_steps,
        })
    }

    /// The paper's schedule for one parameter group: 5 % warm-up from `peak/100`, cosine to
    /// `peak/100` (docs/design.md §6; the HouseCat6D config uses 1e-6 → 1e-4 → 1e-6).
    pub fn paper(peak_lr: f64, total_steps: usize) -> Result<Self, ScheduleError> {
        Self::new(peak_lr / 100.0, peak_lr, peak_lr / 100.0, 0.05, total_steps)
    }

    /// Learning rate at optimizer step `step` (0-based); steps past the end keep the final rate.
    pub fn lr(&self, step: usize) -> f64 {
        let progress = (step.min(self.total_steps) as f64) / self.total_steps as f64;
        if progress < self.warmup_fraction {
            self.start_lr + (self.peak_lr - self.start_lr) * progress / self.warmup_fraction
        } else {
            let tau = (progress - self.warmup_fraction) / (1.0 - self.warmup_fraction);
            self.final_lr
                + 0.5 * (self.peak_lr - self.final_lr) * (1.0 + (std::f64::consts::PI * tau).cos())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_reference_composite() {
        // The HouseCat6D config: lengths [0.02, 0.98], 1e-6 → 1e-4 → 1e-6.
        let s = WarmupCosine::new(1e-6, 1e-4, 1e-6, 0.02, 1000).unwrap();
        assert!((s.lr(0) - 1e-6).abs() < 1e-15);
        assert!((s.lr(10) - (1e-6 + 99e-6 * 0.5)).abs() < 1e-15);
        assert!((s.lr(20) - 1e-4).abs() < 1e-15);
        // Half-way through the cosine part the rate is the mean of peak and final.
        assert!((s.lr(510) - (1e-4 + 1e-6) / 2.0).abs() < 1e-12);
        assert!((s.lr(1000) - 1e-6).abs() < 1e-15);
        assert_eq!(s.lr(5000), s.lr(1000));
    }

    #[test]
    fn is_monotone_in_each_phase() {
        let s = WarmupCosine::paper(5e-4, 400).unwrap();
        let lrs: Vec<f64> = (0..=400).map(|i| s.lr(i)).collect();
        assert!(lrs[..20].windows(2).all(|w| w[0] < w[1]));
        assert!(lrs[20..].windows(2).all(|w| w[0] >= w[1]));
        assert!((lrs[20] - 5e-4).abs() < 1e-15);
    }

    #[test]
    fn rejects_bad_settings() {
        assert_eq!(
            WarmupCosine::new(0.0, 1.0, 0.0, 1.0, 10),
            Err(ScheduleError::WarmupFraction(1.0))
        );
        assert_eq!(
            WarmupCosine::new(0.0, 1.0, 0.0, 0.1, 0),
            Err(ScheduleError::NoSteps)
        );
        assert!(WarmupCosine::new(0.0, f64::NAN, 0.0, 0.1, 10).is_err());
    }
}
