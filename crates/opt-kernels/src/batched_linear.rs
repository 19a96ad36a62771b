//! Burn's `linear` on a batch of matrices, as one graph node with the same numbers as the graph
//! Burn records, bit for bit, and a weight gradient summed as it is made.
//!
//! Under autodiff Burn records `linear(x, W, b)` on `x` `[batch…, rows, d_in]` as a batched
//! matmul with `W` unsqueezed to `[1…, d_in, d_out]` (when its transform policy keeps the batches:
//! rows a multiple of 32, or a fold into one matrix that would not be squarer) and a broadcast
//! bias add. That matmul's backward makes the weight gradient as a `[batch…, d_in, d_out]` tensor,
//! one `xᵀ·dy` product per batch element, and then sums the batch dims one after the other: at the
//! paper's fusion widths (the pairwise position encoder on `[4, 128, 128, 256]`) 128 MiB per layer,
//! written once and read once, most of the object branch's backward. Here each product goes into
//! a running sum in Burn's order instead (batch dim 0 innermost, each sum starting from zero), so
//! the gradient has the same bits without the tensor. The forward and `dx` are one product over
//! every batch's rows where gemm provably gives the per-batch products' bits
//! ([`one_block_general_kernel`]), Burn's own flex ops elsewhere; the bias gradient is Burn's.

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
use burn_backend::ops::{FloatTensorOps, ModuleOps};
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};
use burn_std::{MatmulTransformAction, MatmulTransformAnalysis, MatmulTransformPolicy, Shape};
use rayon::prelude::*;

use crate::autocast;
use crate::bridge::{self, Route};
use crate::matmul::{self, Mat, Out};
use crate::scratch;

/// Elements of the per-item weight-gradient buffers one parallel round holds (64 MiB of f32).
const ROUND_ELEMS: usize = 1 << 24;

/// Terms of the weight gradient's outermost sum each thread makes per parallel round.
const ROUND_PER_THREAD: usize = 2;

/// `x·weight + bias` over the last axis, as Burn's `linear`: `x` `[..., d_in]`, `weight`
/// `[d_in, d_out]`, `bias` `[d_out]` → `[..., d_out]`, the same values and gradients to the bit.
/// Under autodiff on flex (float32), where Burn keeps the batches of a rank ≥ 3 `x`, one node
/// whose weight gradient never holds a per-batch-element tensor; everywhere else Burn's `linear`.
pub fn batched_linear<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D> {
    if autocast::on() || !keeps_batches(&x.shape(), &weight.shape()) {
        return burn_linear(x, weight, bias);
    }
    match bridge::layer_route(&x, &weight, bias.as_ref()) {
        Route::FlexAutodiff => autodiff::<NoCheckpointing, D>(x, weight, bias),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing, D>(x, weight, bias),
        // Without autodiff Burn's linear is these ops already, and nothing is kept.
        Route::Flex | Route::Other => burn_linear(x, weight, bias),
    }
}

/// Whether Burn's `linear` runs `x` `[batch…, rows, d_in]` as a batched matmul against the
/// broadcast weight (rather than folding the batches into the rows of one matrix).
fn keeps_batches(x: &Shape, weight: &Shape) -> bool {
    let rank = x.num_dims();
    rank >= 3
        && weight.num_dims() == 2
        && x[rank - 1] == weight[0]
        && matches!(
            MatmulTransformPolicy::default()
                .action(&MatmulTransformAnalysis::from_shapes(x, weight)),
            MatmulTransformAction::Keep
        )
}

/// `t` (the weight `[d_in, d_out]` or the bias `[d_out]`) with leading dims of 1 up to `rank`, as
/// Burn's linear broadcasts it.
fn unsqueezed(t: &FlexTensor, rank: usize) -> FlexTensor {
    let shape = t.shape();
    let mut dims = vec![1; rank - shape.num_dims()];
    dims.extend(shape.iter());
    Flex::float_reshape(t.clone(), Shape::from(dims))
}

