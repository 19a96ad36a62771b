//! The evaluation protocols of `shared/EVAL.md`, exactly as the reference code computes them,
//! and the inference paths.
//!
//! Present so far: [`average_precision`] (the VOC all-point AP of the NOCS evaluation) and
//! [`pose_error`] (NOCS rotation/translation errors and degree–centimetre accuracies, used by
//! training validation). The other protocols are added by the evaluation issue.

pub mod average_precision;
pub mod pose_error;

pub use average_precision::{ApError, voc_average_precision};
pub use pose_error::{
    DEGREE_CM_THRESHOLDS, PoseAccuracy, rotation_error_deg, translation_error_cm,
};
