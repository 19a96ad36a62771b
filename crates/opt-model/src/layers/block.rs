use super::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::{Attention, AttentionConfig, LayerScale, LayerScaleConfig, Mlp, MlpConfig, Rope2d};

/// Configuration of a [`Block`].
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Model width.
    pub dim: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width as a multiple of `dim` (VGGT: 4).
    #[config(default = 4.0)]
    pub mlp_ratio: f64,
    /// Per-head q/k LayerNorm (VGGT aggregator: true).
    #[config(default = false)]
    pub qk_norm: bool,
    /// LayerScale initial value; `None` for no LayerScale (VGGT aggregator: 0.01).
    pub init_values: Option<f64>,
    /// Epsilon of every LayerNorm in the block (PyTorch default 1e-5; DINOv2 uses 1e-6).
    #[config(default = 1e-5)]
    pub norm_eps: f64,
}

/// Pre-norm transformer block (VGGT `layers/block.py`):
/// `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`.
#[derive(Module, Debug)]
pub struct Block {
    /// LayerNorm before attention.
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// LayerScale of the attention branch.
    pub ls1: Option<LayerScale>,
    /// LayerNorm before the MLP.
    pub norm2: LayerNorm,
    /// Feed-forward network.
    pub mlp: Mlp,
    /// LayerScale of the MLP branch.
    pub ls2: Option<LayerScale>,
}

impl BlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> Block {
        let ls = || {
            self.init_values.map(|v| {
                LayerScaleConfig::new(self.dim)
                    .with_init_value(v)
                    .init(device)
            })
        };
        Block {
            norm1: LayerNormConfig::new(self.dim)
                .with_epsilon(self.norm_eps)
                .init(device),
            attn: AttentionConfig::new(self.dim, self.num_heads)
                .with_qk_norm(self.qk_norm)
                .with_norm_eps(self.norm_eps)
                .init(device),
            ls1: ls(),
            norm2: LayerNormConfig::new(self.dim)
                .with_epsilon(self.norm_eps)
                .init(device),
            mlp: MlpConfig::new(self.dim, (self.dim as f64 * self.mlp_ratio) as usize).init(device),
            ls2: ls(),
        }
    }
}

impl Block {
    /// The MLP half of the block: `x + ls2(mlp(norm2(x)))`, `[B, N, dim] → [B, N, dim]`.
    pub fn feed_forward(&self, x: Tensor<3>) -> Tensor<3> {
        let y = self.mlp.forward(self.norm2.forward(x.clone()));
        x + match &self.ls2 {
            Some(ls) => ls.forward(y),
            None => y,
        }
    }

    /// Adds an attention output to the residual stream: `x + ls1(attn_out)`.
    pub fn add_attention(&self, x: Tensor<3>, attn_out: Tensor<3>) -> Tensor<3> {
        x + match &self.ls1 {
            Some(ls) => ls.forward(attn_out),
            None => attn_out,
        }
    }

    /// The whole block without positional rotation: `[B, N, dim] → [B, N, dim]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_with_rope(x, None)
    }

    /// The whole block, with queries and keys rotated by `rope` after their q/k norms (VGGT's
    /// frame and global blocks): `[B, N, dim] → [B, N, dim]`.
    pub fn forward_with_rope(&self, x: Tensor<3>, rope: Option<&Rope2d>) -> Tensor<3> {
        let attn_out = self
            .attn
            .forward_with_rope(self.norm1.forward(x.clone()), rope);
        self.feed_forward(self.add_attention(x, attn_out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn zero_layer_scale_is_the_identity() {
        let device = Device::flex();
        let block = BlockConfig::new(16, 4)
            .with_qk_norm(true)
            .with_init_values(Some(0.0))
            .init(&device);
        let x = Tensor::<3>::random([1, 7, 16], Distribution::Normal(0.0, 1.0), &device);
        let d = (block.forward(x.clone()) - x)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert_eq!(d, 0.0);
    }

    #[test]
    fn trains_under_autodiff() {
        let device = Device::flex().autodiff();
        let block = BlockConfig::new(16, 4)
            .with_init_values(Some(0.01))
            .init(&device);
        let x = Tensor::<3>::random([2, 5, 16], Distribution::Normal(0.0, 1.0), &device);
        let loss = block.forward(x).square().mean();
        let grads = loss.backward();
        let g = block
            .mlp
            .fc1
            .weight
            .grad(&grads)
            .expect("fc1 has a gradient");
        assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
    }
}
