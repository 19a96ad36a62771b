//! Visual–geometric fusion of keypoint features (reference: `opt/models/vggt.py ::
//! VisualGeoFeatureFusion` / `VisualGeoFusionBlock`, AG-Pose's `GAFA_block`): each block lets a
//! keypoint gather its k nearest points (position-encoded offsets, cosine-attention at τ = 5),
//! then mixes in the global keypoint context and the keypoint layout.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Int, Tensor};
use opt_kernels::reduce::Reductions;
use opt_kernels::relu;

use crate::layers::{batched_linear, conv1d};

/// Configuration of a [`VisualGeoFusion`] (OPT: k = 8, 16, 32; width 256).
#[derive(Config, Debug)]
pub struct VisualGeoFusionConfig {
    /// Neighbour count of each block, in order.
    pub k_list: Vec<usize>,
    /// Feature width D.
    pub d_model: usize,
    /// Hidden width of the position encoders (a literal 64 in the reference).
    #[config(default = 64)]
    pub pos_hidden: usize,
    /// Temperature dividing the cosine similarities.
    #[config(default = 5.0)]
    pub tau: f64,
}

/// `Linear(3, h) → ReLU → Linear(h, D) → ReLU → Linear(D, D)` (reference indices 0, 2, 4).
#[derive(Module, Debug)]
pub struct PositionEncoder {
    /// `3 → h`.
    pub l_0: Linear,
    /// `h → D`.
    pub l_2: Linear,
    /// `D → D`.
    pub l_4: Linear,
}

impl PositionEncoder {
    fn new(hidden: usize, d: usize, device: &Device) -> Self {
        Self {
            l_0: LinearConfig::new(3, hidden).init(device),
            l_2: LinearConfig::new(hidden, d).init(device),
            l_4: LinearConfig::new(d, d).init(device),
        }
    }

    /// `[..., 3] → [..., D]`.
    pub fn forward<const N: usize>(&self, x: Tensor<N>) -> Tensor<N> {
        let hidden = relu(batched_linear(&self.l_0, x));
        batched_linear(&self.l_4, relu(batched_linear(&self.l_2, hidden)))
    }
}

/// One fusion block.
#[derive(Module, Debug)]
pub struct VisualGeoFusionBlock {
    /// `fc_in.0`: Conv1d D → D.
    pub fc_in_0: Conv1d,
    /// `fc_in.1`: BatchNorm1d.
    pub fc_in_1: BatchNorm,
    /// `fc_in.3`: Conv1d D → D.
    pub fc_in_3: Conv1d,
    /// Offsets keypoint − neighbour → D.
    pub fc_delta: PositionEncoder,
    /// `fc_delta_1.0`: `[neighbour feature, offset code]` 2D → D.
    pub fc_delta_1_0: Linear,
    /// `fc_delta_1.2`: D → D.
    pub fc_delta_1_2: Linear,
    /// Offsets between keypoints → D.
    pub fc_delta_l: PositionEncoder,
    /// Absolute keypoint position → D.
    pub fc_delta_abs: PositionEncoder,
    /// `fuse_mlp.0`: Conv1d 3D → D.
    pub fuse_mlp_0: Conv1d,
    /// `fuse_mlp.1`.
    pub fuse_mlp_1: BatchNorm,
    /// `fuse_mlp.3`: Conv1d D → D.
    pub fuse_mlp_3: Conv1d,
    /// `fuse_mlp.4`.
    pub fuse_mlp_4: BatchNorm,
    /// `out_mlp.0`: D → D.
    pub out_mlp_0: Linear,
    /// `out_mlp.2`: D → D.
    pub out_mlp_2: Linear,
    k: usize,
    tau: f64,
}

/// The stack of fusion blocks.
#[derive(Module, Debug)]
pub struct VisualGeoFusion {
    /// One block per neighbour count.
    pub fusion_blocks: Vec<VisualGeoFusionBlock>,
}

fn conv(i: usize, o: usize, device: &Device) -> Conv1d {
    Conv1dConfig::new(i, o, 1).init(device)
}

