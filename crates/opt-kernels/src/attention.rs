//! Scaled dot-product attention with a memory-efficient backward (FlashAttention-2's
//! recomputation) for the flex backend.
//!
//! Under autodiff Burn falls back to the composed attention: the whole `[B, H, N, N]` score
//! tensor and its softmax are materialised, saved and differentiated op by op. Here the forward
//! keeps, per head, only the output and the row log-sum-exps; the backward recomputes each block
//! of scores from q and k. Heads run in parallel; inside a head, blocks of query rows bound the
//! scratch memory to a few MiB whatever the sequence length.

use burn::tensor::Tensor;
use burn::tensor::module::attention as burn_attention;
use burn::tensor::ops::AttentionModuleOptions;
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
use crate::math;
use crate::matmul::{self, Mat, Out};

/// Scaled dot-product attention `softmax(q·kᵀ/√d)·v` per batch element and head.
///
/// Shapes: `q` `[B, H, Nq, d]`, `k` `[B, H, Nk, d]`, `v` `[B, H, Nk, dv]` → `[B, H, Nq, dv]`.
/// No mask, no bias. On flex (float32) it runs this module's kernels, with their own backward
/// under autodiff; at inference on a CubeCL backend burn-cubecl's flash kernel ([`flash`]);
/// elsewhere Burn's `attention`, in the compute type of [`autocast`] when it is on.
pub fn attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    if autocast::on() {
        let (q, k, v) = (autocast::down(q), autocast::down(k), autocast::down(v));
        let options = AttentionModuleOptions::default();
        return autocast::up(burn_attention(q, k, v, None, None, options));
    }
    let route = bridge::common_route(&[bridge::route(&q), bridge::route(&k), bridge::route(&v)]);
    match route {
        Route::Flex => {
            let (q, k, v) = (bridge::flex(q), bridge::flex(k), bridge::flex(v));
            let (q, k, v) = (
                bridge::contiguous(&q),
                bridge::contiguous(&k),
                bridge::contiguous(&v),
            );
            bridge::from_flex(forward(&q, &k, &v, false).0)
        }
        Route::FlexAutodiff => autodiff::<NoCheckpointing>(q, k, v),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing>(q, k, v),
        Route::Other => flash(&q, &k, &v).unwrap_or_else(|| {
            burn_attention(q, k, v, None, None, AttentionModuleOptions::default())
        }),
    }
}

/// burn-cubecl's flash attention (its unit-matmul variant, which needs no matrix units), for
/// tensors of a CubeCL backend without autodiff: the scores live per tile, never as a
/// `[B, H, Nq, Nk]` tensor. Burn's own `attention` reaches this kernel only through its
/// autotune feature, which this workspace does not build, and composes the scores otherwise.
/// Shapes as [`attention`]; `None` where the tensors are elsewhere or the kernel declines the
/// problem.
#[cfg(any(feature = "wgpu", feature = "vulkan", feature = "cuda"))]
pub fn flash(q: &Tensor<4>, k: &Tensor<4>, v: &Tensor<4>) -> Option<Tensor<4>> {
    use burn_cubecl::kernel::attention::{AttentionStrategy, attention as cubecl_attention};
    use burn_dispatch::backends::Cube;
    let primitive = |t: &Tensor<4>| t.clone().try_into_primitive::<Cube>().ok();
    let (qp, kp, vp) = (primitive(q)?, primitive(k)?, primitive(v)?);
    let options = AttentionModuleOptions::default();
    cubecl_attention(
        qp,
        kp,
        vp,
        None,
        None,
        options,
        AttentionStrategy::FlashUnit,
    )
    .ok()
    .map(Tensor::from_primitive::<Cube>)
}

/// No CubeCL backend compiled in: Burn's `attention` everywhere off flex.
#[cfg(not(any(feature = "wgpu", feature = "vulkan", feature = "cuda")))]
pub fn flash(_q: &Tensor<4>, _k: &Tensor<4>, _v: &Tensor<4>) -> Option<Tensor<4>> {
    None
}

/// Sizes of an attention: `heads` sequences (batch × heads) of `nq` queries and `nk` keys.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    pub(crate) heads: usize,
    pub(crate) nq: usize,
    pub(crate) nk: usize,
    pub(crate) d: usize,
    pub(crate) dv: usize,
    pub(crate) scale: f32,
}

