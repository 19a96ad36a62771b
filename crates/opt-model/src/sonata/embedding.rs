//! Sonata's input embedding (`Embedding`): Linear(9 → C₀) → LayerNorm → exact GELU per voxel.
//! The mask token of Sonata's self-supervised pretraining is kept as a parameter (the
//! checkpoints carry it) but OPT-Pose never masks.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::layers::{LayerNorm, LayerNormConfig, linear};

/// Reference `embedding.stem`: `linear`, `norm` (the GELU has no parameters).
#[derive(Module, Debug)]
pub struct Stem {
    pub linear: Linear,
    pub norm: LayerNorm,
}

/// Configuration of an [`Embedding`].
#[derive(Config, Debug)]
pub struct EmbeddingConfig {
    /// Input channels (9: coord, colour, normal).
    pub in_channels: usize,
    /// Output channels C₀.
    pub embed_channels: usize,
    /// Whether the module holds Sonata's `mask_token` `[1, C₀]`.
    #[config(default = true)]
    pub mask_token: bool,
}

/// The embedding.
#[derive(Module, Debug)]
pub struct Embedding {
    pub stem: Stem,
    /// `[1, C₀]`, unused in the forward (no masking).
    pub mask_token: Option<Param<Tensor<2>>>,
}

impl EmbeddingConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> Embedding {
        Embedding {
            stem: Stem {
                linear: LinearConfig::new(self.in_channels, self.embed_channels).init(device),
                norm: LayerNormConfig::new(self.embed_channels).init(device),
            },
            mask_token: self
                .mask_token
                .then(|| Param::from_tensor(Tensor::zeros([1, self.embed_channels], device))),
        }
    }
}

impl Embedding {
    /// Voxel features `[N, in]` → `[N, C₀]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        opt_kernels::gelu(self.stem.norm.forward(linear(&self.stem.linear, x)))
    }
}
