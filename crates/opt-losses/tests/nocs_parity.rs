//! `nocs_loss` (with the three ground-truth modes) against every `nocs_*` case of
//! fixtures/opt-losses: the loss, the per-sample diagnostic and the gradients w.r.t. every input.

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, assert_grad_close, cases_with_prefix, values};
use opt_geometry::SymmetryCodes;
use opt_losses::{
    NocsLossConfig, analytical_nocs_ground_truth, heatmap_nocs_ground_truth, nocs_loss,
};

#[test]
fn nocs_loss_matches_every_case() {
    let cases = cases_with_prefix("opt-losses", "nocs_");
    assert!(!cases.is_empty());
    for Case { name, meta, io } in cases {
        let args = &meta["args"];
        let kwargs = &args["kwargs"];
        let config = NocsLossConfig::new()
            .with_smooth_l1_threshold(kwargs["smooth_l1_threshold"].as_f64().expect("threshold"));
        let codes: Option<Vec<SymmetryCodes>> = io.has("in.sym_codes").then(|| {
            io.i64("in.sym_codes")
                .chunks(3)
                .map(|c| SymmetryCodes::from_codes([c[0], c[1], c[2]]).expect("code"))
                .collect()
        });
        let mode = args["gt_mode"].as_str().expect("gt_mode").to_string();
        let device = opt_fixtures::device().autodiff();
        // The differentiable inputs of this mode, by fixture key.
        let float_inputs: Vec<String> = meta["tensors"]
            .as_object()
            .expect("tensors")
            .keys()
            .filter_map(|k| k.strip_prefix("in.").map(str::to_string))
            .filter(|k| k != "sym_codes" && k != "choose_indices")
            .collect();
        let pred: Tensor<4> = io.tensor("in.nocs", &device).require_grad();
        let (gt, leaves): (Tensor<4>, Vec<(String, Leaf)>) = match mode.as_str() {
            "kpt_nocs_gt" => {
                let gt: Tensor<4> = io.tensor("in.kpt_nocs_gt", &device).require_grad();
                (gt.clone(), vec![("kpt_nocs_gt".into(), Leaf::D4(gt))])
            }
            "analytical" => {
                let kpt: Tensor<4> = io.tensor("in.pred_kpt_3d", &device).require_grad();
                let ext: Tensor<4> = io.tensor("in.abs_extrinsics", &device).require_grad();
                let sizes: Tensor<3> = io.tensor("in.sizes", &device).require_grad();
                let scale: Tensor<1> = io.tensor("in.avg_scale", &device).require_grad();
                let gt = analytical_nocs_ground_truth(
                    kpt.clone(),
                    ext.clone(),
                    sizes.clone(),
                    scale.clone(),
                );
                (
                    gt,
                    vec![
                        ("pred_kpt_3d".into(), Leaf::D4(kpt)),
                        ("abs_extrinsics".into(), Leaf::D4(ext)),
                        ("sizes".into(), Leaf::D3(sizes)),
                        ("avg_scale".into(), Leaf::D1(scale)),
                    ],
                )
            }
            "heatmap" => {
                let heat: Tensor<4> = io.tensor("in.heat_map", &device).require_grad();
                let dense: Tensor<5> = io.tensor("in.nocs_dense", &device).require_grad();
                let choose = io.int_tensor::<3>("in.choose_indices", &device);
                let gt = heatmap_nocs_ground_truth(heat.clone(), dense.clone(), choose);
                (
                    gt,
                    vec![
                        ("heat_map".into(), Leaf::D4(heat)),
                        ("nocs_dense".into(), Leaf::D5(dense)),
                    ],
                )
            }
            other => panic!("{name}: gt_mode {other}"),
        };
        let loss = nocs_loss(pred.clone(), gt, codes.as_deref(), &config);
        assert_close(
            &format!("{name} out.loss_reg_nocs"),
            &values(loss.reg.clone()),
            &io.f32("out.loss_reg_nocs"),
            1e-6,
            1e-5,
        );
        assert_close(
            &format!("{name} out.per_sample_loss_reg_nocs"),
            &values(loss.per_sample.clone()),
            &io.f32("out.per_sample_loss_reg_nocs"),
            1e-6,
            1e-5,
        );
        let grads = loss.reg.backward();
        let mut checked = vec!["nocs".to_string()];
        assert_grad_close(
            &format!("{name} grad.nocs"),
            pred.grad(&grads).map(values),
            &io.f32("grad.nocs"),
        );
        for (input, leaf) in leaves {
            let key = format!("grad.{input}");
            assert_grad_close(&format!("{name} {key}"), leaf.grad(&grads), &io.f32(&key));
            checked.push(input);
        }
        for input in float_inputs {
            assert!(
                checked.contains(&input),
                "{name}: gradient of {input} not checked"
            );
        }
    }
}

/// A differentiable input of any rank.
enum Leaf {
    D1(Tensor<1>),
    D3(Tensor<3>),
    D4(Tensor<4>),
    D5(Tensor<5>),
}

impl Leaf {
    fn grad(&self, grads: &burn::tensor::Gradients) -> Option<Vec<f32>> {
        match self {
            Leaf::D1(t) => t.grad(grads).map(values),
            Leaf::D3(t) => t.grad(grads).map(values),
            Leaf::D4(t) => t.grad(grads).map(values),
            Leaf::D5(t) => t.grad(grads).map(values),
        }
    }
}
