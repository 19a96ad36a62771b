//! The VGGT backbone (facebookresearch/vggt): DINOv2 patch embedding and the alternating
//! frame/global attention aggregator.

mod aggregator;
mod camera_head;
mod config;
mod dinov2;
mod dpt_head;
mod model;

pub use aggregator::{Aggregator, AggregatorConfig, IMAGENET_MEAN, IMAGENET_STD};
pub use camera_head::{CameraHead, CameraHeadConfig, POSE_ENCODING_DIM, activate_pose};
pub use config::{ModelConfigError, VggtConfig};
pub use dinov2::{DinoV2, DinoV2Config, PatchEmbed};
pub use dpt_head::{DptActivation, DptHead, DptHeadConfig, FusionBlock, ResidualConvUnit, Scratch};
pub use model::{TRACK_HEAD_PREFIX, Vggt, VggtOutput};

/// Key renames from the reference state dict to this crate's parameter paths, for
/// [`crate::checkpoint::load_safetensors`]: indices into PyTorch `Sequential`/`ModuleList`s that hold
/// parameter-free layers (`poseLN_modulation.1`, `resize_layers.3`, `output_conv2.2`) and
/// camel-case names (`resConfUnit1`).
pub const REFERENCE_RENAMES: &[(&str, &str)] = &[
    (r"poseLN_modulation\.1\.", "pose_ln_modulation."),
    (r"resize_layers\.0\.", "resize0."),
    (r"resize_layers\.1\.", "resize1."),
    (r"resize_layers\.3\.", "resize3."),
    (r"output_conv2\.0\.", "output_conv2_0."),
    (r"output_conv2\.2\.", "output_conv2_2."),
    (r"resConfUnit1\.", "res_conf_unit1."),
    (r"resConfUnit2\.", "res_conf_unit2."),
];
