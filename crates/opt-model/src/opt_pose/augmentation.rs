//! The reference's keypoint pose augmentation (`generate_augmentation`): in training, the pose
//! head and the reconstructor read the keypoints under a random rigid-and-scale perturbation, and
//! their outputs are mapped back.

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Matrix3;
use rand::Rng;

use crate::object::ObjectPose;

/// The reference's `generate_augmentation` for `n` samples: rotation `Rz·Ry·Rx` with angles in
/// ±20°, translation in ±2 cm, scale in [0.8, 1.2]. Returns row-major rotations `[n·9]`,
/// translations `[n·3]`, scales `[n]`.
pub fn generate_augmentation(n: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut rot, mut trans, mut scale) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        for _ in 0..3 {
            trans.push(rng.random::<f32>() * 0.04 - 0.02);
        }
        let a: Vec<f64> = (0..3)
            .map(|_| ((rng.random::<f32>() * 40.0 - 20.0) as f64).to_radians())
            .collect();
        let rx = Matrix3::new(
            1.0,
            0.0,
            0.0,
            0.0,
            a[0].cos(),
            -a[0].sin(),
            0.0,
            a[0].sin(),
            a[0].cos(),
        );
        let ry = Matrix3::new(
            a[1].cos(),
            0.0,
            a[1].sin(),
            0.0,
            1.0,
            0.0,
            -a[1].sin(),
            0.0,
            a[1].cos(),
        );
        let rz = Matrix3::new(
            a[2].cos(),
            -a[2].sin(),
            0.0,
            a[2].sin(),
            a[2].cos(),
            0.0,
            0.0,
            0.0,
            1.0,
        );
        let r = rz * ry * rx;
        for i in 0..3 {
            for j in 0..3 {
                rot.push(r[(i, j)] as f32);
            }
        }
        scale.push(rng.random::<f32>() * 0.4 + 0.8);
    }
    (rot, trans, scale)
}

/// A keypoint pose augmentation of `[B, S]` frames as tensors: rotation `[B, S, 3, 3]`,
/// translation `[B, S, 1, 3]`, scale `[B, S, 1]`.
pub(super) struct Augmentation {
    pub(super) rotation: Tensor<4>,
    pub(super) translation: Tensor<4>,
    pub(super) scale: Tensor<3>,
}

impl Augmentation {
    /// Shared over the views (multi-view aggregation) or per frame.
    pub(super) fn draw(
        b: usize,
        s: usize,
        shared: bool,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Self {
        let n = if shared { b } else { b * s };
        let (r, t, k) = generate_augmentation(n, rng);
        let rotation = Tensor::<3>::from_data(TensorData::new(r, [n, 3, 3]), device);
        let translation = Tensor::<2>::from_data(TensorData::new(t, [n, 3]), device);
        let scale = Tensor::<1>::from_data(TensorData::new(k, [n]), device);
        let frames = if shared { 1 } else { s };
        Self {
            rotation: rotation.reshape([b, frames, 3, 3]).expand([b, s, 3, 3]),
            translation: translation.reshape([b, frames, 1, 3]).expand([b, s, 1, 3]),
            scale: scale.reshape([b, frames, 1]).expand([b, s, 1]),
        }
    }

    /// `(p − t) / s · R` for row vectors `[B, S, N, 3]`.
    pub(super) fn apply(&self, p: Tensor<4>) -> Tensor<4> {
        let [b, s, n, _] = p.dims();
        let t = self.translation.clone().expand([b, s, n, 3]);
        let k = self
            .scale
            .clone()
            .unsqueeze_dim::<4>(3)
            .expand([b, s, n, 3]);
        ((p - t) / k).matmul(self.rotation.clone())
    }

    /// Maps an augmented-frame pose back: `R ← δR·R`, `t ← δt + δs·δR·t`, size and scale × δs.
    pub(super) fn undo(&self, pose: ObjectPose) -> ObjectPose {
        let a = self;
        let [b, s, _, _] = pose.rotation.dims();
        let rotation = a.rotation.clone().matmul(pose.rotation);
        let t = a
            .rotation
            .clone()
            .matmul(pose.translation.unsqueeze_dim::<4>(3))
            .reshape([b, s, 3]);
        let translation =
            a.translation.clone().reshape([b, s, 3]) + t * a.scale.clone().expand([b, s, 3]);
        let size = pose.size * a.scale.clone().expand([b, s, 3]);
        let scale = pose.scale * a.scale.clone();
        ObjectPose::new(rotation, translation, size, scale, pose.r6)
    }

    /// Points `[N, n, 3]` of the augmented frame (N = B·S) mapped back: `p·δRᵀ·δs + δt`.
    pub(super) fn undo_points(&self, p: Tensor<3>) -> Tensor<3> {
        let [bs, n, _] = p.dims();
        let r_t = self.rotation.clone().reshape([bs, 3, 3]).swap_dims(1, 2);
        let sc = self.scale.clone().reshape([bs, 1, 1]).expand([bs, n, 3]);
        let tr = self
            .translation
            .clone()
            .reshape([bs, 1, 3])
            .expand([bs, n, 3]);
        p.matmul(r_t) * sc + tr
    }
}
