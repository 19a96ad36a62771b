//! The host: where every random value of a run is drawn, so that one seed gives one model, one
//! dropout mask and so one run on every backend.
//!
//! Burn draws `Tensor::random` from the RNG of the tensor's own backend, and each backend has its
//! own generator: the same seed gives other initial weights on wgpu than on flex. Drawing on the
//! host's flex device and moving the values makes the device a detail: a wgpu run starts from
//! the very weights a flex run starts from, and a flex run draws exactly what it always drew.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Distribution, Tensor, TensorData};

/// The host device with `device`'s autodiff context, where a model for `device` is built.
pub fn device_for(device: &Device) -> Device {
    Device::flex().with_autodiff_context_from(device)
}

/// A float tensor's values on the host, row-major, as `f32` (any float dtype is converted).
///
/// # Panics
/// If the tensor's data cannot be read back as floats (a backend error).
pub fn values_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("float tensor data")
}

/// [`values_f32`] widened to `f64`, for host geometry.
pub fn values_f64<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    values_f32(t).into_iter().map(f64::from).collect()
}

/// Seeds the host's RNG and `device`'s own (for anything a backend draws by itself).
pub fn seed(device: &Device, seed: u64) {
    Device::flex().seed(seed);
    device.seed(seed);
}

/// Draws every parameter a module still holds lazily, in the module's order, from the host RNG
/// as it is now (Burn initialises a parameter at its first use).
pub fn materialise<M: Module>(module: &M) {
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            drop(param.val());
        }
    }
    module.visit(&mut Touch);
}

/// A module built on [`device_for`]`(device)` moved to `device`, every lazy parameter drawn
/// first; trainable parameters stay trainable (leaves of `device`'s graph), frozen ones frozen.
pub fn place<M: Module>(module: M, device: &Device) -> M {
    materialise(&module);
    if device.is_autodiff() {
        module.fork(device)
    } else {
        module.to_device(device)
    }
}

/// A tensor of `shape` drawn from `distribution` on the host, on `device`.
pub fn random<const D: usize>(
    shape: [usize; D],
    distribution: Distribution,
    device: &Device,
) -> Tensor<D> {
    let drawn: TensorData = Tensor::<D>::random(shape, distribution, &Device::flex()).into_data();
    Tensor::from_data(drawn, device)
}
