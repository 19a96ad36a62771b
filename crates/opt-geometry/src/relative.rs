//! The paper's post-hoc relative pose between two views of an unseen object (docs/design.md §4).
//!
//! VGGT predicts, for the anchor (frame 0) and the query frame, a point map in the anchor
//! camera's frame up to an unknown scale, and a depth map of each frame in its own camera
//! frame. With the same sampled pixels on the object:
//!
//! 1. a weighted Umeyama **Sim(3)** from the anchor's point-map points to the anchor's
//!    back-projected depth points (weights = point-map confidence) calibrates the point map
//!    to metric anchor-camera coordinates;
//! 2. the calibration is applied to the query's point-map points, which are then in the anchor
//!    camera frame, metric;
//! 3. a **fixed-scale SE(3)** Umeyama from those calibrated points to the query's depth points
//!    gives the rigid motion from the anchor camera frame to the query camera frame — the
//!    relative pose `pose_q · pose_a⁻¹` of the object.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{GeometryError, Result};
use crate::transform::{Se3, Sim3};
use crate::umeyama::{umeyama_se3, umeyama_sim3};

/// One view's correspondences: the same pixels in the point map and in the depth map.
#[derive(Debug, Clone, Copy)]
pub struct ViewCorrespondences<'a> {
    /// Point-map points (anchor camera frame, VGGT's unknown scale).
    pub point_map: &'a [Vector3<f64>],
    /// Back-projected depth points of the same pixels (this view's camera frame, metres).
    pub depth_points: &'a [Vector3<f64>],
    /// Per-point weights, typically the point-map confidence; `None` for unit weights.
    pub weights: Option<&'a [f64]>,
}

/// The result of [`two_step_relative_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePose {
    /// Step 1: point map → metric anchor camera frame.
    pub calibration: Sim3,
    /// Step 3: anchor camera frame → query camera frame (the relative pose).
    pub relative: Se3,
}

/// The two-step weighted Umeyama relative pose of the paper.
pub fn two_step_relative_pose(
    anchor: ViewCorrespondences<'_>,
    query: ViewCorrespondences<'_>,
) -> Result<RelativePose> {
    let calibration = umeyama_sim3(anchor.point_map, anchor.depth_points, anchor.weights)?;
    let calibrated: Vec<Vector3<f64>> = query
        .point_map
        .iter()
        .map(|p| calibration.apply(p))
        .collect();
    let relative = umeyama_se3(&calibrated, query.depth_points, query.weights)?;
    Ok(RelativePose {
        calibration,
        relative,
    })
}

/// The RANSAC of the reference's relative-pose evaluation (`umeyama_similarity_transform` of
/// OPT-Pose's `test_rel_pose_*.py`, used for both steps).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeRansac {
    /// Hypotheses (the reference: 300).
    pub iterations: usize,
    /// Inlier distance in the target frame (metres; the reference: 0.02, strict `<`).
    pub inlier_threshold: f64,
    /// Seed of the sampler (the reference draws from NumPy's global generator, seeded 42).
    pub seed: u64,
}

impl Default for RelativeRansac {
    fn default() -> Self {
        Self {
            iterations: 300,
            inlier_threshold: 0.02,
            seed: 42,
        }
    }
}

/// Three distinct indices drawn one after the other with probability ∝ weight among those
/// left (NumPy's `choice(N, 3, replace=False, p=w/Σw)`); uniformly when fewer than three have
/// positive weight (the reference's fallback when NumPy refuses).
fn draw_three(weights: &[f64], rng: &mut ChaCha8Rng) -> [usize; 3] {
    let n = weights.len();
    let positive = weights.iter().filter(|w| **w > 0.0).count();
    let mut chosen = [usize::MAX; 3];
    for k in 0..3 {
        let free = |i: &usize| !chosen[..k].contains(i);
        if positive >= 3 {
            let total: f64 = (0..n).filter(free).map(|i| weights[i]).sum();
            let mut u = rng.random::<f64>() * total;
            let mut pick = None;
            for i in (0..n).filter(free) {
                if weights[i] <= 0.0 {
                    continue;
                }
                pick = Some(i);
                if u < weights[i] {
                    break;
                }
                u -= weights[i];
            }
            chosen[k] = pick.expect("a positive weight is left");
        } else {
            let left: Vec<usize> = (0..n).filter(free).collect();
            chosen[k] = left[rng.random_range(0..left.len())];
        }
    }
    chosen
}

