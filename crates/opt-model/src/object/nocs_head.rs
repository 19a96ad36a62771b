//! The NOCS predictor (reference: `opt/heads/nocs_head.py :: NOCSPredictor`, called through
//! `NOCSHead.predict_nocs`): keypoint features → MLP (BatchNorm) → 2 self-attention blocks →
//! FiLM on `z_obj` → 1×1 convolutions with a second FiLM → per-axis softmax over 64 bins →
//! expected NOCS coordinate in `[-0.5, 0.5]`. No category input.

use crate::layers::{LayerNorm, LayerNormConfig, conv1d};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use opt_kernels::relu;

use super::mha::{MultiheadAttention, MultiheadAttentionConfig};

/// Configuration of a [`NocsPredictor`] (OPT: width 256, 64 bins, hidden 512, 2 attention
/// blocks of 4 heads, FiLM on).
#[derive(Config, Debug)]
pub struct NocsPredictorConfig {
    /// Keypoint feature width D.
    pub features: usize,
    /// Width of `z_obj`.
    pub d_obj: usize,
    /// Bins per axis.
    #[config(default = 64)]
    pub bins: usize,
    /// Hidden width of the MLP and of the head convolutions (a literal 512 in the reference).
    #[config(default = 512)]
    pub hidden: usize,
    /// Self-attention refinement.
    #[config(default = true)]
    pub use_self_attn: bool,
    /// Self-attention blocks.
    #[config(default = 2)]
    pub attn_blocks: usize,
    /// Heads of the self-attention (a literal 4).
    #[config(default = 4)]
    pub num_heads: usize,
    /// FiLM conditioning on `z_obj`.
    #[config(default = true)]
    pub use_film: bool,
}

/// One pre-LN self-attention block of the reference's `SelfAttnLayer`.
#[derive(Module, Debug)]
pub struct SelfAttnBlock {
    /// Self-attention.
    pub self_attn: MultiheadAttention,
    /// Before the attention.
    pub norm1: LayerNorm,
    /// Before the FFN.
    pub norm2: LayerNorm,
    /// `ffn.0`: D → D.
    pub ffn_0: Linear,
    /// `ffn.3`: D → D.
    pub ffn_3: Linear,
}

impl SelfAttnBlock {
    /// `[B, L, D] → [B, L, D]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = x.clone() + self.self_attn.self_attention(self.norm1.forward(x), None);
        x.clone()
            + self
                .ffn_3
                .forward(relu(self.ffn_0.forward(self.norm2.forward(x))))
    }
}

/// The reference's `SelfAttnLayer` (a list of [`SelfAttnBlock`]s).
#[derive(Module, Debug)]
pub struct SelfAttnLayer {
    /// Blocks in order.
    pub attn_blocks: Vec<SelfAttnBlock>,
}

/// Keypoint NOCS from keypoint features and the object embedding.
#[derive(Module, Debug)]
pub struct NocsPredictor {
    /// Bin centres `[bins, 1]` (a buffer; not trained).
    pub bins_center: Param<Tensor<2>>,
    /// `nocs_mlp.0`: Conv1d D → hidden.
    pub nocs_mlp_0: Conv1d,
    /// `nocs_mlp.1`.
    pub nocs_mlp_1: BatchNorm,
    /// `nocs_mlp.3`: hidden → hidden.
    pub nocs_mlp_3: Conv1d,
    /// `nocs_mlp.4`.
    pub nocs_mlp_4: BatchNorm,
    /// `nocs_mlp.6`: hidden → D.
    pub nocs_mlp_6: Conv1d,
    /// `nocs_mlp.7` (no ReLU after it).
    pub nocs_mlp_7: BatchNorm,
    /// FiLM on the D features: `z → (γ, β)`.
    pub cond_proj: Option<Linear>,
    /// FiLM on the hidden features.
    pub cond_proj_head: Option<Linear>,
    /// D → hidden.
    pub head_conv1: Conv1d,
    /// hidden → hidden.
    pub head_conv2: Conv1d,
    /// hidden → 3·bins (channel = axis·bins + bin).
    pub head_out: Conv1d,
    /// Refinement blocks.
    pub self_attn_layer: Option<SelfAttnLayer>,
    bins: usize,
}

/// `torch.linspace(-0.5, 0.5 − 1/n, n) + 1/(2n)` in `f32`, following PyTorch's CPU kernel
/// (the first half counted up from the start, the second half down from the end).
pub fn bin_centres(n: usize) -> Vec<f32> {
    let bin = 1.0f64 / n as f64;
    let (start, end) = (-0.5f32, (0.5 - bin) as f32);
    let step = if n > 1 {
        (end - start) / (n - 1) as f32
    } else {
        0.0
    };
    let half = n / 2;
    (0..n)
        .map(|i| {
            let v = if i < half {
                start + step * i as f32
            } else {
                end - step * (n - i - 1) as f32
            };
            v + (bin / 2.0) as f32
        })
        .collect()
}

fn conv(i: usize, o: usize, device: &Device) -> Conv1d {
    Conv1dConfig::new(i, o, 1).init(device)
}

