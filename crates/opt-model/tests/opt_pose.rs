//! The whole OPT-Pose model at a tiny size: shapes of every output in single- and multi-view,
//! RGB and RGB-D modes; gradients reach every trainable parameter and none of a frozen module's;
//! the mask token hides the background unless it is kept; the keypoint pose augmentation leaves
//! evaluation untouched; relative poses come out of the two-step Umeyama.

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Gradients, Tensor};
use opt_model::opt_pose::{ForwardMode, OptPose, OptPoseConfig, OptPoseInput};

mod common;

use common::{H, K, W, batch, everything};

/// Every float parameter's path and whether it is trainable and received a non-zero gradient.
struct GradSurvey<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    seen: Vec<(String, bool, bool)>,
}

impl ModuleVisitor for GradSurvey<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let tensor = param.val();
        let trainable = tensor.is_require_grad();
        let nonzero = tensor
            .grad(self.grads)
            .map(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
            .unwrap_or(false);
        self.seen.push((self.path.join("."), trainable, nonzero));
    }
}

#[test]
fn tiny_model_outputs_have_the_documented_shapes() {
    let device = Device::flex();
    let config = OptPoseConfig::tiny();
    let model = config.init(&device);
    let m = model.num_keypoints();
    for (s, rgbd) in [(1, false), (2, true), (3, false)] {
        let out = model.forward(batch(1, s, &device, rgbd), ForwardMode::Eval { seed: 1 });
        assert_eq!(out.geometry.depth.dims(), [1, s, H, W, 1]);
        assert_eq!(out.geometry.world_points.dims(), [1, s, H, W, 3]);
        assert_eq!(out.points.choose.dims(), [1, s, K]);
        assert_eq!(out.object.heat_map.dims(), [1, s, m, K]);
        assert_eq!(out.object.keypoints.dims(), [1, s, m, 3]);
        assert_eq!(out.object.nocs.dims(), [1, s, m, 3]);
        assert_eq!(out.object.z_obj.dims(), [1, s, config.feature_dim]);
        assert_eq!(out.object.pose.rotation.dims(), [1, s, 3, 3]);
        assert_eq!(
            out.object.reconstruction.model.dims(),
            [1, s, 3, m * config.reconstructor.pts_per_kpt]
        );
        assert_eq!(
            out.absolute_scale.is_some(),
            rgbd,
            "absolute scale only with depth"
        );
        assert_eq!(
            out.absolute_scale.as_ref().map(|a| a.derived_scale.dims()),
            rgbd.then_some([1, s])
        );
        assert!(out.relative_scale.is_some());
        let nocs = out
            .object
            .nocs
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(nocs.iter().all(|v| v.is_finite() && v.abs() <= 0.5));
        // Every sampled pixel lies in the mask.
        let choose = out
            .points
            .choose
            .clone()
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .unwrap();
        assert!(choose.iter().all(|i| {
            let (r, c) = ((*i as usize) / W, (*i as usize) % W);
            (14..42).contains(&r) && (14..42).contains(&c)
        }));
        let poses = out.absolute_poses(out.metric_scale().as_deref());
        assert_eq!(poses[0].len(), s);
        if s > 1 {
            let rel = out.relative_poses();
            assert_eq!(rel[0].len(), s - 1);
        }
    }
}

#[test]
fn small_preset_validates_and_runs() {
    let device = Device::flex();
    let config = OptPoseConfig::small();
    config.validate().unwrap();
    assert!(config.num_keypoints > OptPoseConfig::tiny().num_keypoints);
    assert!(config.feature_dim > OptPoseConfig::tiny().feature_dim);
    let model = config.init(&device);
    let out = model.forward(batch(2, 2, &device, true), ForwardMode::Train { seed: 3 });
    assert_eq!(out.object.nocs.dims(), [2, 2, config.num_keypoints, 3]);
    assert_eq!(out.object.z_obj.dims(), [2, 2, config.feature_dim]);
    let r = out
        .object
        .pose
        .rotation
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!(r.iter().all(|v| v.is_finite()));
}

#[test]
fn multi_view_pools_one_pose_and_single_view_does_not() {
    let device = Device::flex();
    let mut config = OptPoseConfig::tiny();
    let input = batch(1, 2, &device, false);
    let mv = config
        .init(&device)
        .forward(input.clone(), ForwardMode::Eval { seed: 2 });
    let t = mv
        .object
        .pose
        .translation
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert_eq!(&t[0..3], &t[3..6], "one pose repeated over the views");
    config.pose.multi_view_aggregation = false;
    config.cross_frame_z_obj = false;
    let sv = config
        .init(&device)
        .forward(input, ForwardMode::Eval { seed: 2 });
    let r = sv.object.pose.r6.dims();
    assert_eq!(r, [2, 6], "one pose per frame");
}

