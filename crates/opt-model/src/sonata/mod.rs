//! Sonata (facebookresearch/sonata): the Point Transformer V3 encoder that OPT-Pose uses as its
//! geometric point encoder, as OPT-Pose runs it — the per-frame transform, all frames collated
//! into one batch, the encoder (`enc_mode`, no flash attention), and the feature up-cast to the
//! input points. Parameter names follow `sonata.model.PointTransformerV3`; in an OPT-Pose state
//! dict they sit under [`OPT_POSE_PREFIX`].
//!
//! Reading order: [`grid_sample`] (transform) → [`serialization`] (z-order / Hilbert codes) →
//! [`structure`] (a stage's voxels, windows, neighbours, pooling clusters) → the modules
//! ([`Embedding`], [`SubMConv3d`], [`SerializedAttention`], [`Block`], [`GridPooling`]) →
//! [`Sonata`] (the whole encoder).

mod attention;
mod block;
mod embedding;
pub mod grid_sample;
mod model;
mod pooling;
pub mod serialization;
mod sparse_conv;
pub mod structure;

use thiserror::Error;

pub use attention::{AttentionWindows, SerializedAttention, SerializedAttentionConfig};
pub use block::{Block, BlockConfig, BlockTrace, Cpe};
pub use embedding::{Embedding, EmbeddingConfig, Stem};
pub use grid_sample::{FrameCloud, GRID_SIZE, GridSampled, INPUT_CHANNELS, VoxelPick, fnv_hash};
pub use model::{
    EncoderStage, OrderShuffle, PointLookup, Sonata, SonataChoices, SonataConfig, SonataOutput,
    StageOutput, sonata_renames, sonata_renames_to_reference, to_reference_key,
};
pub use pooling::{GridPooling, GridPoolingConfig};
pub use serialization::{Serialization, SerializationOrder};
pub use sparse_conv::{NeighbourTable, SubMConv3d, SubMConv3dConfig};
pub use structure::StageLayout;

/// Where Sonata's keys live in an OPT-Pose state dict.
pub const OPT_POSE_PREFIX: &str = "sonata_backbone.model.";

/// Input the encoder cannot take.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SonataError {
    #[error("Sonata input: frame {frame} has no point")]
    EmptyFrame { frame: usize },
    #[error(
        "Sonata input: frame {frame} has {coord} coordinates but {color} colours and {normal} normals"
    )]
    FrameLengths {
        frame: usize,
        coord: usize,
        color: usize,
        normal: usize,
    },
    #[error("Sonata input: frame {frame}, point {point} has a non-finite coordinate")]
    NonFinite { frame: usize, point: usize },
    #[error(
        "Sonata input: frame {frame}, point {point} lies 2^16 or more voxels of {grid_size} m from the frame's corner (the serialization's limit)"
    )]
    TooLarge {
        frame: usize,
        point: usize,
        grid_size: f64,
    },
    #[error("Sonata grid size {0} must be positive and finite")]
    GridSize(f64),
    #[error("Sonata voxel picks: {given} given, {needed_at_least} voxels need one")]
    PickCount {
        given: usize,
        needed_at_least: usize,
    },
    #[error("Sonata voxel pick: frame {frame}, voxel {voxel}: point {pick} is not in that voxel")]
    BadPick {
        frame: usize,
        voxel: usize,
        pick: usize,
    },
    #[error(
        "Sonata serialization: depth {depth} with {frames} frames does not fit a 63-bit code (depth ≤ 16)"
    )]
    Depth { depth: u32, frames: usize },
    #[error("Sonata serialization: {perm:?} is not a permutation of {orders} orders")]
    Permutation { perm: Vec<usize>, orders: usize },
    #[error("Sonata order permutations: {given} given for {stages} stages")]
    PermutationCount { given: usize, stages: usize },
    #[error("Sonata stage: frame indices must be non-decreasing")]
    UnsortedBatch,
    #[error("Sonata stage has no voxel")]
    EmptyStage,
}
