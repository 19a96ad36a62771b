use super::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use opt_kernels::self_attention::HeadNorm;

use super::{Rope2d, linear};

/// Configuration of an [`Attention`].
#[derive(Config, Debug)]
pub struct AttentionConfig {
    /// Model width.
    pub dim: usize,
    /// Number of heads; must divide `dim`.
    pub num_heads: usize,
    /// Bias of the fused q/k/v projection (VGGT: true).
    #[config(default = true)]
    pub qkv_bias: bool,
    /// Bias of the output projection (VGGT: true).
    #[config(default = true)]
    pub proj_bias: bool,
    /// Per-head LayerNorm of queries and keys (VGGT aggregator: true; camera trunk: false).
    #[config(default = false)]
    pub qk_norm: bool,
    /// Epsilon of the q/k LayerNorms (PyTorch's `nn.LayerNorm` default).
    #[config(default = 1e-5)]
    pub norm_eps: f64,
}

/// Multi-head self-attention with a fused `qkv` projection and optional per-head q/k
/// LayerNorm, as VGGT's `layers/attention.py` (parameters `qkv`, `q_norm`, `k_norm`, `proj`).
#[derive(Module, Debug)]
pub struct Attention {
    /// `dim → 3·dim`, output rows ordered q, k, v, each split into contiguous heads.
    pub qkv: Linear,
    /// LayerNorm over the head dimension of the queries.
    pub q_norm: Option<LayerNorm>,
    /// LayerNorm over the head dimension of the keys.
    pub k_norm: Option<LayerNorm>,
    /// `dim → dim`.
    pub proj: Linear,
    num_heads: usize,
}

impl AttentionConfig {
    /// Builds the module.
    ///
    /// # Panics
    /// If `num_heads` does not divide `dim`.
    pub fn init(&self, device: &Device) -> Attention {
        assert!(
            self.num_heads > 0 && self.dim.is_multiple_of(self.num_heads),
            "attention width {} is not divisible by {} heads",
            self.dim,
            self.num_heads
        );
        let head_dim = self.dim / self.num_heads;
        let norm = || {
            self.qk_norm.then(|| {
                LayerNormConfig::new(head_dim)
                    .with_epsilon(self.norm_eps)
                    .init(device)
            })
        };
        Attention {
            qkv: LinearConfig::new(self.dim, 3 * self.dim)
                .with_bias(self.qkv_bias)
                .init(device),
            q_norm: norm(),
            k_norm: norm(),
            proj: LinearConfig::new(self.dim, self.dim)
                .with_bias(self.proj_bias)
                .init(device),
            num_heads: self.num_heads,
        }
    }
}

impl Attention {
    /// Queries, keys and values `[B, heads, N, head_dim]` of tokens `[B, N, dim]`, after the
    /// q/k norms — the point where a positional rotation (VGGT's 2D RoPE) applies.
    pub fn qkv_heads(&self, x: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        self.split_heads(linear(&self.qkv, x))
    }

    /// [`Self::qkv_heads`] of the `qkv` projection's output `[B, N, 3·dim]`.
    fn split_heads(&self, qkv: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, n, three_dim] = qkv.dims();
        let (h, dim) = (self.num_heads, three_dim / 3);
        let qkv = qkv.reshape([b, n, 3, h, dim / h]).permute([2, 0, 3, 1, 4]);
        let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([b, h, n, dim / h]);
        let (mut q, mut k, v) = (part(0), part(1), part(2));
        if let Some(norm) = &self.q_norm {
            q = norm.forward(q);
        }
        if let Some(norm) = &self.k_norm {
            k = norm.forward(k);
        }
        (q, k, v)
    }

    /// The whole self-attention with queries and keys rotated by `rope` after their norms:
    /// `[B, N, dim] → [B, N, dim]`. On flex the part from `qkv` to the merged heads is one fused
    /// op (`opt_kernels::self_attention`); elsewhere the same computation from Burn ops.
    pub fn forward_with_rope(&self, x: Tensor<3>, rope: Option<&Rope2d>) -> Tensor<3> {
        let head_norm = |n: &Option<LayerNorm>| {
            n.as_ref().map(|n| HeadNorm {
                gamma: n.gamma.val(),
                beta: n
                    .beta
                    .as_ref()
                    .map(|b| b.val())
                    .unwrap_or_else(|| n.gamma.val().zeros_like()),
                epsilon: n.epsilon(),
            })
        };
        let heads = opt_kernels::self_attention::self_attention(
            linear(&self.qkv, x),
            self.num_heads,
            head_norm(&self.q_norm),
            head_norm(&self.k_norm),
            rope.map(Rope2d::tables),
            |qkv| {
                let (mut q, mut k, v) = self.split_heads(qkv);
                if let Some(rope) = rope {
                    q = rope.apply(q);
                    k = rope.apply(k);
                }
                let [b, h, n, hd] = q.dims();
                opt_kernels::attention(q, k, v)
                    .swap_dims(1, 2)
                    .reshape([b, n, h * hd])
            },
        );
        linear(&self.proj, heads)
    }

    /// Number of heads.
    pub fn num_heads(&self) -> usize {
        self.num_heads
    }

    /// Self-attention over tokens: `[B, N, dim] → [B, N, dim]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_with_rope(x, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, activation::softmax};

    #[test]
    fn matches_an_explicit_softmax_attention() {
        let device = Device::flex();
        let attn = AttentionConfig::new(8, 2).with_qk_norm(true).init(&device);
        let x = Tensor::<3>::random([2, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        let (q, k, v) = attn.qkv_heads(x.clone());
        let scores = q.matmul(k.swap_dims(2, 3)) / 2.0; // sqrt(head_dim = 4)
        let explicit = softmax(scores, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([2, 5, 8]);
        let explicit = attn.proj.forward(explicit);
        let fused = attn.forward(x);
        let d = (fused - explicit).abs().max().into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
    }
}
