//! The keypoint reconstructor (reference: `opt/heads/reconstructor_head.py ::
//! ReconstructorHead`): every keypoint emits P offsets, reconstructing the observed shape as
//! `M·P` points around the keypoints (trained with the reconstruction loss).

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::tensor::{Device, Tensor};
use opt_kernels::reduce::Reductions;
use opt_kernels::relu;

use crate::layers::conv1d;

/// Configuration of a [`Reconstructor`] (OPT: 8 points per keypoint, width 256).
#[derive(Config, Debug)]
pub struct ReconstructorConfig {
    /// Points generated per keypoint P.
    #[config(default = 8)]
    pub pts_per_kpt: usize,
    /// Keypoint feature width.
    pub ndim: usize,
    /// Hidden widths of the position encoder (reference [64, 128]).
    #[config(default = "vec![64, 128]")]
    pub pos_enc_hidden: Vec<usize>,
    /// Hidden width of the shape decoder (reference 512).
    #[config(default = 512)]
    pub decoder_hidden: usize,
}

/// `Conv → ReLU → Conv → ReLU → Conv` (reference indices 0, 2, 4).
#[derive(Module, Debug)]
pub struct ConvTriple {
    /// First convolution.
    pub l_0: Conv1d,
    /// Second convolution.
    pub l_2: Conv1d,
    /// Output convolution (no activation).
    pub l_4: Conv1d,
}

impl ConvTriple {
    fn new(widths: [usize; 4], device: &Device) -> Self {
        Self {
            l_0: Conv1dConfig::new(widths[0], widths[1], 1).init(device),
            l_2: Conv1dConfig::new(widths[1], widths[2], 1).init(device),
            l_4: Conv1dConfig::new(widths[2], widths[3], 1).init(device),
        }
    }

    /// `[N, C_in, L] → [N, C_out, L]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        conv1d(
            &self.l_4,
            relu(conv1d(&self.l_2, relu(conv1d(&self.l_0, x)))),
        )
    }
}

/// Dense shape from keypoints.
#[derive(Module, Debug)]
pub struct Reconstructor {
    /// Keypoint position → features.
    pub pos_enc: ConvTriple,
    /// `mlp.0`.
    pub mlp_0: Conv1d,
    /// `mlp.2`.
    pub mlp_2: Conv1d,
    /// `[global, local] → 3P` offsets per keypoint.
    pub shape_decoder: ConvTriple,
    pts_per_kpt: usize,
}

impl ReconstructorConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> Reconstructor {
        let n = self.ndim;
        Reconstructor {
            pos_enc: ConvTriple::new(
                [3, self.pos_enc_hidden[0], self.pos_enc_hidden[1], n],
                device,
            ),
            mlp_0: Conv1dConfig::new(n, n, 1).init(device),
            mlp_2: Conv1dConfig::new(n, n, 1).init(device),
            shape_decoder: ConvTriple::new(
                [
                    2 * n,
                    self.decoder_hidden,
                    self.decoder_hidden,
                    3 * self.pts_per_kpt,
                ],
                device,
            ),
            pts_per_kpt: self.pts_per_kpt,
        }
    }
}

impl Reconstructor {
    /// `kpt_3d` `[b, 3, M]` and `kpt_feature` `[b, C, M]` → (reconstruction `[b, 3, M·P]`,
    /// offsets `[b, M·P, 3]`), point `m·P + p` belonging to keypoint `m`.
    pub fn forward(&self, kpt_3d: Tensor<3>, kpt_feature: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let [b, _, m] = kpt_3d.dims();
        let p = self.pts_per_kpt;
        let pos = self.pos_enc.forward(kpt_3d.clone());
        let f = conv1d(&self.mlp_2, relu(conv1d(&self.mlp_0, kpt_feature)));
        let c = f.dims()[1];
        let global = (pos + f.clone()).mean_over(2).expand([b, c, m]);
        let delta = self
            .shape_decoder
            .forward(Tensor::cat(vec![global, f], 1))
            .swap_dims(1, 2)
            .reshape([b, m * p, 3]);
        let repeated = kpt_3d
            .swap_dims(1, 2)
            .unsqueeze_dim::<4>(2)
            .expand([b, m, p, 3])
            .reshape([b, m * p, 3]);
        ((delta.clone() + repeated).swap_dims(1, 2), delta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn points_sit_at_keypoint_plus_offset() {
        let device = Device::flex();
        let r = ReconstructorConfig::new(8)
            .with_pts_per_kpt(3)
            .with_pos_enc_hidden(vec![4, 4])
            .with_decoder_hidden(8)
            .init(&device);
        let kpt = Tensor::<3>::random([2, 3, 5], Distribution::Normal(0.0, 1.0), &device);
        let f = Tensor::<3>::random([2, 8, 5], Distribution::Normal(0.0, 1.0), &device);
        let (model, delta) = r.forward(kpt.clone(), f);
        assert_eq!(model.dims(), [2, 3, 15]);
        // Point 4 (keypoint 1, p = 1) = keypoint 1 + its offset.
        let m = model.swap_dims(1, 2).narrow(1, 4, 1);
        let want = kpt.swap_dims(1, 2).narrow(1, 1, 1) + delta.narrow(1, 4, 1);
        let d = (m - want).abs().max().into_scalar::<f32>();
        assert!(d < 1e-6);
    }
}