/// Whether gemm makes an `m × k` by `k × n` product in its general kernel with each output's sum
/// over k in one block: k ≤ 512 (one block whatever m and n), k > 2, m and n ≥ 2, and more than
/// 256 outputs (not its outer-product, matrix-vector or small-output dot-product paths, which sum
/// in other orders). Then the product's bits do not depend on m — a batched product of `rows × k`
/// by a shared `k × n` equals one product over all the batches' rows — and adding it into `dst`
/// inside gemm is one rounding of `dst + P`, as adding the finished product is.
fn one_block_general_kernel(m: usize, k: usize, n: usize) -> bool {
    (3..=MAX_ONE_BLOCK_K).contains(&k) && m >= 2 && n >= 2 && m * n > SMALL_OUTPUT
}

/// The longest sum over k that gemm makes in one block whatever the other sizes.
const MAX_ONE_BLOCK_K: usize = 512;

/// Outputs of at most this many elements may take gemm's dot-product kernels.
const SMALL_OUTPUT: usize = 256;

/// `[batch…, rows, k] · [k, n]` (`rhs` with its strides) as one product over every row: the
/// values of Burn's batched matmul where [`one_block_general_kernel`].
fn merged_product(
    lhs: &FlexTensor,
    rhs: &FlexTensor,
    rhs_strides: (usize, usize),
    n: usize,
) -> FlexTensor {
    let lhs = bridge::contiguous(lhs);
    let shape = lhs.shape();
    let k = shape[shape.num_dims() - 1];
    let values = bridge::values(&lhs);
    let rows = values.len().checked_div(k).unwrap_or(0);
    let mut out = vec![0.0f32; rows * n];
    let rhs = bridge::contiguous(rhs);
    matmul::gemm(
        [rows, n, k],
        Out::new(&mut out, n, false),
        Mat::new(values, (k, 1)),
        Mat::new(bridge::values(&rhs), rhs_strides),
        1.0,
        matmul::parallelism_for(rows, n, k),
    );
    let mut dims: Vec<usize> = shape.to_vec();
    *dims.last_mut().expect("rank >= 3") = n;
    bridge::new_tensor(out, dims.into())
}

/// The forward: Burn's batched matmul against the unsqueezed weight, then the broadcast bias add.
fn forward(x: &FlexTensor, w: &FlexTensor, bias: Option<&FlexTensor>) -> FlexTensor {
    let shape = x.shape();
    let rank = shape.num_dims();
    let (d_in, d_out) = (w.shape()[0], w.shape()[1]);
    if !one_block_general_kernel(shape[rank - 2], d_in, d_out) {
        return Flex::linear(x.clone(), w.clone(), bias.cloned());
    }
    let out = merged_product(x, w, (d_out, 1), d_out);
    match bias {
        Some(b) => Flex::float_add(out, unsqueezed(b, rank)),
        None => out,
    }
}

/// `dx = dy · Wᵀ`, as Burn's matmul backward makes it against the unsqueezed weight.
fn input_gradient(dy: &FlexTensor, w: &FlexTensor) -> FlexTensor {
    let shape = dy.shape();
    let rank = shape.num_dims();
    let (d_in, d_out) = (w.shape()[0], w.shape()[1]);
    if !one_block_general_kernel(shape[rank - 2], d_out, d_in) {
        let wt = Flex::float_transpose(unsqueezed(w, rank));
        return Flex::float_matmul(dy.clone(), wt);
    }
    // Wᵀ [d_out, d_in] read through the strides of W [d_in, d_out].
    merged_product(dy, w, (1, d_out), d_in)
}

/// The bias gradient of Burn's broadcast add: `dy` summed over every dim but the last that is
/// not already 1, in ascending order, as `[d_out]`.
fn bias_gradient(dy: &FlexTensor) -> FlexTensor {
    let shape = dy.shape();
    let rank = shape.num_dims();
    let summed = (0..rank - 1)
        .filter(|&i| shape[i] != 1)
        .fold(dy.clone(), Flex::float_sum_dim);
    Flex::float_reshape(summed, Shape::new([shape[rank - 1]]))
}

/// Where one batch element's matrix starts and how its rows and columns advance, in elements.
struct Strided<'a> {
    values: &'a [f32],
    start: isize,
    batch_strides: Vec<isize>,
    row_stride: isize,
    col_stride: isize,
}

