//! A pointwise (kernel 1) 1-D convolution whose backward equals Burn's to the bit, with a weight
//! gradient that skips flex's copies.
//!
//! The object heads' MLPs are `Conv1d`s of kernel 1. Under autodiff Burn computes their weight
//! gradient as a convolution of the batch-swapped input by the batch-swapped output gradient,
//! which flex runs as its general 3-D convolution: the swapped input and gradient made
//! contiguous, the input again in NHWC order, the gradient again as a transposed weight, then per
//! input channel a zeroed im2col row filled and one matrix-vector product over the batch's
//! positions. The products here are those same calls, on operands laid out in one pass each. The
//! forward, the input gradient and the bias gradient are Burn's own calls.

use burn::tensor::Tensor;
use burn::tensor::module::conv1d as burn_conv1d;
use burn::tensor::ops::ConvOptions;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::TensorMetadata;
use burn_backend::ops::{FloatTensorOps, ModuleOps};
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::autocast;
use crate::bridge::{self, Route};
use crate::matmul::{self, Mat, Out};

/// Below this many multiply-adds (m·n·k) flex runs a convolution's products on one thread.
const FLEX_PARALLEL_MIN: usize = 192 * 192 * 192;

/// The options of a pointwise convolution: stride 1, no padding, dilation 1, one group.
fn pointwise_options() -> ConvOptions<1> {
    ConvOptions::new([1], [0], [1], 1)
}

/// `conv1d(x, weight, bias)` of kernel size 1 (stride 1, no padding, one group): the same
/// numbers as Burn's `conv1d`, forward and gradients.
///
/// Shapes: `x` `[B, C_in, L]`, `weight` `[C_out, C_in, 1]`, `bias` `[C_out]` → `[B, C_out, L]`.
/// Under autodiff on flex (float32) one graph node whose weight gradient is computed here;
/// elsewhere Burn's `conv1d`, in the compute type of [`autocast`] when it is on.
pub fn pointwise_conv1d(x: Tensor<3>, weight: Tensor<3>, bias: Option<Tensor<1>>) -> Tensor<3> {
    let options = pointwise_options();
    if autocast::on() {
        let bias = bias.map(autocast::down);
        let (x, weight) = (autocast::down(x), autocast::down(weight));
        return autocast::up(burn_conv1d(x, weight, bias, options));
    }
    let [_, c_in, _] = x.dims();
    let [c_out, wc_in, kernel] = weight.dims();
    let fits = wc_in == c_in && kernel == 1 && bias.as_ref().is_none_or(|b| b.dims()[0] == c_out);
    match (bridge::layer_route(&x, &weight, bias.as_ref()), fits) {
        (Route::FlexAutodiff, true) => autodiff::<NoCheckpointing>(x, weight, bias),
        (Route::FlexAutodiffBalanced, true) => autodiff::<BalancedCheckpointing>(x, weight, bias),
        _ => burn_conv1d(x, weight, bias, options),
    }
}

/// Whether flex runs the weight gradient's convolution (`[C_in, B, L]` by a kernel `[C_out, B,
/// L]`) through its general im2col path, the one [`weight_gradient`] reproduces: not its 1×1,
/// depthwise, small-channel or direct paths (burn-flex 0.22's `conv3d_f32` dispatch).
fn general_path(batch: usize, c_out: usize, length: usize) -> bool {
    let one_by_one = length == 1;
    let depthwise = batch == 1 && c_out == 1;
    let small_channel = batch <= 4 && c_out <= 16;
    let direct = batch >= 32 && length <= 8;
    !(one_by_one || depthwise || small_channel || direct)
}

/// `t [B, C, L]` (contiguous) as `[C, L·B]`: row `c` holds `t[b, c, l]` at `l·B + b`, the order
/// in which flex's im2col and transposed weight list the weight gradient's reduction.
fn positions_by_channel(t: &[f32], [batch, channels, length]: [usize; 3]) -> Vec<f32> {
    let row = length * batch;
    let mut out = vec![0.0f32; channels * row];
    out.par_chunks_mut(row.max(1))
        .enumerate()
        .for_each(|(c, dst)| {
            for (b, src) in t.chunks_exact(channels * length).enumerate() {
                let src = &src[c * length..][..length];
                for (l, &v) in src.iter().enumerate() {
                    dst[l * batch + b] = v;
                }
            }
        });
    out
}

