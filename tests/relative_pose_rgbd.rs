//! The RGB-D relative pose of the evaluation (`OptPoseOutput::relative_poses_rgbd`) on a loaded
//! synthetic pair: with the model's point map replaced by the true one (anchor camera frame, an
//! arbitrary VGGT-like scale and offset) it returns the ground-truth relative pose of the crops'
//! objects — the pixel layout, the crop intrinsics and the sensor depth are wired right.

use std::sync::Arc;

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Vector3;
use opt_data::crop::CropConfig;
use opt_data::pipeline::{MultiViewDataset, OptPoseBatcher, SyntheticSource, group_consecutive};
use opt_data::synth::SynthConfig;
use opt_geometry::{ImageSize, RelativeRansac};
use opt_model::opt_pose::{ForwardMode, OptPoseConfig};
use opt_train::model_input;

fn host(t: burn::tensor::TensorData) -> Vec<f32> {
    t.convert::<f32>().try_into_vec::<f32>().unwrap()
}

#[test]
fn the_true_point_map_gives_the_true_relative_pose() {
    let synth = SynthConfig {
        size: ImageSize::new(96, 128),
        views: 2,
        distractors: 0,
        ..SynthConfig::default()
    };
    let source = Arc::new(SyntheticSource::new(synth, 2, 3));
    let groups = group_consecutive(source.as_ref(), 2).unwrap();
    let set = MultiViewDataset::new(
        source,
        groups,
        CropConfig {
            size: 56,
            ..CropConfig::default()
        },
        64,
        None,
        0,
    );
    let items: Vec<_> = (0..set.len()).map(|i| set.get(i, 0).unwrap()).collect();
    let device = Device::flex();
    let batch = OptPoseBatcher.batch(items.clone(), &device);
    let mut out = OptPoseConfig::tiny()
        .init(&device)
        .forward(model_input(&batch), ForwardMode::Eval { seed: 0 });
    let [b, s, h, w] = batch.depth.dims();
    let depth = host(batch.depth.clone().into_data());
    let k = host(batch.intrinsics.clone().into_data());
    let mut points = vec![0f32; b * s * h * w * 3];
    let (scale, offset) = (0.37, Vector3::new(0.05, -0.02, 0.1));
    let mut truths = Vec::new();
    for (i, item) in items.iter().enumerate() {
        let (a, q) = (&item.views[0].object, &item.views[1].object);
        // Object motion anchor camera → query camera: T_q · T_a⁻¹.
        let r = q.rotation * a.rotation.transpose();
        let t = q.translation - r * a.translation;
        truths.push((r, t));
        for f in 0..s {
            let kk = &k[(i * s + f) * 9..];
            for p in 0..h * w {
                let z = depth[(i * s + f) * h * w + p] as f64;
                let (u, v) = ((p % w) as f64, (p / w) as f64);
                let x = Vector3::new(
                    (u - kk[2] as f64) * z / kk[0] as f64,
                    (v - kk[5] as f64) * z / kk[4] as f64,
                    z,
                );
                let in_anchor = if f == 0 { x } else { r.transpose() * (x - t) };
                let pm = in_anchor * scale + offset;
                let o = ((i * s + f) * h * w + p) * 3;
                for c in 0..3 {
                    points[o + c] = pm[c] as f32;
                }
            }
        }
    }
    out.geometry.world_points =
        Tensor::from_data(TensorData::new(points, [b, s, h, w, 3]), &device);
    out.geometry.world_points_conf = Tensor::ones([b, s, h, w], &device);
    let poses = out.relative_poses_rgbd(
        batch.depth.clone(),
        batch.intrinsics.clone(),
        batch.masks.clone(),
        &RelativeRansac::default(),
    );
    assert_eq!(poses.len(), b);
    for (i, (r, t)) in truths.iter().enumerate() {
        // The two views really differ.
        assert!(opt_geometry::geodesic_angle(r, &nalgebra::Matrix3::identity()) > 0.05);
        let got = poses[i][0].as_ref().unwrap();
        let angle = opt_geometry::geodesic_angle(&got.relative.rotation, r);
        assert!(angle < 1e-4, "sample {i}: {angle} rad");
        assert!(
            (got.relative.translation - t).norm() < 1e-4,
            "sample {i}: {} vs {t}",
            got.relative.translation
        );
        assert!((got.calibration.scale - 1.0 / scale).abs() < 1e-4);
    }
}
