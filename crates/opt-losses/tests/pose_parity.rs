//! `symmetry_aware_rotation_loss` against every `sym_rot_*` case and `pose_loss` against every
//! `pose_loss_*` case of fixtures/opt-losses: values, per-sample distances and gradients (the
//! soft-min clamp, hard-min branch choice and frame-0 supervision included).

use burn::tensor::Tensor;
use opt_fixtures::{Case, TensorFile, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_geometry::SymmetryCodes;
use opt_losses::{
    PoseLossConfig, PoseTarget, RotationDistance, pose_loss, symmetric_rotation_distances,
    symmetry_aware_rotation_loss,
};

fn distance_kind(name: &str, s: &str) -> RotationDistance {
    match s {
        "geodesic" => RotationDistance::Geodesic,
        "frobenius" => RotationDistance::Frobenius,
        other => panic!("{name}: loss type {other}"),
    }
}

/// Symmetry codes of `in.sym_codes` (`[B, 3]` or `[B, S, 3]`), one per stored row.
fn codes(io: &TensorFile, name: &str) -> Vec<SymmetryCodes> {
    io.i64("in.sym_codes")
        .chunks(3)
        .map(|c| {
            SymmetryCodes::from_codes([c[0], c[1], c[2]]).unwrap_or_else(|e| panic!("{name}: {e}"))
        })
        .collect()
}

#[test]
fn symmetric_rotation_loss_matches_every_case() {
    let cases = cases_with_prefix("opt-losses", "sym_rot_");
    assert!(!cases.is_empty());
    for Case { name, meta, io } in cases {
        let args = &meta["args"];
        let kind = distance_kind(&name, args["loss_type"].as_str().expect("loss_type"));
        let tau = args["soft_min_temperature"].as_f64().expect("tau");
        let codes = codes(&io, &name);
        let device = opt_fixtures::device().autodiff();
        let r_pred: Tensor<4> = io.tensor("in.R_pred", &device).require_grad();
        let r_gt: Tensor<4> = io.tensor("in.R_gt", &device).require_grad();
        let loss = symmetry_aware_rotation_loss(r_pred.clone(), r_gt.clone(), &codes, kind, tau);
        assert_close(
            &format!("{name} out.loss"),
            &values(loss.clone()),
            &io.f32("out.loss"),
            1e-5,
            1e-5,
        );
        let [b, s, _, _] = r_pred.dims();
        let per_row = opt_losses::codes_per_row(&codes, b * s, s);
        let per_sample = symmetric_rotation_distances(
            r_pred.clone().reshape([b * s, 3, 3]),
            r_gt.clone().reshape([b * s, 3, 3]),
            &per_row,
            kind,
            tau,
        );
        assert_close(
            &format!("{name} out.per_sample_loss"),
            &values(per_sample),
            &io.f32("out.per_sample_loss"),
            1e-5,
            1e-5,
        );
        let grads = loss.backward();
        assert_grad_close(
            &format!("{name} grad.R_pred"),
            r_pred.grad(&grads).map(values),
            &io.f32("grad.R_pred"),
        );
        assert_grad_close(
            &format!("{name} grad.R_gt"),
            r_gt.grad(&grads).map(values),
            &io.f32("grad.R_gt"),
        );
    }
}

#[test]
fn pose_loss_matches_every_case() {
    let cases = cases_with_prefix("opt-losses", "pose_loss_");
    assert!(!cases.is_empty());
    for Case { name, meta, io } in cases {
        let kw = &meta["args"]["kwargs"];
        let num = |k: &str| kw[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"));
        let defaults = PoseLossConfig::new();
        let config = PoseLossConfig::new()
            .with_rotation_weight(num("rotation_weight"))
            .with_translation_weight(num("translation_weight"))
            .with_size_weight(num("size_weight"))
            .with_rotation_distance(distance_kind(
                &name,
                kw["rotation_loss_type"].as_str().expect("type"),
            ))
            // The reference falls back to τ = 0.05 when the config does not set it.
            .with_soft_min_temperature(
                kw["soft_min_temperature"]
                    .as_f64()
                    .unwrap_or(defaults.soft_min_temperature),
            )
            .with_multi_view_aggregation(kw["multi_view_pose_aggregation"].as_bool().expect("mv"));
        let codes = io.has("in.sym_codes").then(|| codes(&io, &name));
        let device = opt_fixtures::device().autodiff();
        // Runs the loss; with `pick`, back-propagates that term and returns each input's gradient.
        let run = |pick: Option<usize>| {
            let rotation: Tensor<4> = io.tensor("in.rotation", &device).require_grad();
            let translation: Tensor<3> = io.tensor("in.translation", &device).require_grad();
            let size: Tensor<3> = io.tensor("in.size", &device).require_grad();
            let ext: Tensor<4> = io.tensor("in.abs_extrinsics", &device).require_grad();
            let sizes: Tensor<3> = io.tensor("in.sizes", &device).require_grad();
            let scale: Option<Tensor<1>> = io
                .has("in.avg_scale")
                .then(|| io.tensor("in.avg_scale", &device).require_grad());
            let loss = pose_loss(
                rotation.clone(),
                translation.clone(),
                size.clone(),
                PoseTarget {
                    abs_extrinsics: ext.clone(),
                    sizes: sizes.clone(),
                    avg_scale: scale.clone(),
                    symmetry: codes.as_deref(),
                },
                &config,
            );
            let terms = [loss.total, loss.rotation, loss.translation, loss.size];
            let mut grads = Vec::new();
            if let Some(pick) = pick {
                let g = terms[pick].backward();
                grads.push(("rotation", rotation.grad(&g).map(values)));
                grads.push(("translation", translation.grad(&g).map(values)));
                grads.push(("size", size.grad(&g).map(values)));
                grads.push(("abs_extrinsics", ext.grad(&g).map(values)));
                grads.push(("sizes", sizes.grad(&g).map(values)));
                if let Some(scale) = &scale {
                    grads.push(("avg_scale", scale.grad(&g).map(values)));
                }
            }
            (terms, grads)
        };
        let (terms, _) = run(None);
        let keys = ["loss_abs_pose", "loss_pose_R", "loss_pose_t", "loss_pose_s"];
        for (key, t) in keys.iter().zip(terms) {
            assert_close(
                &format!("{name} out.{key}"),
                &values(t),
                &io.f32(&format!("out.{key}")),
                1e-5,
                1e-5,
            );
        }
        for (pick, prefix) in [
            "grad",
            "grad_loss_pose_R",
            "grad_loss_pose_t",
            "grad_loss_pose_s",
        ]
        .iter()
        .enumerate()
        {
            for (input, g) in run(Some(pick)).1 {
                let key = format!("{prefix}.{input}");
                assert_grad_close(&format!("{name} {key}"), g, &io.f32(&key));
            }
        }
    }
}