impl VisualGeoFusionConfig {
    /// Builds the module.
    pub fn init(&self, device: &Device) -> VisualGeoFusion {
        let d = self.d_model;
        let bn = || BatchNormConfig::new(d).init(device);
        VisualGeoFusion {
            fusion_blocks: self
                .k_list
                .iter()
                .map(|&k| VisualGeoFusionBlock {
                    fc_in_0: conv(d, d, device),
                    fc_in_1: bn(),
                    fc_in_3: conv(d, d, device),
                    fc_delta: PositionEncoder::new(self.pos_hidden, d, device),
                    fc_delta_1_0: LinearConfig::new(2 * d, d).init(device),
                    fc_delta_1_2: LinearConfig::new(d, d).init(device),
                    fc_delta_l: PositionEncoder::new(self.pos_hidden, d, device),
                    fc_delta_abs: PositionEncoder::new(self.pos_hidden, d, device),
                    fuse_mlp_0: conv(3 * d, d, device),
                    fuse_mlp_1: bn(),
                    fuse_mlp_3: conv(d, d, device),
                    fuse_mlp_4: bn(),
                    out_mlp_0: LinearConfig::new(d, d).init(device),
                    out_mlp_2: LinearConfig::new(d, d).init(device),
                    k,
                    tau: self.tau,
                })
                .collect(),
        }
    }
}

/// Indices `[B, M, k]` of the `k` points nearest to each keypoint (ascending distance), the
/// reference's `dis_mat.argsort()[:, :, :k]`. `keypoints` `[B, M, 3]`, `points` `[B, N, 3]`.
pub fn knn_indices(keypoints: Tensor<3>, points: Tensor<3>, k: usize) -> Tensor<3, Int> {
    let [b, m, _] = keypoints.dims();
    let n = points.dims()[1];
    let d = (keypoints.detach().unsqueeze_dim::<4>(2) - points.detach().unsqueeze_dim::<4>(1))
        .square()
        .sum_over(3)
        .reshape([b, m, n]);
    d.argsort(2).narrow(2, 0, k.min(n))
}

/// `values` `[B, N, C]` at `indices` `[B, M, k]` → `[B, M, k, C]` (the reference's
/// `index_points`).
pub fn gather_points(values: Tensor<3>, indices: Tensor<3, Int>) -> Tensor<4> {
    let [b, m, k] = indices.dims();
    let c = values.dims()[2];
    crate::layers::gather_rows(values, indices.reshape([b, m * k])).reshape([b, m, k, c])
}

impl VisualGeoFusionBlock {
    /// `kpt_feature` `[B, M, D]`, `kpt_3d` `[B, M, 3]`, `pts_feature` `[B, N, D]`, `pts`
    /// `[B, N, 3]` → `[B, M, D]`.
    pub fn forward(
        &self,
        kpt_feature: Tensor<3>,
        kpt_3d: Tensor<3>,
        pts_feature: Tensor<3>,
        pts: Tensor<3>,
    ) -> Tensor<3> {
        let [b, m, d] = kpt_feature.dims();
        let idx = knn_indices(kpt_3d.clone(), pts.clone(), self.k);
        let k = idx.dims()[2];
        let knn_xyz = gather_points(pts, idx.clone());
        let knn_feature = gather_points(pts_feature, idx);

        let pre = kpt_feature.clone();
        let x = conv1d(
            &self.fc_in_3,
            relu(
                self.fc_in_1
                    .forward(conv1d(&self.fc_in_0, kpt_feature.swap_dims(1, 2))),
            ),
        ); // [B, D, M]
        let offsets = kpt_3d.clone().unsqueeze_dim::<4>(2).expand([b, m, k, 3]) - knn_xyz;
        let pos = self.fc_delta.forward(offsets);
        let knn_feature = batched_linear(
            &self.fc_delta_1_2,
            relu(batched_linear(
                &self.fc_delta_1_0,
                Tensor::cat(vec![knn_feature, pos], 3),
            )),
        ); // [B, M, k, D]
        let x = x.swap_dims(1, 2).unsqueeze_dim::<4>(2).expand([b, m, k, d]);
        let dot = (x.clone() * knn_feature.clone()).sum_over(3);
        let norms = x.square().sum_over(3).sqrt() * knn_feature.clone().square().sum_over(3).sqrt();
        let sim = dot / norms.clamp_min(1e-8); // [B, M, k, 1]
        let weights = softmax(sim.reshape([b, m, k]) / self.tau, 2);
        let gathered = weights
            .unsqueeze_dim::<4>(2)
            .matmul(knn_feature)
            .reshape([b, m, d]);
        let kf = relu(gathered + pre);

        let pre = kf.clone();
        let pos_abs = self.fc_delta_abs.forward(kpt_3d.clone());
        let pairwise = kpt_3d.clone().unsqueeze_dim::<4>(2).expand([b, m, m, 3])
            - kpt_3d.unsqueeze_dim::<4>(1).expand([b, m, m, 3]);
        let pos_l = pos_abs
            + self
                .fc_delta_l
                .forward(pairwise)
                .mean_over(2)
                .reshape([b, m, d]);
        let global = kf.clone().mean_over(1).expand([b, m, d]);
        let fused_in = Tensor::cat(
            vec![
                kf.swap_dims(1, 2),
                global.swap_dims(1, 2),
                pos_l.swap_dims(1, 2),
            ],
            1,
        );
        let fused = relu(self.fuse_mlp_4.forward(conv1d(
            &self.fuse_mlp_3,
            relu(self.fuse_mlp_1.forward(conv1d(&self.fuse_mlp_0, fused_in))),
        )));
        let kf = relu(fused.swap_dims(1, 2) + pre);
        let pre = kf.clone();
        let out = batched_linear(&self.out_mlp_2, relu(batched_linear(&self.out_mlp_0, kf)));
        relu(pre + out)
    }
}

