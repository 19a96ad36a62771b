//! VGGT's 2-D rotary position embedding as one op, forward and backward.
//!
//! Composed from Burn ops it is a dozen narrows, negations, concatenations, products and sums on
//! every query and key tensor, each one a pass over memory and a node of the autodiff graph.

use std::sync::Arc;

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

/// Cosine and sine tables of a 2-D RoPE for `n` tokens: each `[n, half]` row-major, where
/// `half` is half the head dimension; `*_y` rotate the first half of a head, `*_x` the second.
#[derive(Clone, Debug)]
pub struct RopeTables {
    /// Tokens.
    pub n: usize,
    /// Half the head dimension.
    pub half: usize,
    /// `[n, half]` cosines of the vertical angles.
    pub cos_y: Arc<Vec<f32>>,
    /// `[n, half]` sines of the vertical angles.
    pub sin_y: Arc<Vec<f32>>,
    /// `[n, half]` cosines of the horizontal angles.
    pub cos_x: Arc<Vec<f32>>,
    /// `[n, half]` sines of the horizontal angles.
    pub sin_x: Arc<Vec<f32>>,
}

/// Rotates queries or keys `x` `[B, heads, n, 2·half]`: within each half of the head `t`,
/// `t·cos + rotate(t)·sin` with `rotate([t₁, t₂]) = [−t₂, t₁]` (the two quarters).
///
/// On flex (float32) one op with its own backward; otherwise, or when `x` does not fit the
/// tables, `composed(x)`: the caller's rotation from Burn ops.
pub fn rope_2d(
    x: Tensor<4>,
    tables: &RopeTables,
    composed: impl FnOnce(Tensor<4>) -> Tensor<4>,
) -> Tensor<4> {
    let [_, _, n, d] = x.dims();
    if n != tables.n || d != 2 * tables.half || !tables.half.is_multiple_of(2) {
        return composed(x);
    }
    match bridge::route(&x) {
        Route::Flex => {
            let x = bridge::contiguous(&bridge::flex(x));
            bridge::from_flex(apply(&x, tables, false))
        }
        Route::FlexAutodiff => autodiff::<NoCheckpointing>(x, tables),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing>(x, tables),
        Route::Other => composed(x),
    }
}

/// The rotation (`transpose = false`) or its transpose, the backward (`true`).
fn apply(x: &FlexTensor, t: &RopeTables, transpose: bool) -> FlexTensor {
    let xs = bridge::values(x);
    let len = t.n * 2 * t.half;
    let mut out = vec![0.0f32; xs.len()];
    // One task per (batch, head) sequence.
    out.par_chunks_mut(len.max(1))
        .zip(xs.par_chunks(len.max(1)))
        .for_each(|(o, x)| rotate_sequence(x, o, t, transpose));
    bridge::new_tensor(out, x.shape())
}

/// The rotation (or its transpose) of one head's sequence `x` `[n, 2·half]` into `out`.
pub(crate) fn rotate_sequence(x: &[f32], out: &mut [f32], t: &RopeTables, transpose: bool) {
    let (n, half) = (t.n, t.half);
    let d = 2 * half;
    let q = half / 2;
    for i in 0..n {
        for (offset, cos, sin) in [(0, &t.cos_y, &t.sin_y), (half, &t.cos_x, &t.sin_x)] {
            let (c, s) = (&cos[i * half..][..half], &sin[i * half..][..half]);
            let src = &x[i * d + offset..][..half];
            let dst = &mut out[i * d + offset..][..half];
            let (t1, t2) = src.split_at(q);
            let (y1, y2) = dst.split_at_mut(q);
            if transpose {
                for k in 0..q {
                    y1[k] = t1[k] * c[k] + t2[k] * s[q + k];
                    y2[k] = t2[k] * c[q + k] - t1[k] * s[k];
                }
            } else {
                for k in 0..q {
                    y1[k] = t1[k] * c[k] - t2[k] * s[k];
                    y2[k] = t2[k] * c[q + k] + t1[k] * s[q + k];
                }
            }
        }
    }
}

