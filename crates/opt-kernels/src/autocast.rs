//! Mixed precision in the manner of PyTorch's autocast: inside [`with`], the matrix products of
//! the routed ops ([`crate::linear`], [`crate::attention`], [`crate::conv2d`]) run in a 16-bit
//! float type on the GPU backends, while parameters, everything else and every op's result stay
//! float32.
//!
//! Each product's inputs (activations and the float32 master weights) are cast down, Burn's own
//! op runs in the lower type and its result is cast back up. Under autodiff the casts are graph
//! nodes whose backward casts the gradient back, so the parameters' gradients arrive in float32
//! and the optimizer never sees a 16-bit number. Reductions (LayerNorm, the losses), the
//! element-wise ops and the fused flex kernels are untouched: the flex backend computes in
//! float32 only, and [`check`] refuses autocast there.
//!
//! The setting is per thread (the step's forward runs on the trainer's thread, as PyTorch's
//! autocast context is thread-local), and [`with`] restores the caller's setting on exit, a
//! panic included.

use std::cell::Cell;

use burn::tensor::{Device, FloatDType, Tensor};
use burn_dispatch::DispatchDevice;

thread_local! {
    static COMPUTE: Cell<Option<FloatDType>> = const { Cell::new(None) };
}

/// Why a device cannot compute a run's products in a lower precision.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AutocastError {
    /// The type is not a 16-bit float.
    #[error("{0:?} is not a 16-bit float type (F16, BF16)")]
    NotHalf(FloatDType),
    /// The flex backend computes in float32 only (its fused kernels are float32).
    #[error(
        "the flex (CPU) backend computes in float32 only: mixed precision needs a GPU backend \
         (--device wgpu, vulkan or cuda)"
    )]
    Flex,
    /// The device has no arithmetic in the type.
    #[error(
        "the device {device} has no {dtype:?} arithmetic (a wgpu/Vulkan device has F16 where the \
         GPU has shaderFloat16; BF16 needs CUDA or a Vulkan device with VK_KHR_shader_bfloat16)"
    )]
    Unsupported {
        /// The type asked for.
        dtype: FloatDType,
        /// The device, as Burn names it.
        device: String,
    },
}

/// Whether `device` can run the routed products in `dtype` (F16 or BF16).
pub fn check(device: &Device, dtype: FloatDType) -> Result<(), AutocastError> {
    if !matches!(dtype, FloatDType::F16 | FloatDType::BF16) {
        return Err(AutocastError::NotHalf(dtype));
    }
    let inner = device.clone().without_autodiff();
    if matches!(inner.as_dispatch(), DispatchDevice::Flex(_)) {
        return Err(AutocastError::Flex);
    }
    if !inner.supports_dtype(dtype) {
        return Err(AutocastError::Unsupported {
            dtype,
            device: format!("{inner:?}"),
        });
    }
    Ok(())
}

/// Runs `f` with the routed products computed in `dtype` (`None`: float32), then restores the
/// caller's setting, also when `f` panics.
pub fn with<T>(dtype: Option<FloatDType>, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<FloatDType>);
    impl Drop for Restore {
        fn drop(&mut self) {
            COMPUTE.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(COMPUTE.with(|c| c.replace(dtype)));
    f()
}

/// The compute type of the routed products on this thread now (`None`: float32).
pub fn current() -> Option<FloatDType> {
    COMPUTE.with(Cell::get)
}

/// `t` in the compute type when autocast is on and `t` is float32; otherwise `t`.
pub(crate) fn down<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    match current() {
        Some(dtype) if t.dtype() == burn::tensor::DType::F32 => t.cast(dtype),
        _ => t,
    }
}

/// A product's result back in float32 when autocast is on; otherwise `t`.
pub(crate) fn up<const D: usize>(t: Tensor<D>) -> Tensor<D> {
    match current() {
        Some(_) => t.cast(FloatDType::F32),
        None => t,
    }
}

/// Whether the routed ops should take Burn's path under autocast (a 16-bit compute type set).
pub(crate) fn on() -> bool {
    current().is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_restores_the_callers_setting_even_on_panic() {
        assert_eq!(current(), None);
        with(Some(FloatDType::F16), || {
            assert_eq!(current(), Some(FloatDType::F16));
            with(None, || assert_eq!(current(), None));
            assert_eq!(current(), Some(FloatDType::F16));
        });
        assert_eq!(current(), None);
        let caught = std::panic::catch_unwind(|| with(Some(FloatDType::BF16), || panic!("boom")));
        assert!(caught.is_err());
        assert_eq!(current(), None);
    }

    #[test]
    fn flex_and_non_half_types_are_refused() {
        let flex = Device::flex();
        assert_eq!(check(&flex, FloatDType::F16), Err(AutocastError::Flex));
        assert_eq!(
            check(&flex.clone().autodiff(), FloatDType::BF16),
            Err(AutocastError::Flex)
        );
        assert_eq!(
            check(&flex, FloatDType::F32),
            Err(AutocastError::NotHalf(FloatDType::F32))
        );
        assert!(
            check(&flex, FloatDType::F16)
                .unwrap_err()
                .to_string()
                .contains("GPU backend")
        );
    }

    #[test]
    fn casts_only_under_autocast() {
        let x = Tensor::<2>::ones([2, 2], &Device::flex());
        assert_eq!(down(x.clone()).dtype(), burn::tensor::DType::F32);
        assert_eq!(up(x.clone()).dtype(), burn::tensor::DType::F32);
    }
}
