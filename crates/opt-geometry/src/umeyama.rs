//! Weighted Umeyama alignment (Sim(3) and SE(3)), a RANSAC wrapper and a batched driver.
//!
//! Given correspondences `xᵢ → yᵢ` with weights `wᵢ ≥ 0`, the Sim(3) fit minimises
//! `Σ wᵢ ‖yᵢ − (s R xᵢ + t)‖²` in closed form (Umeyama 1991, weighted):
//! `μₓ = Σ wᵢxᵢ / W`, `Σₓᵧ = Σ wᵢ (yᵢ − μᵧ)(xᵢ − μₓ)ᵀ / W = U D Vᵀ`,
//! `S = diag(1, 1, sign(det U · det V))` (the reflection fix), `R = U S Vᵀ`,
//! `s = tr(D S) / σₓ²`, `t = μᵧ − s R μₓ`. The SE(3) fit is the same with `s = 1`.
//!
//! Every degenerate input — fewer than three weighted points, all weights zero, coincident or
//! collinear points, NaN/∞ — is reported as a [`GeometryError`], never as NaN.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{GeometryError, Result};
use crate::transform::{Se3, Sim3};

/// Relative threshold below which a principal variance counts as zero (collinear or coincident
/// points): `λ₂ ≤ RANK_TOLERANCE · λ₁`.
const RANK_TOLERANCE: f64 = 1e-10;

fn validate(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<()> {
    if source.len() != target.len() {
        return Err(GeometryError::LengthMismatch {
            what: "source and target points",
            left: source.len(),
            right: target.len(),
        });
    }
    if let Some(w) = weights
        && w.len() != source.len()
    {
        return Err(GeometryError::LengthMismatch {
            what: "points and weights",
            left: source.len(),
            right: w.len(),
        });
    }
    if let Some(index) = source.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(GeometryError::NonFinite {
            what: "source points",
            index,
        });
    }
    if let Some(index) = target.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(GeometryError::NonFinite {
            what: "target points",
            index,
        });
    }
    if let Some(w) = weights {
        if let Some(index) = w.iter().position(|v| !v.is_finite()) {
            return Err(GeometryError::NonFinite {
                what: "weights",
                index,
            });
        }
        if let Some(index) = w.iter().position(|v| *v < 0.0) {
            return Err(GeometryError::InvalidWeights {
                reason: format!("weight {index} is negative ({})", w[index]),
            });
        }
    }
    Ok(())
}

/// Weighted first and second moments of a correspondence set.
pub(crate) struct Moments {
    /// Weighted mean of the source.
    pub(crate) mu_x: Vector3<f64>,
    /// Weighted mean of the target.
    pub(crate) mu_y: Vector3<f64>,
    /// `Σ w (y − μy)(x − μx)ᵀ / Σ w`.
    pub(crate) cov_xy: Matrix3<f64>,
    /// `tr Σxx`.
    pub(crate) var_x: f64,
    /// `Σ w`.
    pub(crate) total: f64,
}