#[derive(Debug)]
struct RopeBackward;

impl Backward<Flex, 1> for RopeBackward {
    type State = RopeTables;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = bridge::contiguous(&grads.consume::<Flex>(&ops.node));
        let [parent] = ops.parents;
        if let Some(node) = parent {
            grads.register::<Flex>(node.id, apply(&dy, &ops.state, true));
        }
    }
}

fn autodiff<C>(x: Tensor<4>, tables: &RopeTables) -> Tensor<4>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (xp, xg) = bridge::autodiff_parts::<C, _>(x);
    let y = apply(&bridge::contiguous(&xp), tables, false);
    let out = match RopeBackward.prepare::<C>([xg]).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(tables.clone(), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

/// Table and reference rotation shared by this crate's tests.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use burn::tensor::TensorData;

    /// Arbitrary (not trigonometric) tables of `n` tokens and half-width `half`.
    pub(crate) fn tables(n: usize, half: usize) -> RopeTables {
        let f = |seed: f32| {
            Arc::new(
                (0..n * half)
                    .map(|i| ((i as f32) * 0.37 + seed).sin())
                    .collect::<Vec<_>>(),
            )
        };
        RopeTables {
            n,
            half,
            cos_y: f(0.1),
            sin_y: f(0.7),
            cos_x: f(1.3),
            sin_x: f(2.1),
        }
    }

    /// The rotation composed from Burn ops, as the model writes it.
    pub(crate) fn composed(x: Tensor<4>, t: &RopeTables) -> Tensor<4> {
        let dev = x.device();
        let table = |v: &Arc<Vec<f32>>| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 1, t.n, t.half]), &dev)
        };
        let rot = |u: Tensor<4>, c: Tensor<4>, s: Tensor<4>| {
            let h = u.dims()[3];
            let r = Tensor::cat(
                vec![
                    u.clone().narrow(3, h / 2, h / 2).neg(),
                    u.clone().narrow(3, 0, h / 2),
                ],
                3,
            );
            u * c + r * s
        };
        let d = x.dims()[3];
        Tensor::cat(
            vec![
                rot(
                    x.clone().narrow(3, 0, d / 2),
                    table(&t.cos_y),
                    table(&t.sin_y),
                ),
                rot(x.narrow(3, d / 2, d / 2), table(&t.cos_x), table(&t.sin_x)),
            ],
            3,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::{composed, tables};
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn equals_the_composed_rotation_and_its_gradient() {
        let t = tables(7, 8);
        let host = Device::flex();
        let x0 = Tensor::<4>::random([2, 3, 7, 16], Distribution::Normal(0.0, 1.0), &host);
        let fallback = |_: Tensor<4>| -> Tensor<4> { panic!("flex takes the fused path") };
        let d = (rope_2d(x0.clone(), &t, fallback) - composed(x0.clone(), &t))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-6, "{d}");
        let device = Device::flex().autodiff();
        let w = Tensor::<4>::random([2, 3, 7, 16], Distribution::Normal(0.0, 1.0), &device);
        let grad = |fused: bool| {
            let x = Tensor::<4>::from_data(x0.to_data(), &device).require_grad();
            let y = if fused {
                rope_2d(x.clone(), &t, fallback)
            } else {
                composed(x.clone(), &t)
            };
            let grads = (y * w.clone()).sum().backward();
            x.grad(&grads).unwrap()
        };
        let d = (grad(true) - grad(false)).abs().max().into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
        // Sizes that do not fit the tables take the caller's composition.
        let other = Tensor::<4>::ones([1, 1, 6, 16], &host);
        let y = rope_2d(other, &t, |x| x * 2.0);
        assert_eq!(y.sum().into_scalar::<f32>(), 192.0);
    }
}
