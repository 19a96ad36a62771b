//! The training losses of OPT-Pose (DESIGN.md §5) as functions of Burn tensors, device-agnostic
//! and differentiable, each matching the reference `training/loss.py` including its quirks.
//!
//! Present so far: [`absolute_scale`] (the RGB-D metric translation/size loss), [`camera`]
//! (VGGT's camera loss), [`infonce`] (supervised InfoNCE), [`reconstruction`]
//! (Chamfer + offset norm), [`keypoint`] (diversity + coverage) and
//! [`normalize`] (VGGT's ground-truth normalisation) and the shared [`sanitize`] guard. The remaining terms are added by the losses issue.

pub mod absolute_scale;
pub mod camera;
pub mod infonce;
pub mod keypoint;
pub mod nocs;
pub mod normalize;
pub mod pose;
pub mod reconstruction;
pub mod regression;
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
pub use pose::{
    PoseLoss, PoseLossConfig, RotationDistance, codes_per_row, pose_loss,
    symmetric_rotation_distances, symmetry_aware_rotation_loss,
};
pub use reconstruction::{
    ReconstructionLoss, ReconstructionLossConfig, chamfer_distance, reconstruction_loss,
};
pub use regression::{
    GradientLoss, RegressionLoss, RegressionLossConfig, depth_loss, filter_by_quantile, point_loss,
    quantile_nearest, regression_loss,
};
pub use sanitize::check_and_fix_inf_nan;
