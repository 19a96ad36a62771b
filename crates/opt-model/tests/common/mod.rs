//! Inputs and a loss shared by the whole-model tests (each test file includes this module).
#![allow(dead_code)]

use burn::tensor::{Device, Distribution, Tensor};
use opt_kernels::reduce::Reductions;
use opt_model::opt_pose::{OptPoseInput, OptPoseOutput};

pub const H: usize = 56;
pub const W: usize = 56;
pub const K: usize = 32;

pub fn batch(b: usize, s: usize, device: &Device, rgbd: bool) -> OptPoseInput {
    let images = Tensor::<5>::random([b, s, 3, H, W], Distribution::Uniform(0.0, 1.0), device);
    // A centred square object mask.
    let mut mask = vec![0f32; b * s * H * W];
    for f in 0..b * s {
        for r in 14..42 {
            for c in 14..42 {
                mask[f * H * W + r * W + c] = 1.0;
            }
        }
    }
    let masks = Tensor::<4>::from_data(burn::tensor::TensorData::new(mask, [b, s, H, W]), device);
    let mut input = OptPoseInput::new(images);
    input.masks = Some(masks);
    input.num_points = K;
    if rgbd {
        input.sensor_depth = Some(Tensor::random(
            [b, s, H, W],
            Distribution::Uniform(0.6, 0.9),
            device,
        ));
    }
    input
}

/// A scalar touching every output, so every used parameter gets a gradient (`mean_all`: Burn's
/// `mean` is wrong for strided views on CubeCL, `opt_kernels::reduce`).
pub fn everything(out: &OptPoseOutput) -> Tensor<1> {
    let mut total = out.object.nocs.clone().mean_all()
        + out.object.pose.rotation.clone().mean_all()
        + out.object.pose.translation.clone().mean_all()
        + out.object.pose.size.clone().mean_all()
        + out.object.reconstruction.model.clone().mean_all()
        + out.object.z_obj.clone().mean_all()
        + out.geometry.depth.clone().mean_all()
        + out.geometry.depth_conf.clone().mean_all()
        + out.geometry.world_points.clone().mean_all()
        + out.geometry.world_points_conf.clone().mean_all()
        + out.geometry.pose_enc.last().unwrap().clone().mean_all();
    if let Some(abs) = &out.absolute_scale {
        total = total + abs.translation.clone().mean_all() + abs.size.clone().mean_all();
    }
    if let Some(rel) = &out.relative_scale {
        total = total + rel.log_scale.clone().mean_all() + rel.confidence.clone().mean_all();
    }
    total
}
