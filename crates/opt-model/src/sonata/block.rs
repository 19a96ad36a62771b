//! One Point Transformer V3 block as Sonata configures it (pre-norm, no layer scale; drop-path
//! is the identity outside training and not used here): conditional positional encoding
//! (submanifold conv → Linear → LayerNorm) added to the input, then serialized attention and
//! the MLP, each on a LayerNorm of the running features and added back.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::attention::{AttentionWindows, SerializedAttention, SerializedAttentionConfig};
use super::sparse_conv::{NeighbourTable, SubMConv3d, SubMConv3dConfig};
use crate::layers::{LayerNorm, LayerNormConfig, Mlp, MlpConfig, linear};

/// The conditional positional encoding (`cpe`: reference `cpe.0`, `cpe.1`, `cpe.2`).
#[derive(Module, Debug)]
pub struct Cpe {
    /// `cpe.0`: submanifold 3×3×3 convolution C → C.
    pub conv: SubMConv3d,
    /// `cpe.1`: C → C.
    pub linear: Linear,
    /// `cpe.2`.
    pub norm: LayerNorm,
}

/// Configuration of a [`Block`].
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Channels C.
    pub channels: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width = `mlp_ratio · C`.
    #[config(default = 4.0)]
    pub mlp_ratio: f64,
    /// Whether the attention's `qkv` has a bias.
    #[config(default = true)]
    pub qkv_bias: bool,
}

/// A pre-norm PTv3 block.
#[derive(Module, Debug)]
pub struct Block {
    pub cpe: Cpe,
    /// `norm1.0`.
    pub norm1: LayerNorm,
    pub attn: SerializedAttention,
    /// `norm2.0`.
    pub norm2: LayerNorm,
    /// `mlp.0`: C → ratio·C → C, exact GELU.
    pub mlp: Mlp,
}

impl BlockConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> Block {
        let c = self.channels;
        let norm = || LayerNormConfig::new(c).init(device);
        Block {
            cpe: Cpe {
                conv: SubMConv3dConfig::new(c, c).init(device),
                linear: LinearConfig::new(c, c).init(device),
                norm: norm(),
            },
            norm1: norm(),
            attn: SerializedAttentionConfig::new(c, self.num_heads)
                .with_qkv_bias(self.qkv_bias)
                .init(device),
            norm2: norm(),
            mlp: MlpConfig::new(c, (c as f64 * self.mlp_ratio) as usize).init(device),
        }
    }
}

/// Every intermediate of one block `[N, C]` (what the reference fixture records).
#[derive(Debug, Clone)]
pub struct BlockTrace {
    pub input: Tensor<2>,
    /// The CPE branch.
    pub cpe_out: Tensor<2>,
    /// `input + cpe_out`.
    pub after_cpe: Tensor<2>,
    /// The attention branch (after `proj`).
    pub attn_out: Tensor<2>,
    /// `after_cpe + attn_out`.
    pub after_attn: Tensor<2>,
    /// The MLP branch.
    pub mlp_out: Tensor<2>,
    /// `after_attn + mlp_out`.
    pub out: Tensor<2>,
}

impl Block {
    /// Features `[N, C]` → every intermediate; `neighbours` is the stage's neighbour table,
    /// `windows` the serialization row this block attends along.
    pub fn forward_traced(
        &self,
        x: Tensor<2>,
        neighbours: &NeighbourTable,
        windows: &AttentionWindows,
    ) -> BlockTrace {
        let cpe_out = self.cpe.norm.forward(linear(
            &self.cpe.linear,
            self.cpe.conv.forward(x.clone(), neighbours),
        ));
        let after_cpe = x.clone() + cpe_out.clone();
        let attn_out = self
            .attn
            .forward(self.norm1.forward(after_cpe.clone()), windows);
        let after_attn = after_cpe.clone() + attn_out.clone();
        let mlp_out = self.mlp.forward(self.norm2.forward(after_attn.clone()));
        let out = after_attn.clone() + mlp_out.clone();
        BlockTrace {
            input: x,
            cpe_out,
            after_cpe,
            attn_out,
            after_attn,
            mlp_out,
            out,
        }
    }

    /// Features `[N, C]` → `[N, C]`.
    pub fn forward(
        &self,
        x: Tensor<2>,
        neighbours: &NeighbourTable,
        windows: &AttentionWindows,
    ) -> Tensor<2> {
        self.forward_traced(x, neighbours, windows).out
    }
}
