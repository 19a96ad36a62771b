//! The whole OPT-Pose model at a tiny size: shapes of every output in single- and multi-view,
//! RGB and RGB-D modes; gradients reach every trainable parameter and none of a frozen module's;
//! the keypoint pose augmentation leaves evaluation untouched; relative poses come out of the
//! two-step Umeyama.

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Gradients, Tensor};
use opt_kernels::reduce::Reductions;
use opt_model::opt_pose::{ForwardMode, OptPose, OptPoseConfig, OptPoseInput, OptPoseOutput};

const H: usize = 56;
const W: usize = 56;
const K: usize = 32;

fn batch(b: usize, s: usize, device: &Device, rgbd: bool) -> OptPoseInput {
    let images = Tensor::<5>::random([b, s, 3, H, W], Distribution::Uniform(0.0, 1.0), device);
    // A centred square object mask.
    let mut mask = vec![0f32; b * s * H * W];
    for f in 0..b * s {
        for r in 14..42 {
            for c in 14..42 {
                mask[f * H * W + r * W + c] = 1.0;
            }
        }
    }
    let masks = Tensor::<4>::from_data(burn::tensor::TensorData::new(mask, [b, s, H, W]), device);
    let mut input = OptPoseInput::new(images);
    input.masks = Some(masks);
    input.num_points = K;
    if rgbd {
        input.sensor_depth = Some(Tensor::random(
            [b, s, H, W],
            Distribution::Uniform(0.6, 0.9),
            device,
        ));
    }
    input
}

/// A scalar touching every output, so every used parameter gets a gradient (`mean_all`: Burn's
/// `mean` is wrong for strided views on CubeCL, `opt_kernels::reduce`).
fn everything(out: &OptPoseOutput) -> Tensor<1> {
    let mut total = out.nocs.clone().mean_all()
        + out.pose.rotation.clone().mean_all()
        + out.pose.translation.clone().mean_all()
        + out.pose.size.clone().mean_all()
        + out.recon_model.clone().mean_all()
        + out.z_obj.clone().mean_all()
        + out.depth.clone().mean_all()
        + out.depth_conf.clone().mean_all()
        + out.world_points.clone().mean_all()
        + out.world_points_conf.clone().mean_all()
        + out.pose_enc.last().unwrap().clone().mean_all();
    for t in [&out.abs_translation, &out.abs_size].into_iter().flatten() {
        total = total + t.clone().mean_all();
    }
    for t in [&out.log_scale_rgb, &out.scale_confidence]
        .into_iter()
        .flatten()
    {
        total = total + t.clone().mean_all();
    }
    total
}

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
        assert_eq!(out.depth.dims(), [1, s, H, W, 1]);
        assert_eq!(out.world_points.dims(), [1, s, H, W, 3]);
        assert_eq!(out.choose.dims(), [1, s, K]);
        assert_eq!(out.heat_map.dims(), [1, s, m, K]);
        assert_eq!(out.keypoints.dims(), [1, s, m, 3]);
        assert_eq!(out.nocs.dims(), [1, s, m, 3]);
        assert_eq!(out.z_obj.dims(), [1, s, config.feature_dim]);
        assert_eq!(out.pose.rotation.dims(), [1, s, 3, 3]);
        assert_eq!(
            out.recon_model.dims(),
            [1, s, 3, m * config.reconstructor.pts_per_kpt]
        );
        assert_eq!(
            out.abs_translation.is_some(),
            rgbd,
            "absolute scale only with depth"
        );
        assert_eq!(out.derived_scale.is_some(), rgbd);
        assert!(out.log_scale_rgb.is_some());
        let nocs = out.nocs.clone().into_data().try_to_vec::<f32>().unwrap();
        assert!(nocs.iter().all(|v| v.is_finite() && v.abs() <= 0.5));
        // Every sampled pixel lies in the mask.
        let choose = out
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
    assert_eq!(out.nocs.dims(), [2, 2, config.num_keypoints, 3]);
    assert_eq!(out.z_obj.dims(), [2, 2, config.feature_dim]);
    let r = out.pose.rotation.into_data().try_to_vec::<f32>().unwrap();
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
    let t = mv.pose.translation.into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(&t[0..3], &t[3..6], "one pose repeated over the views");
    config.pose.multi_view_aggregation = false;
    config.cross_frame_z_obj = false;
    let sv = config
        .init(&device)
        .forward(input, ForwardMode::Eval { seed: 2 });
    let r = sv.pose.r6.dims();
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
            let frozen = path.starts_with("aggregator") || path.starts_with("depth_head");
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
fn augmentation_only_in_training_and_eval_is_deterministic() {
    let device = Device::flex();
    let model = OptPoseConfig::tiny().init(&device);
    let input = batch(1, 2, &device, false);
    let a = model.forward(input.clone(), ForwardMode::Eval { seed: 5 });
    let b = model.forward(input.clone(), ForwardMode::Eval { seed: 5 });
    let d = (a.pose.translation.clone() - b.pose.translation.clone())
        .abs()
        .max()
        .into_scalar::<f32>();
    assert_eq!(d, 0.0);
    // Training with augmentation changes the pose head's input; the undone pose stays close to
    // the un-augmented one only approximately, but its rotation is still a rotation.
    let t = model.forward(input, ForwardMode::Train { seed: 5 });
    let r = t.pose.rotation.clone().narrow(1, 0, 1).reshape([3, 3]);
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
        let valid: Vec<bool> = out
            .abs_valid
            .clone()
            .unwrap()
            .into_data()
            .try_to_vec::<bool>()
            .unwrap();
        let want: Vec<bool> = (0..3).map(|f| f != bad).collect();
        assert_eq!(valid, want);
        let t = host(out.abs_translation.clone().unwrap());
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
        let scale = out
            .derived_scale
            .clone()
            .unwrap()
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

/// Every float parameter's values, in the model's order.
struct Values(Vec<Vec<f32>>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .push(param.val().to_data().try_to_vec::<f32>().unwrap());
    }
}

