//! 2-D convolution as im2col over tiles of output rows and one matrix product per tile, in NCHW
//! throughout; under autodiff one graph node whose backward recomputes the im2col tiles
//! (`dW += dY·colᵀ`, `dx = col2im(Wᵀ·dY)`).
//!
//! Burn's flex convolution goes through a 3-D NHWC im2col that copies element by element and
//! transposes its input and output; the DPT heads run 3×3 convolutions on full-resolution maps.
//! Here each im2col row is a shifted copy of an input row (a `memcpy` at stride 1), and the
//! product writes straight into the NCHW output. Burn's backward (a transposed 3-D convolution
//! for dx and a convolution over the batch for dW) was most of a quickstart training step.

use burn::tensor::Tensor;
use burn::tensor::module::conv2d as burn_conv2d;
use burn::tensor::ops::ConvOptions;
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
use crate::bridge::{self, Route, SharedOut};
use crate::matmul::{self, Mat, Out};
use crate::scratch;

/// Elements of an im2col tile (4 MiB of f32).
const TILE_ELEMS: usize = 1 << 20;

/// `conv2d(x, weight, bias)` with `stride` and `padding` (dilation 1, one group).
///
/// Shapes: `x` `[B, C_in, H, W]`, `weight` `[C_out, C_in, kh, kw]`, `bias` `[C_out]` →
/// `[B, C_out, H_out, W_out]`. On flex (float32, with or without autodiff) this module's kernels
/// run; elsewhere Burn's `conv2d`, in the compute type of [`autocast`] when it is on.
pub fn conv2d(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: [usize; 2],
    padding: [usize; 2],
) -> Tensor<4> {
    let options = ConvOptions::new(stride, padding, [1, 1], 1);
    if autocast::on() {
        let (x, weight, bias) = (
            autocast::down(x),
            autocast::down(weight),
            bias.map(autocast::down),
        );
        return autocast::up(burn_conv2d(x, weight, bias, options));
    }
    let [_, c_in, h, w] = x.dims();
    let [_, wc_in, kh, kw] = weight.dims();
    let fits = c_in == wc_in
        && stride[0] > 0
        && stride[1] > 0
        && h + 2 * padding[0] >= kh
        && w + 2 * padding[1] >= kw;
    match (bridge::layer_route(&x, &weight, bias.as_ref()), fits) {
        (Route::Flex, true) => {
            let x = bridge::contiguous(&bridge::flex(x));
            let weight = bridge::contiguous(&bridge::flex(weight));
            let bias = bias.map(|b| bridge::contiguous(&bridge::flex(b)));
            return bridge::from_flex(forward(&x, &weight, bias.as_ref(), stride, padding));
        }
        (Route::FlexAutodiff, true) => {
            return autodiff::<NoCheckpointing>(x, weight, bias, stride, padding);
        }
        (Route::FlexAutodiffBalanced, true) => {
            return autodiff::<BalancedCheckpointing>(x, weight, bias, stride, padding);
        }
        _ => {}
    }
    burn_conv2d(x, weight, bias, options)
}

