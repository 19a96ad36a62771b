//! The combined objective: assembled from fixture cases of several heads it equals the sum of
//! the reference's weighted head totals; on a degenerate batch (no valid pixel, no positive
//! pair, zero weights) every term is finite and every gradient is finite.

use burn::tensor::Tensor;
use opt_fixtures::{Case, assert_close, cases_with_prefix, values};
use opt_geometry::SymmetryCodes;
use opt_losses::{
    GradientLoss, InfoNceBlockConfig, InfoNceConfig, NocsLossConfig, Objective, ObjectiveConfig,
    PoseLossConfig, PoseTarget, PositiveMode, RegressionLossConfig, depth_loss, infonce_block,
    nocs_loss, point_loss, pose_loss,
};

fn case(name: &str) -> Case {
    cases_with_prefix("opt-losses", name)
        .into_iter()
        .find(|c| c.name == name)
        .unwrap_or_else(|| panic!("fixture {name}"))
}

#[test]
fn objective_sums_the_reference_head_totals() {
    let device = opt_fixtures::device();
    let config = ObjectiveConfig::new();
    let mut objective = Objective::new();
    let mut expected = 0.0f32;

    let depth = case("vggt_depth_loss");
    let regression = RegressionLossConfig::new().with_gradient(GradientLoss::Grad);
    objective.depth(
        depth_loss(
            depth.io.tensor("in.depth", &device),
            depth.io.tensor("in.depth_conf", &device),
            depth.io.tensor("in.depths", &device),
            depth.io.bool_tensor("in.point_masks", &device),
            &regression,
        ),
        &config,
    );
    expected += depth.io.f32("out.loss_depth_total")[0];

    let point = case("vggt_point_loss_grad");
    objective.point(
        point_loss(
            point.io.tensor("in.world_points", &device),
            point.io.tensor("in.world_points_conf", &device),
            point.io.tensor("in.gt_world_points", &device),
            point.io.bool_tensor("in.point_masks", &device),
            &regression,
        ),
        &config,
    );
    expected += point.io.f32("out.loss_point_total")[0];

    let pose = case("pose_loss_housecat");
    let codes: Vec<SymmetryCodes> = pose
        .io
        .i64("in.sym_codes")
        .chunks(3)
        .map(|c| SymmetryCodes::from_codes([c[0], c[1], c[2]]).unwrap())
        .collect();
    objective.pose(
        pose_loss(
            pose.io.tensor("in.rotation", &device),
            pose.io.tensor("in.translation", &device),
            pose.io.tensor("in.size", &device),
            PoseTarget {
                abs_extrinsics: pose.io.tensor("in.abs_extrinsics", &device),
                sizes: pose.io.tensor("in.sizes", &device),
                avg_scale: Some(pose.io.tensor("in.avg_scale", &device)),
                symmetry: Some(&codes),
            },
            &PoseLossConfig::new(),
        ),
        &config,
    );
    expected += pose.io.f32("out.loss_abs_pose")[0] * config.pose as f32;

    let nocs = case("nocs_sym_2fold");
    let codes: Vec<SymmetryCodes> = nocs
        .io
        .i64("in.sym_codes")
        .chunks(3)
        .map(|c| SymmetryCodes::from_codes([c[0], c[1], c[2]]).unwrap())
        .collect();
    objective.nocs(
        nocs_loss(
            nocs.io.tensor("in.nocs", &device),
            nocs.io.tensor("in.kpt_nocs_gt", &device),
            Some(&codes),
            &NocsLossConfig::new(),
        ),
        &config,
    );
    expected += nocs.io.f32("out.loss_reg_nocs")[0] * config.nocs as f32;

    let info = case("infonce_multitask");
    let names: Vec<String> = info.meta["args"]["category_name"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let ids = info.io.i64("in.seq_id");
    objective.infonce(infonce_block(
        info.io.tensor("in.z_obj", &device),
        Some(&ids),
        Some(&names),
        None,
        &InfoNceBlockConfig::new(),
    ));
    expected += info.io.f32("out.objective")[0];

    let total = objective.total().expect("terms were added");
    assert_close("objective", &values(total), &[expected], 1e-6, 1e-5);
    let scalars = objective.scalars();
    for key in [
        "loss_depth_total",
        "loss_point_total",
        "loss_abs_pose",
        "loss_nocs_total",
        "loss_infonce",
        "objective",
    ] {
        assert!(scalars.iter().any(|(n, _)| n == key), "{key} reported");
    }
}

#[test]
fn degenerate_batch_is_finite_and_says_so() {
    let device = opt_fixtures::device().autodiff();
    let (b, s, h, w) = (1, 2, 8, 8);
    let pred_depth = Tensor::<5>::ones([b, s, h, w, 1], &device).require_grad();
    let conf = Tensor::<4>::ones([b, s, h, w], &device).require_grad();
    let gt = Tensor::<4>::zeros([b, s, h, w], &device);
    let empty = Tensor::<4>::zeros([b, s, h, w], &device).greater_elem(0.5);
    // Two different instances of two different categories: no positive pair at all.
    let z = Tensor::<3>::from_floats([[[1.0, 0.0], [0.0, 1.0]]], &device).require_grad();
    let names = vec!["mug".to_string(), "can".to_string()];
    let config = ObjectiveConfig::new().with_camera(0.0).with_nocs(0.0);
    let mut objective = Objective::new();
    let depth = depth_loss(
        pred_depth.clone(),
        conf.clone(),
        gt,
        empty,
        &RegressionLossConfig::new(),
    );
    assert_eq!(depth.valid_pixels, 0);
    objective.depth(depth, &config);
    let block = InfoNceBlockConfig::new()
        .with_infonce(InfoNceConfig::new().with_mode(PositiveMode::LogAvg))
        .with_instance_weight(0.0);
    let terms = infonce_block(z.clone(), Some(&[1, 2]), Some(&names), None, &block);
    assert_eq!(terms.stats.anchors, 0, "no anchor has a positive");
    objective.infonce(terms);
    // A zero-weighted NOCS term on identical points.
    let kpt = Tensor::<4>::zeros([b, s, 4, 3], &device).require_grad();
    objective.nocs(
        nocs_loss(kpt.clone(), kpt.clone(), None, &NocsLossConfig::new()),
        &config,
    );
    assert!(objective.is_finite());
    let total = objective.total().unwrap();
    assert_eq!(total.clone().into_scalar::<f32>(), 0.0);
    let grads = total.backward();
    for g in [
        pred_depth.grad(&grads).map(values),
        conf.grad(&grads).map(values),
        kpt.grad(&grads).map(values),
    ]
    .into_iter()
    .flatten()
    {
        assert!(g.iter().all(|v| v.is_finite()));
    }
    let stats = objective.scalars();
    let anchors = stats
        .iter()
        .find(|(n, _)| n == "stat_infonce_anchors")
        .unwrap()
        .1;
    assert_eq!(anchors, 0.0);
}
