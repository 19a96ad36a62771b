//! Attention across the keypoints of all views of a sample (reference: `opt/models/vggt.py ::
//! CrossFrameAttention`): sinusoidal frame encodings times a learned scale, then PyTorch
//! `nn.TransformerEncoderLayer`s (post-LN, ReLU FFN of width 2D).

use crate::layers::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use opt_kernels::relu;

use super::mha::{MultiheadAttention, MultiheadAttentionConfig};

/// Configuration of a [`CrossFrameAttention`] (OPT: width 256, 4 heads, 1 layer).
#[derive(Config, Debug)]
pub struct CrossFrameAttentionConfig {
    /// Feature width D (even).
    pub dim: usize,
    /// Attention heads.
    #[config(default = 4)]
    pub num_heads: usize,
    /// Encoder layers.
    #[config(default = 1)]
    pub num_layers: usize,
}

/// One post-LN transformer encoder layer (`nn.TransformerEncoderLayer`, eval mode).
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Self-attention.
    pub self_attn: MultiheadAttention,
    /// `D → 2D`.
    pub linear1: Linear,
    /// `2D → D`.
    pub linear2: Linear,
    /// After the attention residual.
    pub norm1: LayerNorm,
    /// After the FFN residual.
    pub norm2: LayerNorm,
}

impl EncoderLayer {
    /// `[B, L, D] → [B, L, D]`; `mask` `[L, L]`, true = may not attend.
    pub fn forward(&self, x: Tensor<3>, mask: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let x = self
            .norm1
            .forward(x.clone() + self.self_attn.self_attention(x, mask));
        self.norm2
            .forward(x.clone() + self.linear2.forward(relu(self.linear1.forward(x))))
    }
}

/// Keypoint features of all S views attend to each other.
#[derive(Module, Debug)]
pub struct CrossFrameAttention {
    /// `[1]` learned scale of the frame encoding.
    pub embed_scale: Param<Tensor<1>>,
    /// Encoder layers.
    pub layers: Vec<EncoderLayer>,
}

impl CrossFrameAttentionConfig {
    /// Builds the module (`embed_scale` = 1).
    pub fn init(&self, device: &Device) -> CrossFrameAttention {
        let d = self.dim;
        CrossFrameAttention {
            embed_scale: Param::from_tensor(Tensor::ones([1], device)),
            layers: (0..self.num_layers)
                .map(|_| EncoderLayer {
                    self_attn: MultiheadAttentionConfig::new(d, self.num_heads).init(device),
                    linear1: LinearConfig::new(d, 2 * d).init(device),
                    linear2: LinearConfig::new(2 * d, d).init(device),
                    norm1: LayerNormConfig::new(d).init(device),
                    norm2: LayerNormConfig::new(d).init(device),
                })
                .collect(),
        }
    }
}

/// The frame encoding `E[s] = [sin θ, cos θ]`, `θᵢ = s / 10000^(2i/D)`, `[S, D]`, computed in
/// `f32` as the reference does.
pub fn frame_encoding(frames: usize, dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let mut data = vec![0f32; frames * dim];
    for s in 0..frames {
        for i in 0..half {
            let denom = 10000f32.powf(2.0 * i as f32 / dim as f32);
            let theta = s as f32 / denom;
            data[s * dim + i] = theta.sin();
            data[s * dim + half + i] = theta.cos();
        }
    }
    Tensor::from_data(TensorData::new(data, [frames, dim]), device)
}

impl CrossFrameAttention {
    /// `x` `[B·S, M, D]` (row `b·S + s`) → `[B·S, M, D]`. With `causal`, the keypoints of the
    /// first S−1 frames may not attend to the last frame's (the reference's `num_ref_frames =
    /// S − 1` read-out); the last frame sees everything.
    pub fn forward(&self, x: Tensor<3>, batch: usize, frames: usize, causal: bool) -> Tensor<3> {
        let [bs, m, d] = x.dims();
        assert_eq!(bs, batch * frames, "rows must be B·S");
        let device = x.device();
        let enc = frame_encoding(frames, d, &device)
            .unsqueeze_dim::<3>(1)
            .expand([frames, m, d])
            .reshape([1, frames * m, d]);
        let scale = self.embed_scale.val().reshape([1, 1, 1]);
        let mut x = x.reshape([batch, frames * m, d]) + enc.expand([batch, frames * m, d]) * scale;
        let mask = (causal && frames > 1).then(|| {
            let l = frames * m;
            let refs = (frames - 1) * m;
            let flags: Vec<f32> = (0..l * l)
                .map(|k| {
                    if k / l < refs && k % l >= refs {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            Tensor::<2>::from_data(TensorData::new(flags, [l, l]), &device).greater_elem(0.5)
        });
        for layer in &self.layers {
            x = layer.forward(x, mask.clone());
        }
        x.reshape([bs, m, d])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn frame_zero_encoding_and_causal_read_out() {
        let device = Device::flex();
        let enc = frame_encoding(2, 4, &device)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(&enc[..4], &[0.0, 0.0, 1.0, 1.0]);
        let attn = CrossFrameAttentionConfig::new(8).init(&device);
        let x = Tensor::<3>::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device);
        let causal = attn.forward(x.clone(), 1, 2, true);
        // Changing the last frame must not change the reference frame's outputs.
        let mut changed = x.clone();
        changed = Tensor::cat(
            vec![
                changed.narrow(0, 0, 1),
                Tensor::random([1, 3, 8], Distribution::Normal(0.0, 1.0), &device),
            ],
            0,
        );
        let causal2 = attn.forward(changed, 1, 2, true);
        let d = (causal.narrow(0, 0, 1) - causal2.narrow(0, 0, 1))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
    }
}
