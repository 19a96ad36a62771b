//! Branch-free `exp` and `erf` on `f32` slices that the compiler vectorises, compiled twice: once
//! for the baseline target and once with AVX2 + FMA, chosen at run time.
//!
//! Burn's flex backend evaluates `exp`/`erf` element by element through libm, which is most of
//! the time of a softmax or an exact GELU on a CPU.

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in a part exact in f32 and the rest (Cody–Waite), as Cephes' `expf`.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// 1.5 · 2²³: adding it rounds to the nearest integer and leaves that integer in the low mantissa.
const ROUND_MAGIC: f32 = 12_582_912.0;
const EXP_MIN: f32 = -87.0;
const EXP_MAX: f32 = 88.0;

/// `e^x`, relative error below 3e-7 on [−87, 88]; inputs outside are clamped (so −∞ → e^−87 ≈
/// 1.6e−38, which no softmax can tell from 0); NaN stays NaN.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(EXP_MIN, EXP_MAX);
    let k = x * LOG2E + ROUND_MAGIC;
    let n = k - ROUND_MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    // Cephes expf polynomial on [−ln2/2, ln2/2].
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n from the integer sitting in k's mantissa.
    let n_int = k.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    y * f32::from_bits(n_int.wrapping_add(127) << 23)
}

/// `erf(x)` (Abramowitz & Stegun 7.1.26): absolute error below 5e-7 in f32 — in an exact GELU
/// `0.5·x·(1 + erf(x/√2))` that is below 1e-7·|x|.
#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    // erf(|x|) = 1 − poly(t)·e^(−x²), t = 1/(1 + p|x|): 1.5e-7 in exact arithmetic, and the
    // subtraction from 1 costs a few f32 ulps of 1 near x = 0.
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let mut p = 1.061_405_4;
    p = p * t - 1.453_152_1;
    p = p * t + 1.421_413_8;
    p = p * t - 0.284_496_74;
    p = p * t + 0.254_829_6;
    let y = 1.0 - p * t * exp(-a * a);
    // copysign without a branch
    f32::from_bits(y.to_bits() | (x.to_bits() & 0x8000_0000))
}

