//! The relative pose of the object from frame 0 to every other frame of a sample, by every
//! route the model offers (docs/evaluation.md, "Routes"): the paper's point maps aligned to the
//! sensor depth, the canonical frame (keypoint NOCS against the sensor points, one joint fit or
//! two composed ones), the pose head's absolute poses composed, and `auto`, which picks per
//! pair. `opt eval --relative` scores them all; `opt infer` reports them.

use std::str::FromStr;

use burn::tensor::Tensor;
use opt_geometry::{CanonicalFit, RelativeRansac, Se3, SymmetryCodes, relative_between};
use opt_model::opt_pose::{OptPoseOutput, PointSource};

use crate::validation::predicted_sa3;

/// How a relative pose is made from the model's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum RelativeRoute {
    /// The paper's: the point maps aligned to the sensor depth by the two-step Umeyama, with
    /// the reference's RANSAC.
    PointMap,
    /// Through the canonical frame: both views' keypoint NOCS against their sensor points, one
    /// fit with a shared scale.
    Canonical,
    /// The canonical route as the composition of the two views' own fits.
    CanonicalComposed,
    /// The pose head's absolute poses of the two views, composed.
    PoseHead,
    /// Per pair: the canonical route where its fit explains the views (RMS residual at most
    /// [`AUTO_MAX_RESIDUAL`] of the fitted scale), the pose head's otherwise.
    Auto,
}

impl RelativeRoute {
    /// Every route.
    pub const ALL: [RelativeRoute; 5] = [
        RelativeRoute::PointMap,
        RelativeRoute::Canonical,
        RelativeRoute::CanonicalComposed,
        RelativeRoute::PoseHead,
        RelativeRoute::Auto,
    ];

    /// The name the command line and the JSON use.
    pub fn name(self) -> &'static str {
        match self {
            RelativeRoute::PointMap => "point_map",
            RelativeRoute::Canonical => "canonical",
            RelativeRoute::CanonicalComposed => "canonical_composed",
            RelativeRoute::PoseHead => "pose_head",
            RelativeRoute::Auto => "auto",
        }
    }
}

impl FromStr for RelativeRoute {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        RelativeRoute::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = RelativeRoute::ALL.iter().map(|r| r.name()).collect();
                format!("unknown route '{s}' (one of: {})", names.join(", "))
            })
    }
}

/// `auto` takes the canonical route when its fit's RMS residual is at most this fraction of
/// the object's fitted scale (its NOCS diagonal, metres). Chosen on the quickstart's model
/// (docs/training.md, "The quickstart"): 0.02–0.15 trade the pose head's better symmetric
/// objects against the canonical route's better asymmetric ones; 0.08 keeps most of both.
pub const AUTO_MAX_RESIDUAL: f64 = 0.08;

/// One frame pair's relative pose by each route (`None` where the route's fit failed).
pub type RoutePoses = Vec<(RelativeRoute, Option<Se3>)>;

/// The sensor data of a batch the depth-based routes need.
#[derive(Debug, Clone)]
pub struct SensorViews<'a> {
    /// Sensor depth `[B, S, H, W]` (metres, 0 = none).
    pub depth: Tensor<4>,
    /// The crops' intrinsics `[B, S, 3, 3]`.
    pub intrinsics: Tensor<4>,
    /// Object masks `[B, S, H, W]`.
    pub masks: Tensor<4>,
    /// The object's symmetry, one per sample (`SymmetryCodes::NONE` for an unknown object).
    pub symmetry: &'a [SymmetryCodes],
}

/// The relative pose frame 0 → s of every sample by every route, `[B][S − 1]`. Without `sensor` (RGB only) only
/// the pose head's route is available (and `auto` is it).
pub fn relative_poses_by_route(
    out: &OptPoseOutput,
    sensor: Option<&SensorViews<'_>>,
    point_source: PointSource,
) -> Vec<Vec<RoutePoses>> {
    let [b, s, _, _] = out.object.pose.rotation.dims();
    let heads = predicted_sa3(out, point_source);
    let se3 = |p: &opt_geometry::Sa3| Se3::new(p.rotation, p.translation);
    let symmetry = |i: usize| {
        sensor
            .and_then(|v| v.symmetry.get(i).copied())
            .unwrap_or(SymmetryCodes::NONE)
    };
    let fits = sensor.map(|v| {
        let point_map = out.relative_poses_rgbd(
            v.depth.clone(),
            v.intrinsics.clone(),
            v.masks.clone(),
            &RelativeRansac::default(),
        );
        let canonical = |fit| {
            out.relative_poses_canonical(v.depth.clone(), v.intrinsics.clone(), v.symmetry, fit)
        };
        (
            point_map,
            canonical(CanonicalFit::Joint),
            canonical(CanonicalFit::Composed),
        )
    });
    (0..b)
        .map(|i| {
            (1..s)
                .map(|f| {
                    let head =
                        relative_between(&se3(&heads[i * s]), &se3(&heads[i * s + f]), symmetry(i));
                    let Some((point_map, joint, composed)) = &fits else {
                        return vec![
                            (RelativeRoute::PoseHead, Some(head)),
                            (RelativeRoute::Auto, Some(head)),
                        ];
                    };
                    let joint = joint[i][f - 1].as_ref().ok();
                    let auto = match joint {
                        Some(j) if j.residual <= AUTO_MAX_RESIDUAL * j.anchor.scale => j.relative,
                        _ => head,
                    };
                    vec![
                        (
                            RelativeRoute::PointMap,
                            point_map[i][f - 1].as_ref().ok().map(|r| r.relative),
                        ),
                        (RelativeRoute::Canonical, joint.map(|j| j.relative)),
                        (
                            RelativeRoute::CanonicalComposed,
                            composed[i][f - 1].as_ref().ok().map(|c| c.relative),
                        ),
                        (RelativeRoute::PoseHead, Some(head)),
                        (RelativeRoute::Auto, Some(auto)),
                    ]
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn route_names_round_trip() {
        for route in RelativeRoute::ALL {
            assert_eq!(route.name().parse::<RelativeRoute>(), Ok(route));
        }
        let e = "best".parse::<RelativeRoute>().unwrap_err();
        assert!(e.contains("point_map, canonical"), "{e}");
    }
}