impl Dims {
    fn of(q: &FlexTensor, k: &FlexTensor, v: &FlexTensor) -> Self {
        let (qs, ks, vs) = (q.shape(), k.shape(), v.shape());
        assert!(
            qs.num_dims() == 4 && ks.num_dims() == 4 && vs.num_dims() == 4,
            "attention takes [B, H, N, d] tensors"
        );
        assert!(
            qs[0] == ks[0] && qs[1] == ks[1] && ks[0] == vs[0] && ks[1] == vs[1],
            "attention: q {qs:?}, k {ks:?} and v {vs:?} disagree on batch or heads"
        );
        assert!(
            qs[3] == ks[3] && ks[2] == vs[2],
            "attention: q {qs:?}, k {ks:?}, v {vs:?} have mismatched sizes"
        );
        Dims {
            heads: qs[0] * qs[1],
            nq: qs[2],
            nk: ks[2],
            d: qs[3],
            dv: vs[3],
            scale: 1.0 / (qs[3] as f32).sqrt(),
        }
    }

    /// Query rows per block: the scores of a block stay within ~1 MiB.
    fn block(&self) -> usize {
        (262_144 / self.nk.max(1)).clamp(16, self.nq.max(16))
    }
}

/// A product inside one head's task: heads already run in parallel.
fn gemm(mnk: [usize; 3], dst: Out<'_>, lhs: Mat<'_>, rhs: Mat<'_>, alpha: f32) {
    matmul::gemm(mnk, dst, lhs, rhs, alpha, matmul::Parallelism::None);
}

/// One head's forward: `o` `[nq, dv]` (and the row log-sum-exps into `lse` when given) from
/// contiguous `q` `[nq, d]`, `k` `[nk, d]`, `v` `[nk, dv]`.
pub(crate) fn head_forward(
    dims: &Dims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &mut [f32],
    mut lse: Option<&mut [f32]>,
) {
    let Dims {
        nq,
        nk,
        d,
        dv,
        scale,
        ..
    } = *dims;
    if nq == 0 || dv == 0 {
        return;
    }
    let block = dims.block();
    let mut scores = vec![0.0f32; block.min(nq) * nk];
    for r0 in (0..nq).step_by(block) {
        let rows = block.min(nq - r0);
        let s = &mut scores[..rows * nk];
        gemm(
            [rows, nk, d],
            Out::new(s, nk, false),
            Mat::new(&q[r0 * d..], (d, 1)),
            Mat::new(k, (1, d)),
            scale,
        );
        for (i, row) in s.chunks_exact_mut(nk.max(1)).enumerate() {
            let max = math::row_max(row);
            let sum = math::softmax_row(row, max);
            if let Some(lse) = lse.as_deref_mut() {
                lse[r0 + i] = max + sum.ln();
            }
        }
        gemm(
            [rows, dv, nk],
            Out::new(&mut o[r0 * dv..], dv, false),
            Mat::new(s, (nk, 1)),
            Mat::new(v, (dv, 1)),
            1.0,
        );
    }
}

/// What one head's backward reads, each contiguous: its inputs `q` `[nq, d]`, `k` `[nk, d]`,
/// `v` `[nk, dv]`, its output `o` and the output's gradient `dout` `[nq, dv]`, and the saved
/// row log-sum-exps `lse` `[nq]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct HeadSaved<'a> {
    pub(crate) q: &'a [f32],
    pub(crate) k: &'a [f32],
    pub(crate) v: &'a [f32],
    pub(crate) o: &'a [f32],
    pub(crate) dout: &'a [f32],
    pub(crate) lse: &'a [f32],
}

