//! The relative pose of an object between two views through its canonical (NOCS) frame.
//!
//! Where the backbone does not register the views (its point maps put the query where the
//! anchor is), the object branch still knows the object in each view: its predicted NOCS
//! coordinates at the keypoints, against the keypoints' camera-frame positions, give each
//! view's similarity `X = s R C + t` from canonical to camera. The motion from the anchor camera
//! to the query camera is then `R = R_q R_aᵀ`, `t = t_q − R t_a` (the object's centre, `C = 0`,
//! goes to the centre), two ways:
//!
//! - [`CanonicalFit::Composed`]: each view's own Umeyama Sim(3), composed;
//! - [`CanonicalFit::Joint`]: one weighted fit over the union of both views' correspondences
//!   with one shared scale (the object's size is the same in both views), each view keeping its
//!   rotation; the closed form: per-view rotations from the cross-covariances, the scale
//!   `Σ_v W_v tr(D_v S_v) / Σ_v W_v σ²_v`, the translations from the means.
//!
//! A symmetric object's canonical frame is defined only up to its symmetries, so each view's
//! NOCS can be turned by a symmetry independently; [`SymmetryCodes`] given, the query's rotation
//! is replaced by the symmetric equivalent nearest the anchor's (the closed-form spin about a
//! continuous axis, the best element of the discrete group), so the relative rotation is the
//! smallest one the symmetry allows.

use nalgebra::{Matrix3, Vector3};

use crate::error::{GeometryError, Result};
use crate::symmetry::SymmetryCodes;
use crate::transform::{Se3, Sim3};
use crate::umeyama::{Moments, moments, umeyama_sim3};

/// One view's canonical correspondences.
#[derive(Debug, Clone, Copy)]
pub struct CanonicalView<'a> {
    /// Predicted canonical (NOCS) coordinates, `[−0.5, 0.5]³`.
    pub nocs: &'a [Vector3<f64>],
    /// The same points in this view's camera frame (metres).
    pub camera_points: &'a [Vector3<f64>],
    /// Per-point weights (≥ 0); `None` for unit weights.
    pub weights: Option<&'a [f64]>,
}

/// How the two views' canonical fits become one relative pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CanonicalFit {
    /// One fit over the union of the correspondences, with one shared scale.
    Joint,
    /// Each view's own Sim(3), composed.
    Composed,
}

/// The result of [`canonical_relative_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanonicalRelative {
    /// Canonical → anchor camera.
    pub anchor: Sim3,
    /// Canonical → query camera (its rotation the symmetric equivalent nearest the anchor's).
    pub query: Sim3,
    /// Anchor camera → query camera.
    pub relative: Se3,
    /// Weighted RMS distance (metres) of both views' camera points from their fitted
    /// canonical points (before the symmetric turn): how well the predicted NOCS explains the
    /// views.
    pub residual: f64,
}

/// The relative pose anchor camera → query camera through the canonical frame (module docs).
pub fn canonical_relative_pose(
    anchor: CanonicalView<'_>,
    query: CanonicalView<'_>,
    fit: CanonicalFit,
    symmetry: SymmetryCodes,
) -> Result<CanonicalRelative> {
    let mut a = umeyama_sim3(anchor.nocs, anchor.camera_points, anchor.weights)?;
    let mut q = umeyama_sim3(query.nocs, query.camera_points, query.weights)?;
    if fit == CanonicalFit::Joint {
        let ma = moments(anchor.nocs, anchor.camera_points, anchor.weights)?;
        let mq = moments(query.nocs, query.camera_points, query.weights)?;
        // Umeyama's scale is tr(DS)/σ²_c: the shared scale weighs each view's by W σ²_c.
        let (wa, wq) = (ma.total * ma.var_x, mq.total * mq.var_x);
        let scale = (a.scale * wa + q.scale * wq) / (wa + wq);
        if !(scale.is_finite() && scale > 0.0) {
            return Err(GeometryError::Degenerate {
                reason: "shared scale is not positive",
            });
        }
        // Each view keeps its rotation; the translation maps the canonical mean to the
        // camera mean.
        let with_scale =
            |m: &Moments, r: Matrix3<f64>| Sim3::new(r, m.mu_y - scale * (r * m.mu_x), scale);
        a = with_scale(&ma, a.rotation);
        q = with_scale(&mq, q.rotation);
    }
    // The fits' own residual: a symmetric turn of a view's frame moves its correspondences.
    let residual = rms_residual(&[(&anchor, &a), (&query, &q)]);
    let relative = relative_between(
        &Se3::new(a.rotation, a.translation),
        &Se3::new(q.rotation, q.translation),
        symmetry,
    );
    // The query's frame as the relative pose turned it.
    q = Sim3::new(relative.rotation * a.rotation, q.translation, q.scale);
    Ok(CanonicalRelative {
        anchor: a,
        query: q,
        relative,
        residual,
    })
}