fn values_of(model: &OptPose) -> Vec<Vec<f32>> {
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}

/// The tiny model from seed 5 built for `device` through the host, as the trainer builds it.
fn seeded_model(config: &OptPoseConfig, device: &Device) -> OptPose {
    opt_kernels::host::seed(device, 5);
    opt_kernels::host::place(config.init(&opt_kernels::host::device_for(device)), device)
}

/// On the backend under test (`OPT_DEVICE`): one seed gives flex's model bit for bit, and the
/// whole model's forward and backward (VGGT, the point encoder, the object branch, both scale
/// heads with their dropout) run there with flex's objective and gradients.
///
/// VGGT alone is compared tightly. The whole model's gradient is compared at 2 %: PointNet++'s
/// farthest-point sampling and ball query are discrete in the point positions, so the backends'
/// round-off (1e-6 in the point map) moves a few boundary points between groups, and the
/// BatchNorm layers after them (batch statistics of one sample) amplify that in their gradients.
#[test]
fn one_seed_one_model_and_flexs_gradients_on_the_backend_under_test() {
    let config = OptPoseConfig::tiny();
    let device = opt_fixtures::device().autodiff();
    let flex = Device::flex().autodiff();
    let (on_device, on_flex) = (seeded_model(&config, &device), seeded_model(&config, &flex));
    assert_eq!(
        values_of(&on_device),
        values_of(&on_flex),
        "initial weights"
    );

    // Known intrinsics, as in training (a random VGGT can predict a zero field of view).
    let input = batch(1, 2, &Device::flex(), true);
    let k = [50f32, 0.0, 28.0, 0.0, 50.0, 28.0, 0.0, 0.0, 1.0];
    let moved = |d: &Device| {
        let mut i = OptPoseInput::new(input.images.clone().to_device(d));
        i.masks = input.masks.clone().map(|m| m.to_device(d));
        i.sensor_depth = input.sensor_depth.clone().map(|t| t.to_device(d));
        let k = Tensor::<2>::from_data(burn::tensor::TensorData::new(k.to_vec(), [3, 3]), d);
        i.intrinsics = Some(k.reshape([1, 1, 3, 3]).expand([1, 2, 3, 3]));
        i.num_points = input.num_points;
        i
    };
    let gradients = |model: &OptPose, total: Tensor<1>| {
        let value = total.clone().into_scalar::<f32>();
        let grads = total.backward();
        let mut survey = GradValues {
            grads: &grads,
            path: Vec::new(),
            seen: Vec::new(),
        };
        model.visit(&mut survey);
        (value, survey.seen)
    };
    let geometry = |model: &OptPose, d: &Device| {
        let out = model.forward_geometry(&moved(d));
        let total = out.depth.mean_all()
            + out.depth_conf.mean_all()
            + out.world_points.mean_all()
            + out.world_points_conf.mean_all()
            + out.pose_enc.last().unwrap().clone().mean_all();
        gradients(model, total)
    };
    let whole = |model: &OptPose, d: &Device| {
        opt_kernels::host::seed(d, 9);
        let out = model.forward(moved(d), ForwardMode::Train { seed: 9 });
        gradients(model, everything(&out))
    };
    let factor = opt_fixtures::tolerance_factor();
    let backend = opt_fixtures::backend();
    for (what, run, objective_tolerance, gradient_tolerance) in [
        (
            "VGGT",
            &geometry as &dyn Fn(&OptPose, &Device) -> _,
            1e-5 * factor,
            1e-4 * factor,
        ),
        ("the whole model", &whole, 1e-5 * factor, 2e-2),
    ] {
        let (got, got_grads) = run(&on_device, &device);
        let (want, want_grads) = run(&on_flex, &flex);
        assert!(
            (got - want).abs() <= objective_tolerance * want.abs().max(1.0),
            "{what} on {backend}: objective {got}, flex {want}"
        );
        let relative = relative_difference(&got_grads, &want_grads);
        eprintln!("{what} on {backend}: objective {got} (flex {want}), gradient {relative:.2e}");
        assert!(
            relative <= gradient_tolerance as f64,
            "{what} on {backend}: the gradient differs from flex's by {relative:.3e} (relative L2)"
        );
    }
}

