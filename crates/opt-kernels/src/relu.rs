//! ReLU whose backward keeps its output instead of its input.
//!
//! Burn's autodiff ReLU saves its input for the backward mask. The output gives the same mask
//! (`y > 0` exactly where `x > 0`, NaN where NaN), and in the usual `relu(linear(x))` the next
//! layer saves that output anyway: the input — the previous layer's output — is then freed
//! after the forward instead of living until the backward. One activation less per ReLU, the
//! same values and gradients bit for bit (flex's own `relu` and `relu_backward` compute both).

use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::ops::ActivationOps;
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};

use crate::bridge::{self, Route};

/// `max(x, 0)` elementwise (NaN stays NaN), any shape. Under autodiff on flex (float32) one
/// node that saves the output; elsewhere Burn's `relu`.
pub fn relu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    match bridge::route(&x) {
        Route::FlexAutodiff => autodiff::<NoCheckpointing, D>(x),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing, D>(x),
        Route::Flex | Route::Other => burn::tensor::activation::relu(x),
    }
}

#[derive(Debug)]
struct ReluBackward;

impl Backward<Flex, 1> for ReluBackward {
    /// The forward's output.
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let [parent] = ops.parents;
        if let Some(node) = parent {
            grads.register::<Flex>(node.id, Flex::relu_backward(ops.state, dy));
        }
    }
}

fn autodiff<C, const D: usize>(x: Tensor<D>) -> Tensor<D>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (xp, xg) = bridge::autodiff_parts::<C, _>(x);
    let y = Flex::relu(xp);
    let out = match ReluBackward.prepare::<C>([xg]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(y.clone(), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::bits;
    use burn::tensor::{Device, Distribution, TensorData};

    /// The output and the input's gradient of `relu` and of Burn's ReLU on `x0` (transposed
    /// first when `transpose`: a strided input), as bit patterns.
    fn both(x0: &Tensor<2>, transpose: bool) -> [(Vec<u32>, Vec<u32>); 2] {
        let device = Device::flex().autodiff();
        let [r, c] = x0.dims();
        let dims = if transpose { [c, r] } else { [r, c] };
        let w = Tensor::<2>::random(dims, Distribution::Normal(0.0, 1.0), &device);
        [true, false].map(|ours| {
            let x = Tensor::<2>::from_data(x0.to_data(), &device).require_grad();
            let t = if transpose {
                x.clone().swap_dims(0, 1)
            } else {
                x.clone()
            };
            let y = if ours {
                relu(t)
            } else {
                burn::tensor::activation::relu(t)
            };
            // A layer after the ReLU, so its output is also saved there.
            let grads = (y.clone() * w.clone()).sum().backward();
            let g = x.grad(&grads).expect("a gradient for x");
            (bits(y.inner()), bits(g))
        })
    }

    #[test]
    fn equals_burns_relu_bit_for_bit_with_its_gradient() {
        let mut values: Vec<f32> =
            Tensor::<1>::random([600], Distribution::Normal(0.0, 1.0), &Device::flex())
                .to_data()
                .try_to_vec::<f32>()
                .unwrap();
        values[..6].copy_from_slice(&[0.0, -0.0, f32::NAN, f32::INFINITY, -f32::INFINITY, 1e-40]);
        let x0 = Tensor::<2>::from_data(TensorData::new(values, [20, 30]), &Device::flex());
        let [(y1, g1), (y2, g2)] = both(&x0, false);
        assert_eq!(y1, y2);
        assert_eq!(g1, g2);
        assert!(
            f32::from_bits(y1[2]).is_nan() && f32::from_bits(g1[2]) != 0.0,
            "NaN passes its gradient on, as Burn's does"
        );
    }

    #[test]
    fn a_transposed_input_gives_burns_values_and_gradient() {
        let x0 = Tensor::<2>::random([7, 5], Distribution::Normal(0.0, 1.0), &Device::flex());
        let [(y1, g1), (y2, g2)] = both(&x0, true);
        assert_eq!(y1, y2);
        assert_eq!(g1, g2);
    }
}
