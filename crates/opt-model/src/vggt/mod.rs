//! The VGGT backbone (facebookresearch/vggt): DINOv2 patch embedding and the alternating
//! frame/global attention aggregator.

mod aggregator;
mod dinov2;

pub use aggregator::{Aggregator, AggregatorConfig, IMAGENET_MEAN, IMAGENET_STD};
pub use dinov2::{DinoV2, DinoV2Config, PatchEmbed};
