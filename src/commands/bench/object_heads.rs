//! The object branch alone at the paper's widths, the case `scripts/bench/object_bench.py` runs
//! with the reference modules: keypoints, fusion, cross-frame attention, object embedding, NOCS,
//! pose head and reconstructor, from the projected features and the centred points.

use anyhow::{Result, ensure};
use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use clap::Args;

use super::{median_seconds, peak_memory_mib};
use opt_model::opt_pose::{
    BranchPoints, ForwardMode, OptPoseConfig, OptPoseInput, OptPoseOutput, PointFeatures,
};

#[derive(Args, Debug)]
pub struct ObjectHeadsArgs {
    /// Samples per batch B.
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Frames per sample S.
    #[arg(long, default_value_t = 2)]
    frames: usize,
    /// Sampled pixels per frame K.
    #[arg(long, default_value_t = 1024)]
    points: usize,
    /// Keypoints M (the paper's 128).
    #[arg(long, default_value_t = 128)]
    keypoints: usize,
    /// Timed runs (after one warm-up run).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

/// Side of the square crop the branch's inputs are drawn from: K pixels must fit in it.
const CROP: usize = 56;

pub(super) fn object_heads(args: ObjectHeadsArgs, device: &Device) -> Result<()> {
    ensure!(
        args.batch > 0 && args.frames > 0 && args.runs > 0 && args.keypoints > 0,
        "--batch, --frames, --keypoints and --runs must be at least 1"
    );
    ensure!(
        (1..=CROP * CROP).contains(&args.points),
        "--points must be between 1 and {}",
        CROP * CROP
    );
    // The paper's object branch; the stages before it (which only make its inputs here) tiny.
    let tiny = OptPoseConfig::tiny();
    let config = OptPoseConfig {
        vggt: tiny.vggt,
        sonata: tiny.sonata,
        num_keypoints: args.keypoints,
        absolute_scale: None,
        relative_scale: None,
        ..OptPoseConfig::paper()
    };
    config.validate().map_err(anyhow::Error::msg)?;
    let forward = run(&config, &args, device, false)?;
    let step = run(&config, &args, &device.clone().autodiff(), true)?;
    let sizes = format!(
        "B {} x S {}, K {}, M {}, D {}",
        args.batch, args.frames, args.points, args.keypoints, config.feature_dim
    );
    println!("object heads forward on {device:?}: {sizes}: median {forward:.3} s/forward");
    println!(
        "object heads forward+backward: {sizes}: median {step:.3} s/step (median of {}), peak memory {:.0} MiB",
        args.runs,
        peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}

/// The median seconds of the branch's forward (`backward`: forward + backward of the sum of
/// its outputs' mean squares) on `device`.
fn run(
    config: &OptPoseConfig,
    args: &ObjectHeadsArgs,
    device: &Device,
    backward: bool,
) -> Result<f64> {
    let (b, s, k) = (args.batch, args.frames, args.points);
    let model = config.init(device);
    // One whole forward on the plain device makes the branch's inputs (under autodiff its graph
    // would stay alive beside the timed runs'); then most are replaced by the PyTorch side's
    // distributions: N(0, 1) features (leaves that take a gradient), points in a 12 cm cube
    // 0.6 m away.
    let (plain_model, plain) = match backward {
        true => (model.valid(), device.clone().inner()),
        false => (model.clone(), device.clone()),
    };
    let images = Tensor::<5>::random(
        [b, s, 3, CROP, CROP],
        Distribution::Uniform(0.0, 1.0),
        &plain,
    );
    let mut plain_input = OptPoseInput::new(images.clone());
    plain_input.num_points = k;
    let OptPoseOutput {
        points, features, ..
    } = plain_model.forward(plain_input, ForwardMode::Eval { seed: 0 });
    let input = OptPoseInput::new(Tensor::from_data(images.into_data(), device));
    let mut points = points_on(points, device);
    let half = config.feature_dim / 2;
    let leaf = |t: Tensor<3>| if backward { t.require_grad() } else { t };
    let normal = || Tensor::<3>::random([b * s, half, k], Distribution::Normal(0.0, 1.0), device);
    let features = PointFeatures {
        visual_feats: Tensor::from_data(features.visual_feats.into_data(), device),
        rgb_local: leaf(normal()),
        geometric: Tensor::from_data(features.geometric.into_data(), device),
        sonata: None,
        pts_local: leaf(normal()),
    };
    points.centred = Tensor::random([b * s, k, 3], Distribution::Uniform(-0.06, 0.06), device);
    points.center_pm = Tensor::<1>::from_floats([0.0, 0.0, 0.6], device)
        .reshape([1, 1, 1, 3])
        .expand([b, s, 1, 3]);
    median_seconds(1, args.runs, |_| {
        let object = model.object_prediction(&input, &points, &features, None);
        let loss = output_loss(&object);
        if backward {
            let grads = loss.backward();
            let g = super::pose_head_gradient(&model, &grads)?;
            ensure!(g.is_finite(), "non-finite gradient");
        } else {
            ensure!(loss.into_scalar::<f32>().is_finite(), "non-finite output");
        }
        Ok(())
    })
}

/// `p`'s tensors copied to `device`.
fn points_on(p: BranchPoints, device: &Device) -> BranchPoints {
    fn on<const D: usize>(t: Tensor<D>, device: &Device) -> Tensor<D> {
        Tensor::from_data(t.into_data(), device)
    }
    BranchPoints {
        choose: Tensor::from_data(p.choose.into_data(), device),
        camera_points_dense: on(p.camera_points_dense, device),
        normals_dense: on(p.normals_dense, device),
        points_pm: on(p.points_pm, device),
        points_cam: on(p.points_cam, device),
        colors: on(p.colors, device),
        normals: on(p.normals, device),
        branch_points: on(p.branch_points, device),
        center_pm: on(p.center_pm, device),
        centred: on(p.centred, device),
    }
}

/// The sum of the mean squares of NOCS, the embedding, the pose and the reconstruction.
fn output_loss(object: &opt_model::opt_pose::ObjectPrediction) -> Tensor<1> {
    let r = &object.reconstruction;
    let p = &object.pose;
    object.nocs.clone().square().mean()
        + object.z_obj.clone().square().mean()
        + p.rotation.clone().square().mean()
        + p.translation.clone().square().mean()
        + p.size.clone().square().mean()
        + r.model.clone().square().mean()
        + r.delta.clone().square().mean()
}