/// The motion anchor camera → query camera of an object whose canonical frame is at `anchor`
/// in the one and at `query` in the other (canonical → camera): `R = R_q S R_aᵀ`,
/// `t = t_q − R t_a`, with `S` the symmetry of `symmetry` that makes `R` the smallest (the
/// identity for an asymmetric object).
pub fn relative_between(anchor: &Se3, query: &Se3, symmetry: SymmetryCodes) -> Se3 {
    // A turn of the canonical frame about its origin: the centre's image stays.
    let spin = nearest_symmetric(&anchor.rotation, &query.rotation, symmetry);
    let rotation = query.rotation * spin * anchor.rotation.transpose();
    Se3::new(rotation, query.translation - rotation * anchor.translation)
}

/// The symmetry `S` of the canonical frame that brings `query · S` nearest `anchor` (maximal
/// `tr(anchorᵀ · query · S)`): the identity for an asymmetric object.
fn nearest_symmetric(
    anchor: &Matrix3<f64>,
    query: &Matrix3<f64>,
    symmetry: SymmetryCodes,
) -> Matrix3<f64> {
    let continuous = symmetry.continuous_axes();
    if continuous.len() >= 2 {
        // Symmetric under every rotation: the query may be turned onto the anchor.
        return query.transpose() * anchor;
    }
    let m = anchor.transpose() * query;
    let closeness = |s: &Matrix3<f64>| (m * s).trace();
    let mut best = (f64::NEG_INFINITY, Matrix3::identity());
    for g in symmetry.discrete_group_f32() {
        let g = Matrix3::from_fn(|r, c| f64::from(g[r][c]));
        let s = match continuous.first() {
            Some(&axis) => g * best_spin(&(m * g), axis),
            None => g,
        };
        let score = closeness(&s);
        if score > best.0 {
            best = (score, s);
        }
    }
    best.1
}

/// The rotation about canonical axis `axis` maximising `tr(m · Rot(θ))`: with `K` the axis's
/// cross-product matrix, `tr(m Rot(θ)) = tr(m (I + K²)) + sin θ tr(m K) − cos θ tr(m K²)`.
fn best_spin(m: &Matrix3<f64>, axis: usize) -> Matrix3<f64> {
    let e = Vector3::ith(axis, 1.0);
    let k = e.cross_matrix();
    let theta = (m * k).trace().atan2(-(m * k * k).trace());
    nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_unchecked(e), theta).into_inner()
}

