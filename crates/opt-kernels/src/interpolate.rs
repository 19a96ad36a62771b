//! Bilinear resizing of `[B, C, H, W]` feature maps, separable: each input row is resampled
//! horizontally once, then output rows blend two of those.
//!
//! Burn's flex kernel recomputes both source coordinates in f64 for every output pixel; the DPT
//! heads resize full-resolution maps several times per forward.
//!
//! On every other backend the resize is two matrix products with the interpolation weights
//! (`x · Rx`, then `· Ry` along the other axis): Burn 0.22's CubeCL backends have no backward for
//! bilinear interpolation (`interpolate_backward` fails with "Bilinear interpolation backward is
//! not supported by JIT backend") and ndarray has none either, while a matrix product
//! differentiates everywhere. The weights are PyTorch's, so the values equal the kernel's up to
//! f32 rounding.

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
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
        (_, true) => by_matrices(x, [out_h, out_w], align_corners),
        (_, false) => interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(align_corners)
                .with_output_size([out_h, out_w]),
        ),
    }
}

/// The resize as two matrix products, differentiable on every backend: `[B, C, H, W]` →
/// `[B, C, out_h, out_w]`.
fn by_matrices(x: Tensor<4>, [out_h, out_w]: [usize; 2], align_corners: bool) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let dtype = x.dtype();
    let rx = weights(w, out_w, align_corners, &device).cast(dtype);
    let ry = weights(h, out_h, align_corners, &device).cast(dtype);
    let rows = x.reshape([b * c * h, w]).matmul(rx);
    let cols = rows
        .reshape([b * c, h, out_w])
        .swap_dims(1, 2)
        .reshape([b * c * out_w, h])
        .matmul(ry);
    cols.reshape([b * c, out_w, out_h])
        .swap_dims(1, 2)
        .reshape([b, c, out_h, out_w])
}

/// The `[input, output]` matrix whose column `o` holds the two taps of output coordinate `o`.
fn weights(input: usize, output: usize, align_corners: bool, device: &Device) -> Tensor<2> {
    let mut m = vec![0.0f32; input * output];
    for (o, (low, high, a)) in taps(input, output, align_corners).into_iter().enumerate() {
        m[low * output + o] += 1.0 - a;
        m[high * output + o] += a;
    }
    Tensor::from_data(TensorData::new(m, [input, output]), device)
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

    /// The other backends' path: the same values and gradients as the flex kernel.
    #[test]
    fn matrix_products_match_the_kernel() {
        let device = Device::flex().autodiff();
        for (size, out, align) in [
            ([5, 7], [10, 14], true),
            ([5, 7], [11, 3], false),
            ([8, 8], [4, 4], false),
            ([1, 6], [3, 9], true),
            ([4, 1], [7, 1], false),
        ] {
            let x0 = Tensor::<4>::random(
                [2, 3, size[0], size[1]],
                Distribution::Normal(0.0, 1.0),
                &Device::flex(),
            );
            let w = Tensor::<4>::random(
                [2, 3, out[0], out[1]],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let run = |matrices: bool| {
                let x = Tensor::<4>::from_data(x0.to_data(), &device).require_grad();
                let y = if matrices {
                    by_matrices(x.clone(), out, align)
                } else {
                    bilinear(x.clone(), out, align)
                };
                let values = y.to_data().try_to_vec::<f32>().unwrap();
                let grads = (y * w.clone()).sum().backward();
                let g = x
                    .grad(&grads)
                    .unwrap()
                    .to_data()
                    .try_to_vec::<f32>()
                    .unwrap();
                (values, g)
            };
            let (kernel, matrix) = (run(false), run(true));
            for (what, a, b) in [
                ("values", &kernel.0, &matrix.0),
                ("grads", &kernel.1, &matrix.1),
            ] {
                let d = a
                    .iter()
                    .zip(b)
                    .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()));
                assert!(
                    d < 1e-5,
                    "{size:?}->{out:?} align {align}: {what} differ by {d}"
                );
            }
        }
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
