//! The pose/size head (reference: `opt/heads/posenet_head.py :: PoseNetHead`): keypoint
//! positions, NOCS and features → 1×1 convolutions with FiLM on `z_obj` (`γ·x + β`) → a global
//! vector → 6D rotation (identity at init), translation residual w.r.t. the point-cloud centre,
//! and per-axis size; per frame or pooled over the views (one canonical → frame-0 pose).

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};
use opt_geometry::batched::{homogeneous, rotation_6d_to_matrix};
use opt_kernels::reduce::Reductions;
use opt_kernels::relu;

use crate::layers::conv1d;

/// Configuration of a [`PoseHead`] (defaults: the reference's hard-coded widths).
#[derive(Config, Debug)]
pub struct PoseHeadConfig {
    /// Keypoint feature width C.
    pub features: usize,
    /// Width of `z_obj`.
    pub d_obj: usize,
    /// Hidden width of the point encoders (reference 32).
    #[config(default = 32)]
    pub pts_hidden: usize,
    /// Output width of the point encoders (reference 64).
    #[config(default = 64)]
    pub pts_out: usize,
    /// Hidden width of `pose_mlp1` (reference 512).
    #[config(default = 512)]
    pub pose_hidden: usize,
    /// Per-keypoint width after `pose_mlp1` (reference 256).
    #[config(default = 256)]
    pub pose_local: usize,
    /// Global width after `pose_mlp2` (reference 512).
    #[config(default = 512)]
    pub pose_global: usize,
    /// Hidden width of the FiLM projections (reference 256).
    #[config(default = 256)]
    pub film_hidden: usize,
    /// Hidden widths of the three estimators (reference [512, 256]).
    #[config(default = "vec![512, 256]")]
    pub est_hidden: Vec<usize>,
    /// One pose per sample from all views' keypoints (OPT default) instead of one per frame.
    #[config(default = true)]
    pub multi_view_aggregation: bool,
    /// Floor of the isotropic scale.
    #[config(default = 1e-8)]
    pub eps: f64,
}

/// `Linear → ReLU → Linear → ReLU → Linear` (reference indices 0, 2, 4).
#[derive(Module, Debug)]
pub struct Estimator {
    /// First layer.
    pub l_0: Linear,
    /// Second layer.
    pub l_2: Linear,
    /// Output layer.
    pub l_4: Linear,
}

impl Estimator {
    fn new(i: usize, hidden: &[usize], o: usize, device: &Device) -> Self {
        Self {
            l_0: LinearConfig::new(i, hidden[0]).init(device),
            l_2: LinearConfig::new(hidden[0], hidden[1]).init(device),
            l_4: LinearConfig::new(hidden[1], o).init(device),
        }
    }

    /// `[N, i] → [N, o]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.l_4
            .forward(relu(self.l_2.forward(relu(self.l_0.forward(x)))))
    }
}

/// `Conv1d → ReLU → Conv1d → ReLU` (reference indices 0, 2).
#[derive(Module, Debug)]
pub struct ConvPair {
    /// First convolution.
    pub l_0: Conv1d,
    /// Second convolution.
    pub l_2: Conv1d,
}

impl ConvPair {
    fn new(i: usize, h: usize, o: usize, device: &Device) -> Self {
        Self {
            l_0: Conv1dConfig::new(i, h, 1).init(device),
            l_2: Conv1dConfig::new(h, o, 1).init(device),
        }
    }

    /// `[N, i, L] → [N, o, L]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        relu(conv1d(&self.l_2, relu(conv1d(&self.l_0, x))))
    }
}

/// `Linear → ReLU → Linear` (reference indices 0, 2).
#[derive(Module, Debug)]
pub struct LinearPair {
    /// First layer.
    pub l_0: Linear,
    /// Second layer.
    pub l_2: Linear,
}

impl LinearPair {
    /// `i → h → o`.
    pub fn new(i: usize, h: usize, o: usize, device: &Device) -> Self {
        Self {
            l_0: LinearConfig::new(i, h).init(device),
            l_2: LinearConfig::new(h, o).init(device),
        }
    }

    /// `[N, i] → [N, o]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.l_2.forward(relu(self.l_0.forward(x)))
    }
}

/// Keypoints → absolute SA(3) pose.
#[derive(Module, Debug)]
pub struct PoseHead {
    /// Encoder of the keypoint positions.
    pub pts_mlp1: ConvPair,
    /// Encoder of the keypoint NOCS.
    pub pts_mlp2: ConvPair,
    /// `[pts, features, nocs] → pose_local`.
    pub pose_mlp1: ConvPair,
    /// `[local, mean] → pose_global`, then averaged over keypoints.
    pub pose_mlp2: ConvPair,
    /// FiLM of the per-keypoint features.
    pub film_kpt: LinearPair,
    /// FiLM of the global vector.
    pub film_global: LinearPair,
    /// → 6D rotation.
    pub rotation_estimator: Estimator,
    /// → translation residual.
    pub translation_estimator: Estimator,
    /// → per-axis size.
    pub size_estimator: Estimator,
    multi_view_aggregation: bool,
    eps: f64,
}

