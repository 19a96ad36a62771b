//! The evaluation protocols of docs/evaluation.md, exactly as the reference code computes them,
//! and the inference paths.
//!
//! [`average_precision`] (the VOC all-point AP of the NOCS evaluation),
//! [`pose_error`] (NOCS rotation/translation errors and degree–centimetre accuracies, used by
//! training validation), [`class_accuracy`] (those per class, as a short table), [`nocs`] (the NOCS / REAL275 / CAMERA25 mAP protocol and its HouseCat6D
//! variant, legacy and corrected IoU), [`omni6dpose`] (cutoop's calibrated rotation, exact
//! oriented-box IoU, AUC/VUS), [`bop`] (MSSD, MSPD, VSD, AR, ADD(-S)), [`relative`] (Oryon's
//! anchor/query pair protocol) and [`results`] (result files of other methods).

pub mod average_precision;
pub mod bop;
pub mod class_accuracy;
pub mod error;
pub mod nocs;
pub mod omni6dpose;
pub mod pose_error;
pub mod relative;
pub mod results;

pub use average_precision::{ApError, voc_average_precision};
pub use class_accuracy::ClassPoseAccuracy;
pub use pose_error::{
    DEGREE_CM_THRESHOLDS, PoseAccuracy, median, rotation_error_deg, translation_error_cm,
};
