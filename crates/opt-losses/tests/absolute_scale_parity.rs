//! `absolute_scale_loss` against every `absolute_scale_loss_*` case of fixtures/opt-losses:
//! outputs and gradients of the total and of each term w.r.t. every input.

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_losses::{AbsoluteScaleLoss, AbsoluteScaleLossConfig, RegressionKind, absolute_scale_loss};

const INPUTS: [&str; 4] = ["abs_translation", "abs_size", "abs_extrinsics", "sizes"];

#[test]
fn absolute_scale_loss_matches_every_case() {
    for Case { name, meta, io } in cases_with_prefix("opt-losses", "absolute_scale_loss") {
        let args = &meta["args"];
        let kind = match args["loss_type"].as_str().expect("args.loss_type") {
            "l1" => RegressionKind::L1,
            "l2" => RegressionKind::L2,
            other => panic!("{name}: unknown loss_type {other}"),
        };
        let config = AbsoluteScaleLossConfig::new()
            .with_t_weight(args["t_weight"].as_f64().expect("t_weight"))
            .with_s_weight(args["s_weight"].as_f64().expect("s_weight"))
            .with_kind(kind);
        let device = opt_fixtures::device().autodiff();
        let run = || {
            let t: Tensor<3> = io.tensor("in.abs_translation", &device).require_grad();
            let s: Tensor<3> = io.tensor("in.abs_size", &device).require_grad();
            let e: Tensor<4> = io.tensor("in.abs_extrinsics", &device).require_grad();
            let g: Tensor<3> = io.tensor("in.sizes", &device).require_grad();
            let out = absolute_scale_loss(t.clone(), s.clone(), e.clone(), g.clone(), &config);
            (out, t, s, e, g)
        };
        let (out, ..) = run();
        let AbsoluteScaleLoss {
            total,
            translation,
            size,
        } = out;
        for (key, value) in [
            ("loss_absolute_scale", total),
            ("loss_abs_translation", translation),
            ("loss_abs_size", size),
        ] {
            assert_close(
                &format!("{name} out.{key}"),
                &values(value),
                &io.f32(&format!("out.{key}")),
                1e-6,
                1e-5,
            );
        }
        for (prefix, pick) in [
            ("grad", 0usize),
            ("grad_loss_abs_translation", 1),
            ("grad_loss_abs_size", 2),
        ] {
            let (out, t, s, e, g) = run();
            let target = [out.total, out.translation, out.size][pick].clone();
            let grads = target.backward();
            let got = [
                t.grad(&grads).map(values),
                s.grad(&grads).map(values),
                e.grad(&grads).map(values),
                g.grad(&grads).map(values),
            ];
            for (input, got) in INPUTS.iter().zip(got) {
                let key = format!("{prefix}.{input}");
                assert_grad_close(&format!("{name} {key}"), got, &io.f32(&key));
            }
        }
    }
}