/// Declares `pub(crate) fn $name(args)` that runs `$body` compiled for AVX2 + FMA when the CPU
/// has them, and for the baseline target otherwise.
macro_rules! multiversion {
    ($(#[$meta:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        pub(crate) fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    generic($($arg),*)
                }
                if $crate::math::has_avx2_fma() {
                    // SAFETY: the CPU was checked for AVX2 and FMA just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            generic($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// Whether this CPU has AVX2 and FMA (checked once, then cached by std).
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

multiversion! {
    /// Softmax of one row in place, given its maximum; returns the sum of the exponentials
    /// before normalisation (so `max + ln(sum)` is the row's log-sum-exp).
    fn softmax_row(row: &mut [f32], max: f32) -> f32 {
        let mut sum = 0.0f32;
        // Eight partial sums keep the loop vectorisable.
        let mut acc = [0.0f32; 8];
        let mut chunks = row.chunks_exact_mut(8);
        for c in &mut chunks {
            for i in 0..8 {
                c[i] = exp(c[i] - max);
                acc[i] += c[i];
            }
        }
        for x in chunks.into_remainder() {
            *x = exp(*x - max);
            sum += *x;
        }
        sum += acc.iter().sum::<f32>();
        let inv = 1.0 / sum;
        for x in row.iter_mut() {
            *x *= inv;
        }
        sum
    }
}

multiversion! {
    /// Maximum of a non-empty row (−∞ for an empty one).
    fn row_max(row: &[f32]) -> f32 {
        let mut acc = [f32::NEG_INFINITY; 8];
        let mut chunks = row.chunks_exact(8);
        for c in &mut chunks {
            for i in 0..8 {
                acc[i] = acc[i].max(c[i]);
            }
        }
        let mut m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for &x in chunks.remainder() {
            m = m.max(x);
        }
        m
    }
}

multiversion! {
    /// `row[j] = exp(row[j] − lse)`: the softmax probabilities recomputed from the scores and
    /// the saved log-sum-exp.
    fn exp_minus(row: &mut [f32], lse: f32) {
        for x in row.iter_mut() {
            *x = exp(*x - lse);
        }
    }
}

multiversion! {
    /// Exact GELU `0.5·x·(1 + erf(x/√2))`, `out[i]` from `x[i]`.
    fn gelu(x: &[f32], out: &mut [f32]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = 0.5 * v * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

multiversion! {
    /// Gradient of the exact GELU: `dx[i] = dy[i]·(Φ(x) + x·φ(x))`.
    fn gelu_backward(x: &[f32], dy: &[f32], dx: &mut [f32]) {
        // 1/√(2π)
        const INV_SQRT_2PI: f32 = 0.398_942_3;
        for ((d, &v), &g) in dx.iter_mut().zip(x).zip(dy) {
            let cdf = 0.5 * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
            let pdf = INV_SQRT_2PI * exp(-0.5 * v * v);
            *d = g * (cdf + v * pdf);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_the_softmax_range() {
        let mut worst = 0.0f64;
        for i in -86_900..=87_900 {
            let x = i as f32 * 1e-3;
            let want = (x as f64).exp();
            let rel = ((exp(x) as f64 - want) / want).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert!(exp(f32::NEG_INFINITY) < 1e-37);
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn erf_is_accurate() {
        let mut worst = 0.0f64;
        for i in -6000..=6000 {
            let x = i as f32 * 1e-3;
            let want = libm_erf(x as f64);
            worst = worst.max((erf(x) as f64 - want).abs());
        }
        assert!(worst < 5e-7, "worst absolute error {worst}");
    }

    /// erf by its Maclaurin series / continued fraction in f64, the test's reference.
    fn libm_erf(x: f64) -> f64 {
        // W. J. Cody's rational approximations are overkill here: the series converges for
        // |x| ≤ 3 and erfc's continued fraction beyond.
        if x.abs() <= 3.0 {
            let mut term = x;
            let mut sum = x;
            let mut n = 0.0;
            while term.abs() > 1e-17 {
                n += 1.0;
                term *= -x * x / n;
                sum += term / (2.0 * n + 1.0);
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(x) = e^{-x²}/(x√π) · 1/(1 + 1/(2x²)/(1 + 2/(2x²)/(1 + …)))
            let a = x.abs();
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = k as f64 / 2.0 / (a + f);
            }
            let erfc = (-a * a).exp() / (a + f) / std::f64::consts::PI.sqrt();
            (1.0 - erfc).copysign(x)
        }
    }

    #[test]
    fn softmax_row_sums_to_one() {
        let mut row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin() * 5.0).collect();
        let max = row_max(&row);
        let sum = softmax_row(&mut row, max);
        assert!(sum >= 1.0);
        let total: f32 = row.iter().sum();
        assert!((total - 1.0).abs() < 1e-6, "{total}");
    }

    #[test]
    fn gelu_and_its_gradient_match_finite_differences() {
        let x: Vec<f32> = (-40..=40).map(|i| i as f32 * 0.1).collect();
        let mut y = vec![0.0; x.len()];
        gelu(&x, &mut y);
        let mut dx = vec![0.0; x.len()];
        gelu_backward(&x, &vec![1.0; x.len()], &mut dx);
        for (i, &v) in x.iter().enumerate() {
            let v = v as f64;
            let g = |t: f64| 0.5 * t * (1.0 + libm_erf(t / 2f64.sqrt()));
            assert!((y[i] as f64 - g(v)).abs() < 1e-6);
            let fd = (g(v + 1e-4) - g(v - 1e-4)) / 2e-4;
            assert!((dx[i] as f64 - fd).abs() < 1e-5, "{v}: {} vs {fd}", dx[i]);
        }
    }
}