/// Sizes of one convolution.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    b: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    sh: usize,
    sw: usize,
    ph: usize,
    pw: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    fn of(x: &FlexTensor, weight: &FlexTensor, stride: [usize; 2], padding: [usize; 2]) -> Self {
        let (xs, ws) = (x.shape(), weight.shape());
        Self::new(
            [xs[0], xs[1], xs[2], xs[3]],
            [ws[0], ws[2], ws[3]],
            stride,
            padding,
        )
    }

    /// Input `[b, c_in, h, w]`, kernel `[c_out, kh, kw]`.
    fn new(
        [b, c_in, h, w]: [usize; 4],
        [c_out, kh, kw]: [usize; 3],
        [sh, sw]: [usize; 2],
        [ph, pw]: [usize; 2],
    ) -> Self {
        Geometry {
            b,
            c_in,
            h,
            w,
            c_out,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh: (h + 2 * ph - kh) / sh + 1,
            ow: (w + 2 * pw - kw) / sw + 1,
        }
    }

    /// Rows of the im2col matrix.
    fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// A 1×1 convolution at stride 1 without padding: its im2col matrix is the image itself
    /// (`[c_in, h·w]`, rows `h·w` apart), so no tile is copied.
    fn pointwise(&self) -> bool {
        (self.kh, self.kw, self.sh, self.sw, self.ph, self.pw) == (1, 1, 1, 1, 0, 0)
    }

    /// Output rows per im2col tile.
    fn rows_per_tile(&self) -> usize {
        (TILE_ELEMS / (self.k() * self.ow).max(1)).clamp(1, self.oh.max(1))
    }

    /// For kernel column `j`: the output columns `[lo, hi)` whose input column is inside the
    /// image, at stride 1 (input column = output column + j − pw).
    fn run(&self, j: usize) -> (usize, usize) {
        let lo = self.pw.saturating_sub(j);
        let hi = (self.w + self.pw).saturating_sub(j).min(self.ow);
        (lo, hi.max(lo))
    }

    /// im2col of output rows `r0..r0 + rows` of one image `[c_in, h, w]` into `col` `[k, n]`
    /// (n = rows·ow): row (c, i, j) holds input (c, r·sh + i − ph, x·sw + j − pw), zero in the
    /// padding. Every element of `col` is written.
    fn im2col(&self, img: &[f32], r0: usize, rows: usize, col: &mut [f32]) {
        if self.sw == 1 && self.ow == self.w && self.kw <= self.w {
            return self.im2col_shifted(img, r0, rows, col);
        }
        self.im2col_rows(img, r0, rows, col);
    }

    /// [`Self::im2col`] one output row at a time (any stride and padding).
    fn im2col_rows(&self, img: &[f32], r0: usize, rows: usize, col: &mut [f32]) {
        let (h, w, ow) = (self.h, self.w, self.ow);
        let n = rows * ow;
        for c in 0..self.c_in {
            let chan = &img[c * h * w..][..h * w];
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let dst = &mut col[((c * self.kh + i) * self.kw + j) * n..][..n];
                    for r in 0..rows {
                        let drow = &mut dst[r * ow..][..ow];
                        let iy = ((r0 + r) * self.sh + i)
                            .checked_sub(self.ph)
                            .filter(|&iy| iy < h);
                        let Some(iy) = iy else {
                            drow.fill(0.0);
                            continue;
                        };
                        let src = &chan[iy * w..][..w];
                        if self.sw == 1 {
                            let (lo, hi) = self.run(j);
                            let s0 = lo + j - self.pw;
                            drow[..lo].fill(0.0);
                            drow[lo..hi].copy_from_slice(&src[s0..s0 + (hi - lo)]);
                            drow[hi..].fill(0.0);
                        } else {
                            for (xo, d) in drow.iter_mut().enumerate() {
                                let ix = xo * self.sw + j;
                                *d = if ix >= self.pw && ix - self.pw < w {
                                    src[ix - self.pw]
                                } else {
                                    0.0
                                };
                            }
                        }
                    }
                }
            }
        }
    }

    /// [`Self::im2col`] at column stride 1 when the output is as wide as the input (`ow = w`:
    /// "same" padding, a kernel no wider than the image). Each output row then reads its input
    /// row at the column offset `j − pw`, so a run of output rows that read consecutive input
    /// rows is one copy (zeros written back into each row's padded columns), and the rows outside
    /// the image are zeros: the values of [`Self::im2col_rows`] in a handful of calls instead of
    /// one per output row.
    fn im2col_shifted(&self, img: &[f32], r0: usize, rows: usize, col: &mut [f32]) {
        let (h, w) = (self.h, self.w);
        let n = rows * w;
        for c in 0..self.c_in {
            let chan = &img[c * h * w..][..h * w];
            for i in 0..self.kh {
                // Output rows r whose input row iy = r0 + r·sh + i − ph lies in the image; at row
                // stride sh > 1 consecutive output rows are not consecutive input rows.
                let valid = |r: usize| {
                    ((r0 + r) * self.sh + i)
                        .checked_sub(self.ph)
                        .filter(|&iy| iy < h)
                };
                for j in 0..self.kw {
                    let dst = &mut col[((c * self.kh + i) * self.kw + j) * n..][..n];
                    let (lo, hi) = self.run(j);
                    let mut r = 0;
                    while r < rows {
                        let Some(iy) = valid(r) else {
                            dst[r * w..][..w].fill(0.0);
                            r += 1;
                            continue;
                        };
                        // The run of rows r.. that read consecutive input rows iy..
                        let mut end = r + 1;
                        while end < rows && self.sh == 1 && valid(end) == Some(iy + end - r) {
                            end += 1;
                        }
                        let block = &mut dst[r * w..end * w];
                        // Element x of output row r reads input (iy, x + j − pw): one offset.
                        let start = iy * w + lo + j - self.pw;
                        let len = (end - r) * w - lo - (w - hi);
                        block[lo..lo + len].copy_from_slice(&chan[start..start + len]);
                        for row in block.chunks_exact_mut(w) {
                            row[..lo].fill(0.0);
                            row[hi..].fill(0.0);
                        }
                        r = end;
                    }
                }
            }
        }
    }

    /// The adjoint of [`Self::im2col`]: adds `col` `[k, n]` into the image gradient `[c_in, h, w]`.
    fn col2im(&self, col: &[f32], r0: usize, rows: usize, img: &mut [f32]) {
        let (h, w, ow) = (self.h, self.w, self.ow);
        let n = rows * ow;
        for c in 0..self.c_in {
            let chan = &mut img[c * h * w..][..h * w];
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let src = &col[((c * self.kh + i) * self.kw + j) * n..][..n];
                    for r in 0..rows {
                        let Some(iy) = ((r0 + r) * self.sh + i).checked_sub(self.ph) else {
                            continue;
                        };
                        if iy >= h {
                            continue;
                        }
                        let drow = &mut chan[iy * w..][..w];
                        let srow = &src[r * ow..][..ow];
                        if self.sw == 1 {
                            let (lo, hi) = self.run(j);
                            let d0 = lo + j - self.pw;
                            for (d, &v) in drow[d0..d0 + (hi - lo)].iter_mut().zip(&srow[lo..hi]) {
                                *d += v;
                            }
                        } else {
                            for (xo, &v) in srow.iter().enumerate() {
                                let ix = xo * self.sw + j;
                                if ix >= self.pw && ix - self.pw < w {
                                    drow[ix - self.pw] += v;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Whether a loop over `tasks` independent pieces should run them in parallel (each with a
/// single-threaded product) or one after the other with multi-threaded products.
fn parallel_tasks(tasks: usize) -> bool {
    tasks >= rayon::current_num_threads()
}

fn gemm_parallelism(outer_parallel: bool) -> matmul::Parallelism {
    if outer_parallel {
        matmul::Parallelism::None
    } else {
        matmul::Parallelism::Rayon(0)
    }
}

fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    stride: [usize; 2],
    padding: [usize; 2],
) -> FlexTensor {
    let g = Geometry::of(x, weight, stride, padding);
    let (xs, ws) = (bridge::values(x), bridge::values(weight));
    let bias = bias.map(bridge::values);
    let (k, plane) = (g.k(), g.oh * g.ow);
    let mut out = vec![0.0f32; g.b * g.c_out * plane];
    let rows_per_tile = g.rows_per_tile();
    let tiles = g.oh.div_ceil(rows_per_tile);
    let shared = SharedOut::new(&mut out);
    let out_len = shared.len();
    let outer = parallel_tasks(g.b * tiles);
    let task = |task: usize| {
        let (bi, tile) = (task / tiles, task % tiles);
        let r0 = tile * rows_per_tile;
        let rows = rows_per_tile.min(g.oh - r0);
        let n = rows * g.ow;
        let ximg = &xs[bi * g.c_in * g.h * g.w..][..g.c_in * g.h * g.w];
        let pointwise = g.pointwise();
        let mut scratch_tile = scratch::take(if pointwise { 0 } else { k * n });
        // The tile [k, n] as (first element, row stride): a 1×1 convolution's is the image.
        let (col, col_rs) = if pointwise {
            (&ximg[r0 * g.w..], plane)
        } else {
            g.im2col(ximg, r0, rows, &mut scratch_tile);
            (&scratch_tile[..], n)
        };
        assert!(k == 0 || (k - 1) * col_rs + n <= col.len());
        // out[bi, :, r0.., :] = W [c_out, k] · col [k, n], rows of the output plane-strided.
        let dst_offset = bi * g.c_out * plane + r0 * g.ow;
        assert!(g.c_out == 0 || dst_offset + (g.c_out - 1) * plane + n <= out_len);
        // SAFETY: this task writes the elements bi·c_out·plane + co·plane + r0·ow + [0, n) for
        // co < c_out: in bounds (checked above) and disjoint from every other task's, since
        // tasks differ in batch element or in their output-row range.
        unsafe {
            gemm::gemm(
                g.c_out,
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
                col_rs as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm_parallelism(outer),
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
    };
    if outer {
        (0..g.b * tiles).into_par_iter().for_each(task);
    } else {
        (0..g.b * tiles).for_each(task);
    }
    bridge::new_tensor(out, [g.b, g.c_out, g.oh, g.ow].into())
}

/// Gradients `(dx, dweight, dbias)` of the convolution from its input, weight and `dy`.
fn backward(
    x: &FlexTensor,
    weight: &FlexTensor,
    dy: &FlexTensor,
    stride: [usize; 2],
    padding: [usize; 2],
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let g = Geometry::of(x, weight, stride, padding);
    let dy = bridge::contiguous(dy);
    let (xs, ws, dys) = (
        bridge::values(x),
        bridge::values(weight),
        bridge::values(&dy),
    );
    let (k, plane, img) = (g.k(), g.oh * g.ow, g.c_in * g.h * g.w);
    let rows_per_tile = g.rows_per_tile();
    let mut dx = vec![0.0f32; g.b * img];
    // One task per image: the col2im of its tiles overlap in input rows.
    let outer = parallel_tasks(g.b);
    let image = |bi: usize, dximg: &mut [f32]| -> Vec<f32> {
        // [dweight (c_out·k), dbias (c_out)] of this image.
        let mut acc = vec![0.0f32; g.c_out * k + g.c_out];
        let (dw, db) = acc.split_at_mut(g.c_out * k);
        let ximg = &xs[bi * img..][..img];
        let dyimg = &dys[bi * g.c_out * plane..][..g.c_out * plane];
        for (co, d) in db.iter_mut().enumerate() {
            *d = dyimg[co * plane..][..plane].iter().sum();
        }
        let pointwise = g.pointwise();
        let tile_len = if pointwise {
            0
        } else {
            k * rows_per_tile * g.ow
        };
        let (mut col, mut dcol) = (scratch::take(tile_len), scratch::take(tile_len));
        for r0 in (0..g.oh).step_by(rows_per_tile) {
            let rows = rows_per_tile.min(g.oh - r0);
            let n = rows * g.ow;
            let dy_t = &dyimg[r0 * g.ow..];
            let par = gemm_parallelism(outer);
            // The tile [k, n] as (first element, row stride): a 1×1 convolution's is the image.
            let (tile, tile_rs) = if pointwise {
                (&ximg[r0 * g.w..], plane)
            } else {
                g.im2col(ximg, r0, rows, &mut col[..k * n]);
                (&col[..k * n], n)
            };
            // dW [c_out, k] += dY [c_out, n] · colᵀ [n, k] (dY rows are plane-strided)
            matmul::gemm(
                [g.c_out, k, n],
                Out::new(dw, k, true),
                Mat::new(dy_t, (plane, 1)),
                Mat::new(tile, (1, tile_rs)),
                1.0,
                par,
            );
            // dcol [k, n] = Wᵀ [k, c_out] · dY [c_out, n]; a 1×1 convolution's dcol is its dx,
            // added straight onto the image gradient (zero so far, as col2im would add it).
            let (dcol_out, dcol_rs) = if pointwise {
                (&mut dximg[r0 * g.w..], plane)
            } else {
                (&mut dcol[..k * n], n)
            };
            matmul::gemm(
                [k, n, g.c_out],
                Out::new(dcol_out, dcol_rs, pointwise),
                Mat::new(ws, (1, k)),
                Mat::new(dy_t, (plane, 1)),
                1.0,
                par,
            );
            if !pointwise {
                g.col2im(&dcol[..k * n], r0, rows, dximg);
            }
        }
        acc
    };
    let partial: Vec<Vec<f32>> = if g.b == 0 || img == 0 {
        Vec::new()
    } else if outer {
        dx.par_chunks_mut(img)
            .enumerate()
            .map(|(bi, d)| image(bi, d))
            .collect()
    } else {
        dx.chunks_mut(img)
            .enumerate()
            .map(|(bi, d)| image(bi, d))
            .collect()
    };
    let mut acc = vec![0.0f32; g.c_out * k + g.c_out];
    for p in &partial {
        for (a, v) in acc.iter_mut().zip(p) {
            *a += v;
        }
    }
    let db = acc.split_off(g.c_out * k);
    (
        bridge::new_tensor(dx, x.shape()),
        bridge::new_tensor(acc, weight.shape()),
        bridge::new_tensor(db, [g.c_out].into()),
    )
}

#[derive(Debug)]
struct Conv2dBackward;

#[derive(Clone, Debug)]
struct Conv2dState {
    x: FlexTensor,
    weight: FlexTensor,
    stride: [usize; 2],
    padding: [usize; 2],
}

impl Backward<Flex, 3> for Conv2dBackward {
    type State = Conv2dState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let s = &ops.state;
        let (dx, dw, db) = backward(&s.x, &s.weight, &dy, s.stride, s.padding);
        let [px, pw, pb] = ops.parents;
        for (parent, grad) in [(px, dx), (pw, dw), (pb, db)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

fn autodiff<C>(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: [usize; 2],
    padding: [usize; 2],
) -> Tensor<4>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let c_out = weight.dims()[0];
    // A missing bias is added as zeros (it takes no gradient).
    let bridge::LayerParts {
        x: (xp, xg),
        weight: (wp, wg),
        bias: (bp, bg),
        ..
    } = bridge::layer_parts::<C, 4, 4>(x, weight, bias, c_out);
    let (xc, wc, bc) = (
        bridge::contiguous(&xp),
        bridge::contiguous(&wp),
        bridge::contiguous(&bp),
    );
    let y = forward(&xc, &wc, Some(&bc), stride, padding);
    let out = match Conv2dBackward
        .prepare::<C>([xg, wg, bg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            Conv2dState {
                x: xc,
                weight: wc,
                stride,
                padding,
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

    #[test]
    fn the_shifted_im2col_equals_the_row_by_row_one() {
        // "Same" padding at column stride 1, row strides 1 and 2, tiles that start inside the
        // image and tiles that reach into the padding.
        for (c_in, [h, w], [kh, kw], [sh, ph, pw]) in [
            (2, [7, 6], [3, 3], [1, 1, 1]),
            (1, [9, 5], [5, 5], [1, 2, 2]),
            (3, [8, 4], [3, 1], [2, 1, 0]),
            (2, [6, 7], [1, 3], [1, 0, 1]),
        ] {
            let g = Geometry::new([1, c_in, h, w], [1, kh, kw], [sh, 1], [ph, pw]);
            assert_eq!(g.ow, w);
            let img: Vec<f32> = (0..c_in * h * w).map(|v| v as f32 + 1.0).collect();
            for (r0, rows) in [(0, g.oh), (1, g.oh - 1), (0, 1), (g.oh - 2, 2)] {
                let len = g.k() * rows * g.ow;
                let (mut a, mut b) = (vec![f32::NAN; len], vec![f32::NAN; len]);
                g.im2col_shifted(&img, r0, rows, &mut a);
                g.im2col_rows(&img, r0, rows, &mut b);
                assert_eq!(a, b, "{c_in} {h}x{w} k{kh}x{kw} sh{sh} p{ph},{pw} r0 {r0}");
            }
        }
    }

    #[test]
    fn stale_scratch_values_do_not_reach_the_padding() {
        // Every thread's scratch buffers hold NaN from an earlier "call".
        let poison = || scratch::take(1 << 16).fill(f32::NAN);
        rayon::broadcast(|_| poison());
        poison();
        let device = Device::flex();
        let x = Tensor::<4>::random([3, 4, 9, 11], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<4>::random([5, 4, 3, 3], Distribution::Normal(0.0, 1.0), &device);
        let ours = conv2d(x.clone(), w.clone(), None, [1, 1], [1, 1]);
        let theirs = burn_conv2d(x, w, None, ConvOptions::new([1, 1], [1, 1], [1, 1], 1));
        let d = (ours - theirs).abs().max().into_scalar::<f32>();
        assert!(d < 1e-4, "{d}");
    }

    #[test]
    fn gradients_match_burns_conv2d() {
        let host = Device::flex();
        for (balanced, batch, c_in, c_out, size, k, stride, pad, bias) in [
            (false, 2, 3, 5, [9, 11], [3, 3], [1, 1], [1, 1], true),
            (true, 1, 4, 2, [8, 8], [3, 3], [2, 2], [1, 1], false),
            (false, 3, 2, 3, [7, 5], [1, 1], [1, 1], [0, 0], true),
            (false, 1, 3, 4, [6, 9], [4, 2], [2, 1], [0, 1], true),
        ] {
            let device = if balanced {
                Device::flex().autodiff().gradient_checkpointing()
            } else {
                Device::flex().autodiff()
            };
            let x0 = Tensor::<4>::random(
                [batch, c_in, size[0], size[1]],
                Distribution::Normal(0.0, 1.0),
                &host,
            );
            let w0 = Tensor::<4>::random(
                [c_out, c_in, k[0], k[1]],
                Distribution::Normal(0.0, 1.0),
                &host,
            );
            let b0 = Tensor::<1>::random([c_out], Distribution::Normal(0.0, 1.0), &host);
            let run = |fused: bool| {
                let x = Tensor::<4>::from_data(x0.to_data(), &device).require_grad();
                let w = Tensor::<4>::from_data(w0.to_data(), &device).require_grad();
                let b = bias.then(|| Tensor::<1>::from_data(b0.to_data(), &device).require_grad());
                let y = if fused {
                    conv2d(x.clone(), w.clone(), b.clone(), stride, pad)
                } else {
                    burn_conv2d(
                        x.clone(),
                        w.clone(),
                        b.clone(),
                        ConvOptions::new(stride, pad, [1, 1], 1),
                    )
                };
                // A fixed, position-dependent loss weight.
                let n = y.dims().iter().product::<usize>();
                let lw = Tensor::<1>::from_data(
                    burn::tensor::TensorData::new(
                        (0..n)
                            .map(|i| ((i * 7 % 13) as f32) * 0.1 - 0.6)
                            .collect::<Vec<_>>(),
                        [n],
                    ),
                    &device,
                )
                .reshape(y.dims());
                let grads = (y * lw).sum().backward();
                (
                    x.grad(&grads).unwrap(),
                    w.grad(&grads).unwrap(),
                    b.map(|b| b.grad(&grads).unwrap()),
                )
            };
            let ((dx1, dw1, db1), (dx2, dw2, db2)) = (run(true), run(false));
            let d = |a: Tensor<4>, b: Tensor<4>| (a - b).abs().max().into_scalar::<f32>();
            assert!(d(dx1, dx2) < 1e-4, "dx");
            assert!(d(dw1, dw2) < 1e-3, "dw");
            if let (Some(a), Some(b)) = (db1, db2) {
                assert!((a - b).abs().max().into_scalar::<f32>() < 1e-3, "db");
            }
        }
    }
}