/// The moments of validated input; too few positive weights, a bad weight sum or degenerate
/// points are errors.
pub(crate) fn moments(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<Moments> {
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let positive = (0..source.len()).filter(|&i| w(i) > 0.0).count();
    if positive < 3 {
        return Err(GeometryError::TooFewPoints {
            needed: 3,
            got: positive,
        });
    }
    let total: f64 = (0..source.len()).map(w).sum();
    if total <= 0.0 || !total.is_finite() {
        return Err(GeometryError::InvalidWeights {
            reason: format!("weights sum to {total}"),
        });
    }
    let mut mu_x = Vector3::zeros();
    let mut mu_y = Vector3::zeros();
    for i in 0..source.len() {
        mu_x += source[i] * w(i);
        mu_y += target[i] * w(i);
    }
    mu_x /= total;
    mu_y /= total;

    let mut cov_xy = Matrix3::zeros();
    let mut cov_xx = Matrix3::zeros();
    let mut var_y = 0.0;
    for i in 0..source.len() {
        let wi = w(i);
        if wi == 0.0 {
            continue;
        }
        let dx = source[i] - mu_x;
        let dy = target[i] - mu_y;
        cov_xy += (dy * dx.transpose()) * wi;
        cov_xx += (dx * dx.transpose()) * wi;
        var_y += dy.norm_squared() * wi;
    }
    cov_xy /= total;
    cov_xx /= total;
    var_y /= total;
    let var_x = cov_xx.trace();

    let mut lambda = SymmetricEigen::new(cov_xx).eigenvalues;
    lambda.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if var_x <= f64::MIN_POSITIVE || lambda[0] <= 0.0 {
        return Err(GeometryError::Degenerate {
            reason: "source points coincide",
        });
    }
    if lambda[1] <= RANK_TOLERANCE * lambda[0] {
        return Err(GeometryError::Degenerate {
            reason: "source points are collinear",
        });
    }
    if var_y <= f64::MIN_POSITIVE {
        return Err(GeometryError::Degenerate {
            reason: "target points coincide",
        });
    }
    Ok(Moments {
        mu_x,
        mu_y,
        cov_xy,
        var_x,
        total,
    })
}

/// The closed-form solve on validated input. `estimate_scale = false` fixes `s = 1`.
fn solve(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
    estimate_scale: bool,
) -> Result<Sim3> {
    let Moments {
        mu_x,
        mu_y,
        cov_xy,
        var_x,
        ..
    } = moments(source, target, weights)?;
    let svd = cov_xy.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => {
            return Err(GeometryError::Degenerate {
                reason: "SVD did not converge",
            });
        }
    };
    let d = svd.singular_values;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| d[b].total_cmp(&d[a]));
    if d[order[1]] <= RANK_TOLERANCE.sqrt() * d[order[0]] {
        return Err(GeometryError::Degenerate {
            reason: "target points are collinear or coincide",
        });
    }
    let mut s = Vector3::repeat(1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        s[order[2]] = -1.0;
    }
    let rotation = u * Matrix3::from_diagonal(&s) * v_t;
    let scale = if estimate_scale {
        d.dot(&s) / var_x
    } else {
        1.0
    };
    if estimate_scale && scale <= 0.0 {
        return Err(GeometryError::Degenerate {
            reason: "estimated scale is not positive",
        });
    }
    let translation = mu_y - scale * (rotation * mu_x);
    let fit = Sim3::new(rotation, translation, scale);
    if !fit
        .rotation
        .iter()
        .chain(fit.translation.iter())
        .all(|v| v.is_finite())
        || !scale.is_finite()
    {
        return Err(GeometryError::Degenerate {
            reason: "solution is not finite",
        });
    }
    Ok(fit)
}

/// Weighted Sim(3) from `source` to `target`: `target ≈ s R source + t`.
///
/// `weights` (≥ 0, at least three positive) default to 1.
pub fn umeyama_sim3(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<Sim3> {
    validate(source, target, weights)?;
    solve(source, target, weights, true)
}

/// Weighted SE(3) from `source` to `target` with the scale fixed to 1:
/// `target ≈ R source + t`. To fix another scale, scale the source first.
pub fn umeyama_se3(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<Se3> {
    validate(source, target, weights)?;
    solve(source, target, weights, false).map(|s| s.rigid())
}

/// Settings of [`ransac_umeyama`].
#[derive(Debug, Clone, PartialEq)]
pub struct RansacConfig {
    /// Number of random hypotheses.
    pub iterations: usize,
    /// Correspondences per hypothesis (5 by default).
    pub sample_size: usize,
    /// Inlier threshold as a fraction of the source diameter (bounding-box diagonal of the
    /// weighted source points); residuals are measured in the source frame.
    pub inlier_ratio: f64,
    /// Fewest inliers a result may have (at least 3 are always required).
    pub min_inliers: usize,
    /// Whether to estimate the scale (Sim(3)) or fix it to 1 (SE(3)).
    pub estimate_scale: bool,
    /// Seed of the sampler: the same seed gives the same result.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            iterations: 200,
            sample_size: 5,
            inlier_ratio: 0.05,
            min_inliers: 3,
            estimate_scale: true,
            seed: 0,
        }
    }
}

/// A robust fit: the refitted transform and which correspondences it explains.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacFit {
    /// The transform refitted on the inliers (scale 1 when `estimate_scale` is false).
    pub transform: Sim3,
    /// One flag per correspondence.
    pub inliers: Vec<bool>,
    /// Number of `true` flags.
    pub num_inliers: usize,
}