impl<'a> Strided<'a> {
    fn new(t: &'a FlexTensor) -> Self {
        let layout = t.layout();
        let (shape, strides) = (layout.shape(), layout.strides());
        let rank = shape.num_dims();
        Strided {
            values: t.storage::<f32>(),
            start: layout.start_offset() as isize,
            // Burn reads a batch dim of size 1 with stride 0.
            batch_strides: (0..rank - 2)
                .map(|i| if shape[i] > 1 { strides[i] } else { 0 })
                .collect(),
            row_stride: strides[rank - 2],
            col_stride: strides[rank - 1],
        }
    }

    /// Whether the `rows × cols` matrix starting at `offset` lies inside the storage.
    fn holds(&self, offset: isize, rows: usize, cols: usize) -> bool {
        let reach = |n: usize, stride: isize| (n as isize - 1) * stride;
        let corners = [
            offset,
            offset + reach(rows, self.row_stride),
            offset + reach(cols, self.col_stride),
            offset + reach(rows, self.row_stride) + reach(cols, self.col_stride),
        ];
        corners
            .iter()
            .all(|&c| c >= 0 && c < self.values.len() as isize)
    }

    /// The element offset of batch element `index` (one index per batch dim).
    fn offset(&self, index: &[usize]) -> isize {
        self.start
            + index
                .iter()
                .zip(&self.batch_strides)
                .map(|(&i, &s)| i as isize * s)
                .sum::<isize>()
    }
}

/// The weight gradient `[d_in, d_out]` of Burn's batched linear: `Σ xᵀ·dy` over the batch
/// elements, each product made as Burn's flex matmul makes it and the sums in Burn's order.
fn weight_gradient(x: &FlexTensor, dy: &FlexTensor, d_out: usize) -> FlexTensor {
    let shape = x.shape();
    let rank = shape.num_dims();
    let (rows, d_in) = (shape[rank - 2], shape[rank - 1]);
    let batch: Vec<usize> = shape[..rank - 2].to_vec();
    let len = d_in * d_out;
    if rows == 0 || len == 0 || batch.contains(&0) {
        return bridge::new_tensor(vec![0.0; len], Shape::new([d_in, d_out]));
    }
    let grad = WeightGradient {
        x: Strided::new(x),
        dy: Strided::new(dy),
        rows,
        d_in,
        d_out,
        // The batch dims Burn sums (those not already 1), innermost first.
        summed: (0..batch.len()).filter(|&i| batch[i] != 1).collect(),
        batch,
    };
    let mut out = vec![0.0f32; len];
    grad.total(&mut out);
    bridge::new_tensor(out, Shape::new([d_in, d_out]))
}

struct WeightGradient<'a> {
    x: Strided<'a>,
    dy: Strided<'a>,
    rows: usize,
    d_in: usize,
    d_out: usize,
    batch: Vec<usize>,
    summed: Vec<usize>,
}

