//! Serialized attention (`SerializedAttention`, the path without flash attention): the voxels
//! sorted along one space-filling curve, cut into windows of K, full softmax attention inside
//! each window, read back in voxel order. No mask, no relative position.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::layers::linear;

/// The windows of one serialization row on the device: the voxel read at every padded position
/// (`serialized_order[row][pad]`) and the padded position every voxel's output comes from
/// (`unpad[serialized_inverse[row]]`), see [`super::StageLayout::attention_indices`].
#[derive(Debug, Clone)]
pub struct AttentionWindows {
    gather: Tensor<1, Int>,
    scatter: Tensor<1, Int>,
    patch_size: usize,
}

impl AttentionWindows {
    /// From host indices; `gather.len()` must be a multiple of `patch_size`.
    pub fn new(gather: &[usize], scatter: &[usize], patch_size: usize, device: &Device) -> Self {
        assert!(
            patch_size > 0 && gather.len().is_multiple_of(patch_size),
            "{} padded positions do not make windows of {patch_size}",
            gather.len()
        );
        let int = |v: &[usize]| {
            Tensor::from_data(
                TensorData::new(v.iter().map(|&i| i as i64).collect::<Vec<_>>(), [v.len()]),
                device,
            )
        };
        Self {
            gather: int(gather),
            scatter: int(scatter),
            patch_size,
        }
    }
}

/// Configuration of a [`SerializedAttention`].
#[derive(Config, Debug)]
pub struct SerializedAttentionConfig {
    /// Channels C.
    pub channels: usize,
    /// Heads H (C divisible by H).
    pub num_heads: usize,
    /// Whether `qkv` has a bias (Sonata: yes).
    #[config(default = true)]
    pub qkv_bias: bool,
}

/// Multi-head attention within serialized windows; `qkv` columns are laid out `[3][H][C/H]`,
/// the scale is `(C/H)^-½`.
#[derive(Module, Debug)]
pub struct SerializedAttention {
    /// `C → 3C`.
    pub qkv: Linear,
    /// `C → C`.
    pub proj: Linear,
    num_heads: usize,
}

impl SerializedAttentionConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> SerializedAttention {
        assert!(
            self.num_heads > 0 && self.channels.is_multiple_of(self.num_heads),
            "{} channels do not split into {} heads",
            self.channels,
            self.num_heads
        );
        SerializedAttention {
            qkv: LinearConfig::new(self.channels, 3 * self.channels)
                .with_bias(self.qkv_bias)
                .init(device),
            proj: LinearConfig::new(self.channels, self.channels).init(device),
            num_heads: self.num_heads,
        }
    }
}

impl SerializedAttention {
    /// Features `[N, C]` in voxel order → `[N, C]`.
    pub fn forward(&self, x: Tensor<2>, windows: &AttentionWindows) -> Tensor<2> {
        let [_, c] = x.dims();
        let k = windows.patch_size;
        let padded = windows.gather.dims()[0];
        let qkv = linear(&self.qkv, x)
            .select(0, windows.gather.clone())
            .reshape([padded / k, k, 3 * c]);
        let h = self.num_heads;
        let heads = opt_kernels::self_attention::self_attention(qkv, h, None, None, None, |qkv| {
            let [p, k, _] = qkv.dims();
            let qkv = qkv.reshape([p, k, 3, h, c / h]).permute([2, 0, 3, 1, 4]);
            let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([p, h, k, c / h]);
            opt_kernels::attention(part(0), part(1), part(2))
                .swap_dims(1, 2)
                .reshape([p, k, c])
        });
        linear(
            &self.proj,
            heads
                .reshape([padded, c])
                .select(0, windows.scatter.clone()),
        )
    }
}
