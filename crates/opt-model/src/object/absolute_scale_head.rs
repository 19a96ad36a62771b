//! The absolute-scale head of the RGB-D mode (reference: `opt/heads/absolute_scale_head.py ::
//! AbsoluteScaleHead`): PointNet++ on the centred sensor-depth points (with the detached visual
//! features) fused with `z_obj` predicts the metric translation offset and per-axis size; the
//! metric scale then follows from comparing them with the pose head's normalised ones.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig};
use burn::tensor::{Device, Tensor};
use opt_kernels::relu;

use crate::layers::{conv1d, dropout};

use super::pointnet2::{PointNet2Msg, PointNet2MsgConfig};
use super::pose_head::LinearPair;
use opt_kernels::reduce::Reductions;

/// Configuration of an [`AbsoluteScaleHead`] (OPT: z 256, visual 128, AG-Pose radii).
#[derive(Config, Debug)]
pub struct AbsoluteScaleHeadConfig {
    /// Width of `z_obj`.
    pub z_obj_dim: usize,
    /// Width of the per-point visual features.
    pub rgb_feature_dim: usize,
    /// The PointNet++ (its `dim_in` must be `3 + rgb_feature_dim`: the xyz copy and the features).
    pub pointnet: PointNet2MsgConfig,
    /// Width of the projected `z_obj` (a literal 256 in the reference, where the MLPs' input is
    /// written `256 + z_obj_dim`, which only adds up for `z_obj_dim = 256`).
    #[config(default = 256)]
    pub z_proj_dim: usize,
    /// Hidden widths of the translation and size MLPs (reference [256, 128]).
    #[config(default = "vec![256, 128]")]
    pub mlp_hidden: Vec<usize>,
    /// Dropout before the last layer (training only).
    #[config(default = 0.2)]
    pub dropout: f64,
}

/// `Conv → BN → ReLU → Conv → BN → ReLU → Dropout → Conv` (reference indices 0, 1, 3, 4, 7).
#[derive(Module, Debug)]
pub struct PointMlp {
    /// `.0`.
    pub l_0: Conv1d,
    /// `.1`.
    pub l_1: BatchNorm,
    /// `.3`.
    pub l_3: Conv1d,
    /// `.4`.
    pub l_4: BatchNorm,
    /// `.7`.
    pub l_7: Conv1d,
    dropout: Dropout,
}

impl PointMlp {
    fn new(i: usize, h: &[usize], p: f64, device: &Device) -> Self {
        Self {
            l_0: Conv1dConfig::new(i, h[0], 1).init(device),
            l_1: BatchNormConfig::new(h[0]).init(device),
            l_3: Conv1dConfig::new(h[0], h[1], 1).init(device),
            l_4: BatchNormConfig::new(h[1]).init(device),
            l_7: Conv1dConfig::new(h[1], 3, 1).init(device),
            dropout: DropoutConfig::new(p).init(),
        }
    }

    /// `[N, i, K] → [N, 3, K]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = relu(self.l_1.forward(conv1d(&self.l_0, x)));
        let x = relu(self.l_4.forward(conv1d(&self.l_3, x)));
        conv1d(&self.l_7, dropout(&self.dropout, x))
    }
}

/// Metric translation and size from sensor-depth points.
#[derive(Module, Debug)]
pub struct AbsoluteScaleHead {
    /// PointNet++ on `[xyz, xyz, visual]`.
    pub pn2msg: PointNet2Msg,
    /// `z_obj` projection.
    pub z_proj: LinearPair,
    /// Translation offset per point.
    pub t_mlp: PointMlp,
    /// Size per point.
    pub s_mlp: PointMlp,
}

impl AbsoluteScaleHeadConfig {
    /// Builds the module (zero bias on the translation output, as the reference).
    ///
    /// # Panics
    /// If the PointNet++ input width is not `3 + rgb_feature_dim`.
    pub fn init(&self, device: &Device) -> AbsoluteScaleHead {
        assert_eq!(
            self.pointnet.dim_in,
            3 + self.rgb_feature_dim,
            "the absolute-scale PointNet++ takes the xyz copy and the visual features"
        );
        let pn_out = *self
            .pointnet
            .fp_mlps
            .first()
            .and_then(|l| l.last())
            .expect("PointNet++ feature-propagation widths");
        let fused = pn_out + self.z_proj_dim;
        let mut t_mlp = PointMlp::new(fused, &self.mlp_hidden, self.dropout, device);
        // A fresh parameter (a mapped one would not be tracked for gradients).
        t_mlp.l_7.bias = Some(burn::module::Param::from_tensor(Tensor::zeros([3], device)));
        AbsoluteScaleHead {
            pn2msg: self.pointnet.init(device),
            z_proj: LinearPair::new(self.z_obj_dim, self.z_proj_dim, self.z_proj_dim, device),
            t_mlp,
            s_mlp: PointMlp::new(fused, &self.mlp_hidden, self.dropout, device),
        }
    }
}

