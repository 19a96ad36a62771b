//! Geometry core of OPT-Pose: rotations, SE(3)/Sim(3)/SA(3) transforms, weighted Umeyama (with
//! RANSAC), the paper's two-step relative pose, pinhole cameras, VGGT's pose encoding,
//! back-projection and normals.
//!
//! Host-side solvers use nalgebra in `f64`; what the model differentiates is in [`batched`], on
//! Burn tensors of any device. Conventions (units, frames, quaternion order, the 6D
//! representation) are those of `docs/conventions.md` and are defined here once.

pub mod batched;
pub mod camera;
pub mod canonical;
pub mod error;
pub mod relative;
pub mod resample;
pub mod rotation;
pub mod sampling;
pub mod symmetry;
pub mod transform;
pub mod umeyama;

pub use camera::{
    ImageSize, Intrinsics, PointMap, PoseEncoding, back_project_depth, decode_pose, encode_pose,
    normals_from_point_map,
};
pub use canonical::{
    CanonicalFit, CanonicalRelative, CanonicalView, canonical_relative_pose, relative_between,
};
pub use error::{GeometryError, Result};
pub use relative::{
    RelativePose, RelativeRansac, ViewCorrespondences, reference_ransac_umeyama,
    two_step_relative_pose, two_step_relative_pose_ransac,
};
pub use rotation::{ROTATION_TOLERANCE, geodesic_angle, rotation_defect, rotation_from_6d};
pub use symmetry::{AxisSymmetry, SymmetryCodes};
pub use transform::{Sa3, Se3, Sim3};
pub use umeyama::{
    RansacConfig, RansacFit, ransac_umeyama, umeyama_batched, umeyama_se3, umeyama_sim3,
};