/// One head's backward: `dq` `[nq, d]`, `dk` `[nk, d]`, `dvh` `[nk, dv]` (all overwritten) from
/// what the forward saved.
pub(crate) fn head_backward(dims: &Dims, saved: HeadSaved<'_>, [dq, dk, dvh]: [&mut [f32]; 3]) {
    let HeadSaved {
        q,
        k,
        v,
        o,
        dout,
        lse,
    } = saved;
    let Dims {
        nq,
        nk,
        d,
        dv,
        scale,
        ..
    } = *dims;
    dq.fill(0.0);
    dk.fill(0.0);
    dvh.fill(0.0);
    if nq == 0 || nk == 0 {
        return;
    }
    let block = dims.block();
    // D_i = Σ_j dO_ij·O_ij: the softmax backward's row term.
    let delta: Vec<f32> = if dv == 0 {
        vec![0.0; nq]
    } else {
        o.chunks_exact(dv)
            .zip(dout.chunks_exact(dv))
            .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x * y).sum())
            .collect()
    };
    let rows_max = block.min(nq);
    let mut p = vec![0.0f32; rows_max * nk];
    let mut dp = vec![0.0f32; rows_max * nk];
    for r0 in (0..nq).step_by(block) {
        let rows = block.min(nq - r0);
        let p = &mut p[..rows * nk];
        let dp = &mut dp[..rows * nk];
        let q_b = &q[r0 * d..];
        let do_b = &dout[r0 * dv..];
        // P = exp(scale·q·kᵀ − lse)
        gemm(
            [rows, nk, d],
            Out::new(p, nk, false),
            Mat::new(q_b, (d, 1)),
            Mat::new(k, (1, d)),
            scale,
        );
        for (i, row) in p.chunks_exact_mut(nk).enumerate() {
            math::exp_minus(row, lse[r0 + i]);
        }
        // dV += Pᵀ·dO
        gemm(
            [nk, dv, rows],
            Out::new(dvh, dv, true),
            Mat::new(p, (1, nk)),
            Mat::new(do_b, (dv, 1)),
            1.0,
        );
        // dP = dO·Vᵀ
        if dv > 0 {
            gemm(
                [rows, nk, dv],
                Out::new(dp, nk, false),
                Mat::new(do_b, (dv, 1)),
                Mat::new(v, (1, dv)),
                1.0,
            );
        } else {
            dp.fill(0.0);
        }
        // dS = P ∘ (dP − D)
        for (i, (dpr, pr)) in dp.chunks_exact_mut(nk).zip(p.chunks_exact(nk)).enumerate() {
            let di = delta[r0 + i];
            for (x, &pv) in dpr.iter_mut().zip(pr) {
                *x = pv * (*x - di);
            }
        }
        if d > 0 {
            // dQ = scale·dS·K
            gemm(
                [rows, d, nk],
                Out::new(&mut dq[r0 * d..], d, false),
                Mat::new(dp, (nk, 1)),
                Mat::new(k, (d, 1)),
                scale,
            );
            // dK += scale·dSᵀ·Q
            gemm(
                [nk, d, rows],
                Out::new(dk, d, true),
                Mat::new(dp, (1, nk)),
                Mat::new(q_b, (d, 1)),
                scale,
            );
        }
    }
}

/// Output `[B, H, Nq, dv]` and, when asked, the row log-sum-exps `[B·H·Nq]` of the scaled scores.
fn forward(
    q: &FlexTensor,
    k: &FlexTensor,
    v: &FlexTensor,
    keep_lse: bool,
) -> (FlexTensor, Vec<f32>) {
    let dims = Dims::of(q, k, v);
    let (qs, ks, vs) = (bridge::values(q), bridge::values(k), bridge::values(v));
    let Dims {
        heads,
        nq,
        nk,
        d,
        dv,
        ..
    } = dims;
    let mut out = vec![0.0f32; heads * nq * dv];
    let mut lse = vec![0.0f32; if keep_lse { heads * nq } else { 0 }];
    if heads * nq * dv > 0 {
        let run = |h: usize, o: &mut [f32], lse: Option<&mut [f32]>| {
            head_forward(
                &dims,
                &qs[h * nq * d..][..nq * d],
                &ks[h * nk * d..][..nk * d],
                &vs[h * nk * dv..][..nk * dv],
                o,
                lse,
            )
        };
        if keep_lse {
            out.par_chunks_mut(nq * dv)
                .zip(lse.par_chunks_mut(nq))
                .enumerate()
                .for_each(|(h, (o, l))| run(h, o, Some(l)));
        } else {
            out.par_chunks_mut(nq * dv)
                .enumerate()
                .for_each(|(h, o)| run(h, o, None));
        }
    }
    let shape = [q.shape()[0], q.shape()[1], nq, dv];
    (bridge::new_tensor(out, shape.into()), lse)
}

/// `(dq, dk, dv)` of the attention from the saved inputs, output and log-sum-exps.
fn backward(state: &AttentionState, dout: &FlexTensor) -> (FlexTensor, FlexTensor, FlexTensor) {
    let (q, k, v, o) = (&state.q, &state.k, &state.v, &state.out);
    let dims = Dims::of(q, k, v);
    let Dims {
        heads,
        nq,
        nk,
        d,
        dv,
        ..
    } = dims;
    let dout = bridge::contiguous(dout);
    let (qs, ks, vs, os, dos) = (
        bridge::values(q),
        bridge::values(k),
        bridge::values(v),
        bridge::values(o),
        bridge::values(&dout),
    );
    let lse = &state.lse[..];
    let mut dq = vec![0.0f32; heads * nq * d];
    let mut dk = vec![0.0f32; heads * nk * d];
    let mut dvv = vec![0.0f32; heads * nk * dv];
    if heads > 0 && nq > 0 && nk > 0 {
        dq.par_chunks_mut(nq * d.max(1))
            .zip(dk.par_chunks_mut(nk * d.max(1)))
            .zip(dvv.par_chunks_mut(nk * dv.max(1)))
            .enumerate()
            .for_each(|(h, ((dq, dk), dvh))| {
                let saved = HeadSaved {
                    q: &qs[h * nq * d..][..nq * d],
                    k: &ks[h * nk * d..][..nk * d],
                    v: &vs[h * nk * dv..][..nk * dv],
                    o: &os[h * nq * dv..][..nq * dv],
                    dout: &dos[h * nq * dv..][..nq * dv],
                    lse: &lse[h * nq..][..nq],
                };
                head_backward(&dims, saved, [dq, dk, dvh])
            });
    }
    let [b, h] = [q.shape()[0], q.shape()[1]];
    (
        bridge::new_tensor(dq, [b, h, nq, d].into()),
        bridge::new_tensor(dk, [b, h, nk, d].into()),
        bridge::new_tensor(dvv, [b, h, nk, dv].into()),
    )
}

