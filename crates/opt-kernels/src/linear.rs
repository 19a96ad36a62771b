//! `x·W + b` as one op: the bias is the product's initial value, and the backward reads `x` and
//! `W` transposed through strides (two products and a column sum, no copies).
//!
//! Burn's linear under autodiff is a matmul node plus a broadcast bias-add node; its weight
//! gradient multiplies a transposed view of the activations, which flex copies first.

use burn::tensor::Tensor;
use burn::tensor::module::linear as burn_linear;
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

use crate::autocast;
use crate::bridge::{self, Route};
use crate::matmul::{self, Mat, Out};

/// `x·weight + bias` over the last axis: `x` `[..., d_in]`, `weight` `[d_in, d_out]` (Burn's
/// layout), `bias` `[d_out]` → `[..., d_out]`. On flex (float32) one op with its own backward;
/// elsewhere Burn's `linear`, in the compute type of [`autocast`] when it is on.
pub fn linear<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D> {
    if autocast::on() {
        let bias = bias.map(autocast::down);
        return autocast::up(burn_linear(autocast::down(x), autocast::down(weight), bias));
    }
    let fits = D >= 2 && x.dims()[D - 1] == weight.dims()[0];
    match (bridge::layer_route(&x, &weight, bias.as_ref()), fits) {
        (Route::Flex, true) => {
            let x = bridge::contiguous(&bridge::flex(x));
            let w = bridge::contiguous(&bridge::flex(weight));
            let b = bias.map(|b| bridge::contiguous(&bridge::flex(b)));
            bridge::from_flex(forward(&x, &w, b.as_ref()))
        }
        (Route::FlexAutodiff, true) => autodiff::<NoCheckpointing, D>(x, weight, bias),
        (Route::FlexAutodiffBalanced, true) => {
            autodiff::<BalancedCheckpointing, D>(x, weight, bias)
        }
        _ => burn_linear(x, weight, bias),
    }
}

/// `dst [m, n] (=|+=) lhs [m, k] · rhs [k, n]`.
fn product([m, n, k]: [usize; 3], dst: Out<'_>, lhs: Mat<'_>, rhs: Mat<'_>) {
    matmul::gemm(
        [m, n, k],
        dst,
        lhs,
        rhs,
        1.0,
        matmul::parallelism_for(m, n, k),
    );
}

fn forward(x: &FlexTensor, w: &FlexTensor, bias: Option<&FlexTensor>) -> FlexTensor {
    let shape = x.shape();
    let (d_in, d_out) = (w.shape()[0], w.shape()[1]);
    let xs = bridge::values(x);
    let rows = xs.len().checked_div(d_in).unwrap_or(0);
    let mut out = match bias {
        // The bias as the product's starting value: one pass instead of a separate add.
        Some(b) => bridge::values(b).repeat(rows),
        None => vec![0.0f32; rows * d_out],
    };
    product(
        [rows, d_out, d_in],
        Out::new(&mut out, d_out, bias.is_some()),
        Mat::new(xs, (d_in, 1)),
        Mat::new(bridge::values(w), (d_out, 1)),
    );
    let mut dims: Vec<usize> = shape.to_vec();
    *dims.last_mut().expect("rank >= 2") = d_out;
    bridge::new_tensor(out, dims.into())
}

