//! The VGGT backbone (facebookresearch/vggt): DINOv2 patch embedding and the alternating
//! frame/global attention aggregator.

mod aggregator;
mod camera_head;
mod dinov2;

pub use aggregator::{Aggregator, AggregatorConfig, IMAGENET_MEAN, IMAGENET_STD};
pub use camera_head::{CameraHead, CameraHeadConfig, POSE_ENCODING_DIM, activate_pose};
pub use dinov2::{DinoV2, DinoV2Config, PatchEmbed};

/// Key renames from the reference state dict to this crate's parameter paths, for
/// [`crate::checkpoint::load_safetensors`]: module names Rust cannot spell (`poseLN_modulation.1`,
/// the linear at index 1 of a `Sequential`).
pub const REFERENCE_RENAMES: &[(&str, &str)] =
    &[(r"poseLN_modulation\.1\.", "pose_ln_modulation.")];
