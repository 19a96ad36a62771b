//! Exact (erf) GELU with a vectorised erf, forward and backward.

use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::TensorMetadata;
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::bridge::{self, Route};
use crate::math;

/// Elements per rayon task.
const CHUNK: usize = 16_384;

/// `0.5·x·(1 + erf(x/√2))`, elementwise, any shape. On flex (float32) the vectorised kernel,
/// with its own backward under autodiff; elsewhere Burn's `gelu`.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    match bridge::route(&x) {
        Route::Flex => bridge::from_flex(forward(&bridge::contiguous(&bridge::flex(x)))),
        Route::FlexAutodiff => autodiff::<NoCheckpointing, D>(x),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing, D>(x),
        Route::Other => burn::tensor::activation::gelu(x),
    }
}

fn forward(x: &FlexTensor) -> FlexTensor {
    let xs = bridge::values(x);
    let mut y = vec![0.0f32; xs.len()];
    y.par_chunks_mut(CHUNK)
        .zip(xs.par_chunks(CHUNK))
        .for_each(|(y, x)| math::gelu(x, y));
    bridge::new_tensor(y, x.shape())
}

#[derive(Debug)]
struct GeluBackward;

impl Backward<Flex, 1> for GeluBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = bridge::contiguous(&grads.consume::<Flex>(&ops.node));
        let [parent] = ops.parents;
        if let Some(node) = parent {
            let x = &ops.state;
            let (xs, dys) = (bridge::values(x), bridge::values(&dy));
            let mut dx = vec![0.0f32; xs.len()];
            dx.par_chunks_mut(CHUNK)
                .zip(xs.par_chunks(CHUNK).zip(dys.par_chunks(CHUNK)))
                .for_each(|(dx, (x, dy))| math::gelu_backward(x, dy, dx));
            grads.register::<Flex>(node.id, bridge::new_tensor(dx, x.shape()));
        }
    }
}

fn autodiff<C, const D: usize>(x: Tensor<D>) -> Tensor<D>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (xp, xg) = bridge::autodiff_parts::<C, _>(x);
    let xc = bridge::contiguous(&xp);
    let y = forward(&xc);
    let out = match GeluBackward.prepare::<C>([xg]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(xc, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn matches_burns_gelu_and_its_gradient() {
        let device = Device::flex().autodiff();
        let x0 = Tensor::<3>::random([3, 50, 41], Distribution::Normal(0.0, 3.0), &Device::flex());
        let w = Tensor::<3>::random([3, 50, 41], Distribution::Normal(0.0, 1.0), &device);
        let run = |fused: bool| {
            let x = Tensor::<3>::from_data(x0.to_data(), &device).require_grad();
            let y = if fused {
                gelu(x.clone())
            } else {
                burn::tensor::activation::gelu(x.clone())
            };
            let grads = (y.clone() * w.clone()).sum().backward();
            (y.inner(), x.grad(&grads).unwrap())
        };
        let ((y1, g1), (y2, g2)) = (run(true), run(false));
        assert!((y1 - y2).abs().max().into_scalar::<f32>() < 1e-5);
        assert!((g1 - g2).abs().max().into_scalar::<f32>() < 1e-5);
        let plain = gelu(x0.clone()) - burn::tensor::activation::gelu(x0);
        assert!(plain.abs().max().into_scalar::<f32>() < 1e-5);
    }
}
