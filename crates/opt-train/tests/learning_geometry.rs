//! The geometry pretraining stage learns: a few dozen optimizer steps of VGGT alone
//! (`OptPose::forward_geometry`, the camera, depth and point-map terms) on a fixed synthetic
//! batch reduce the point-map error after scale alignment, the depth error and the camera
//! error — measured with the validation's metrics, not only the loss.
//!
//! Alone in its binary: the initialisation is seeded through the device's global RNG.

use burn::data::dataloader::batcher::Batcher;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use opt_data::pipeline::{OptPoseBatch, OptPoseBatcher};
use opt_model::opt_pose::OptPose;
use opt_train::geometry_metrics::{GeometryAccuracy, normalised_ground_truth};
use opt_train::objective::geometry_objective;
use opt_train::{model_config, model_input};

mod common;
use common::{config, synthetic_items};

fn accuracy(model: &OptPose, batch: &OptPoseBatch) -> std::collections::BTreeMap<String, f64> {
    let out = model.forward_geometry(&model_input(batch));
    let (norm, valid) = normalised_ground_truth(batch);
    let [b, s, h, w, _] = out.depth.dims();
    let mut acc = GeometryAccuracy::default();
    acc.depth.add(
        out.depth.reshape([b, s, h, w]),
        norm.depths,
        valid.clone(),
        batch.masks.clone(),
    );
    acc.camera.add(out.extrinsics, norm.extrinsics);
    acc.points.add(out.world_points, norm.world_points, valid);
    acc.summary().into_iter().collect()
}

#[test]
fn a_few_dozen_geometry_steps_reduce_the_point_depth_and_camera_errors() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), &["run.stage=\"geometry\"".into()]);
    let items = synthetic_items(2, 11);
    let device = Device::flex().autodiff();
    let batch = OptPoseBatcher.batch(items, &device);
    let mcfg = model_config(&cfg).unwrap();
    device.seed(3);
    let mut model = mcfg.init(&device);
    let before = accuracy(&model, &batch);
    let mut optim = AdamWConfig::new().with_weight_decay(1e-2).init();
    let mut losses = Vec::new();
    for _ in 0..40 {
        let out = model.forward_geometry(&model_input(&batch));
        let obj = geometry_objective(&out, &batch, &cfg);
        let names: Vec<String> = obj.scalars().into_iter().map(|(k, _)| k).collect();
        for term in ["loss_camera", "loss_depth_total", "loss_point_total"] {
            assert!(names.iter().any(|n| n == term), "{term} missing: {names:?}");
        }
        assert!(
            !names
                .iter()
                .any(|n| n.starts_with("loss_pose") || n.contains("nocs")),
            "object terms in the geometry stage: {names:?}"
        );
        let total = obj.total().unwrap();
        losses.push(total.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(total.backward(), &model);
        model = optim.step(1e-3, model, grads);
    }
    let after = accuracy(&model, &batch);
    let show = format!("before {before:?}\nafter {after:?}\nlosses {losses:?}");
    eprintln!("{show}");
    assert!(losses[39] < 0.5 * losses[0], "{show}");
    assert!(
        after["point_error_aligned"] < 0.5 * before["point_error_aligned"],
        "{show}"
    );
    assert!(after["depth_abs_rel"] < before["depth_abs_rel"], "{show}");
    assert!(after["camera_trans"] < before["camera_trans"], "{show}");
}
