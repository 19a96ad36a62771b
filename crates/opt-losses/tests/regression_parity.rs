//! `depth_loss` / `point_loss` against every `vggt_depth_loss*` and `vggt_point_loss*` case of
//! fixtures/opt-losses: each term, the head total and the gradients of each w.r.t. every input
//! (quantile filter with Python rounding, multi-scale gradient and normal terms included).

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_losses::{GradientLoss, RegressionLoss, RegressionLossConfig, depth_loss, point_loss};

/// Which head a case exercises, with the fixture's key names.
#[derive(Clone, Copy)]
enum Head {
    Depth,
    Point,
}

impl Head {
    fn suffix(self) -> &'static str {
        match self {
            Head::Depth => "depth",
            Head::Point => "point",
        }
    }
    /// (prediction, confidence, ground truth) input keys.
    fn inputs(self) -> [&'static str; 3] {
        match self {
            Head::Depth => ["depth", "depth_conf", "depths"],
            Head::Point => ["world_points", "world_points_conf", "gt_world_points"],
        }
    }
}

fn config_of(case: &Case, head: Head) -> (RegressionLossConfig, f64) {
    let args = &case.meta["args"];
    let cfg = &args[format!("{}_cfg", head.suffix())];
    let defaults = &args["defaults_used"];
    let num = |v: &serde_json::Value, k: &str| {
        v[k].as_f64()
            .unwrap_or_else(|| panic!("{}: no {k}", case.name))
    };
    let config = RegressionLossConfig::new()
        .with_gamma(num(defaults, "gamma"))
        .with_alpha(num(defaults, "alpha"))
        .with_valid_range(num(cfg, "valid_range"))
        .with_gradient(GradientLoss::from_reference(
            cfg["gradient_loss_fn"].as_str(),
        ));
    (config, num(cfg, "weight"))
}

fn run_head(head: Head, prefix: &str) {
    let cases = cases_with_prefix("opt-losses", prefix);
    assert!(!cases.is_empty(), "no {prefix} fixtures");
    for case in cases {
        let (config, weight) = config_of(&case, head);
        let Case { name, io, .. } = &case;
        let device = opt_fixtures::device().autodiff();
        let [pred_key, conf_key, gt_key] = head.inputs();
        let run = || {
            let pred: Tensor<5> = io.tensor(&format!("in.{pred_key}"), &device).require_grad();
            let conf: Tensor<4> = io.tensor(&format!("in.{conf_key}"), &device).require_grad();
            let mask = io.bool_tensor::<4>("in.point_masks", &device);
            match head {
                Head::Depth => {
                    let gt: Tensor<4> = io.tensor(&format!("in.{gt_key}"), &device).require_grad();
                    let loss = depth_loss(pred.clone(), conf.clone(), gt.clone(), mask, &config);
                    (loss, pred, conf, GtHandle::Depths(gt))
                }
                Head::Point => {
                    let gt: Tensor<5> = io.tensor(&format!("in.{gt_key}"), &device).require_grad();
                    let loss = point_loss(pred.clone(), conf.clone(), gt.clone(), mask, &config);
                    (loss, pred, conf, GtHandle::Points(gt))
                }
            }
        };
        let s = head.suffix();
        let (loss, ..) = run();
        let RegressionLoss {
            conf, reg, grad, ..
        } = loss.clone();
        for (key, t) in [
            (format!("loss_conf_{s}"), conf),
            (format!("loss_reg_{s}"), reg),
            (format!("loss_grad_{s}"), grad),
            (format!("loss_{s}_total"), loss.sum() * weight),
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
            ("grad".to_string(), 0usize),
            (format!("grad_loss_conf_{s}"), 1),
            (format!("grad_loss_reg_{s}"), 2),
            (format!("grad_loss_grad_{s}"), 3),
        ] {
            let (loss, pred, conf, gt) = run();
            let target = [
                loss.sum() * weight,
                loss.conf.clone(),
                loss.reg.clone(),
                loss.grad.clone(),
            ][pick]
                .clone();
            let grads = target.backward();
            let got = [
                (pred_key, pred.grad(&grads).map(values)),
                (conf_key, conf.grad(&grads).map(values)),
                (gt_key, gt.grad(&grads)),
            ];
            for (input, g) in got {
                let key = format!("{prefix}.{input}");
                assert_grad_close(&format!("{name} {key}"), g, &io.f32(&key));
            }
        }
    }
}

/// The ground-truth input, whose rank differs between the heads.
enum GtHandle {
    Depths(Tensor<4>),
    Points(Tensor<5>),
}

impl GtHandle {
    fn grad(&self, grads: &burn::tensor::Gradients) -> Option<Vec<f32>> {
        match self {
            GtHandle::Depths(t) => t.grad(grads).map(values),
            GtHandle::Points(t) => t.grad(grads).map(values),
        }
    }
}

#[test]
fn depth_loss_matches_every_case() {
    run_head(Head::Depth, "vggt_depth_loss");
}

#[test]
fn point_loss_matches_every_case() {
    run_head(Head::Point, "vggt_point_loss");
}
