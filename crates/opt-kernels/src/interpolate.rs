//! Bilinear resizing of `[B, C, H, W]` feature maps, separable: each input row is resampled
//! horizontally once, then output rows blend two of those.
//!
//! Burn's flex kernel recomputes both source coordinates in f64 for every output pixel; the DPT
//! heads resize full-resolution maps several times per forward.

use burn::tensor::Tensor;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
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

/// Bilinear resize of `x` `[B, C, H, W]` to `[B, C, out_h, out_w]`, with PyTorch's
/// `align_corners` semantics (Burn's and PyTorch's source-coordinate rule, border clamped).
pub fn bilinear(x: Tensor<4>, [out_h, out_w]: [usize; 2], align_corners: bool) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    let usable = h > 0 && w > 0 && out_h > 0 && out_w > 0;
    match (bridge::route(&x), usable) {
        (Route::Flex, true) => {
            let x = bridge::contiguous(&bridge::flex(x));
            bridge::from_flex(forward(&x, out_h, out_w, align_corners))
        }
        (Route::FlexAutodiff, true) => {
            autodiff::<NoCheckpointing>(x, [out_h, out_w], align_corners)
        }
        (Route::FlexAutodiffBalanced, true) => {
            autodiff::<BalancedCheckpointing>(x, [out_h, out_w], align_corners)
        }
        _ => interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(align_corners)
                .with_output_size([out_h, out_w]),
        ),
    }
}

/// For each output coordinate: the two source indices and the weight of the second.
fn taps(input: usize, output: usize, align_corners: bool) -> Vec<(usize, usize, f32)> {
    let ratio = if align_corners {
        (input as f64 - 1.0) / (output.max(1) - 1).max(1) as f64
    } else {
        input as f64 / output as f64
    };
    (0..output)
        .map(|o| {
            let src = if align_corners {
                o as f64 * ratio
            } else {
                (o as f64 + 0.5) * ratio - 0.5
            };
            let low = src.floor().max(0.0) as usize;
            let low = low.min(input - 1);
            let high = (low + 1).min(input - 1);
            (low, high, (src - low as f64).max(0.0) as f32)
        })
        .collect()
}

fn forward(x: &FlexTensor, out_h: usize, out_w: usize, align_corners: bool) -> FlexTensor {
    let s = x.shape();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let xs = bridge::values(x);
    let ty = taps(h, out_h, align_corners);
    let tx = taps(w, out_w, align_corners);
    let mut out = vec![0.0f32; b * c * out_h * out_w];
    out.par_chunks_mut(out_h * out_w)
        .zip(xs.par_chunks(h * w))
        .for_each(|(o, plane)| {
            // Every input row resampled horizontally: [h, out_w].
            let mut rows = vec![0.0f32; h * out_w];
            for (y, row) in rows.chunks_exact_mut(out_w).enumerate() {
                let src = &plane[y * w..][..w];
                for (r, &(x0, x1, a)) in row.iter_mut().zip(&tx) {
                    *r = src[x0] + a * (src[x1] - src[x0]);
                }
            }
            for (orow, &(y0, y1, a)) in o.chunks_exact_mut(out_w).zip(&ty) {
                let (r0, r1) = (&rows[y0 * out_w..][..out_w], &rows[y1 * out_w..][..out_w]);
                for ((v, &p), &q) in orow.iter_mut().zip(r0).zip(r1) {
                    *v = p + a * (q - p);
                }
            }
        });
    bridge::new_tensor(out, [b, c, out_h, out_w].into())
}

/// The adjoint of [`forward`]: `dy` `[B, C, out_h, out_w]` → `dx` `[B, C, h, w]`.
fn backward(dy: &FlexTensor, h: usize, w: usize, align_corners: bool) -> FlexTensor {
    let s = dy.shape();
    let (b, c, out_h, out_w) = (s[0], s[1], s[2], s[3]);
    let dy = bridge::contiguous(dy);
    let dys = bridge::values(&dy);
    let ty = taps(h, out_h, align_corners);
    let tx = taps(w, out_w, align_corners);
    let mut dx = vec![0.0f32; b * c * h * w];
    dx.par_chunks_mut(h * w)
        .zip(dys.par_chunks(out_h * out_w))
        .for_each(|(dplane, g)| {
            let mut rows = vec![0.0f32; h * out_w];
            for (grow, &(y0, y1, a)) in g.chunks_exact(out_w).zip(&ty) {
                for (i, &v) in grow.iter().enumerate() {
                    rows[y0 * out_w + i] += (1.0 - a) * v;
                    rows[y1 * out_w + i] += a * v;
                }
            }
            for (y, row) in rows.chunks_exact(out_w).enumerate() {
                let dst = &mut dplane[y * w..][..w];
                for (&v, &(x0, x1, a)) in row.iter().zip(&tx) {
                    dst[x0] += (1.0 - a) * v;
                    dst[x1] += a * v;
                }
            }
        });
    bridge::new_tensor(dx, [b, c, h, w].into())
}

#[derive(Debug)]
struct BilinearBackward;

impl Backward<Flex, 1> for BilinearBackward {
    /// Input height, width and `align_corners`.
    type State = (usize, usize, bool);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let [parent] = ops.parents;
        if let Some(node) = parent {
            let (h, w, align) = ops.state;
            grads.register::<Flex>(node.id, backward(&dy, h, w, align));
        }
    }
}

fn autodiff<C>(x: Tensor<4>, [out_h, out_w]: [usize; 2], align_corners: bool) -> Tensor<4>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let [_, _, h, w] = x.dims();
    let (xp, xg) = bridge::autodiff_parts::<C, _>(x);
    let y = forward(&bridge::contiguous(&xp), out_h, out_w, align_corners);
    let out = match BilinearBackward
        .prepare::<C>([xg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((h, w, align_corners), y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn burns(x: Tensor<4>, size: [usize; 2], align: bool) -> Tensor<4> {
        interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(align)
                .with_output_size(size),
        )
    }

    #[test]
    fn forward_and_gradient_match_burns_interpolate() {
        let host = Device::flex();
        let device = Device::flex().autodiff();
        for (size, out, align) in [
            ([5, 7], [10, 14], true),
            ([5, 7], [11, 3], false),
            ([8, 8], [4, 4], false),
            ([1, 6], [3, 9], true),
        ] {
            let x0 = Tensor::<4>::random(
                [2, 3, size[0], size[1]],
                Distribution::Normal(0.0, 1.0),
                &host,
            );
            let d = (bilinear(x0.clone(), out, align) - burns(x0.clone(), out, align))
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-5, "{size:?}->{out:?} align {align}: {d}");
            let w = Tensor::<4>::random(
                [2, 3, out[0], out[1]],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let grad = |fused: bool| {
                let x = Tensor::<4>::from_data(x0.to_data(), &device).require_grad();
                let y = if fused {
                    bilinear(x.clone(), out, align)
                } else {
                    burns(x.clone(), out, align)
                };
                let grads = (y * w.clone()).sum().backward();
                x.grad(&grads).unwrap()
            };
            let d = (grad(true) - grad(false)).abs().max().into_scalar::<f32>();
            assert!(d < 1e-4, "gradient {size:?}->{out:?} align {align}: {d}");
        }
    }
}
