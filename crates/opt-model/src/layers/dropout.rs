//! Dropout whose mask is drawn on the host (`opt_kernels::host`), so a seed gives the same mask on
//! every backend; on flex it draws exactly what Burn's `Dropout::forward` draws.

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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::DropoutConfig;
    use burn::tensor::Device;

    /// On flex the host mask is Burn's own mask: a flex run is unchanged.
    #[test]
    fn equals_burns_dropout_on_flex() {
        let device = Device::flex().autodiff();
        let layer = DropoutConfig::new(0.3).init();
        let x = Tensor::<2>::ones([16, 9], &device);
        device.seed(11);
        let burns = layer.forward(x.clone()).to_data();
        opt_kernels::host::seed(&device, 11);
        let ours = dropout(&layer, x.clone()).to_data();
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
}
