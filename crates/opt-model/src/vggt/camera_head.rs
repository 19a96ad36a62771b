use crate::layers::{LayerNorm, LayerNormConfig};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor};
use opt_kernels::relu;

use crate::layers::{Block, BlockConfig, Mlp, MlpConfig};
use opt_kernels::reduce::Reductions;

/// Size of VGGT's camera encoding `[t(3), q_xyzw(4), fov_h, fov_w]`.
pub const POSE_ENCODING_DIM: usize = 9;

/// Configuration of the [`CameraHead`].
#[derive(Config, Debug)]
pub struct CameraHeadConfig {
    /// Width of the aggregated tokens (2 × embed_dim).
    pub dim_in: usize,
    /// Trunk blocks.
    #[config(default = 4)]
    pub trunk_depth: usize,
    /// Trunk heads.
    #[config(default = 16)]
    pub num_heads: usize,
    /// LayerScale initial value of the trunk.
    #[config(default = 0.01)]
    pub init_values: f64,
}

/// VGGT's camera head: the camera token of the last aggregator layer, refined iteratively by a
/// transformer trunk over the frames with adaLN modulation from the previous estimate
/// (parameters `token_norm`, `trunk.{i}`, `trunk_norm`, `embed_pose`, `poseLN_modulation.1`,
/// `pose_branch`, `empty_pose_tokens`). Activations: translation and quaternion linear, FoV ReLU.
#[derive(Module, Debug)]
pub struct CameraHead {
    /// LayerNorm of the input camera tokens.
    pub token_norm: LayerNorm,
    /// Trunk (no q/k norm, no RoPE).
    pub trunk: Vec<Block>,
    /// LayerNorm after the trunk.
    pub trunk_norm: LayerNorm,
    /// `9 → dim_in`.
    pub embed_pose: Linear,
    /// The linear of the reference's `poseLN_modulation = Sequential(SiLU, Linear(d, 3d))`
    /// (key `poseLN_modulation.1.*`, renamed by [`super::REFERENCE_RENAMES`]).
    pub pose_ln_modulation: Linear,
    /// `dim_in → dim_in/2 → 9`.
    pub pose_branch: Mlp,
    /// `[1, 1, 9]`: the input of the first iteration.
    pub empty_pose_tokens: Param<Tensor<3>>,
    adaln_eps: f64,
}

/// LayerNorm without affine parameters over the last axis (biased variance, as PyTorch).
fn layer_norm_plain(x: Tensor<3>, eps: f64) -> Tensor<3> {
    let mean = x.clone().mean_over(2);
    let centred = x - mean;
    let var = centred.clone().square().mean_over(2);
    centred / (var + eps).sqrt()
}

impl CameraHeadConfig {
    /// Builds the head (zero initial pose tokens, as the reference).
    pub fn init(&self, device: &Device) -> CameraHead {
        let d = self.dim_in;
        let block = BlockConfig::new(d, self.num_heads).with_init_values(Some(self.init_values));
        CameraHead {
            token_norm: LayerNormConfig::new(d).init(device),
            trunk: (0..self.trunk_depth).map(|_| block.init(device)).collect(),
            trunk_norm: LayerNormConfig::new(d).init(device),
            embed_pose: LinearConfig::new(POSE_ENCODING_DIM, d).init(device),
            pose_ln_modulation: LinearConfig::new(d, 3 * d).init(device),
            pose_branch: MlpConfig::new(d, d / 2)
                .with_out(Some(POSE_ENCODING_DIM))
                .init(device),
            empty_pose_tokens: Param::from_tensor(Tensor::zeros([1, 1, POSE_ENCODING_DIM], device)),
            adaln_eps: 1e-6,
        }
    }
}

impl CameraHead {
    /// Pose encodings `[B, S, 9]` of every iteration from the last aggregator layer
    /// `[B, S, T, dim_in]` (its token 0 is the camera token). Each iteration's input estimate is
    /// detached, as in the reference.
    pub fn forward(&self, last_layer: Tensor<4>, iterations: usize) -> Vec<Tensor<3>> {
        let [b, s, _, d] = last_layer.dims();
        let tokens = self
            .token_norm
            .forward(last_layer.narrow(2, 0, 1).reshape([b, s, d]));
        let mut estimate: Option<Tensor<3>> = None;
        let mut outputs = Vec::with_capacity(iterations);
        for _ in 0..iterations {
            let input = match &estimate {
                None => self
                    .embed_pose
                    .forward(
                        self.empty_pose_tokens
                            .val()
                            .expand([b, s, POSE_ENCODING_DIM]),
                    ),
                Some(e) => self.embed_pose.forward(e.clone().detach()),
            };
            let modulation = self.pose_ln_modulation.forward(silu(input));
            let shift = modulation.clone().narrow(2, 0, d);
            let scale = modulation.clone().narrow(2, d, d);
            let gate = modulation.narrow(2, 2 * d, d);
            let modulated = gate
                * (layer_norm_plain(tokens.clone(), self.adaln_eps) * (scale + 1.0) + shift)
                + tokens.clone();
            let trunk = self.trunk.iter().fold(modulated, |x, blk| blk.forward(x));
            let delta = self.pose_branch.forward(self.trunk_norm.forward(trunk));
            let next = match estimate {
                None => delta,
                Some(e) => e + delta,
            };
            outputs.push(activate_pose(next.clone()));
            estimate = Some(next);
        }
        outputs
    }
}

/// VGGT's `activate_pose` for the camera head: translation and quaternion linear, FoV ReLU.
pub fn activate_pose(encoding: Tensor<3>) -> Tensor<3> {
    let t_q = encoding.clone().narrow(2, 0, 7);
    let fov = relu(encoding.narrow(2, 7, 2));
    Tensor::cat(vec![t_q, fov], 2)
}