#[derive(Debug)]
struct AttentionBackward;

#[derive(Clone, Debug)]
struct AttentionState {
    q: FlexTensor,
    k: FlexTensor,
    v: FlexTensor,
    out: FlexTensor,
    lse: std::sync::Arc<Vec<f32>>,
}

impl Backward<Flex, 3> for AttentionBackward {
    type State = AttentionState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dout = grads.consume::<Flex>(&ops.node);
        let (dq, dk, dv) = backward(&ops.state, &dout);
        let [pq, pk, pv] = ops.parents;
        for (parent, grad) in [(pq, dq), (pk, dk), (pv, dv)] {
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, grad);
            }
        }
    }
}

fn autodiff<C>(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let prim = bridge::autodiff_parts::<C, 4>;
    let ((qp, qg), (kp, kg), (vp, vg)) = (prim(q), prim(k), prim(v));
    let (q, k, v) = (
        bridge::contiguous(&qp),
        bridge::contiguous(&kp),
        bridge::contiguous(&vp),
    );
    let out = match AttentionBackward
        .prepare::<C>([qg, kg, vg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (out, lse) = forward(&q, &k, &v, true);
            prep.finish(
                AttentionState {
                    q,
                    k,
                    v,
                    out: out.clone(),
                    lse: std::sync::Arc::new(lse),
                },
                out,
            )
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(&q, &k, &v, false).0),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::softmax;
    use burn::tensor::{Device, Distribution};

    fn explicit(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
        let d = q.dims()[3] as f64;
        softmax(q.matmul(k.swap_dims(2, 3)) / d.sqrt(), 3).matmul(v)
    }

    fn max_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn forward_matches_the_explicit_softmax() {
        let device = Device::flex();
        // Nk large enough for several query blocks.
        for (nq, nk) in [(5, 7), (300, 1100), (1, 1)] {
            let q = Tensor::<4>::random([2, 3, nq, 8], Distribution::Normal(0.0, 1.0), &device);
            let k = Tensor::<4>::random([2, 3, nk, 8], Distribution::Normal(0.0, 1.0), &device);
            let v = Tensor::<4>::random([2, 3, nk, 5], Distribution::Normal(0.0, 1.0), &device);
            let d = max_diff(
                attention(q.clone(), k.clone(), v.clone()),
                explicit(q, k, v),
            );
            assert!(d < 1e-5, "{nq}x{nk}: {d}");
        }
    }

    #[test]
    fn gradients_match_the_composed_attention() {
        for (balanced, nq, nk) in [(false, 6, 9), (true, 4, 4), (false, 40, 1500)] {
            let device = if balanced {
                Device::flex().autodiff().gradient_checkpointing()
            } else {
                Device::flex().autodiff()
            };
            let host = Device::flex();
            let q0 = Tensor::<4>::random([1, 2, nq, 16], Distribution::Normal(0.0, 1.0), &host);
            let k0 = Tensor::<4>::random([1, 2, nk, 16], Distribution::Normal(0.0, 1.0), &host);
            let v0 = Tensor::<4>::random([1, 2, nk, 16], Distribution::Normal(0.0, 1.0), &host);
            let w0 = Tensor::<4>::random([1, 2, nq, 16], Distribution::Normal(0.0, 1.0), &host);
            let run = |fused: bool| {
                let lift =
                    |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), &device).require_grad();
                let (q, k, v) = (lift(&q0), lift(&k0), lift(&v0));
                let w = Tensor::<4>::from_data(w0.to_data(), &device);
                // A strided v, as the model's q/k/v split gives.
                let vt = v.clone().swap_dims(2, 3).swap_dims(2, 3);
                let y = if fused {
                    attention(q.clone(), k.clone(), vt)
                } else {
                    explicit(q.clone(), k.clone(), vt)
                };
                let grads = (y.clone() * w).sum().backward();
                [
                    y.inner(),
                    q.grad(&grads).unwrap(),
                    k.grad(&grads).unwrap(),
                    v.grad(&grads).unwrap(),
                ]
            };
            let (a, b) = (run(true), run(false));
            for (i, (x, y)) in a.into_iter().zip(b).enumerate() {
                let d = max_diff(x, y);
                assert!(d < 2e-4, "{nq}x{nk} output/grad {i}: {d}");
            }
        }
    }
}
