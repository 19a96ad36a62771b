//! Dropout whose mask is drawn on the host (`opt_kernels::host`), so a seed gives the same mask on
//! every backend; on flex it draws exactly what Burn's `Dropout::forward` draws (tested in
//! `tests/one_model.rs`, a binary of its own: the flex RNG is process-global).

use burn::nn::Dropout;
use burn::tensor::{Distribution, Tensor};

/// `layer` applied to `x` (any shape): in training on an autodiff device each entry is kept
/// with probability `1 − p` and scaled by `1 / (1 − p)`; otherwise `x` unchanged.
pub fn dropout<const D: usize>(layer: &Dropout, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if !layer.training.is_enabled() || !device.is_autodiff() || layer.prob == 0.0 {
        return x;
    }
    let keep = 1.0 - layer.prob;
    let mask = opt_kernels::host::random(x.dims(), Distribution::Bernoulli(keep), &device);
    x * mask * (1.0 / keep)
}