impl NocsPredictorConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> NocsPredictor {
        let (d, h) = (self.features, self.hidden);
        let bins = Tensor::<2>::from_data(
            TensorData::new(bin_centres(self.bins), [self.bins, 1]),
            device,
        );
        NocsPredictor {
            bins_center: Param::from_tensor(bins).set_require_grad(false),
            nocs_mlp_0: conv(d, h, device),
            nocs_mlp_1: BatchNormConfig::new(h).init(device),
            nocs_mlp_3: conv(h, h, device),
            nocs_mlp_4: BatchNormConfig::new(h).init(device),
            nocs_mlp_6: conv(h, d, device),
            nocs_mlp_7: BatchNormConfig::new(d).init(device),
            cond_proj: self
                .use_film
                .then(|| LinearConfig::new(self.d_obj, 2 * d).init(device)),
            cond_proj_head: self
                .use_film
                .then(|| LinearConfig::new(self.d_obj, 2 * h).init(device)),
            head_conv1: conv(d, h, device),
            head_conv2: conv(h, h, device),
            head_out: conv(h, 3 * self.bins, device),
            self_attn_layer: self.use_self_attn.then(|| SelfAttnLayer {
                attn_blocks: (0..self.attn_blocks)
                    .map(|_| SelfAttnBlock {
                        self_attn: MultiheadAttentionConfig::new(d, self.num_heads).init(device),
                        norm1: LayerNormConfig::new(d).init(device),
                        norm2: LayerNormConfig::new(d).init(device),
                        ffn_0: LinearConfig::new(d, d).init(device),
                        ffn_3: LinearConfig::new(d, d).init(device),
                    })
                    .collect(),
            }),
            bins: self.bins,
        }
    }
}

/// `x·(1 + γ) + β` with `(γ, β)` the halves of `proj(z)`; `x` `[B, C, L]`, `z` `[B, d_obj]`.
fn film(x: Tensor<3>, proj: &Linear, z: Tensor<2>) -> Tensor<3> {
    let [b, c, l] = x.dims();
    let p = proj.forward(z);
    let gamma = p
        .clone()
        .narrow(1, 0, c)
        .reshape([b, c, 1])
        .expand([b, c, l]);
    let beta = p.narrow(1, c, c).reshape([b, c, 1]).expand([b, c, l]);
    x * (gamma + 1.0) + beta
}

impl NocsPredictor {
    /// The head's logits `[BS, 3·bins, M]` (channel = axis·bins + bin) before the softmax.
    pub fn logits(&self, kpt_features: Tensor<3>, z_obj: Option<Tensor<2>>) -> Tensor<3> {
        let x = kpt_features.swap_dims(1, 2);
        let x = relu(self.nocs_mlp_1.forward(conv1d(&self.nocs_mlp_0, x)));
        let x = relu(self.nocs_mlp_4.forward(conv1d(&self.nocs_mlp_3, x)));
        let x = self.nocs_mlp_7.forward(conv1d(&self.nocs_mlp_6, x));
        let x = match &self.self_attn_layer {
            Some(layer) => layer
                .attn_blocks
                .iter()
                .fold(x.swap_dims(1, 2), |x, b| b.forward(x))
                .swap_dims(1, 2),
            None => x,
        };
        let z = match (&self.cond_proj, z_obj) {
            (Some(_), None) => {
                panic!("the NOCS predictor has FiLM conditioning: z_obj is required")
            }
            (_, z) => z,
        };
        let x = match (&self.cond_proj, &z) {
            (Some(p), Some(z)) => film(x, p, z.clone()),
            _ => x,
        };
        let x = relu(conv1d(&self.head_conv2, relu(conv1d(&self.head_conv1, x))));
        let x = match (&self.cond_proj_head, &z) {
            (Some(p), Some(z)) => film(x, p, z.clone()),
            _ => x,
        };
        conv1d(&self.head_out, x)
    }

    /// Keypoint NOCS `[BS, M, 3]` from `kpt_features` `[BS, M, D]` and `z_obj` `[BS, d_obj]`
    /// (required when FiLM is on).
    ///
    /// # Panics
    /// If FiLM is on and `z_obj` is `None`.
    pub fn forward(&self, kpt_features: Tensor<3>, z_obj: Option<Tensor<2>>) -> Tensor<3> {
        self.nocs_from_logits(self.logits(kpt_features, z_obj))
    }

    /// Keypoint NOCS `[BS, M, 3]` from the logits `[BS, 3·bins, M]` of [`NocsPredictor::logits`]:
    /// per axis the softmax over the bins, then the expectation over the bin centres.
    pub fn nocs_from_logits(&self, logits: Tensor<3>) -> Tensor<3> {
        let [bs, _, m] = logits.dims();
        let probs = softmax(logits.reshape([bs, 3, self.bins, m]), 2).permute([0, 3, 1, 2]);
        let centres = self
            .bins_center
            .val()
            .reshape([1, 1, self.bins, 1])
            .expand([bs, m, self.bins, 1]);
        probs.matmul(centres).reshape([bs, m, 3])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn bins_cover_the_unit_cube_and_outputs_stay_inside() {
        let c = bin_centres(64);
        assert!((c[0] + 0.5 - 1.0 / 128.0).abs() < 1e-7);
        assert!((c[63] - (0.5 - 1.0 / 128.0)).abs() < 1e-7);
        let device = Device::flex();
        let head = NocsPredictorConfig::new(8, 6).with_hidden(16).init(&device);
        let f = Tensor::<3>::random([3, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        let z = Tensor::<2>::random([3, 6], Distribution::Normal(0.0, 1.0), &device);
        let nocs = head
            .forward(f, Some(z))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(nocs.len(), 45);
        assert!(nocs.iter().all(|v| v.abs() < 0.5));
    }
}
