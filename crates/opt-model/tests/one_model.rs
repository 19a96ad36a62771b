//! One model on every backend (`OPT_DEVICE`): the seed's initial weights are flex's bit for bit
//! and the whole model's forward and backward give flex's objective and gradients. A test binary
//! of its own: it seeds the process-wide host RNG, which tests running beside it would draw from.

mod common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::DropoutConfig;
use burn::tensor::{Device, Gradients, Tensor};
use common::{batch, everything};
use opt_kernels::reduce::Reductions;
use opt_model::layers::dropout;
use opt_model::opt_pose::{ForwardMode, OptPose, OptPoseConfig, OptPoseInput};

/// The host RNG is process-global: the tests that seed it take turns.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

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
    let _turn = RNG.lock().unwrap_or_else(|p| p.into_inner());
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

/// On flex the host-drawn dropout mask is Burn's own mask: a flex run is unchanged.
#[test]
fn host_dropout_equals_burns_dropout_on_flex() {
    let _turn = RNG.lock().unwrap_or_else(|p| p.into_inner());
    let device = Device::flex().autodiff();
    let layer = DropoutConfig::new(0.3).init();
    let x = Tensor::<2>::ones([16, 9], &device);
    device.seed(11);
    let burns = layer.forward(x.clone()).to_data();
    opt_kernels::host::seed(&device, 11);
    let ours = dropout(&layer, x).to_data();
    assert_eq!(burns, ours);
    let kept = ours
        .try_to_vec::<f32>()
        .unwrap()
        .iter()
        .filter(|&&v| v > 0.0)
        .count();
    assert!((60..=140).contains(&kept), "{kept} of 144 kept at p = 0.3");
    let eval = Tensor::<2>::ones([3, 3], &Device::flex());
    assert_eq!(dropout(&layer, eval.clone()).to_data(), eval.to_data());
}
