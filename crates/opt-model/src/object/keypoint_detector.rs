//! AG-Pose's keypoint detector as OPT-Pose uses it (reference: `opt/models/vggt.py ::
//! KeyPointDetector`): M learned queries read the per-point features by cross-attention, refine
//! themselves by self-attention and an FFN (pre-LN, no final norm), and each becomes a softmax
//! heat map over the K points from cosine similarity at temperature 0.1.

use crate::layers::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Distribution, Tensor};
use opt_kernels::relu;

use super::mha::{MultiheadAttention, MultiheadAttentionConfig};
use opt_kernels::reduce::Reductions;

/// Configuration of a [`KeypointDetector`] (OPT: M 128, width 256 = 128 visual + 128
/// geometric channels, 4 heads).
#[derive(Config, Debug)]
pub struct KeypointDetectorConfig {
    /// Number of keypoints M.
    pub num_keypoints: usize,
    /// Query width D; equals the concatenated point-feature width.
    pub dim: usize,
    /// Attention heads (hard-coded 4 in the reference).
    #[config(default = 4)]
    pub num_heads: usize,
    /// Softmax temperature of the heat map.
    #[config(default = 0.1)]
    pub temperature: f64,
}

/// Learned keypoint queries → heat maps over the sampled points.
#[derive(Module, Debug)]
pub struct KeypointDetector {
    /// `[M, D]` keypoint queries.
    pub kpt_query: Param<Tensor<2>>,
    /// Queries attend to the point features.
    pub multihead_attn: MultiheadAttention,
    /// Queries attend to each other.
    pub self_attn: MultiheadAttention,
    /// Before the cross-attention.
    pub norm1: LayerNorm,
    /// Before the self-attention.
    pub norm2: LayerNorm,
    /// Before the FFN.
    pub norm3: LayerNorm,
    /// `D → 2D` (reference `ffn.0`).
    pub ffn_0: Linear,
    /// `2D → D` (reference `ffn.2`).
    pub ffn_2: Linear,
    temperature: f64,
}

/// The outputs of [`KeypointDetector::forward`].
#[derive(Debug, Clone)]
pub struct Keypoints {
    /// Refined queries `[BS, M, D]`.
    pub queries: Tensor<3>,
    /// Heat maps `[BS, M, K]`, each row a distribution over the K points.
    pub heatmap: Tensor<3>,
    /// Point features as attended `[BS, K, D]`: `[geometric, visual]` channels.
    pub fused: Tensor<3>,
    /// Keypoint positions `[BS, M, 3]` = heat map · points (same unit as the points).
    pub positions: Tensor<3>,
    /// Keypoint features `[BS, M, D]` = heat map · fused features.
    pub features: Tensor<3>,
}

impl KeypointDetectorConfig {
    /// Builds the module (Xavier-normal queries, as the reference).
    pub fn init(&self, device: &Device) -> KeypointDetector {
        let std = (2.0 / (self.num_keypoints + self.dim) as f64).sqrt();
        let mha = || MultiheadAttentionConfig::new(self.dim, self.num_heads).init(device);
        let norm = || LayerNormConfig::new(self.dim).init(device);
        KeypointDetector {
            kpt_query: Param::from_tensor(Tensor::random(
                [self.num_keypoints, self.dim],
                Distribution::Normal(0.0, std),
                device,
            )),
            multihead_attn: mha(),
            self_attn: mha(),
            norm1: norm(),
            norm2: norm(),
            norm3: norm(),
            ffn_0: LinearConfig::new(self.dim, 2 * self.dim).init(device),
            ffn_2: LinearConfig::new(2 * self.dim, self.dim).init(device),
            temperature: self.temperature,
        }
    }
}

impl KeypointDetector {
    /// Keypoints of `rgb_local` and `pts_local` (`[BS, C, K]` each, `2C = D`) over the sampled
    /// points `points` `[BS, K, 3]`.
    pub fn forward(
        &self,
        rgb_local: Tensor<3>,
        pts_local: Tensor<3>,
        points: Tensor<3>,
    ) -> Keypoints {
        let [bs, _, _] = rgb_local.dims();
        let fused = Tensor::cat(vec![pts_local, rgb_local], 1).swap_dims(1, 2); // [BS, K, D]
        let [m, d] = self.kpt_query.dims();
        let mut q = self
            .kpt_query
            .val()
            .unsqueeze_dim::<3>(0)
            .expand([bs, m, d]);
        let attended = self.multihead_attn.forward(
            self.norm1.forward(q.clone()),
            fused.clone(),
            fused.clone(),
            None,
        );
        q = q + attended;
        q = q.clone() + self.self_attn.self_attention(self.norm2.forward(q), None);
        q = q.clone()
            + self
                .ffn_2
                .forward(relu(self.ffn_0.forward(self.norm3.forward(q))));

        let q_norm = q.clone().square().sum_over(2).sqrt(); // [BS, M, 1]
        let f_norm = fused.clone().square().sum_over(2).sqrt().swap_dims(1, 2); // [BS, 1, K]
        let k = fused.dims()[1];
        let cosine = q.clone().matmul(fused.clone().swap_dims(1, 2))
            / (q_norm.expand([bs, m, k]) * f_norm.expand([bs, m, k]) + 1e-7);
        let heatmap = softmax(cosine / self.temperature, 2);
        Keypoints {
            positions: heatmap.clone().matmul(points),
            features: heatmap.clone().matmul(fused.clone()),
            queries: q,
            heatmap,
            fused,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_and_heatmaps_are_distributions() {
        let device = Device::flex();
        let det = KeypointDetectorConfig::new(5, 16).init(&device);
        let rgb = Tensor::<3>::random([3, 8, 20], Distribution::Normal(0.0, 1.0), &device);
        let pts = Tensor::<3>::random([3, 8, 20], Distribution::Normal(0.0, 1.0), &device);
        let xyz = Tensor::<3>::random([3, 20, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let out = det.forward(rgb, pts, xyz);
        assert_eq!(out.heatmap.dims(), [3, 5, 20]);
        assert_eq!(out.positions.dims(), [3, 5, 3]);
        assert_eq!(out.features.dims(), [3, 5, 16]);
        let sums = out
            .heatmap
            .sum_dim(2)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
        // Keypoints are convex combinations of the points.
        let p = out.positions.into_data().try_to_vec::<f32>().unwrap();
        assert!(p.iter().all(|v| v.abs() <= 1.0 + 1e-5));
    }
}
