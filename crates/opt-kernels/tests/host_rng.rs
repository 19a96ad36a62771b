//! Initial weights drawn on the host from a seed. Alone in their test binary: the flex RNG is
//! process-global, and the unit tests of this crate draw from it concurrently.

use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Tensor};
use opt_kernels::host::{device_for, place, random, seed};

/// The flex RNG is process-global: the tests that seed it take turns.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn values(layer: &Linear) -> Vec<f32> {
    layer.weight.val().to_data().try_to_vec::<f32>().unwrap()
}

/// A layer built through the host is the layer a flex run builds from the same seed, and a
/// trainable leaf on an autodiff device.
#[test]
fn placed_weights_are_the_seeded_flex_weights() {
    let _turn = RNG.lock().unwrap_or_else(|p| p.into_inner());
    let device = Device::flex().autodiff();
    device.seed(7);
    let direct = LinearConfig::new(6, 5).init(&device);
    let direct = values(&direct);

    seed(&device, 7);
    let placed = place(LinearConfig::new(6, 5).init(&device_for(&device)), &device);
    assert_eq!(values(&placed), direct);
    assert!(placed.weight.val().is_require_grad());
    let x = Tensor::<2>::ones([2, 6], &device);
    let grads = placed.forward(x).sum().backward();
    assert!(
        placed.weight.grad(&grads).is_some(),
        "the placed weight is a leaf"
    );
}

#[test]
fn random_draws_on_the_host() {
    let _turn = RNG.lock().unwrap_or_else(|p| p.into_inner());
    seed(&Device::flex(), 3);
    let a = random([4, 3], Distribution::Default, &Device::flex().autodiff());
    Device::flex().seed(3);
    let b = Tensor::<2>::random([4, 3], Distribution::Default, &Device::flex());
    assert_eq!(
        a.to_data().try_to_vec::<f32>(),
        b.to_data().try_to_vec::<f32>()
    );
}