#[test]
fn gradients_reach_every_trainable_parameter_and_no_frozen_one() {
    let device = Device::flex().autodiff();
    // Known intrinsics, as training always passes them: the predicted field of view goes
    // through VGGT's ReLU, so a random initialisation can predict 0, an infinite focal length
    // and NaN gradients through every projection (the reference behaves the same).
    let input = || {
        let mut input = batch(1, 2, &device, true);
        let k = Tensor::<2>::from_data(
            burn::tensor::TensorData::new(
                vec![50f32, 0.0, 28.0, 0.0, 50.0, 28.0, 0.0, 0.0, 1.0],
                [3, 3],
            ),
            &device,
        );
        input.intrinsics = Some(k.reshape([1, 1, 3, 3]).expand([1, 2, 3, 3]));
        input
    };
    // The zero-initialised output layers themselves are trained from step 0.
    {
        let model: OptPose = OptPoseConfig::tiny().init(&device);
        let out = model.forward(input(), ForwardMode::Train { seed: 3 });
        let grads = everything(&out).backward();
        for (name, w) in [
            ("film_kpt.l_2", model.pose_head.film_kpt.l_2.weight.val()),
            (
                "film_global.l_2",
                model.pose_head.film_global.l_2.weight.val(),
            ),
            (
                "rotation_estimator.l_4",
                model.pose_head.rotation_estimator.l_4.weight.val(),
            ),
        ] {
            let g = w
                .grad(&grads)
                .unwrap_or_else(|| panic!("{name} gets no gradient"));
            assert!(
                g.abs().sum().into_scalar::<f32>() > 0.0,
                "{name}: zero gradient"
            );
        }
    }
    // The FiLM projections and the rotation output start at zero weight (identity / identity
    // rotation, as the reference), which blocks the gradient of the layers before them at step
    // 0; give them random weights so that every path carries a gradient. A ReLU layer of the
    // tiny model can be dead for one random initialisation and batch: a parameter must get a
    // gradient under at least one of three initialisations (a wiring fault fails all three).
    let randomise = |l: &Linear| {
        let [i, o] = l.weight.dims();
        LinearConfig::new(i, o).init(&device)
    };
    let mut reached = std::collections::BTreeSet::new();
    let mut missing = Vec::new();
    for attempt in 0..3 {
        let mut model: OptPose = OptPoseConfig::tiny().init(&device);
        model.pose_head.film_kpt.l_2 = randomise(&model.pose_head.film_kpt.l_2);
        model.pose_head.film_global.l_2 = randomise(&model.pose_head.film_global.l_2);
        model.pose_head.rotation_estimator.l_4 = randomise(&model.pose_head.rotation_estimator.l_4);
        let model = model
            .freeze(&["aggregator", "depth_head"])
            .expect("known modules");
        assert!(model.clone().freeze(&["nope"]).is_err());
        let out = model.forward(input(), ForwardMode::Train { seed: 3 + attempt });
        let loss = everything(&out);
        assert!(loss.clone().into_scalar::<f32>().is_finite());
        let grads = loss.backward();
        let mut survey = GradSurvey {
            grads: &grads,
            path: Vec::new(),
            seen: Vec::new(),
        };
        model.visit(&mut survey);
        assert!(survey.seen.len() > 100);
        missing.clear();
        for (path, trainable, nonzero) in &survey.seen {
            let frozen =
                path.starts_with("vggt.aggregator.") || path.starts_with("vggt.depth_head.");
            if frozen {
                assert!(
                    !trainable && !nonzero,
                    "frozen parameter {path} is trainable or got a gradient"
                );
            } else if *nonzero {
                reached.insert(path.clone());
            } else if *trainable && !reached.contains(path) {
                missing.push(path.clone());
            }
        }
        if missing.is_empty() {
            break;
        }
    }
    assert!(
        missing.is_empty(),
        "trainable parameters without gradient: {missing:?}"
    );
}

