//! 2-D convolution forward (inference) as im2col over tiles of output rows and one matrix
//! product per tile, in NCHW throughout.
//!
//! Burn's flex convolution goes through a 3-D NHWC im2col that copies element by element and
//! transposes its input and output; the DPT heads run 3×3 convolutions on full-resolution maps.
//! Here each im2col row is a shifted copy of an input row (a `memcpy` at stride 1), and the
//! product writes straight into the NCHW output. Under autodiff Burn's own convolution (and its
//! backward) runs.

use burn::tensor::Tensor;
use burn::tensor::module::conv2d as burn_conv2d;
use burn::tensor::ops::ConvOptions;
use burn_backend::TensorMetadata;
use burn_flex::FlexTensor;
use rayon::prelude::*;

use crate::bridge::{self, Route};

/// Elements of an im2col tile (4 MiB of f32).
const TILE_ELEMS: usize = 1 << 20;

/// `conv2d(x, weight, bias)` with `stride` and `padding` (dilation 1, one group).
///
/// Shapes: `x` `[B, C_in, H, W]`, `weight` `[C_out, C_in, kh, kw]`, `bias` `[C_out]` →
/// `[B, C_out, H_out, W_out]`. Flex without autodiff (float32) runs this module's kernel; every
/// other case Burn's `conv2d`.
pub fn conv2d(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: [usize; 2],
    padding: [usize; 2],
) -> Tensor<4> {
    let mut routes = vec![bridge::route(&x), bridge::route(&weight)];
    if let Some(b) = &bias {
        routes.push(bridge::route(b));
    }
    let [_, c_in, h, w] = x.dims();
    let [_, wc_in, kh, kw] = weight.dims();
    let fits = c_in == wc_in
        && stride[0] > 0
        && stride[1] > 0
        && h + 2 * padding[0] >= kh
        && w + 2 * padding[1] >= kw;
    if bridge::common_route(&routes) == Route::Flex && fits {
        let x = bridge::contiguous(&bridge::flex(x));
        let weight = bridge::contiguous(&bridge::flex(weight));
        let bias = bias.map(|b| bridge::contiguous(&bridge::flex(b)));
        return bridge::from_flex(forward(&x, &weight, bias.as_ref(), stride, padding));
    }
    burn_conv2d(
        x,
        weight,
        bias,
        ConvOptions::new(stride, padding, [1, 1], 1),
    )
}

/// A raw pointer that rayon tasks writing disjoint elements may share.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: the tasks that share it write disjoint index sets (see `forward`).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    // A method, so closures capture the whole `Sync` wrapper rather than its raw-pointer field.
    fn at(&self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    [sh, sw]: [usize; 2],
    [ph, pw]: [usize; 2],
) -> FlexTensor {
    let (xs_shape, ws_shape) = (x.shape(), weight.shape());
    let (b, c_in, h, w) = (xs_shape[0], xs_shape[1], xs_shape[2], xs_shape[3]);
    let (c_out, kh, kw) = (ws_shape[0], ws_shape[2], ws_shape[3]);
    let oh = (h + 2 * ph - kh) / sh + 1;
    let ow = (w + 2 * pw - kw) / sw + 1;
    let (xs, ws) = (bridge::values(x), bridge::values(weight));
    let bias = bias.map(bridge::values);
    let k = c_in * kh * kw;
    let plane = oh * ow;
    let mut out = vec![0.0f32; b * c_out * plane];
    let rows_per_tile = (TILE_ELEMS / (k * ow).max(1)).clamp(1, oh.max(1));
    let tiles = oh.div_ceil(rows_per_tile);
    let shared = SharedOut(out.as_mut_ptr());
    let out_len = out.len();
    (0..b * tiles).into_par_iter().for_each(|task| {
        let (bi, tile) = (task / tiles, task % tiles);
        let r0 = tile * rows_per_tile;
        let rows = rows_per_tile.min(oh - r0);
        let n = rows * ow;
        // im2col of output rows r0..r0+rows: [k, n], row (c, i, j) = input (c, r·sh + i − ph,
        // x·sw + j − pw), zero outside.
        let mut col = vec![0.0f32; k * n];
        let img = &xs[bi * c_in * h * w..][..c_in * h * w];
        for c in 0..c_in {
            let chan = &img[c * h * w..][..h * w];
            for i in 0..kh {
                for j in 0..kw {
                    let dst = &mut col[((c * kh + i) * kw + j) * n..][..n];
                    for r in 0..rows {
                        let iy = (r0 + r) * sh + i;
                        if iy < ph || iy - ph >= h {
                            continue;
                        }
                        let src = &chan[(iy - ph) * w..][..w];
                        let drow = &mut dst[r * ow..][..ow];
                        if sw == 1 {
                            // x + j − pw in [0, w): a contiguous run.
                            let lo = pw.saturating_sub(j);
                            let hi = (w + pw).saturating_sub(j).min(ow);
                            if lo < hi {
                                let s0 = lo + j - pw;
                                drow[lo..hi].copy_from_slice(&src[s0..s0 + (hi - lo)]);
                            }
                        } else {
                            for (xo, d) in drow.iter_mut().enumerate() {
                                let ix = xo * sw + j;
                                if ix >= pw && ix - pw < w {
                                    *d = src[ix - pw];
                                }
                            }
                        }
                    }
                }
            }
        }
        // out[bi, :, r0.., :] = W [c_out, k] · col [k, n], rows of the output plane-strided.
        let dst_offset = bi * c_out * plane + r0 * ow;
        assert!(c_out == 0 || dst_offset + (c_out - 1) * plane + n <= out_len);
        // SAFETY: this task writes the elements bi·c_out·plane + co·plane + r0·ow + [0, n) for
        // co < c_out: in bounds (checked above) and disjoint from every other task's, since
        // tasks differ in batch element or in their output-row range.
        unsafe {
            gemm::gemm(
                c_out,
                n,
                k,
                shared.at(dst_offset),
                1,
                plane as isize,
                false,
                ws.as_ptr(),
                1,
                k as isize,
                col.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
            if let Some(bias) = bias {
                for (co, &bv) in bias.iter().enumerate() {
                    let row = shared.at(dst_offset + co * plane);
                    for e in 0..n {
                        *row.add(e) += bv;
                    }
                }
            }
        }
    });
    bridge::new_tensor(out, [b, c_out, oh, ow].into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn matches_burns_conv2d() {
        let device = Device::flex();
        for (c_in, c_out, size, k, stride, pad, bias) in [
            (3, 5, [9, 11], [3, 3], [1, 1], [1, 1], true),
            (4, 2, [8, 8], [3, 3], [2, 2], [1, 1], false),
            (2, 3, [7, 5], [1, 1], [1, 1], [0, 0], true),
            (3, 4, [6, 9], [4, 2], [2, 1], [0, 1], true),
        ] {
            let x = Tensor::<4>::random(
                [2, c_in, size[0], size[1]],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let w = Tensor::<4>::random(
                [c_out, c_in, k[0], k[1]],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let b =
                bias.then(|| Tensor::<1>::random([c_out], Distribution::Normal(0.0, 1.0), &device));
            let ours = conv2d(x.clone(), w.clone(), b.clone(), stride, pad);
            let theirs = burn_conv2d(x, w, b, ConvOptions::new(stride, pad, [1, 1], 1));
            assert_eq!(ours.dims(), theirs.dims());
            let d = (ours - theirs).abs().max().into_scalar::<f32>();
            assert!(
                d < 1e-4,
                "{c_in}->{c_out} {size:?} k{k:?} s{stride:?} p{pad:?}: {d}"
            );
        }
    }
}