/// Burn's weight gradient of a pointwise convolution, to the bit: `x` `[B, C_in, L]`, `weight`
/// `[C_out, C_in, 1]`, `dy` `[B, C_out, L]` → `[C_out, C_in, 1]`, the same view of a `[C_in,
/// C_out, 1]` buffer that Burn returns.
///
/// Each element is flex's product for it: gemm's `C_out × 1` product over `k = B·L`, the
/// reduction in `(l, b)` order, per input channel.
fn weight_gradient(x: &FlexTensor, weight: &FlexTensor, dy: &FlexTensor) -> FlexTensor {
    let [batch, c_in, length] = dims3(x);
    let c_out = dims3(dy)[1];
    let empty = batch * c_in * c_out * length == 0;
    if empty || !general_path(batch, c_out, length) {
        return Flex::conv1d_weight_backward(
            x.clone(),
            weight.clone(),
            dy.clone(),
            pointwise_options(),
        );
    }
    let (x, dy) = (bridge::contiguous(x), bridge::contiguous(dy));
    let k = batch * length;
    let xs = positions_by_channel(bridge::values(&x), [batch, c_in, length]);
    let dys = positions_by_channel(bridge::values(&dy), [batch, c_out, length]);
    let parallelism = if c_out * k >= FLEX_PARALLEL_MIN {
        matmul::Parallelism::Rayon(0)
    } else {
        matmul::Parallelism::None
    };
    // Per input channel flex's call: dst [c_out × 1] = dys [c_out × k] · col [k × 1], not
    // accumulated (gemm's path, and so its order of sums, follows from these sizes and strides).
    let mut out = vec![0.0f32; c_in * c_out];
    out.par_chunks_mut(c_out)
        .zip(xs.par_chunks(k))
        .for_each(|(dst, col)| {
            matmul::gemm(
                [c_out, 1, k],
                Out::new(dst, 1, false),
                Mat::new(&dys, (k, 1)),
                Mat::new(col, (1, k)),
                1.0,
                parallelism,
            );
        });
    let grad = bridge::new_tensor(out, [c_in, c_out, 1].into());
    Flex::float_swap_dims(grad, 0, 1)
}

fn dims3(t: &FlexTensor) -> [usize; 3] {
    let shape = t.shape();
    [shape[0], shape[1], shape[2]]
}

#[derive(Debug)]
struct PointwiseConv1dBackward;

#[derive(Clone, Debug)]
struct PointwiseConv1dState {
    x: FlexTensor,
    weight: FlexTensor,
    bias: FlexTensor,
}

impl Backward<Flex, 3> for PointwiseConv1dBackward {
    type State = PointwiseConv1dState;

    /// Burn's `Conv1DWithBias` backward, but for the weight gradient.
    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let PointwiseConv1dState { x, weight, bias } = ops.state;
        let [px, pw, pb] = ops.parents;
        if let Some(node) = px {
            let dx =
                Flex::conv1d_x_backward(x.clone(), weight.clone(), dy.clone(), pointwise_options());
            grads.register::<Flex>(node.id, dx);
        }
        if let Some(node) = pw {
            grads.register::<Flex>(node.id, weight_gradient(&x, &weight, &dy));
        }
        if let Some(node) = pb {
            grads.register::<Flex>(node.id, Flex::conv1d_bias_backward(x, bias, dy));
        }
    }
}

