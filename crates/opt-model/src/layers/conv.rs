use burn::nn::conv::{Conv1d, Conv2d};
use burn::nn::{PaddingConfig1d, PaddingConfig2d};
use burn::tensor::Tensor;

/// A [`Conv1d`] applied through `opt_kernels::pointwise_conv1d` (Burn's numbers, with a weight
/// gradient that skips flex's copies under autodiff) when it is pointwise: kernel 1, stride 1,
/// no padding, one group; through Burn's `Conv1d::forward` otherwise. `[B, C_in, L] → [B, C_out,
/// L_out]`, the same bits either way.
pub fn conv1d(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    let unpadded = matches!(
        conv.padding,
        PaddingConfig1d::Valid | PaddingConfig1d::Explicit(0, 0)
    );
    let unit = conv.stride == 1 && conv.dilation == 1 && conv.groups == 1;
    if conv.kernel_size == 1 && unit && unpadded {
        opt_kernels::pointwise_conv1d(x, conv.weight.val(), conv.bias.as_ref().map(|b| b.val()))
    } else {
        conv.forward(x)
    }
}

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
    use burn::nn::conv::{Conv1dConfig, Conv2dConfig};
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_conv1d_to_the_bit() {
        let device = Device::flex().autodiff();
        for (kernel, padding) in [
            (1, PaddingConfig1d::Valid),
            (3, PaddingConfig1d::Explicit(1, 1)),
        ] {
            let conv = Conv1dConfig::new(6, 5, kernel)
                .with_padding(padding)
                .init(&device);
            let x = Tensor::<3>::random([8, 6, 40], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let bits = |y: Tensor<3>| {
                let grads = y.clone().powi_scalar(2).sum().backward();
                let weight = conv.weight.val().grad(&grads).expect("weight gradient");
                [
                    y.inner().into_data(),
                    weight.into_data(),
                    x.grad(&grads).expect("x").into_data(),
                ]
                .map(|d| d.try_to_vec::<f32>().expect("float32"))
                .map(|v| v.iter().map(|e| e.to_bits()).collect::<Vec<_>>())
            };
            assert_eq!(
                bits(conv1d(&conv, x.clone())),
                bits(conv.forward(x.clone()))
            );
        }
    }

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
