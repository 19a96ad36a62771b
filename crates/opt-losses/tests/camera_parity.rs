//! `camera_loss` against every `vggt_camera_loss*` case of fixtures/opt-losses: the valid-batch
//! rule, the GT encoding, every term and the gradients of each w.r.t. every input.

use burn::tensor::Tensor;
use opt_fixtures::{Case, Values, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_geometry::ImageSize;
use opt_losses::{CameraLossConfig, RegressionKind, camera_loss, valid_camera_batches};

#[test]
fn camera_loss_matches_every_case() {
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "vggt_camera_loss") {
        let args = &meta["args"];
        let n = args["n_stages"].as_u64().expect("n_stages") as usize;
        let hw = args["image_hw"].as_array().expect("image_hw");
        let image = ImageSize::new(
            hw[0].as_u64().unwrap() as usize,
            hw[1].as_u64().unwrap() as usize,
        );
        let cfg = &args["camera_cfg"];
        let defaults = &args["defaults_used"];
        let num = |v: &serde_json::Value, k: &str| {
            v[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"))
        };
        let kind = match cfg["loss_type"].as_str().unwrap_or("l1") {
            "l1" => RegressionKind::L1,
            "l2" => RegressionKind::L2,
            other => panic!("{name}: loss_type {other}"),
        };
        let config = CameraLossConfig::new()
            .with_gamma(num(defaults, "gamma"))
            .with_weight_trans(num(defaults, "weight_trans"))
            .with_weight_rot(num(defaults, "weight_rot"))
            .with_weight_focal(num(defaults, "weight_focal"))
            .with_kind(kind);
        let device = opt_fixtures::device().autodiff();
        let masks = io.bool_tensor::<4>("in.point_masks", &device);
        let valid = valid_camera_batches(masks);
        let want_valid = match &io.tensors["out.valid_batch_mask"].values {
            Values::Bool(v) => v.clone(),
            other => panic!("{name}: valid_batch_mask is {other:?}"),
        };
        assert_eq!(valid, want_valid, "{name}: valid batch elements");

        let run = || {
            let stages: Vec<Tensor<3>> = (0..n)
                .map(|i| {
                    io.tensor::<3>(&format!("in.pose_enc_list.{i}"), &device)
                        .require_grad()
                })
                .collect();
            let ext: Tensor<4> = io.tensor("in.extrinsics", &device).require_grad();
            let intr: Tensor<4> = io.tensor("in.intrinsics", &device).require_grad();
            let loss = camera_loss(&stages, &valid, ext.clone(), intr.clone(), image, &config);
            (loss, stages, ext, intr)
        };
        let (loss, ..) = run();
        for (key, t) in [
            ("loss_camera", loss.total),
            ("loss_T", loss.translation),
            ("loss_R", loss.rotation),
            ("loss_FL", loss.focal),
        ] {
            assert_close(
                &format!("{name} out.{key}"),
                &values(t),
                &io.f32(&format!("out.{key}")),
                1e-6,
                1e-5,
            );
        }
        let gt = opt_geometry::batched::pose_encoding_from_cameras(
            io.tensor("in.extrinsics", &opt_fixtures::device()),
            io.tensor("in.intrinsics", &opt_fixtures::device()),
            image,
        );
        assert_close(
            &format!("{name} out.gt_pose_encoding"),
            &values(gt),
            &io.f32("out.gt_pose_encoding"),
            1e-6,
            1e-5,
        );

        for (prefix, pick) in [
            ("grad", 0usize),
            ("grad_loss_T", 1),
            ("grad_loss_R", 2),
            ("grad_loss_FL", 3),
        ] {
            let (loss, stages, ext, intr) = run();
            let target = [loss.total, loss.translation, loss.rotation, loss.focal][pick].clone();
            let grads = target.backward();
            let mut got: Vec<(String, Option<Vec<f32>>)> = stages
                .iter()
                .enumerate()
                .map(|(i, s)| (format!("pose_enc_list.{i}"), s.grad(&grads).map(values)))
                .collect();
            got.push(("extrinsics".into(), ext.grad(&grads).map(values)));
            got.push(("intrinsics".into(), intr.grad(&grads).map(values)));
            for (input, g) in got {
                let key = format!("{prefix}.{input}");
                assert_grad_close(&format!("{name} {key}"), g, &io.f32(&key));
            }
        }
    }
}
