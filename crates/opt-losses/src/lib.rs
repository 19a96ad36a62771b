//! The training losses of OPT-Pose (docs/design.md §5) as functions of Burn tensors, device-agnostic
//! and differentiable, each matching the reference `training/loss.py` including its quirks.
//!
//! Every term of docs/design.md §5: [`camera`], [`regression`] (depth and point maps), [`nocs`],
//! [`keypoint`], [`reconstruction`], [`pose`], [`infonce`], [`absolute_scale`],
//! [`relative_scale`], combined by [`objective`] under the reference's key names; plus
//! [`normalize`] (VGGT's ground-truth normalisation) and the shared [`sanitize`] guard. Formulas
//! and quirks: `docs/training.md`.

pub mod absolute_scale;
pub mod camera;
pub mod infonce;
pub mod keypoint;
pub mod nocs;
pub mod normalize;
pub mod objective;
pub mod pose;
pub mod reconstruction;
pub mod regression;
pub mod relative_scale;
pub mod sanitize;
mod util;

pub use absolute_scale::{
    AbsoluteScaleLoss, AbsoluteScaleLossConfig, RegressionKind, absolute_scale_loss,
};
pub use camera::{CameraLoss, CameraLossConfig, camera_loss, valid_camera_batches};
pub use infonce::{
    GatheredLatents, InfoNceBlockConfig, InfoNceConfig, InfoNceStats, InfoNceTerms, PositiveMode,
    anchors_with_positives, infonce_block, instance_variance_loss, positive_mask,
    supervised_infonce,
};
pub use keypoint::{DiversityKind, KeypointLoss, KeypointLossConfig, keypoint_losses};
pub use nocs::{
    NocsLoss, NocsLossConfig, analytical_nocs_ground_truth, heatmap_nocs_ground_truth, nocs_loss,
};
pub use normalize::{NormalizedGroundTruth, normalize_vggt_ground_truth};
pub use objective::{Objective, ObjectiveConfig};
pub use pose::{
    PoseLoss, PoseLossConfig, PoseTarget, RotationDistance, codes_per_row, pose_loss,
    symmetric_rotation_distances, symmetry_aware_rotation_loss,
};
pub use reconstruction::{
    ReconstructionLoss, ReconstructionLossConfig, chamfer_distance, reconstruction_loss,
};
pub use regression::{
    GradientLoss, RegressionLoss, RegressionLossConfig, depth_loss, filter_by_quantile, point_loss,
    quantile_nearest, regression_loss,
};
pub use relative_scale::{RelativeScaleLossConfig, relative_scale_loss};
pub use sanitize::check_and_fix_inf_nan;