impl AbsoluteScaleHead {
    /// Translation offset `[BS, 3]` (add the sensor centre) and size `[BS, 3]` from centred
    /// sensor points `[BS, K, 3]` (metres), visual features `[BS, K, C]` and `z_obj`
    /// `[BS, z]` (detached by the caller, as the reference does).
    pub fn forward(
        &self,
        points: Tensor<3>,
        visual: Tensor<3>,
        z_obj: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        let [bs, k, _] = points.dims();
        let feats = Tensor::cat(vec![points.clone(), visual], 2).swap_dims(1, 2);
        let x = self.pn2msg.forward(points.clone(), feats);
        let z = self.z_proj.forward(z_obj);
        let zc = z.dims()[1];
        let fused = Tensor::cat(vec![x, z.reshape([bs, zc, 1]).expand([bs, zc, k])], 1);
        let t = (self.t_mlp.forward(fused.clone()) + points.swap_dims(1, 2))
            .mean_over(2)
            .reshape([bs, 3]);
        let s = self.s_mlp.forward(fused).mean_over(2).reshape([bs, 3]);
        (t, s)
    }
}

/// The metric scale from absolute and normalised predictions (the reference's
/// `compute_scale_from_absolute` with the geometric-mean reduction): per frame
/// `exp((log s_t + log s_s)/2)` with `s_t = ‖t_abs‖/(‖t_norm‖ + 1e-6)`, `s_s` likewise for the
/// sizes (each floored at 1e-6 before the log). `[B, S, 3]` inputs → `[B, S]`.
pub fn scale_from_absolute(
    abs_translation: Tensor<3>,
    abs_size: Tensor<3>,
    norm_translation: Tensor<3>,
    norm_size: Tensor<3>,
) -> Tensor<2> {
    let [b, s, _] = abs_translation.dims();
    let norm = |x: Tensor<3>| x.square().sum_over(2).sqrt().reshape([b, s]);
    let st = norm(abs_translation) / (norm(norm_translation) + 1e-6);
    let ss = norm(abs_size) / (norm(norm_size) + 1e-6);
    ((st.clamp_min(1e-6).log() + ss.clamp_min(1e-6).log()) / 2.0).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn scale_is_the_ratio_of_absolute_to_normalised() {
        let device = Device::flex();
        let t = Tensor::<3>::from_floats([[[0.1, 0.2, 0.5]]], &device);
        let s = Tensor::<3>::from_floats([[[0.2, 0.1, 0.3]]], &device);
        let scale =
            scale_from_absolute(t.clone() * 2.5, s.clone() * 2.5, t, s).into_scalar::<f32>();
        assert!((scale - 2.5).abs() < 1e-4, "{scale}");
    }

    #[test]
    fn head_shapes() {
        let device = Device::flex();
        let pn = PointNet2MsgConfig::new(vec![vec![0.1, 0.2]; 2], 3 + 4)
            .with_npoints(vec![8, 4])
            .with_nsamples(vec![4, 4])
            .with_sa_mlps(vec![vec![4, 8], vec![8, 8]])
            .with_fp_mlps(vec![vec![16], vec![16]]);
        let head = AbsoluteScaleHeadConfig::new(6, 4, pn)
            .with_z_proj_dim(8)
            .with_mlp_hidden(vec![8, 8])
            .init(&device);
        let pts = Tensor::<3>::random([2, 16, 3], Distribution::Uniform(-0.1, 0.1), &device);
        let vis = Tensor::<3>::random([2, 16, 4], Distribution::Normal(0.0, 1.0), &device);
        let z = Tensor::<2>::random([2, 6], Distribution::Normal(0.0, 1.0), &device);
        let (t, s) = head.forward(pts, vis, z);
        assert_eq!(t.dims(), [2, 3]);
        assert_eq!(s.dims(), [2, 3]);
    }
}
