//! The OPT-Pose model on Burn.
//!
//! This crate holds every module of the network (docs/design.md §4). Library code takes a `&Device`
//! and never names a backend.
//!
//! [`layers`] are the building blocks (VGGT's `Block` with q/k norm, LayerScale and 2-D RoPE,
//! LayerNorm, convolutions, dropout); [`vggt`] the backbone (DINOv2 patch embedding, the
//! aggregator, camera and DPT heads, [`vggt::Vggt`]); [`sonata`] the paper's point encoder;
//! [`object`] every module of the object branch; [`opt_pose`] the whole model, read top to bottom
//! in the paper's stages; [`checkpoint`] the import and export of reference state dicts. Parameter
//! names are the reference's (docs/architecture.md).

pub mod checkpoint;
pub mod layers;
pub mod object;
pub mod opt_pose;
pub mod sonata;
pub mod vggt;
