//! `reconstruction_loss` against every `reconstruction_loss*` case of fixtures/opt-losses.

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_losses::{ReconstructionLossConfig, reconstruction_loss};

#[test]
fn reconstruction_loss_matches_every_case() {
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "reconstruction_loss") {
        let kwargs = &meta["args"]["kwargs"];
        let config = ReconstructionLossConfig::new()
            .with_weight(kwargs["weight"].as_f64().expect("weight"))
            .with_delta_weight(kwargs["delta_weight"].as_f64().expect("delta_weight"));
        let device = opt_fixtures::device().autodiff();
        let run = || {
            let model: Tensor<4> = io.tensor("in.recon_model", &device).require_grad();
            let delta: Tensor<4> = io.tensor("in.recon_delta", &device).require_grad();
            let pts: Tensor<4> = io.tensor("in.pts_3d_pm", &device).require_grad();
            (
                reconstruction_loss(model.clone(), delta.clone(), pts.clone(), &config),
                [model, delta, pts],
            )
        };
        let (loss, _) = run();
        for (key, t) in [
            ("loss_recon_total", loss.total),
            ("loss_recon", loss.chamfer),
            ("loss_delta", loss.delta),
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
            ("grad_loss_recon", 1),
            ("grad_loss_delta", 2),
        ] {
            let (loss, inputs) = run();
            let grads = [loss.total, loss.chamfer, loss.delta][pick]
                .clone()
                .backward();
            for (input, t) in ["recon_model", "recon_delta", "pts_3d_pm"]
                .iter()
                .zip(&inputs)
            {
                let key = format!("{prefix}.{input}");
                assert_grad_close(
                    &format!("{name} {key}"),
                    t.grad(&grads).map(values),
                    &io.f32(&key),
                );
            }
        }
    }
}
