//! Transformer building blocks shared by the aggregator and the heads (VGGT `layers/`).

mod attention;
mod block;
mod conv;
mod dropout;
mod gather;
mod interpolate;
mod layer_norm;
mod layer_scale;
mod linear;
mod mlp;
mod rope;

pub use attention::{Attention, AttentionConfig};
pub use block::{Block, BlockConfig};
pub use conv::{conv1d, conv2d};
pub use dropout::dropout;
pub use gather::gather_rows;
pub use interpolate::resize_bicubic_aa;
pub use layer_norm::{LayerNorm, LayerNormConfig};
pub use layer_scale::{LayerScale, LayerScaleConfig};
pub use linear::{batched_linear, linear};
pub use mlp::{Mlp, MlpConfig};
pub use rope::{Rope2d, grid_positions};
