use burn::nn::Linear;
use burn::tensor::Tensor;

/// A [`Linear`] applied through `opt_kernels::linear` (one op with a copy-free backward on flex,
/// Burn's `linear` elsewhere): `[..., d_in] → [..., d_out]`, the same numbers either way.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    opt_kernels::linear(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

/// A [`Linear`] as Burn applies it, to the bit, through `opt_kernels::batched_linear` (under
/// autodiff on flex, where Burn keeps `x`'s batches, a weight gradient without a per-batch tensor):
/// `[..., d_in] → [..., d_out]`.
pub fn batched_linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    opt_kernels::batched_linear(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_linear_forward() {
        let device = Device::flex();
        for bias in [true, false] {
            let layer = LinearConfig::new(6, 4).with_bias(bias).init(&device);
            let x = Tensor::<3>::random([2, 3, 6], Distribution::Normal(0.0, 1.0), &device);
            let d = (linear(&layer, x.clone()) - layer.forward(x))
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-5, "{d}");
        }
    }
}
