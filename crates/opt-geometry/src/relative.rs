//! The paper's post-hoc relative pose between two views of an unseen object (DESIGN.md §4).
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

use crate::error::Result;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::GeometryError;
    use crate::rotation::{geodesic_angle, matrix_from_axis_angle};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