/// `‖got − want‖ / ‖want‖` over every parameter's gradient; both must have the same parameters
/// with gradients, and `want` a non-zero one.
fn relative_difference(
    got: &[(String, Option<Vec<f32>>)],
    want: &[(String, Option<Vec<f32>>)],
) -> f64 {
    assert_eq!(got.len(), want.len());
    let (mut diff, mut norm) = (0.0f64, 0.0f64);
    for ((name, got), (_, want)) in got.iter().zip(want) {
        assert_eq!(
            got.is_some(),
            want.is_some(),
            "{name}: a gradient on one backend only"
        );
        if let (Some(got), Some(want)) = (got, want) {
            for (g, w) in got.iter().zip(want) {
                diff += ((g - w) as f64).powi(2);
                norm += (*w as f64).powi(2);
            }
        }
    }
    assert!(
        norm > 0.0 && norm.is_finite(),
        "no finite gradient to compare"
    );
    (diff / norm).sqrt()
}

/// Every float parameter's path and gradient values, when it has a gradient.
struct GradValues<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    seen: Vec<(String, Option<Vec<f32>>)>,
}

impl ModuleVisitor for GradValues<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grad = param
            .val()
            .grad(self.grads)
            .map(|g| g.to_data().try_to_vec::<f32>().unwrap());
        self.seen.push((self.path.join("."), grad));
    }
}