fn autodiff<C>(x: Tensor<3>, weight: Tensor<3>, bias: Option<Tensor<1>>) -> Tensor<3>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let c_out = weight.dims()[0];
    // A missing bias is a constant zero (no gradient), and not added (that would turn −0 into +0).
    let bridge::LayerParts {
        x: (xp, xg),
        weight: (wp, wg),
        bias: (bp, bg),
        has_bias,
    } = bridge::layer_parts::<C, 3, 3>(x, weight, bias, c_out);
    let y = Flex::conv1d(
        xp.clone(),
        wp.clone(),
        has_bias.then(|| bp.clone()),
        pointwise_options(),
    );
    let out = match PointwiseConv1dBackward
        .prepare::<C>([xg, wg, bg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            PointwiseConv1dState {
                x: xp,
                weight: wp,
                bias: bp,
            },
            y,
        ),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{bits, output_and_gradient_bits};
    use burn::tensor::{Device, Distribution};

    /// Output and gradients of [`pointwise_conv1d`] against Burn's `conv1d` on the same inputs:
    /// equal to the bit. `transposed`: `x` reaches the op as a strided view.
    fn compare(
        [batch, c_in, length]: [usize; 3],
        c_out: usize,
        bias: bool,
        transposed: bool,
        device: &Device,
    ) {
        let host = Device::flex();
        let x_dims = if transposed {
            [batch, length, c_in]
        } else {
            [batch, c_in, length]
        };
        let x0 = Tensor::<3>::random(x_dims, Distribution::Normal(0.0, 1.0), &host);
        let w0 = Tensor::<3>::random([c_out, c_in, 1], Distribution::Normal(0.0, 0.3), &host);
        let b0 = Tensor::<1>::random([c_out], Distribution::Normal(0.0, 1.0), &host);
        let g0 = Tensor::<3>::random(
            [batch, c_out, length],
            Distribution::Normal(0.0, 1.0),
            &host,
        );
        let run = |ours: bool| {
            let x = Tensor::<3>::from_data(x0.to_data(), device).require_grad();
            let w = Tensor::<3>::from_data(w0.to_data(), device).require_grad();
            let b = bias.then(|| Tensor::<1>::from_data(b0.to_data(), device).require_grad());
            let xin = if transposed {
                x.clone().swap_dims(1, 2)
            } else {
                x.clone()
            };
            let y = if ours {
                pointwise_conv1d(xin, w.clone(), b.clone())
            } else {
                burn_conv1d(xin, w.clone(), b.clone(), pointwise_options())
            };
            let g = Tensor::<3>::from_data(g0.to_data(), device);
            output_and_gradient_bits(y, g, &x, &w, b.as_ref())
        };
        let (ours, burns) = (run(true), run(false));
        assert_eq!(ours.len(), burns.len());
        for (i, (a, b)) in ours.iter().zip(&burns).enumerate() {
            assert!(
                a == b,
                "[{batch}, {c_in}, {length}] → {c_out}: output {i} differs from Burn's"
            );
        }
    }

    #[test]
    fn equals_burns_conv1d_to_the_bit() {
        let plain = Device::flex().autodiff();
        let balanced = Device::flex().autodiff().gradient_checkpointing();
        // The object heads' shapes at the quickstart's sizes (B·S 8, K 512, M 8) and wider.
        assert!(general_path(8, 64, 512));
        compare([8, 35, 512], 64, true, true, &plain);
        compare([8, 64, 512], 3, true, false, &plain);
        compare([8, 128, 8], 128, true, true, &plain);
        compare([4, 32, 300], 300, true, false, &plain);
        compare([6, 16, 40], 24, false, true, &plain);
        compare([6, 16, 40], 24, true, false, &balanced);
        // A reduction above gemm's 1024-long blocks, and over 256 outputs (its other product).
        compare([5, 12, 700], 20, true, false, &plain);
        compare([5, 12, 70], 260, true, true, &plain);
        // Flex's other paths for the weight gradient: 1×1, small-channel, direct, depthwise.
        for (dims, c_out) in [
            ([8, 10, 1], 12),
            ([3, 10, 50], 8),
            ([40, 33, 6], 20),
            ([1, 7, 30], 1),
        ] {
            assert!(!general_path(dims[0], c_out, dims[2]));
            compare(dims, c_out, true, false, &plain);
        }
    }

    #[test]
    fn off_autodiff_it_is_burns_conv1d() {
        let device = Device::flex();
        let x = Tensor::<3>::random([2, 5, 9], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<3>::random([4, 5, 1], Distribution::Normal(0.0, 1.0), &device);
        let b = Tensor::<1>::random([4], Distribution::Normal(0.0, 1.0), &device);
        let ours = pointwise_conv1d(x.clone(), w.clone(), Some(b.clone()));
        let burns = burn_conv1d(x, w, Some(b), pointwise_options());
        assert_eq!(bits(ours), bits(burns));
    }
}
