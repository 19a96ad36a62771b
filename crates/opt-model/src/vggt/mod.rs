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

/// Reference key fragments and the parameter paths of this crate that differ from them:
/// indices into PyTorch `Sequential`/`ModuleList`s that hold parameter-free layers
/// (`poseLN_modulation.1`, `resize_layers.3`, `output_conv2.2`) and camel-case names
/// (`resConfUnit1`). Each pair is `(reference, crate)`; both directions derive from this table.
pub const REFERENCE_KEY_NAMES: &[(&str, &str)] = &[
    ("poseLN_modulation.1.", "pose_ln_modulation."),
    ("resize_layers.0.", "resize0."),
    ("resize_layers.1.", "resize1."),
    ("resize_layers.3.", "resize3."),
    ("output_conv2.0.", "output_conv2_0."),
    ("output_conv2.2.", "output_conv2_2."),
    ("resConfUnit1.", "res_conf_unit1."),
    ("resConfUnit2.", "res_conf_unit2."),
];

/// The `(regex, replacement)` renames that turn reference keys into this crate's paths, for
/// [`crate::checkpoint::import_checkpoint`].
pub fn reference_renames() -> Vec<(String, String)> {
    REFERENCE_KEY_NAMES
        .iter()
        .map(|(r, c)| (regex_escape(r), (*c).to_string()))
        .collect()
}

/// The `(regex, replacement)` renames that turn this crate's paths into reference keys, for
/// [`crate::checkpoint::export_reference`].
pub fn renames_to_reference() -> Vec<(String, String)> {
    REFERENCE_KEY_NAMES
        .iter()
        .map(|(r, c)| (regex_escape(c), (*r).to_string()))
        .collect()
}

fn regex_escape(s: &str) -> String {
    s.chars()
        .flat_map(|ch| {
            if ".+*?()|[]{}^$\\".contains(ch) {
                vec!['\\', ch]
            } else {
                vec![ch]
            }
        })
        .collect()
}