fn source_diameter(source: &[Vector3<f64>], weights: Option<&[f64]>) -> f64 {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for (i, p) in source.iter().enumerate() {
        if weights.is_none_or(|w| w[i] > 0.0) {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
    }
    (hi - lo).norm()
}

/// Residuals in the source frame: `‖T⁻¹(yᵢ) − xᵢ‖ = ‖yᵢ − T(xᵢ)‖ / s`.
fn count_inliers(
    fit: &Sim3,
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
    threshold: f64,
) -> (Vec<bool>, usize, f64) {
    let mut flags = vec![false; source.len()];
    let mut count = 0;
    let mut residual_sum = 0.0;
    for i in 0..source.len() {
        if weights.is_some_and(|w| w[i] <= 0.0) {
            continue;
        }
        let r = (target[i] - fit.apply(&source[i])).norm() / fit.scale;
        if r <= threshold {
            flags[i] = true;
            count += 1;
            residual_sum += r;
        }
    }
    (flags, count, residual_sum)
}

/// RANSAC around the weighted Umeyama fit: random `sample_size`-point hypotheses, inliers within
/// `inlier_ratio × diameter(source)`, the hypothesis with the most inliers (ties: the smaller
/// residual sum) refitted on its inliers with their weights.
pub fn ransac_umeyama(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
    config: &RansacConfig,
) -> Result<RansacFit> {
    validate(source, target, weights)?;
    if config.sample_size < 3 {
        return Err(GeometryError::TooFewPoints {
            needed: 3,
            got: config.sample_size,
        });
    }
    let candidates: Vec<usize> = (0..source.len())
        .filter(|&i| weights.is_none_or(|w| w[i] > 0.0))
        .collect();
    if candidates.len() < config.sample_size {
        return Err(GeometryError::TooFewPoints {
            needed: config.sample_size,
            got: candidates.len(),
        });
    }
    let threshold = config.inlier_ratio * source_diameter(source, weights);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut best: Option<(Vec<bool>, usize, f64)> = None;
    let mut sample_src = Vec::with_capacity(config.sample_size);
    let mut sample_dst = Vec::with_capacity(config.sample_size);
    let mut sample_w = Vec::with_capacity(config.sample_size);
    for _ in 0..config.iterations {
        sample_src.clear();
        sample_dst.clear();
        sample_w.clear();
        for k in rand::seq::index::sample(&mut rng, candidates.len(), config.sample_size) {
            let i = candidates[k];
            sample_src.push(source[i]);
            sample_dst.push(target[i]);
            sample_w.push(weights.map_or(1.0, |w| w[i]));
        }
        let Ok(hypothesis) = solve(
            &sample_src,
            &sample_dst,
            Some(&sample_w),
            config.estimate_scale,
        ) else {
            continue;
        };
        let scored = count_inliers(&hypothesis, source, target, weights, threshold);
        let better = match &best {
            None => true,
            Some((_, n, r)) => scored.1 > *n || (scored.1 == *n && scored.2 < *r),
        };
        if better {
            best = Some(scored);
        }
    }
    let needed = config.min_inliers.max(3);
    let Some((flags, count, _)) = best else {
        return Err(GeometryError::NoConsensus { best: 0, needed });
    };
    if count < needed {
        return Err(GeometryError::NoConsensus {
            best: count,
            needed,
        });
    }
    let inlier_weights: Vec<f64> = (0..source.len())
        .map(|i| {
            if flags[i] {
                weights.map_or(1.0, |w| w[i])
            } else {
                0.0
            }
        })
        .collect();
    let transform = solve(source, target, Some(&inlier_weights), config.estimate_scale)?;
    let (inliers, num_inliers, _) = count_inliers(&transform, source, target, weights, threshold);
    Ok(RansacFit {
        transform,
        inliers,
        num_inliers,
    })
}

/// Many independent Sim(3) (or SE(3)) fits at once, as the model needs them: `N` problems of
/// `P` points each, laid out as tensor data — `source` and `target` are `[N, P, 3]` row-major,
/// `weights` `[N, P]` (or `None` for unit weights). The problems are split over the available
/// cores. Each result is that problem's fit or its error.
pub fn umeyama_batched(
    source: &[f32],
    target: &[f32],
    weights: Option<&[f32]>,
    points_per_problem: usize,
    estimate_scale: bool,
) -> Result<Vec<Result<Sim3>>> {
    let p = points_per_problem;
    if p == 0 || !source.len().is_multiple_of(3 * p) {
        return Err(GeometryError::LengthMismatch {
            what: "batched source (expected a multiple of 3 × points per problem)",
            left: source.len(),
            right: 3 * p,
        });
    }
    if target.len() != source.len() {
        return Err(GeometryError::LengthMismatch {
            what: "batched source and target",
            left: source.len(),
            right: target.len(),
        });
    }
    let n = source.len() / (3 * p);
    if let Some(w) = weights
        && w.len() != n * p
    {
        return Err(GeometryError::LengthMismatch {
            what: "batched weights",
            left: w.len(),
            right: n * p,
        });
    }
    let fit_one = |i: usize, buf: &mut (Vec<Vector3<f64>>, Vec<Vector3<f64>>, Vec<f64>)| {
        let (src, dst, w) = buf;
        src.clear();
        dst.clear();
        w.clear();
        for k in 0..p {
            let o = 3 * (i * p + k);
            src.push(Vector3::new(
                source[o] as f64,
                source[o + 1] as f64,
                source[o + 2] as f64,
            ));
            dst.push(Vector3::new(
                target[o] as f64,
                target[o + 1] as f64,
                target[o + 2] as f64,
            ));
            w.push(weights.map_or(1.0, |w| w[i * p + k] as f64));
        }
        validate(src, dst, Some(w)).and_then(|_| solve(src, dst, Some(w), estimate_scale))
    };
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .min(n.max(1));
    let chunk = n.div_ceil(threads.max(1)).max(1);
    let mut results: Vec<Result<Sim3>> = Vec::with_capacity(n);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..n)
            .step_by(chunk)
            .map(|start| {
                let fit_one = &fit_one;
                scope.spawn(move || {
                    let mut buf = (
                        Vec::with_capacity(p),
                        Vec::with_capacity(p),
                        Vec::with_capacity(p),
                    );
                    (start..(start + chunk).min(n))
                        .map(|i| fit_one(i, &mut buf))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            results.extend(h.join().expect("an Umeyama worker panicked"));
        }
    });
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{geodesic_angle, matrix_from_axis_angle};
    use proptest::prelude::*;
    use rand::Rng;

    fn random_points(rng: &mut ChaCha8Rng, n: usize, spread: f64) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-spread..spread),
                    rng.random_range(-spread..spread),
                    rng.random_range(-spread..spread),
                )
            })
            .collect()
    }

    fn sim3_strategy() -> impl Strategy<Value = Sim3> {
        (
            (-3.0f64..3.0, -3.0f64..3.0, -3.0f64..3.0),
            (-2.0f64..2.0, -2.0f64..2.0, -2.0f64..2.0),
            -3.0f64..3.0,
        )
            .prop_map(|((a, b, c), (x, y, z), log_s)| {
                Sim3::new(
                    matrix_from_axis_angle(&Vector3::new(a, b, c)),
                    Vector3::new(x, y, z),
                    log_s.exp(),
                )
            })
    }

    fn assert_sim3_close(a: &Sim3, b: &Sim3, tol: f64) {
        assert!(
            geodesic_angle(&a.rotation, &b.rotation) < tol,
            "rotation {a:?} vs {b:?}"
        );
        assert!((a.translation - b.translation).norm() < tol * (1.0 + b.translation.norm()));
        assert!((a.scale - b.scale).abs() < tol * b.scale);
    }

    #[test]
    fn known_transform_is_recovered() {
        let truth = Sim3::new(
            matrix_from_axis_angle(&Vector3::new(0.3, -1.2, 0.5)),
            Vector3::new(0.1, -0.2, 1.5),
            0.37,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let src = random_points(&mut rng, 50, 0.5);
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        assert_sim3_close(&umeyama_sim3(&src, &dst, None).unwrap(), &truth, 1e-10);
        let rigid = truth.rigid();
        let dst: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
        let fit = umeyama_se3(&src, &dst, None).unwrap();
        assert!(geodesic_angle(&fit.rotation, &rigid.rotation) < 1e-10);
        assert!((fit.translation - rigid.translation).norm() < 1e-10);
    }

    #[test]
    fn weights_select_the_points_that_count() {
        let truth = Sim3::new(
            matrix_from_axis_angle(&Vector3::new(0.0, 1.0, 0.0)),
            Vector3::new(1.0, 0.0, 0.0),
            2.0,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let src = random_points(&mut rng, 40, 1.0);
        let mut dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let mut w = vec![1.0; 40];
        for i in 30..40 {
            dst[i] += Vector3::new(5.0, -3.0, 2.0);
            w[i] = 0.0;
        }
        assert_sim3_close(&umeyama_sim3(&src, &dst, Some(&w)).unwrap(), &truth, 1e-10);
        // Unweighted, the corrupted points pull the fit away.
        let unweighted = umeyama_sim3(&src, &dst, None).unwrap();
        assert!((unweighted.translation - truth.translation).norm() > 0.1);
    }

    #[test]
    fn reflection_is_fixed() {
        // Target is a mirror image: the best proper rotation is returned, never a reflection.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let src = random_points(&mut rng, 30, 1.0);
        let dst: Vec<_> = src.iter().map(|p| Vector3::new(p.x, p.y, -p.z)).collect();
        let fit = umeyama_sim3(&src, &dst, None).unwrap();
        assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
        assert!(fit.scale > 0.0);
    }

    #[test]
    fn degenerate_inputs_are_errors_not_nan() {
        let p = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let two = [p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0)];
        assert_eq!(
            umeyama_sim3(&two, &two, None),
            Err(GeometryError::TooFewPoints { needed: 3, got: 2 })
        );
        let tri = [p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0), p(0.0, 1.0, 0.0)];
        assert!(matches!(
            umeyama_sim3(&tri, &tri, Some(&[0.0, 0.0, 0.0])),
            Err(GeometryError::TooFewPoints { .. })
        ));
        assert!(matches!(
            umeyama_sim3(&tri, &tri, Some(&[1.0, -1.0, 1.0])),
            Err(GeometryError::InvalidWeights { .. })
        ));
        assert!(matches!(
            umeyama_sim3(&tri, &tri, Some(&[1.0, 1.0])),
            Err(GeometryError::LengthMismatch { .. })
        ));
        let line = [
            p(0.0, 0.0, 0.0),
            p(1.0, 1.0, 1.0),
            p(2.0, 2.0, 2.0),
            p(-1.0, -1.0, -1.0),
        ];
        assert_eq!(
            umeyama_sim3(&line, &line, None),
            Err(GeometryError::Degenerate {
                reason: "source points are collinear"
            })
        );
        assert!(umeyama_se3(&line, &line, None).is_err());
        let same = [p(1.0, 2.0, 3.0); 5];
        assert_eq!(
            umeyama_sim3(&same, &same, None),
            Err(GeometryError::Degenerate {
                reason: "source points coincide"
            })
        );
        let collapsed = [p(0.5, 0.5, 0.5); 3];
        assert!(matches!(
            umeyama_sim3(&tri, &collapsed, None),
            Err(GeometryError::Degenerate { .. })
        ));
        let mut nan = tri;
        nan[1].y = f64::NAN;
        assert_eq!(
            umeyama_sim3(&nan, &tri, None),
            Err(GeometryError::NonFinite {
                what: "source points",
                index: 1
            })
        );
        assert!(matches!(
            umeyama_sim3(&tri, &tri, Some(&[1.0, f64::INFINITY, 1.0])),
            Err(GeometryError::NonFinite { .. })
        ));
    }

    #[test]
    fn ransac_rejects_outliers() {
        let truth = Sim3::new(
            matrix_from_axis_angle(&Vector3::new(-0.4, 0.2, 2.0)),
            Vector3::new(0.0, 0.3, 0.8),
            0.2,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let src = random_points(&mut rng, 200, 0.5);
        let mut dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let outliers: Vec<usize> = (0..200).filter(|i| i % 10 < 4).collect(); // 40 %
        for &i in &outliers {
            let dir = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            dst[i] += dir.normalize() * rng.random_range(0.2..1.0);
        }
        let fit = ransac_umeyama(&src, &dst, None, &RansacConfig::default()).unwrap();
        assert_sim3_close(&fit.transform, &truth, 1e-9);
        assert_eq!(fit.num_inliers, 120);
        assert!(outliers.iter().all(|&i| !fit.inliers[i]));
        // Deterministic by seed.
        assert_eq!(
            fit,
            ransac_umeyama(&src, &dst, None, &RansacConfig::default()).unwrap()
        );
    }

    #[test]
    fn ransac_without_consensus_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let src = random_points(&mut rng, 50, 1.0);
        let dst = random_points(&mut rng, 50, 1.0);
        let config = RansacConfig {
            min_inliers: 40,
            inlier_ratio: 0.01,
            ..RansacConfig::default()
        };
        assert!(matches!(
            ransac_umeyama(&src, &dst, None, &config),
            Err(GeometryError::NoConsensus { .. })
        ));
    }

    #[test]
    fn batched_matches_single_and_isolates_failures() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let (n, p) = (7, 64);
        let mut src = Vec::new();
        let mut dst = Vec::new();
        let mut truths = Vec::new();
        for i in 0..n {
            let t = Sim3::new(
                matrix_from_axis_angle(&Vector3::new(0.1 * i as f64, 0.5, -0.2)),
                Vector3::new(0.0, 0.0, i as f64),
                0.5 + i as f64,
            );
            for q in random_points(&mut rng, p, 0.5) {
                // Problem 3 is degenerate: all its source points coincide.
                let q = if i == 3 { Vector3::zeros() } else { q };
                let y = t.apply(&q);
                src.extend(q.iter().map(|v| *v as f32));
                dst.extend(y.iter().map(|v| *v as f32));
            }
            truths.push(t);
        }
        let fits = umeyama_batched(&src, &dst, None, p, true).unwrap();
        assert_eq!(fits.len(), n);
        for (i, fit) in fits.iter().enumerate() {
            if i == 3 {
                assert!(fit.is_err());
            } else {
                assert_sim3_close(fit.as_ref().unwrap(), &truths[i], 1e-4);
            }
        }
        assert!(umeyama_batched(&src[..10], &dst[..10], None, p, true).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn sim3_is_recovered_exactly(truth in sim3_strategy(), seed in 0u64..1000, n in 3usize..100) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let src = random_points(&mut rng, n, 1.0);
            let w: Vec<f64> = (0..n).map(|_| rng.random_range(0.1..2.0)).collect();
            let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
            let fit = umeyama_sim3(&src, &dst, Some(&w)).unwrap();
            prop_assert!(geodesic_angle(&fit.rotation, &truth.rotation) < 1e-8);
            prop_assert!((fit.scale - truth.scale).abs() < 1e-8 * truth.scale);
            prop_assert!((fit.translation - truth.translation).norm() < 1e-8 * (1.0 + truth.translation.norm()));
        }

        #[test]
        fn se3_is_recovered_exactly(truth in sim3_strategy(), seed in 0u64..1000) {
            let rigid = truth.rigid();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let src = random_points(&mut rng, 20, 1.0);
            let dst: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
            let fit = umeyama_se3(&src, &dst, None).unwrap();
            prop_assert!(geodesic_angle(&fit.rotation, &rigid.rotation) < 1e-9);
            prop_assert!((fit.translation - rigid.translation).norm() < 1e-9 * (1.0 + rigid.translation.norm()));
        }

        #[test]
        fn ransac_is_robust_to_outliers(truth in sim3_strategy(), seed in 0u64..1000, ratio in 0.0f64..0.45) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = 150;
            let src = random_points(&mut rng, n, 1.0);
            let mut dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
            let n_out = (ratio * n as f64) as usize;
            for d in dst.iter_mut().take(n_out) {
                // Displace far beyond the inlier threshold (in target units).
                let dir = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                *d += dir.normalize() * truth.scale * rng.random_range(0.5..2.0);
            }
            let fit = ransac_umeyama(&src, &dst, None, &RansacConfig { seed, ..RansacConfig::default() }).unwrap();
            prop_assert!(geodesic_angle(&fit.transform.rotation, &truth.rotation) < 1e-7);
            prop_assert!((fit.transform.scale - truth.scale).abs() < 1e-7 * truth.scale);
            prop_assert_eq!(fit.num_inliers, n - n_out);
        }
    }
}
