//! PyTorch's `nn.MultiheadAttention` (batch-first, no dropout), with its parameter names: the
//! fused `in_proj_weight` `[3D, D]` / `in_proj_bias` `[3D]` (rows q, k, v; heads contiguous
//! `D/heads` slices) and `out_proj`.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Distribution, Tensor};

/// Configuration of a [`MultiheadAttention`].
#[derive(Config, Debug)]
pub struct MultiheadAttentionConfig {
    /// Model width `D` (queries, keys and values all have it, as every use in OPT-Pose does).
    pub dim: usize,
    /// Number of heads; must divide `dim`.
    pub num_heads: usize,
}

/// Multi-head attention with separate query, key and value inputs.
#[derive(Module, Debug)]
pub struct MultiheadAttention {
    /// `[3D, D]`: rows `0..D` project queries, `D..2D` keys, `2D..3D` values (PyTorch layout).
    pub in_proj_weight: Param<Tensor<2>>,
    /// `[3D]`.
    pub in_proj_bias: Param<Tensor<1>>,
    /// `D → D`.
    pub out_proj: Linear,
    num_heads: usize,
}

impl MultiheadAttentionConfig {
    /// Builds the module (Xavier-uniform input projection and zero biases, as PyTorch).
    ///
    /// # Panics
    /// If `num_heads` does not divide `dim`.
    pub fn init(&self, device: &Device) -> MultiheadAttention {
        assert!(
            self.num_heads > 0 && self.dim.is_multiple_of(self.num_heads),
            "attention width {} is not divisible by {} heads",
            self.dim,
            self.num_heads
        );
        let bound = (6.0 / (4.0 * self.dim as f64)).sqrt();
        MultiheadAttention {
            in_proj_weight: Param::from_tensor(Tensor::random(
                [3 * self.dim, self.dim],
                Distribution::Uniform(-bound, bound),
                device,
            )),
            in_proj_bias: Param::from_tensor(Tensor::zeros([3 * self.dim], device)),
            out_proj: LinearConfig::new(self.dim, self.dim).init(device),
            num_heads: self.num_heads,
        }
    }
}

impl MultiheadAttention {
    fn project(&self, x: Tensor<3>, part: usize) -> Tensor<4> {
        let [b, n, d] = x.dims();
        let h = self.num_heads;
        let w = self.in_proj_weight.val().narrow(0, part * d, d);
        let bias = self.in_proj_bias.val().narrow(0, part * d, d);
        let y = x.matmul(w.transpose().unsqueeze_dim::<3>(0).expand([b, d, d]))
            + bias.reshape([1, 1, d]).expand([b, n, d]);
        y.reshape([b, n, h, d / h]).swap_dims(1, 2)
    }

    /// `query` `[B, Lq, D]` attends to `key`/`value` `[B, Lk, D]`; `mask` `[Lq, Lk]` with `true`
    /// = may not attend (PyTorch's boolean `attn_mask`). Returns `[B, Lq, D]`.
    pub fn forward(
        &self,
        query: Tensor<3>,
        key: Tensor<3>,
        value: Tensor<3>,
        mask: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let [b, lq, d] = query.dims();
        let lk = key.dims()[1];
        let q = self.project(query, 0);
        let k = self.project(key, 1);
        let v = self.project(value, 2);
        let h = self.num_heads;
        let out = match mask {
            Some(m) => {
                let m = m.reshape([1, 1, lq, lk]).expand([b, h, lq, lk]);
                attention(q, k, v, Some(m), None, AttentionModuleOptions::default())
            }
            None => opt_kernels::attention(q, k, v),
        };
        self.out_proj
            .forward(out.swap_dims(1, 2).reshape([b, lq, d]))
    }

    /// Self-attention: `[B, L, D] → [B, L, D]`.
    pub fn self_attention(&self, x: Tensor<3>, mask: Option<Tensor<2, Bool>>) -> Tensor<3> {
        self.forward(x.clone(), x.clone(), x, mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::softmax;

    #[test]
    fn matches_explicit_attention_with_a_mask() {
        let device = Device::flex();
        let mha = MultiheadAttentionConfig::new(8, 2).init(&device);
        let q = Tensor::<3>::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let kv = Tensor::<3>::random([2, 4, 8], Distribution::Normal(0.0, 1.0), &device);
        let flags = [false, true, false, false].repeat(3);
        let ones: Vec<f32> = flags.iter().map(|f| if *f { 1.0 } else { 0.0 }).collect();
        let mask = Tensor::<2>::from_data(burn::tensor::TensorData::new(ones, [3, 4]), &device)
            .greater_elem(0.5);
        let got = mha.forward(q.clone(), kv.clone(), kv.clone(), Some(mask.clone()));
        let (qh, kh, vh) = (
            mha.project(q, 0),
            mha.project(kv.clone(), 1),
            mha.project(kv, 2),
        );
        let scores = qh.matmul(kh.swap_dims(2, 3)) / 2.0;
        let scores = scores.mask_fill(
            mask.reshape([1, 1, 3, 4]).expand([2, 2, 3, 4]),
            f32::NEG_INFINITY,
        );
        let explicit = softmax(scores, 3)
            .matmul(vh)
            .swap_dims(1, 2)
            .reshape([2, 3, 8]);
        let explicit = mha.out_proj.forward(explicit);
        let d = (got - explicit).abs().max().into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
    }
}