/// The absolute pose of every frame (`[B, S, …]`; in multi-view mode the same pose repeated).
#[derive(Debug, Clone)]
pub struct ObjectPose {
    /// Rotation object → camera (frame 0 in multi-view mode) `[B, S, 3, 3]`.
    pub rotation: Tensor<4>,
    /// Translation `[B, S, 3]` (the centre added when given).
    pub translation: Tensor<3>,
    /// Per-axis size `[B, S, 3]`.
    pub size: Tensor<3>,
    /// Isotropic scale `mean|size|` (≥ eps) `[B, S, 1]`.
    pub scale: Tensor<3>,
    /// `[[scale·R, t], [0 0 0 1]]` `[B, S, 4, 4]`.
    pub transform: Tensor<4>,
    /// The raw 6D rotation `[N, 6]` (N = B·S, or B in multi-view mode).
    pub r6: Tensor<2>,
}

impl ObjectPose {
    /// The pose of its parts, with its 4×4 `transform` `[[scale·R, t], [0 0 0 1]]`.
    pub fn new(
        rotation: Tensor<4>,
        translation: Tensor<3>,
        size: Tensor<3>,
        scale: Tensor<3>,
        r6: Tensor<2>,
    ) -> Self {
        let [b, s, _, _] = rotation.dims();
        let linear = rotation.clone() * scale.clone().unsqueeze_dim::<4>(3).expand([b, s, 3, 3]);
        Self {
            transform: homogeneous(linear, translation.clone()),
            rotation,
            translation,
            size,
            scale,
            r6,
        }
    }
}

/// Sets the last layer of a FiLM projection to the identity transform (γ = 1, β = 0).
fn identity_film(layer: Linear, channels: usize, device: &Device) -> Linear {
    let [i, o] = layer.weight.dims();
    let mut bias = vec![0f32; o];
    bias[..channels].iter_mut().for_each(|b| *b = 1.0);
    // Fresh parameters: a `Param::map`ped tensor would not be tracked for gradients.
    let _ = layer;
    Linear {
        weight: Param::from_tensor(Tensor::zeros([i, o], device)),
        bias: Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(bias, [o]),
            device,
        ))),
    }
}

impl PoseHeadConfig {
    /// Builds the module; the FiLM projections start as the identity and the rotation
    /// estimator outputs `[1, 0, 0, 0, 1, 0]` (the identity rotation), as the reference.
    pub fn init(&self, device: &Device) -> PoseHead {
        let mut film_kpt =
            LinearPair::new(self.d_obj, self.film_hidden, 2 * self.pose_local, device);
        film_kpt.l_2 = identity_film(film_kpt.l_2, self.pose_local, device);
        let mut film_global =
            LinearPair::new(self.d_obj, self.film_hidden, 2 * self.pose_global, device);
        film_global.l_2 = identity_film(film_global.l_2, self.pose_global, device);
        let mut rotation = Estimator::new(self.pose_global, &self.est_hidden, 6, device);
        let [i, o] = rotation.l_4.weight.dims();
        rotation.l_4 = Linear {
            weight: Param::from_tensor(Tensor::zeros([i, o], device)),
            bias: Some(Param::from_tensor({
                Tensor::from_data(TensorData::new(vec![1f32, 0., 0., 0., 1., 0.], [6]), device)
            })),
        };
        PoseHead {
            pts_mlp1: ConvPair::new(3, self.pts_hidden, self.pts_out, device),
            pts_mlp2: ConvPair::new(3, self.pts_hidden, self.pts_out, device),
            pose_mlp1: ConvPair::new(
                2 * self.pts_out + self.features,
                self.pose_hidden,
                self.pose_local,
                device,
            ),
            pose_mlp2: ConvPair::new(
                2 * self.pose_local,
                self.pose_global,
                self.pose_global,
                device,
            ),
            film_kpt,
            film_global,
            rotation_estimator: rotation,
            translation_estimator: Estimator::new(self.pose_global, &self.est_hidden, 3, device),
            size_estimator: Estimator::new(self.pose_global, &self.est_hidden, 3, device),
            multi_view_aggregation: self.multi_view_aggregation,
            eps: self.eps,
        }
    }
}

impl PoseHead {
    /// Whether the head pools all views into one pose.
    pub fn multi_view(&self) -> bool {
        self.multi_view_aggregation
    }

