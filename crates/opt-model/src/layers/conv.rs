use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;

/// A [`Conv2d`] applied through `opt_kernels::conv2d` (NCHW im2col kernels on flex, with their own
/// backward under autodiff)
/// when it has one group, unit dilation and symmetric padding; through Burn's `Conv2d::forward`
/// otherwise. `[B, C_in, H, W] → [B, C_out, H_out, W_out]`, the same numbers either way.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let padding = match conv.padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            Some([top, left])
        }
        _ => None,
    };
    match padding {
        Some(padding) if conv.groups == 1 && conv.dilation == [1, 1] => opt_kernels::conv2d(
            x,
            conv.weight.val(),
            conv.bias.as_ref().map(|b| b.val()),
            conv.stride,
            padding,
        ),
        _ => conv.forward(x),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_conv2d_forward() {
        let device = Device::flex();
        for (padding, stride) in [
            (PaddingConfig2d::Explicit(1, 1, 1, 1), [1, 1]),
            (PaddingConfig2d::Valid, [2, 2]),
            (PaddingConfig2d::Explicit(0, 1, 1, 0), [1, 1]),
        ] {
            let conv = Conv2dConfig::new([3, 4], [3, 3])
                .with_padding(padding)
                .with_stride(stride)
                .init(&device);
            let x = Tensor::<4>::random([2, 3, 10, 9], Distribution::Normal(0.0, 1.0), &device);
            let d = (conv2d(&conv, x.clone()) - conv.forward(x))
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-4, "{d}");
        }
    }
}