impl VisualGeoFusion {
    /// Runs every block in turn (the keypoint positions stay fixed).
    pub fn forward(
        &self,
        kpt_feature: Tensor<3>,
        kpt_3d: Tensor<3>,
        pts_feature: Tensor<3>,
        pts: Tensor<3>,
    ) -> Tensor<3> {
        self.forward_blocks(kpt_feature, kpt_3d, pts_feature, pts)
            .pop()
            .expect("the fusion has blocks")
    }

    /// [`VisualGeoFusion::forward`], returning every block's output `[B, M, D]` (the last is
    /// the fusion's output; the input when there is no block).
    pub fn forward_blocks(
        &self,
        kpt_feature: Tensor<3>,
        kpt_3d: Tensor<3>,
        pts_feature: Tensor<3>,
        pts: Tensor<3>,
    ) -> Vec<Tensor<3>> {
        let mut out = Vec::with_capacity(self.fusion_blocks.len());
        let mut f = kpt_feature;
        for block in &self.fusion_blocks {
            f = block.forward(f, kpt_3d.clone(), pts_feature.clone(), pts.clone());
            out.push(f.clone());
        }
        if out.is_empty() {
            out.push(f);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    #[test]
    fn knn_is_ascending_and_gather_picks_rows() {
        let device = Device::flex();
        let pts = Tensor::<3>::from_floats(
            [[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [1.0, 0.0, 0.0]]],
            &device,
        );
        let kpt = Tensor::<3>::from_floats([[[0.9, 0.0, 0.0]]], &device);
        let idx = knn_indices(kpt, pts.clone(), 2);
        let v = idx
            .clone()
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .unwrap();
        assert_eq!(v, vec![2, 0]);
        let g = gather_points(pts, idx)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(g, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let _ = TensorData::new(vec![0f32], [1]);
    }

    #[test]
    fn block_shapes() {
        let device = Device::flex();
        let fusion = VisualGeoFusionConfig::new(vec![2, 4], 8).init(&device);
        let out = fusion.forward(
            Tensor::random([2, 3, 8], Distribution::Normal(0.0, 1.0), &device),
            Tensor::random([2, 3, 3], Distribution::Normal(0.0, 1.0), &device),
            Tensor::random([2, 10, 8], Distribution::Normal(0.0, 1.0), &device),
            Tensor::random([2, 10, 3], Distribution::Normal(0.0, 1.0), &device),
        );
        assert_eq!(out.dims(), [2, 3, 8]);
    }
}