    /// Pose from `kpt_nocs`, `kpt_3d` (`[B, S, M, 3]`) and `kpt_feat` (`[B, S, M, C]`), with the
    /// point-cloud `center` `[B, S, 1, 3]` added to the translation and FiLM on `z_obj`
    /// `[B, S, d_obj]` when given. Multi-view mode (S > 1) uses all S·M keypoints, frame 0's
    /// embedding and centre, and repeats the pose over the views.
    pub fn forward(
        &self,
        kpt_nocs: Tensor<4>,
        kpt_3d: Tensor<4>,
        kpt_feat: Tensor<4>,
        center: Option<Tensor<4>>,
        z_obj: Option<Tensor<3>>,
    ) -> ObjectPose {
        let [b, s, m, _] = kpt_3d.dims();
        let c = kpt_feat.dims()[3];
        let mv = self.multi_view_aggregation && s > 1;
        let (n, l) = if mv { (b, s * m) } else { (b * s, m) };
        let nocs = kpt_nocs.reshape([n, l, 3]);
        let pts = kpt_3d.reshape([n, l, 3]);
        let feat = kpt_feat.reshape([n, l, c]);
        let z = z_obj.map(|z| {
            let d = z.dims()[2];
            if mv {
                z.narrow(1, 0, 1).reshape([b, d])
            } else {
                z.reshape([b * s, d])
            }
        });
        let p1 = self.pts_mlp1.forward(pts.swap_dims(1, 2));
        let p2 = self.pts_mlp2.forward(nocs.swap_dims(1, 2));
        let mut x = self
            .pose_mlp1
            .forward(Tensor::cat(vec![p1, feat.swap_dims(1, 2), p2], 1));
        let local = x.dims()[1];
        if let Some(z) = &z {
            let f = self.film_kpt.forward(z.clone());
            let gamma = f
                .clone()
                .narrow(1, 0, local)
                .reshape([n, local, 1])
                .expand([n, local, l]);
            let beta = f
                .narrow(1, local, local)
                .reshape([n, local, 1])
                .expand([n, local, l]);
            x = gamma * x + beta;
        }
        let global = x.clone().mean_over(2).expand([n, local, l]);
        let pooled = self
            .pose_mlp2
            .forward(Tensor::cat(vec![x, global], 1))
            .mean_over(2);
        let g = pooled.dims()[1];
        let mut v = pooled.reshape([n, g]);
        if let Some(z) = &z {
            let f = self.film_global.forward(z.clone());
            v = f.clone().narrow(1, 0, g) * v + f.narrow(1, g, g);
        }
        let r6 = self.rotation_estimator.forward(v.clone());
        let rot = rotation_6d_to_matrix(r6.clone());
        let t = self.translation_estimator.forward(v.clone());
        let size = self.size_estimator.forward(v);
        let (rotation, mut translation, size) = if mv {
            (
                rot.reshape([b, 1, 3, 3]).expand([b, s, 3, 3]),
                t.reshape([b, 1, 3]).expand([b, s, 3]),
                size.reshape([b, 1, 3]).expand([b, s, 3]),
            )
        } else {
            (
                rot.reshape([b, s, 3, 3]),
                t.reshape([b, s, 3]),
                size.reshape([b, s, 3]),
            )
        };
        if let Some(center) = center {
            let centre = if mv {
                center.narrow(1, 0, 1).reshape([b, 1, 3]).expand([b, s, 3])
            } else {
                center.reshape([b, s, 3])
            };
            translation = translation + centre;
        }
        let scale = size.clone().abs().mean_over(2).clamp_min(self.eps);
        ObjectPose::new(rotation, translation, size, scale, r6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn identity_rotation_at_init_and_broadcast_in_multi_view() {
        let device = Device::flex();
        let head = PoseHeadConfig::new(8, 6)
            .with_pts_hidden(4)
            .with_pts_out(4)
            .with_pose_hidden(16)
            .with_pose_local(8)
            .with_pose_global(16)
            .with_film_hidden(8)
            .with_est_hidden(vec![16, 8])
            .init(&device);
        let r = || Tensor::<4>::random([2, 3, 5, 3], Distribution::Normal(0.0, 0.2), &device);
        let feat = Tensor::<4>::random([2, 3, 5, 8], Distribution::Normal(0.0, 1.0), &device);
        let z = Tensor::<3>::random([2, 3, 6], Distribution::Normal(0.0, 1.0), &device);
        let pose = head.forward(r(), r(), feat, None, Some(z));
        let rot = pose
            .rotation
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for frame in rot.chunks(9) {
            for (k, v) in frame.iter().enumerate() {
                let id = if k % 4 == 0 { 1.0 } else { 0.0 };
                assert!((v - id).abs() < 1e-6);
            }
        }
        let t = pose.translation.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(&t[0..3], &t[3..6], "multi-view: one pose per sample");
        assert_eq!(pose.transform.dims(), [2, 3, 4, 4]);
    }
}
