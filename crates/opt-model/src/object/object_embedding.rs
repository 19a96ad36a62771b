//! The object embedding head (reference: `opt/models/vggt.py :: ObjectEmbeddingHead`): one
//! learned token attends to the keypoint features; its projection is mixed with the plain mean
//! by a learned gate and mapped to a unit-norm embedding `z_obj`.

use crate::layers::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Distribution, Tensor};
use opt_kernels::relu;

use super::mha::{MultiheadAttention, MultiheadAttentionConfig};
use opt_kernels::reduce::Reductions;

/// Configuration of an [`ObjectEmbeddingHead`] (OPT: width 256, 4 heads).
#[derive(Config, Debug)]
pub struct ObjectEmbeddingHeadConfig {
    /// Width D of the keypoint features and of `z_obj`.
    pub dim: usize,
    /// Attention heads.
    #[config(default = 4)]
    pub num_heads: usize,
}

/// Keypoint features → `z_obj`.
#[derive(Module, Debug)]
pub struct ObjectEmbeddingHead {
    /// `[1, 1, D]` learned query token.
    pub obj_init_token: Param<Tensor<3>>,
    /// The token attends to the keypoints.
    pub obj_cross_attn: MultiheadAttention,
    /// Norm of the query.
    pub obj_query_norm: LayerNorm,
    /// Norm of keys/values.
    pub obj_kv_norm: LayerNorm,
    /// `obj_attn_proj.0`.
    pub obj_attn_proj_0: Linear,
    /// `obj_attn_proj.2`.
    pub obj_attn_proj_2: Linear,
    /// Gate logit between attention read-out and mean (0-d in the reference; `[1]` here).
    pub z_obj_mix_logit: Param<Tensor<1>>,
    /// `z_mlp.0`.
    pub z_mlp_0: Linear,
    /// `z_mlp.2`.
    pub z_mlp_2: Linear,
}

impl ObjectEmbeddingHeadConfig {
    /// Builds the module (gate logit 0: an even mix).
    pub fn init(&self, device: &Device) -> ObjectEmbeddingHead {
        let d = self.dim;
        let std = (2.0 / (1.0 + d as f64)).sqrt();
        let lin = || LinearConfig::new(d, d).init(device);
        ObjectEmbeddingHead {
            obj_init_token: Param::from_tensor(Tensor::random(
                [1, 1, d],
                Distribution::Normal(0.0, std),
                device,
            )),
            obj_cross_attn: MultiheadAttentionConfig::new(d, self.num_heads).init(device),
            obj_query_norm: LayerNormConfig::new(d).init(device),
            obj_kv_norm: LayerNormConfig::new(d).init(device),
            obj_attn_proj_0: lin(),
            obj_attn_proj_2: lin(),
            z_obj_mix_logit: Param::from_tensor(Tensor::zeros([1], device)),
            z_mlp_0: lin(),
            z_mlp_2: lin(),
        }
    }
}

/// L2 normalisation over the last dimension with torch's `F.normalize` floor (1e-12).
pub fn l2_normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = x.clone().square().sum_over(D - 1).sqrt().clamp_min(1e-12);
    x / norm
}

impl ObjectEmbeddingHead {
    /// `[BS, M, D]` keypoint features → `[BS, D]` unit-norm embeddings.
    pub fn forward(&self, kpt_features: Tensor<3>) -> Tensor<2> {
        let [bs, _, d] = kpt_features.dims();
        let mean = kpt_features.clone().mean_over(1).reshape([bs, d]);
        let q = self
            .obj_query_norm
            .forward(self.obj_init_token.val().expand([bs, 1, d]));
        let kv = self.obj_kv_norm.forward(kpt_features);
        let attn = self
            .obj_cross_attn
            .forward(q, kv.clone(), kv, None)
            .reshape([bs, d]);
        let attn = self
            .obj_attn_proj_2
            .forward(relu(self.obj_attn_proj_0.forward(attn)));
        let mix = sigmoid(self.z_obj_mix_logit.val()).reshape([1, 1]);
        let seed = attn * mix.clone() + mean * (mix.neg() + 1.0);
        l2_normalize(self.z_mlp_2.forward(relu(self.z_mlp_0.forward(seed))))
    }
}

/// `z_obj` `[B·S, D]` averaged over the views of each sample and broadcast back (not
/// re-normalised, as the reference's `cross_frame_z_obj`); with `causal`, the mean is over the
/// first S−1 views only.
pub fn pool_over_views(z: Tensor<2>, batch: usize, frames: usize, causal: bool) -> Tensor<2> {
    let [bs, d] = z.dims();
    assert_eq!(bs, batch * frames, "rows must be B·S");
    let z = z.reshape([batch, frames, d]);
    let used = if causal && frames > 1 {
        frames - 1
    } else {
        frames
    };
    z.narrow(1, 0, used)
        .mean_over(1)
        .expand([batch, frames, d])
        .reshape([bs, d])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_norm_embeddings_and_pooling() {
        let device = Device::flex();
        let head = ObjectEmbeddingHeadConfig::new(8).init(&device);
        let x = Tensor::<3>::random([4, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        let z = head.forward(x);
        let norms = z
            .clone()
            .square()
            .sum_dim(1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5));
        let pooled = pool_over_views(z, 2, 2, false)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(&pooled[..8], &pooled[8..16]);
    }
}