/// Weighted RMS of `‖s R C + t − X‖` over every view's points.
fn rms_residual(views: &[(&CanonicalView<'_>, &Sim3)]) -> f64 {
    let (mut sum, mut weight) = (0.0, 0.0);
    for (view, fit) in views {
        for i in 0..view.nocs.len() {
            let w = view.weights.map_or(1.0, |w| w[i].max(0.0));
            sum += w * (fit.apply(&view.nocs[i]) - view.camera_points[i]).norm_squared();
            weight += w;
        }
    }
    (sum / weight).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{geodesic_angle, matrix_from_axis_angle};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_rotation(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        matrix_from_axis_angle(&(v.normalize() * rng.random_range(0.1..3.0)))
    }

    fn nocs_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-0.4..0.4),
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-0.3..0.3),
                )
            })
            .collect()
    }

    /// Exact NOCS and camera points of a known motion: both fits recover it to round-off, with
    /// the object's scale, and no residual.
    #[test]
    fn exact_nocs_and_depth_recover_the_relative_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let scale = rng.random_range(0.05..0.4);
            let pose_a = Sim3::new(
                random_rotation(&mut rng),
                Vector3::new(0.1, -0.05, 0.8),
                scale,
            );
            let motion = Se3::new(random_rotation(&mut rng), Vector3::new(0.2, 0.1, -0.1));
            let (ca, cq) = (nocs_points(&mut rng, 24), nocs_points(&mut rng, 30));
            let xa: Vec<_> = ca.iter().map(|c| pose_a.apply(c)).collect();
            let xq: Vec<_> = cq.iter().map(|c| motion.apply(&pose_a.apply(c))).collect();
            let weights: Vec<f64> = (0..30).map(|_| rng.random_range(0.2..1.0)).collect();
            for fit in [CanonicalFit::Joint, CanonicalFit::Composed] {
                let got = canonical_relative_pose(
                    CanonicalView {
                        nocs: &ca,
                        camera_points: &xa,
                        weights: None,
                    },
                    CanonicalView {
                        nocs: &cq,
                        camera_points: &xq,
                        weights: Some(&weights),
                    },
                    fit,
                    SymmetryCodes::NONE,
                )
                .unwrap();
                assert!(geodesic_angle(&got.relative.rotation, &motion.rotation) < 1e-7);
                assert!((got.relative.translation - motion.translation).norm() < 1e-9);
                assert!((got.anchor.scale - scale).abs() < 1e-9);
                assert!(got.residual < 1e-9, "{}", got.residual);
            }
        }
    }

    /// The joint fit shares one scale: when the two views' NOCS disagree on the object's size,
    /// it lies between the views' own scales and both views keep their centres' images.
    #[test]
    fn the_joint_fit_shares_one_scale() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let c = nocs_points(&mut rng, 40);
        let r = random_rotation(&mut rng);
        let xa: Vec<_> = c.iter().map(|p| r * p * 0.20).collect();
        let xq: Vec<_> = c
            .iter()
            .map(|p| r * p * 0.22 + Vector3::new(0.0, 0.0, 0.1))
            .collect();
        let view = |x| CanonicalView {
            nocs: &c,
            camera_points: x,
            weights: None,
        };
        let joint = canonical_relative_pose(
            view(&xa),
            view(&xq),
            CanonicalFit::Joint,
            SymmetryCodes::NONE,
        )
        .unwrap();
        assert_eq!(joint.anchor.scale, joint.query.scale);
        assert!((0.20..0.22).contains(&joint.anchor.scale));
        assert!(geodesic_angle(&joint.relative.rotation, &Matrix3::identity()) < 1e-7);
        assert!((joint.relative.translation - Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-3);
    }

    /// A bottle's NOCS turned about its axis in the query view: without the symmetry the
    /// relative rotation carries the turn; with it, the motion is recovered.
    #[test]
    fn a_turn_about_the_symmetry_axis_is_no_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let pose = Sim3::new(random_rotation(&mut rng), Vector3::new(0.0, 0.0, 0.7), 0.2);
        let motion = Se3::new(
            matrix_from_axis_angle(&Vector3::new(0.0, 0.3, 0.0)),
            Vector3::new(0.05, 0.0, 0.0),
        );
        let c = nocs_points(&mut rng, 32);
        let xa: Vec<_> = c.iter().map(|p| pose.apply(p)).collect();
        let spun = matrix_from_axis_angle(&Vector3::new(0.0, 1.2, 0.0));
        // The query's predicted NOCS is the true canonical point turned about y.
        let cq: Vec<_> = c.iter().map(|p| spun.transpose() * p).collect();
        let xq: Vec<_> = c.iter().map(|p| motion.apply(&pose.apply(p))).collect();
        let run = |symmetry| {
            canonical_relative_pose(
                CanonicalView {
                    nocs: &c,
                    camera_points: &xa,
                    weights: None,
                },
                CanonicalView {
                    nocs: &cq,
                    camera_points: &xq,
                    weights: None,
                },
                CanonicalFit::Composed,
                symmetry,
            )
            .unwrap()
        };
        let plain = run(SymmetryCodes::NONE);
        assert!(geodesic_angle(&plain.relative.rotation, &motion.rotation) > 0.5);
        // With the symmetry: a motion equivalent to the true one (the object's axis and centre
        // go where the true motion takes them), and the smallest such.
        let symmetric = run(SymmetryCodes::CONTINUOUS_Y);
        let r = symmetric.relative.rotation;
        let axis = pose.rotation * Vector3::y();
        assert!((r * axis - motion.rotation * axis).norm() < 1e-9);
        let centre = |m: &Se3| m.apply(&pose.translation);
        assert!((centre(&symmetric.relative) - centre(&motion)).norm() < 1e-9);
        let angle = |m: &Matrix3<f64>| geodesic_angle(m, &Matrix3::identity());
        assert!(angle(&r) <= angle(&motion.rotation) + 1e-9);
        // A two-fold symmetry picks the half turn when it is the nearer.
        let half = matrix_from_axis_angle(&Vector3::new(0.0, std::f64::consts::PI, 0.0));
        let cq: Vec<_> = c.iter().map(|p| half * p).collect();
        let two_fold = SymmetryCodes::from_codes([0, 3, 0]).unwrap();
        let got = canonical_relative_pose(
            CanonicalView {
                nocs: &c,
                camera_points: &xa,
                weights: None,
            },
            CanonicalView {
                nocs: &cq,
                camera_points: &xq,
                weights: None,
            },
            CanonicalFit::Joint,
            two_fold,
        )
        .unwrap();
        // (The discrete group is the reference's, in f32.)
        assert!(geodesic_angle(&got.relative.rotation, &motion.rotation) < 1e-6);
        assert!((got.relative.translation - motion.translation).norm() < 1e-6);
    }

    #[test]
    fn too_few_points_is_an_error() {
        let c = [Vector3::zeros(), Vector3::x()];
        let view = CanonicalView {
            nocs: &c,
            camera_points: &c,
            weights: None,
        };
        assert!(matches!(
            canonical_relative_pose(view, view, CanonicalFit::Joint, SymmetryCodes::NONE),
            Err(GeometryError::TooFewPoints { .. })
        ));
    }
}
