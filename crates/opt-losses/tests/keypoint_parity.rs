//! `keypoint_losses` against every `keypoint_losses*` case of fixtures/opt-losses (the `stat_*`
//! diagnostics are not reproduced).

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_losses::{DiversityKind, KeypointLossConfig, keypoint_losses};

#[test]
fn keypoint_losses_match_every_case() {
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "keypoint_losses") {
        let kw = &meta["args"]["kwargs"];
        let f = |k: &str| kw[k].as_f64().unwrap_or_else(|| panic!("{name}: {k}"));
        let kind = match kw["diversity_loss_type"]
            .as_str()
            .expect("diversity_loss_type")
        {
            "linear" => DiversityKind::Linear,
            "exponential" => DiversityKind::Exponential,
            other => panic!("{name}: {other}"),
        };
        let config = KeypointLossConfig::new()
            .with_keypoint_weight(f("keypoint_weight"))
            .with_diversity_weight(kw["keypoint_loss_weights"]["diversity"].as_f64().unwrap())
            .with_coverage_weight(kw["keypoint_loss_weights"]["cd"].as_f64().unwrap())
            .with_diversity_threshold(f("diversity_threshold"))
            .with_diversity_kind(kind)
            .with_coverage_smooth_threshold(f("cd_smooth_threshold"));
        let device = opt_fixtures::device().autodiff();
        let run = || {
            let kpt: Tensor<4> = io.tensor("in.pred_kpt_3d", &device).require_grad();
            let pts: Tensor<4> = io.tensor("in.pts_3d_cam", &device).require_grad();
            let sizes: Tensor<3> = io.tensor("in.sizes", &device).require_grad();
            (
                keypoint_losses(kpt.clone(), pts.clone(), sizes.clone(), &config),
                [kpt, pts],
            )
        };
        let (loss, _) = run();
        for (key, t) in [
            ("loss_keypoint_total", loss.total),
            ("loss_diversity", loss.diversity),
            ("loss_cd", loss.coverage),
        ] {
            assert_close(
                &format!("{name} out.{key}"),
                &values(t),
                &io.f32(&format!("out.{key}")),
                1e-6,
                1e-5,
            );
        }
        for (prefix, pick) in [
            ("grad", 0usize),
            ("grad_loss_diversity", 1),
            ("grad_loss_cd", 2),
        ] {
            let (loss, inputs) = run();
            let grads = [loss.total, loss.diversity, loss.coverage][pick]
                .clone()
                .backward();
            for (input, t) in ["pred_kpt_3d", "pts_3d_cam"].iter().zip(&inputs) {
                let key = format!("{prefix}.{input}");
                if !io.has(&key) {
                    continue;
                }
                assert_grad_close(
                    &format!("{name} {key}"),
                    t.grad(&grads).map(values),
                    &io.f32(&key),
                );
            }
            let key = format!("{prefix}.sizes");
            if io.has(&key) {
                assert!(
                    io.f32(&key).iter().all(|g| *g == 0.0),
                    "{name}: the reference has a gradient w.r.t. sizes"
                );
            }
        }
    }
}