/// `(dx, dweight, dbias)` of `x·W + b` given `dy`.
fn backward(
    x: &FlexTensor,
    w: &FlexTensor,
    dy: &FlexTensor,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let (d_in, d_out) = (w.shape()[0], w.shape()[1]);
    let dy = bridge::contiguous(dy);
    let (xs, ws, dys) = (bridge::values(x), bridge::values(w), bridge::values(&dy));
    let rows = xs.len().checked_div(d_in).unwrap_or(0);
    // dx [rows, d_in] = dy [rows, d_out] · Wᵀ [d_out, d_in]
    let mut dx = vec![0.0f32; rows * d_in];
    product(
        [rows, d_in, d_out],
        Out::new(&mut dx, d_in, false),
        Mat::new(dys, (d_out, 1)),
        Mat::new(ws, (1, d_out)),
    );
    // dW [d_in, d_out] = xᵀ [d_in, rows] · dy [rows, d_out]
    let mut dw = vec![0.0f32; d_in * d_out];
    product(
        [d_in, d_out, rows],
        Out::new(&mut dw, d_out, false),
        Mat::new(xs, (1, d_in)),
        Mat::new(dys, (d_out, 1)),
    );
    // db = Σ_rows dy, in row chunks summed in order (deterministic).
    let chunk = (16_384 / d_out.max(1)).max(1);
    let partial: Vec<Vec<f32>> = if d_out == 0 {
        Vec::new()
    } else {
        dys.par_chunks(chunk * d_out)
            .map(|rows| {
                let mut acc = vec![0.0f32; d_out];
                for row in rows.chunks_exact(d_out) {
                    for (a, v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
                acc
            })
            .collect()
    };
    let mut db = vec![0.0f32; d_out];
    for p in &partial {
        for (a, v) in db.iter_mut().zip(p) {
            *a += v;
        }
    }
    (
        bridge::new_tensor(dx, x.shape()),
        bridge::new_tensor(dw, w.shape()),
        bridge::new_tensor(db, [d_out].into()),
    )
}

#[derive(Debug)]
struct LinearBackward;

#[derive(Clone, Debug)]
struct LinearState {
    x: FlexTensor,
    weight: FlexTensor,
}

impl Backward<Flex, 3> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let (dx, dw, db) = backward(&ops.state.x, &ops.state.weight, &dy);
        let [px, pw, pb] = ops.parents;
        for (parent, grad) in [(px, dx), (pw, dw), (pb, db)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

fn autodiff<C, const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let d_out = weight.dims()[1];
    let bridge::LayerParts {
        x: (xp, xg),
        weight: (wp, wg),
        bias: (bp, bg),
        has_bias,
    } = bridge::layer_parts::<C, D, 2>(x, weight, bias, d_out);
    let (xc, wc, bc) = (
        bridge::contiguous(&xp),
        bridge::contiguous(&wp),
        bridge::contiguous(&bp),
    );
    let y = forward(&xc, &wc, has_bias.then_some(&bc));
    let out = match LinearBackward
        .prepare::<C>([xg, wg, bg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(LinearState { x: xc, weight: wc }, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_burns_linear_with_gradients() {
        let host = Device::flex();
        for (balanced, bias, rows) in [(false, true, 37), (true, false, 5), (false, true, 300)] {
            let device = if balanced {
                Device::flex().autodiff().gradient_checkpointing()
            } else {
                Device::flex().autodiff()
            };
            let x0 = Tensor::<3>::random([3, rows, 24], Distribution::Normal(0.0, 1.0), &host);
            let w0 = Tensor::<2>::random([24, 40], Distribution::Normal(0.0, 0.3), &host);
            let b0 = Tensor::<1>::random([40], Distribution::Normal(0.0, 1.0), &host);
            let d = (linear(x0.clone(), w0.clone(), bias.then(|| b0.clone()))
                - burn_linear(x0.clone(), w0.clone(), bias.then(|| b0.clone())))
            .abs()
            .max()
            .into_scalar::<f32>();
            assert!(d < 1e-4, "forward {d}");
            let lw = Tensor::<3>::random([3, rows, 40], Distribution::Normal(0.0, 1.0), &host);
            let run = |fused: bool| {
                let x = Tensor::<3>::from_data(x0.to_data(), &device).require_grad();
                let w = Tensor::<2>::from_data(w0.to_data(), &device).require_grad();
                let b = bias.then(|| Tensor::<1>::from_data(b0.to_data(), &device).require_grad());
                // A strided input, as after a transpose.
                let xt = x.clone().swap_dims(0, 1).swap_dims(0, 1);
                let y = if fused {
                    linear(xt, w.clone(), b.clone())
                } else {
                    burn_linear(xt, w.clone(), b.clone())
                };
                let grads = (y * Tensor::<3>::from_data(lw.to_data(), &device))
                    .sum()
                    .backward();
                let mut out = vec![
                    x.grad(&grads).unwrap().flatten::<1>(0, 2),
                    w.grad(&grads).unwrap().flatten::<1>(0, 1),
                ];
                if let Some(b) = b {
                    out.push(b.grad(&grads).unwrap());
                }
                out
            };
            for (i, (a, c)) in run(true).into_iter().zip(run(false)).enumerate() {
                let d = (a - c).abs().max().into_scalar::<f32>();
                assert!(d < 1e-3, "gradient {i}: {d}");
            }
        }
    }
}