impl WeightGradient<'_> {
    /// Writes the whole sum into `out` `[d_in·d_out]`, zero on entry. The outermost sum's terms
    /// are made in parallel rounds and added in order; each term is a serial sum of the inner
    /// levels.
    fn total(&self, out: &mut [f32]) {
        let index = vec![0; self.batch.len()];
        let Some(&top) = self.summed.last() else {
            // No batch dim to sum: the one product is the gradient.
            return self.product(&index, out, false);
        };
        let level = self.summed.len() - 1;
        let len = out.len();
        // A few terms per thread at a time: their buffers come back from the threads' scratch
        // lists instead of fresh pages.
        let round = (ROUND_ELEMS / len)
            .min(ROUND_PER_THREAD * rayon::current_num_threads())
            .clamp(1, self.batch[top]);
        for start in (0..self.batch[top]).step_by(round) {
            let end = (start + round).min(self.batch[top]);
            let terms: Vec<scratch::Scratch> = (start..end)
                .into_par_iter()
                .map(|i| {
                    let mut index = index.clone();
                    index[top] = i;
                    let mut term = scratch::take(len);
                    self.level(level, &mut index, &mut term);
                    term
                })
                .collect();
            for term in &terms {
                add(out, term);
            }
        }
    }

    /// Level 0 is one batch element's product; level k the sum over the k-th summed dim (from
    /// zero, in index order) of level k − 1, the indices of the dims above fixed in `index`.
    fn level(&self, k: usize, index: &mut [usize], out: &mut [f32]) {
        if k == 0 {
            return self.product(index, out, false);
        }
        let dim = self.summed[k - 1];
        out.fill(0.0);
        // Each product `[d_in, d_out]` sums over the rows: added inside gemm where exact.
        if k == 1 && one_block_general_kernel(self.d_in, self.rows, self.d_out) {
            for i in 0..self.batch[dim] {
                index[dim] = i;
                self.product(index, out, true);
            }
            return;
        }
        let mut term = scratch::take(out.len());
        for i in 0..self.batch[dim] {
            index[dim] = i;
            self.level(k - 1, index, &mut term);
            add(out, &term);
        }
    }

    /// `out` `[d_in, d_out]` = `x[index]ᵀ · dy[index]` (`+=` when `accumulate`): the call Burn's
    /// flex matmul makes for one batch element of `transpose(x) · dy` (a transposed view of `x`,
    /// `dy` as it is).
    fn product(&self, index: &[usize], out: &mut [f32], accumulate: bool) {
        let (x, dy) = (&self.x, &self.dy);
        let (xo, dyo) = (x.offset(index), dy.offset(index));
        assert!(x.holds(xo, self.rows, self.d_in) && dy.holds(dyo, self.rows, self.d_out));
        assert_eq!(out.len(), self.d_in * self.d_out);
        // SAFETY: both operands' elements lie inside their tensors' storage (checked above), and
        // `out` holds the d_in·d_out elements written row-major.
        unsafe {
            gemm::gemm(
                self.d_in,
                self.d_out,
                self.rows,
                out.as_mut_ptr(),
                1,
                self.d_out as isize,
                accumulate,
                x.values.as_ptr().offset(xo),
                x.row_stride,
                x.col_stride,
                dy.values.as_ptr().offset(dyo),
                dy.col_stride,
                dy.row_stride,
                if accumulate { 1.0 } else { 0.0 },
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

fn add(acc: &mut [f32], term: &[f32]) {
    for (a, t) in acc.iter_mut().zip(term) {
        *a += t;
    }
}

#[derive(Debug)]
struct BatchedLinearBackward;

#[derive(Clone, Debug)]
struct BatchedLinearState {
    x: FlexTensor,
    weight: FlexTensor,
}

impl Backward<Flex, 3> for BatchedLinearBackward {
    type State = BatchedLinearState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let BatchedLinearState { x, weight } = &ops.state;
        let [px, pw, pb] = ops.parents;
        let d_out = weight.shape()[1];
        if let Some(node) = px {
            grads.register::<Flex>(node.id, input_gradient(&dy, weight));
        }
        if let Some(node) = pw {
            grads.register::<Flex>(node.id, weight_gradient(x, &dy, d_out));
        }
        if let Some(node) = pb {
            grads.register::<Flex>(node.id, bias_gradient(&dy));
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
    // Burn adds no bias when there is none (adding zeros would turn −0 into +0).
    let y = forward(&xp, &wp, has_bias.then_some(&bp));
    let prepared = BatchedLinearBackward.prepare::<C>([xg, wg, bg]);
    let out = match prepared.compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(BatchedLinearState { x: xp, weight: wp }, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{bits, output_and_gradient_bits};
    use burn::tensor::{Device, Distribution};

    /// Forward and gradients of `batched_linear` against Burn's `linear` on the same inputs:
    /// equal to the bit. `transposed`: `x` reaches the op as a strided view.
    fn compare<const D: usize>(
        dims: [usize; D],
        d_out: usize,
        bias: bool,
        transposed: bool,
        device: &Device,
    ) {
        let host = Device::flex();
        let d_in = dims[D - 1];
        let x0 = Tensor::<D>::random(dims, Distribution::Normal(0.0, 1.0), &host);
        let w0 = Tensor::<2>::random([d_in, d_out], Distribution::Normal(0.0, 0.3), &host);
        let b0 = Tensor::<1>::random([d_out], Distribution::Normal(0.0, 1.0), &host);
        let mut out_dims = dims;
        out_dims[D - 1] = d_out;
        let g0 = Tensor::<D>::random(out_dims, Distribution::Normal(0.0, 1.0), &host);
        let run = |ours: bool| {
            let x = Tensor::<D>::from_data(x0.to_data(), device).require_grad();
            let w = Tensor::<2>::from_data(w0.to_data(), device).require_grad();
            let b = bias.then(|| Tensor::<1>::from_data(b0.to_data(), device).require_grad());
            let xin = if transposed {
                x.clone().swap_dims(0, 1).swap_dims(0, 1)
            } else {
                x.clone()
            };
            let y = if ours {
                batched_linear(xin, w.clone(), b.clone())
            } else {
                burn_linear(xin, w.clone(), b.clone())
            };
            let g = Tensor::<D>::from_data(g0.to_data(), device);
            output_and_gradient_bits(y, g, &x, &w, b.as_ref())
        };
        let (ours, burns) = (run(true), run(false));
        for (i, (a, b)) in ours.iter().zip(&burns).enumerate() {
            assert!(a == b, "{dims:?} → {d_out}: output {i} differs from Burn's");
        }
    }

    #[test]
    fn equals_burns_linear_to_the_bit() {
        let plain = Device::flex().autodiff();
        let balanced = Device::flex().autodiff().gradient_checkpointing();
        // Rows a multiple of 32 and rows that do not fold: both kept as batches by Burn.
        assert!(keeps_batches(
            &Shape::new([3, 5, 32, 12]),
            &Shape::new([12, 7])
        ));
        assert!(keeps_batches(
            &Shape::new([2, 6, 16, 48]),
            &Shape::new([48, 8])
        ));
        compare([3, 5, 32, 12], 7, true, false, &plain);
        compare([2, 6, 16, 48], 8, true, true, &plain);
        compare([2, 6, 16, 48], 8, false, false, &balanced);
        compare([4, 64, 20], 9, true, true, &plain);
        // A batch dim of 1 (not summed by Burn) and no batch to sum at all.
        compare([1, 6, 32, 8], 5, true, false, &plain);
        compare([1, 1, 32, 8], 5, true, false, &plain);
        // Products above flex's threshold for a multi-threaded product, on two batch elements.
        compare([2, 256, 96], 320, true, false, &plain);
        // The quickstart's fusion shapes (M 8, k 8 and 4, D 32, the encoder's hidden 64).
        compare([8, 8, 8, 3], 64, true, false, &plain);
        compare([8, 8, 8, 64], 32, true, false, &plain);
        compare([8, 8, 4, 32], 32, true, false, &plain);
        // Where the products are not merged or not accumulated: k ≤ 2, k > 512, rows ≤ 2, one
        // output column, rows above one block of the weight gradient's sum.
        compare([3, 4, 32, 2], 16, true, false, &plain);
        compare([2, 3, 32, 520], 6, true, false, &plain);
        compare([2, 3, 32, 24], 530, true, false, &plain);
        compare([5, 9, 2, 8], 6, true, false, &plain);
        compare([4, 6, 32, 8], 1, true, false, &plain);
        compare([1, 6, 32, 8], 8, true, false, &plain);
        compare([2, 6, 8, 16], 16, true, false, &plain);
        compare([2, 2, 600, 8], 5, true, false, &plain);
    }

    #[test]
    fn falls_back_to_burns_linear_where_it_folds_the_batches() {
        assert!(!keeps_batches(
            &Shape::new([8, 2, 12]),
            &Shape::new([12, 64])
        ));
        assert!(!keeps_batches(&Shape::new([5, 12]), &Shape::new([12, 7])));
        compare([8, 2, 12], 64, true, false, &Device::flex().autodiff());
    }

    #[test]
    fn inference_is_burns_linear() {
        let device = Device::flex();
        let x = Tensor::<3>::random([2, 32, 6], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<2>::random([6, 4], Distribution::Normal(0.0, 1.0), &device);
        let b = Tensor::<1>::random([4], Distribution::Normal(0.0, 1.0), &device);
        assert_eq!(
            bits(batched_linear(x.clone(), w.clone(), Some(b.clone()))),
            bits(burn_linear(x, w, Some(b)))
        );
    }
}