/// The reference's robust weighted Umeyama: `iterations` unweighted 3-point hypotheses drawn by
/// weight, inliers `‖s R x + t − y‖ < threshold` in the target frame, the first hypothesis with
/// the most inliers (stopping when every point is one), refitted on its inliers with their
/// weights; the plain weighted fit when no hypothesis has an inlier or there are fewer than 3
/// points. Negative weights count as 0, all-zero weights as 1 (as the reference).
pub fn reference_ransac_umeyama(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    weights: Option<&[f64]>,
    estimate_scale: bool,
    config: &RelativeRansac,
) -> Result<Sim3> {
    let n = source.len();
    if target.len() != n {
        return Err(GeometryError::LengthMismatch {
            what: "source and target",
            left: n,
            right: target.len(),
        });
    }
    let mut w: Vec<f64> = match weights {
        Some(w) => w.iter().map(|v| v.max(0.0)).collect(),
        None => vec![1.0; n],
    };
    if w.iter().sum::<f64>() <= 0.0 {
        w = vec![1.0; n];
    }
    let fit = |idx: &[usize], weighted: bool| -> Result<Sim3> {
        let src: Vec<_> = idx.iter().map(|&i| source[i]).collect();
        let dst: Vec<_> = idx.iter().map(|&i| target[i]).collect();
        let ws: Vec<f64> = idx
            .iter()
            .map(|&i| if weighted { w[i] } else { 1.0 })
            .collect();
        if estimate_scale {
            umeyama_sim3(&src, &dst, Some(&ws))
        } else {
            umeyama_se3(&src, &dst, Some(&ws)).map(|t| Sim3::new(t.rotation, t.translation, 1.0))
        }
    };
    let all: Vec<usize> = (0..n).collect();
    if n < 3 {
        return fit(&all, true);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut best: Option<Vec<usize>> = None;
    for _ in 0..config.iterations {
        let sample = draw_three(&w, &mut rng);
        let Ok(hypothesis) = fit(&sample, false) else {
            continue;
        };
        let inliers: Vec<usize> = (0..n)
            .filter(|&i| {
                (hypothesis.apply(&source[i]) - target[i]).norm() < config.inlier_threshold
            })
            .collect();
        if inliers.len() > best.as_ref().map_or(0, Vec::len) {
            let everything = inliers.len() == n;
            best = Some(inliers);
            if everything {
                break;
            }
        }
    }
    match best {
        Some(inliers) => fit(&inliers, true),
        None => fit(&all, true),
    }
}

/// The two-step relative pose as the reference evaluates it on RGB-D pairs: both steps through
/// [`reference_ransac_umeyama`] (Sim(3) for the anchor calibration, SE(3) for the query), on
/// every object pixel rather than the model's sampled ones.
pub fn two_step_relative_pose_ransac(
    anchor: ViewCorrespondences<'_>,
    query: ViewCorrespondences<'_>,
    config: &RelativeRansac,
) -> Result<RelativePose> {
    let calibration = reference_ransac_umeyama(
        anchor.point_map,
        anchor.depth_points,
        anchor.weights,
        true,
        config,
    )?;
    let calibrated: Vec<Vector3<f64>> = query
        .point_map
        .iter()
        .map(|p| calibration.apply(p))
        .collect();
    let relative = reference_ransac_umeyama(
        &calibrated,
        query.depth_points,
        query.weights,
        false,
        config,
    )?
    .rigid();
    Ok(RelativePose {
        calibration,
        relative,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::GeometryError;
    use crate::rotation::{geodesic_angle, matrix_from_axis_angle};

    #[test]
    fn recovers_the_relative_pose_of_a_synthetic_pair() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // Object points in the anchor camera frame (metres), in front of the camera.
        let mut object_points = || -> Vec<Vector3<f64>> {
            (0..300)
                .map(|_| {
                    Vector3::new(
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        rng.random_range(0.6..0.8),
                    )
                })
                .collect()
        };
        let object_a = object_points();
        let relative = Se3::new(
            matrix_from_axis_angle(&Vector3::new(0.1, 0.6, -0.05)),
            Vector3::new(0.2, -0.05, 0.1),
        );
        // The query camera sees a different subset of pixels of the same object.
        let object_q = object_points();
        let depth_q: Vec<_> = object_q.iter().map(|p| relative.apply(p)).collect();
        // VGGT's point map: anchor frame, arbitrary scale and an offset in its normalisation.
        let to_point_map = Sim3::new(
            matrix_from_axis_angle(&Vector3::zeros()),
            Vector3::new(0.01, 0.0, -0.02),
            1.7,
        );
        let pm_a: Vec<_> = object_a.iter().map(|p| to_point_map.apply(p)).collect();
        let pm_q: Vec<_> = object_q.iter().map(|p| to_point_map.apply(p)).collect();
        let conf = vec![1.0; 300];

        let pose = two_step_relative_pose(
            ViewCorrespondences {
                point_map: &pm_a,
                depth_points: &object_a,
                weights: Some(&conf),
            },
            ViewCorrespondences {
                point_map: &pm_q,
                depth_points: &depth_q,
                weights: None,
            },
        )
        .unwrap();
        assert!((pose.calibration.scale - 1.0 / 1.7).abs() < 1e-10);
        assert!(geodesic_angle(&pose.relative.rotation, &relative.rotation) < 1e-10);
        assert!((pose.relative.translation - relative.translation).norm() < 1e-10);
    }

    #[test]
    fn the_reference_ransac_ignores_outliers_and_recovers_the_pair() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut cloud = |n: usize| -> Vec<Vector3<f64>> {
            (0..n)
                .map(|_| {
                    Vector3::new(
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        rng.random_range(0.6..0.8),
                    )
                })
                .collect()
        };
        let object_a = cloud(400);
        let object_q = cloud(400);
        let relative = Se3::new(
            matrix_from_axis_angle(&Vector3::new(-0.2, 0.4, 0.1)),
            Vector3::new(0.05, 0.02, -0.1),
        );
        let depth_q: Vec<_> = object_q.iter().map(|p| relative.apply(p)).collect();
        let to_point_map = Sim3::new(
            matrix_from_axis_angle(&Vector3::new(0.0, 0.0, 0.0)),
            Vector3::new(0.02, -0.01, 0.0),
            0.6,
        );
        let mut pm_a: Vec<_> = object_a.iter().map(|p| to_point_map.apply(p)).collect();
        let mut pm_q: Vec<_> = object_q.iter().map(|p| to_point_map.apply(p)).collect();
        // A quarter of each point map is garbage.
        for i in (0..400).step_by(4) {
            pm_a[i] += Vector3::new(0.3, -0.2, 0.5);
            pm_q[i] -= Vector3::new(0.1, 0.4, 0.2);
        }
        let conf = vec![1.0; 400];
        let config = RelativeRansac::default();
        let pose = two_step_relative_pose_ransac(
            ViewCorrespondences {
                point_map: &pm_a,
                depth_points: &object_a,
                weights: Some(&conf),
            },
            ViewCorrespondences {
                point_map: &pm_q,
                depth_points: &depth_q,
                weights: Some(&conf),
            },
            &config,
        )
        .unwrap();
        assert!(geodesic_angle(&pose.relative.rotation, &relative.rotation) < 1e-9);
        assert!((pose.relative.translation - relative.translation).norm() < 1e-9);
        // The plain fit is pulled away by the same outliers.
        let plain = two_step_relative_pose(
            ViewCorrespondences {
                point_map: &pm_a,
                depth_points: &object_a,
                weights: None,
            },
            ViewCorrespondences {
                point_map: &pm_q,
                depth_points: &depth_q,
                weights: None,
            },
        )
        .unwrap();
        assert!((plain.relative.translation - relative.translation).norm() > 1e-2);
        // Same seed, same answer; zero-weight points are never drawn nor kept.
        let again = two_step_relative_pose_ransac(
            ViewCorrespondences {
                point_map: &pm_a,
                depth_points: &object_a,
                weights: Some(&conf),
            },
            ViewCorrespondences {
                point_map: &pm_q,
                depth_points: &depth_q,
                weights: Some(&conf),
            },
            &config,
        )
        .unwrap();
        assert_eq!(again, pose);
    }

    #[test]
    fn weighted_draws_never_pick_a_zero_weight_unless_they_must() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let w = [0.0, 1.0, 0.0, 2.0, 3.0, 0.0];
        for _ in 0..200 {
            let d = draw_three(&w, &mut rng);
            assert!(d.iter().all(|&i| w[i] > 0.0), "{d:?}");
            assert!(d[0] != d[1] && d[1] != d[2] && d[0] != d[2]);
        }
        // Two positive weights only: uniform fallback over all, still distinct.
        let w = [0.0, 1.0, 0.0, 2.0];
        for _ in 0..50 {
            let d = draw_three(&w, &mut rng);
            assert!(d[0] != d[1] && d[1] != d[2] && d[0] != d[2]);
        }
    }

    #[test]
    fn a_degenerate_anchor_is_reported() {
        let p = [Vector3::new(0.0, 0.0, 1.0); 4];
        let err = two_step_relative_pose(
            ViewCorrespondences {
                point_map: &p,
                depth_points: &p,
                weights: None,
            },
            ViewCorrespondences {
                point_map: &p,
                depth_points: &p,
                weights: None,
            },
        )
        .unwrap_err();
        assert!(matches!(err, GeometryError::Degenerate { .. }));
    }
}