#[test]
fn the_background_reaches_the_backbone_only_when_kept() {
    let device = Device::flex();
    let model = OptPoseConfig::tiny().init(&device);
    let input = batch(1, 2, &device, false);
    // The same object pixels, other colours around it.
    let mut repainted = input.clone();
    let background = input
        .masks
        .clone()
        .unwrap()
        .lower_elem(0.5)
        .unsqueeze_dim::<5>(2)
        .repeat_dim(2, 3);
    let paint = Tensor::<5>::random(
        input.images.dims(),
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    repainted.images = input.images.clone().mask_where(background, paint);
    let change = |mask_background: bool| {
        let depth = |x: &OptPoseInput| {
            let mut x = x.clone();
            x.mask_background = mask_background;
            model.forward_geometry(&x).depth
        };
        (depth(&input) - depth(&repainted))
            .abs()
            .max()
            .into_scalar::<f32>()
    };
    assert_eq!(change(true), 0.0, "the mask token hides the background");
    assert!(change(false) > 1e-4, "a kept background is seen");
}

#[test]
fn augmentation_only_in_training_and_eval_is_deterministic() {
    let device = Device::flex();
    let model = OptPoseConfig::tiny().init(&device);
    let input = batch(1, 2, &device, false);
    let a = model.forward(input.clone(), ForwardMode::Eval { seed: 5 });
    let b = model.forward(input.clone(), ForwardMode::Eval { seed: 5 });
    let d = (a.object.pose.translation.clone() - b.object.pose.translation.clone())
        .abs()
        .max()
        .into_scalar::<f32>();
    assert_eq!(d, 0.0);
    // Training with augmentation changes the pose head's input; the undone pose stays close to
    // the un-augmented one only approximately, but its rotation is still a rotation.
    let t = model.forward(input, ForwardMode::Train { seed: 5 });
    let r = t
        .object
        .pose
        .rotation
        .clone()
        .narrow(1, 0, 1)
        .reshape([3, 3]);
    let rtr = r.clone().transpose().matmul(r);
    let err = (rtr - Tensor::<2>::eye(3, &device))
        .abs()
        .max()
        .into_scalar::<f32>();
    assert!(err < 1e-4, "{err}");
}

#[test]
fn frames_without_a_finite_sensor_point_are_invalid_at_evaluation() {
    let device = Device::flex();
    let model = OptPoseConfig::tiny().init(&device);
    let host = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    for bad in [1usize, 0] {
        let mut input = batch(1, 3, &device, true);
        let depth = input.sensor_depth.take().unwrap();
        let inf = Tensor::<4>::full([1, 1, H, W], f32::INFINITY, &device);
        input.sensor_depth = Some(depth.slice_assign([0..1, bad..bad + 1, 0..H, 0..W], inf));
        let out = model.forward(input, ForwardMode::Eval { seed: 2 });
        let abs = out.absolute_scale.as_ref().unwrap();
        let valid: Vec<bool> = abs.valid.clone().into_data().try_to_vec::<bool>().unwrap();
        let want: Vec<bool> = (0..3).map(|f| f != bad).collect();
        assert_eq!(valid, want);
        let t = host(abs.translation.clone());
        for f in 0..3 {
            let row = &t[f * 3..f * 3 + 3];
            assert_eq!(
                row.iter().all(|v| v.is_nan()),
                f == bad,
                "frame {f}: {row:?}"
            );
            assert!(f == bad || row.iter().all(|v| v.is_finite()));
        }
        // Multi-view: the scale comes from frame 0; without it there is none (1).
        let scale = abs
            .derived_scale
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            scale.iter().all(|v| v.is_finite() && *v == scale[0]),
            "{scale:?}"
        );
        if bad == 0 {
            assert_eq!(scale[0], 1.0);
        } else {
            assert_ne!(scale[0], 1.0);
        }
    }
}

/// The NOCS head's visual extractor reads its own aggregator layers with its own widths (the
/// reference's `nocs_kwargs`), not the depth head's; a layer beyond the aggregator is refused.
#[test]
fn the_visual_extractor_has_its_own_layers_and_widths() {
    let device = Device::flex();
    let mut config = OptPoseConfig::tiny();
    assert_ne!(config.vggt.dpt_layer_idx, [1, 1, 0, 1]);
    config.visual_layer_idx = Some([1, 1, 0, 1]);
    config.visual_out_channels = Some([8, 16, 24, 32]);
    let model = config.init(&device);
    let shapes = model.reference_state_dict_shapes();
    for (i, width) in [8, 16, 24, 32].into_iter().enumerate() {
        let key = format!("nocs_head.visual_extractor.projects.{i}.weight");
        let shape = &shapes.iter().find(|(k, _)| *k == key).expect(&key).1;
        assert_eq!(shape[0], width, "{key}");
    }
    let out = model.forward(batch(1, 2, &device, true), ForwardMode::Eval { seed: 1 });
    assert_eq!(out.features.visual_feats.dims()[2], config.visual_features);
    assert!(
        out.object
            .nocs
            .into_data()
            .iter::<f32>()
            .all(f32::is_finite)
    );
    // The depth head keeps its own widths.
    let depth = &shapes
        .iter()
        .find(|(k, _)| k == "depth_head.projects.0.weight")
        .expect("depth head")
        .1;
    assert_eq!(depth[0], config.vggt.dpt_out_channels[0]);

    // Other layers, the same weights (copied from one model): other features.
    let input = batch(1, 2, &device, true);
    let reference = OptPoseConfig::tiny().init(&device);
    opt_kernels::host::materialise(&reference);
    let visual = |layers: [usize; 4]| {
        let mut c = OptPoseConfig::tiny();
        c.visual_layer_idx = Some(layers);
        let model = c.init(&device).load_record(reference.clone().into_record());
        let out = model.forward(input.clone(), ForwardMode::Eval { seed: 1 });
        out.features
            .visual_feats
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let depth_layers = OptPoseConfig::tiny().vggt.dpt_layer_idx;
    assert_eq!(visual(depth_layers), visual(depth_layers));
    assert_ne!(visual(depth_layers), visual([1, 1, 1, 1]));

    config.visual_layer_idx = Some([0, 1, 2, 1]);
    let err = config.validate().unwrap_err();
    assert!(err.contains("visual_layer_idx"), "{err}");
}
