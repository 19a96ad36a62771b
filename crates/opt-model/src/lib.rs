//! The OPT-Pose model on Burn.
//!
//! This crate holds every module of the network (docs/design.md §4). Library code takes a `&Device`
//! and never names a backend.
//!
//! Present so far: [`layers`], the transformer building blocks of VGGT's aggregator and camera
//! head (`Block` = pre-norm attention with optional per-head q/k LayerNorm and LayerScale, plus
//! an MLP), with the reference PyTorch parameter names.

pub mod checkpoint;
pub mod layers;
pub mod object;
pub mod opt_pose;
pub mod sonata;
pub mod vggt;
