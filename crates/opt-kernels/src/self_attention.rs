//! A transformer block's whole attention core as one op: from the fused `qkv` projection to the
//! merged heads, with the per-head q/k LayerNorms and the 2-D RoPE in between (VGGT's
//! `Attention.forward` up to `proj`).
//!
//! Composed, under autodiff, this is a reshape/permute and three narrows of `qkv` (each a copy,
//! and in the backward a zero-filled full-size gradient plus a slice assignment), two
//! LayerNorms, two rotations, the attention, and a transpose back — a dozen tensors per block.
//! Here one pass gathers each head, and the backward recomputes the normalised and rotated
//! q and k from `qkv` and writes the three gradients straight into one `d(qkv)`.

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

use crate::attention::{Dims, HeadSaved, head_backward, head_forward};
use crate::bridge::{self, Route, SharedOut};
use crate::layer_norm::{backward_rows, forward_rows};
use crate::rope::{RopeTables, rotate_sequence};

/// A per-head LayerNorm: `gamma`, `beta` `[head_dim]` and its epsilon.
#[derive(Clone, Debug)]
pub struct HeadNorm {
    /// Scale `[head_dim]`.
    pub gamma: Tensor<1>,
    /// Shift `[head_dim]`.
    pub beta: Tensor<1>,
    /// Added to the variance.
    pub epsilon: f64,
}

/// `softmax(q·kᵀ/√d)·v` per head, heads merged, from `qkv` `[B, N, 3·D]` (columns q, k, v, each
/// split into `heads` contiguous heads of `D/heads`), with q and k first normalised by their
/// [`HeadNorm`]s and then rotated by `rope` when given. Returns `[B, N, D]` (before the output
/// projection).
///
/// On flex (float32) one op with its own backward; otherwise `composed(qkv)`, the caller's same
/// computation from Burn ops.
pub fn self_attention(
    qkv: Tensor<3>,
    heads: usize,
    q_norm: Option<HeadNorm>,
    k_norm: Option<HeadNorm>,
    rope: Option<&RopeTables>,
    composed: impl FnOnce(Tensor<3>) -> Tensor<3>,
) -> Tensor<3> {
    let [_, n, three_d] = qkv.dims();
    let fits = heads > 0
        && three_d.is_multiple_of(3 * heads)
        && rope.is_none_or(|t| t.n == n && 2 * t.half == three_d / 3 / heads && t.half % 2 == 0)
        && [&q_norm, &k_norm].iter().all(|nm| {
            nm.as_ref()
                .is_none_or(|nm| nm.gamma.dims()[0] == three_d / 3 / heads)
        });
    let mut routes = vec![bridge::route(&qkv)];
    for nm in [&q_norm, &k_norm].into_iter().flatten() {
        routes.push(bridge::route(&nm.gamma));
        routes.push(bridge::route(&nm.beta));
    }
    // Under autocast the composed path's products take the compute type (crate::autocast).
    if !fits || crate::autocast::on() {
        return composed(qkv);
    }
    let spec = Spec {
        heads,
        q_eps: q_norm.as_ref().map(|nm| nm.epsilon as f32),
        k_eps: k_norm.as_ref().map(|nm| nm.epsilon as f32),
        rope: rope.cloned(),
    };
    match bridge::common_route(&routes) {
        Route::Flex => {
            let flex = |t: Tensor<1>| bridge::contiguous(&bridge::flex(t));
            let norms = [q_norm, k_norm].map(|nm| nm.map(|nm| (flex(nm.gamma), flex(nm.beta))));
            let qkv = bridge::contiguous(&bridge::flex(qkv));
            bridge::from_flex(forward(&qkv, &spec, &norms, false).out)
        }
        Route::FlexAutodiff => autodiff::<NoCheckpointing>(qkv, q_norm, k_norm, spec),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCheckpointing>(qkv, q_norm, k_norm, spec),
        Route::Other => composed(qkv),
    }
}

/// What the op does besides attending.
#[derive(Clone, Debug)]
struct Spec {
    heads: usize,
    /// Epsilon of the q norm, when there is one.
    q_eps: Option<f32>,
    /// Epsilon of the k norm, when there is one.
    k_eps: Option<f32>,
    rope: Option<RopeTables>,
}

/// `(gamma, beta)` of the q and k norms, contiguous.
type Norms = [Option<(FlexTensor, FlexTensor)>; 2];

struct Forward {
    out: FlexTensor,
    /// `[B·H·N]` log-sum-exps.
    lse: Vec<f32>,
}

/// Sizes, derived from `qkv` `[B, N, 3·D]`.
#[derive(Clone, Copy)]
struct Layout {
    b: usize,
    n: usize,
    dim: usize,
    hd: usize,
}

impl Layout {
    fn of(qkv: &FlexTensor, heads: usize) -> Self {
        let s = qkv.shape();
        let dim = s[2] / 3;
        Layout {
            b: s[0],
            n: s[1],
            dim,
            hd: dim / heads,
        }
    }

    fn dims(&self, heads: usize) -> Dims {
        Dims {
            heads: self.b * heads,
            nq: self.n,
            nk: self.n,
            d: self.hd,
            dv: self.hd,
            scale: 1.0 / (self.hd as f32).sqrt(),
        }
    }

    /// Copies part `part` (0 q, 1 k, 2 v) of head `h` of batch element `b` into `dst` `[n, hd]`.
    fn gather(&self, qkv: &[f32], b: usize, h: usize, part: usize, dst: &mut [f32]) {
        let row = 3 * self.dim;
        for (i, d) in dst.chunks_exact_mut(self.hd).enumerate() {
            d.copy_from_slice(
                &qkv[(b * self.n + i) * row + part * self.dim + h * self.hd..][..self.hd],
            );
        }
    }
}

/// `y = LayerNorm(x)` of each row (with `stats` ← mean, 1/σ), or a copy without a norm.
fn normalise(
    x: &[f32],
    norm: Option<(&[f32], &[f32], f32)>,
    y: &mut [f32],
    mean: &mut [f32],
    rstd: &mut [f32],
) {
    match norm {
        Some((g, b, eps)) => forward_rows(x, g, Some(b), eps, y, mean, rstd),
        None => y.copy_from_slice(x),
    }
}

/// The normalised (and rotated) q or k of one head, recomputed or computed.
fn prepare(
    raw: &[f32],
    norm: Option<(&[f32], &[f32], f32)>,
    rope: Option<&RopeTables>,
    mean: &mut [f32],
    rstd: &mut [f32],
    scratch: &mut [f32],
    out: &mut [f32],
) {
    match rope {
        Some(t) => {
            normalise(raw, norm, scratch, mean, rstd);
            rotate_sequence(scratch, out, t, false);
        }
        None => normalise(raw, norm, out, mean, rstd),
    }
}

fn forward(qkv: &FlexTensor, spec: &Spec, norms: &Norms, keep: bool) -> Forward {
    let l = Layout::of(qkv, spec.heads);
    let dims = l.dims(spec.heads);
    let xs = bridge::values(qkv);
    let (heads, n, hd) = (spec.heads, l.n, l.hd);
    let tasks = l.b * heads;
    let mut out = vec![0.0f32; l.b * n * l.dim];
    let mut lse = vec![0.0f32; if keep { tasks * n } else { 0 }];
    let shared = SharedOut::new(&mut out);
    let norm_of = |i: usize, eps: Option<f32>| {
        norms[i]
            .as_ref()
            .zip(eps)
            .map(|((g, b), e)| (bridge::values(g), bridge::values(b), e))
    };
    let (qn, kn) = (norm_of(0, spec.q_eps), norm_of(1, spec.k_eps));
    let lse_chunks: Vec<Option<&mut [f32]>> = if keep {
        lse.chunks_mut(n.max(1)).map(Some).collect()
    } else {
        (0..tasks).map(|_| None).collect()
    };
    lse_chunks
        .into_par_iter()
        .enumerate()
        .for_each(|(task, lse)| {
            let (bi, h) = (task / heads, task % heads);
            let buf = || vec![0.0f32; n * hd];
            let (mut raw, mut scratch, mut q, mut k, mut v) = (buf(), buf(), buf(), buf(), buf());
            let (mut mean, mut rstd) = (vec![0.0f32; n], vec![0.0f32; n]);
            l.gather(xs, bi, h, 0, &mut raw);
            prepare(
                &raw,
                qn,
                spec.rope.as_ref(),
                &mut mean,
                &mut rstd,
                &mut scratch,
                &mut q,
            );
            l.gather(xs, bi, h, 1, &mut raw);
            prepare(
                &raw,
                kn,
                spec.rope.as_ref(),
                &mut mean,
                &mut rstd,
                &mut scratch,
                &mut k,
            );
            l.gather(xs, bi, h, 2, &mut v);
            let mut o = scratch;
            head_forward(&dims, &q, &k, &v, &mut o, lse);
            // Head h of batch element bi: columns h·hd.. of rows bi·n.. of out [B, N, D].
            for (i, row) in o.chunks_exact(hd.max(1)).enumerate() {
                shared.write((bi * n + i) * l.dim + h * hd, row);
            }
        });
    Forward {
        out: bridge::new_tensor(out, [l.b, n, l.dim].into()),
        lse,
    }
}

#[derive(Clone, Debug)]
struct State {
    qkv: FlexTensor,
    out: FlexTensor,
    lse: Arc<Vec<f32>>,
    norms: Arc<Norms>,
    spec: Spec,
}

/// `d(qkv)` and the gradients of the q and k norms (`[dγ_q, dβ_q, dγ_k, dβ_k]`, each `[hd]`).
fn backward(s: &State, dout: &FlexTensor) -> (FlexTensor, Vec<f32>) {
    let spec = &s.spec;
    let l = Layout::of(&s.qkv, spec.heads);
    let dims = l.dims(spec.heads);
    let (heads, n, hd) = (spec.heads, l.n, l.hd);
    let tasks = l.b * heads;
    let dout = bridge::contiguous(dout);
    let (xs, os, dos) = (
        bridge::values(&s.qkv),
        bridge::values(&s.out),
        bridge::values(&dout),
    );
    let mut dqkv = vec![0.0f32; xs.len()];
    let shared = SharedOut::new(&mut dqkv);
    let norm_of = |i: usize, eps: Option<f32>| {
        s.norms[i]
            .as_ref()
            .zip(eps)
            .map(|((g, b), e)| (bridge::values(g), bridge::values(b), e))
    };
    let (qn, kn) = (norm_of(0, spec.q_eps), norm_of(1, spec.k_eps));
    let partial: Vec<Vec<f32>> = (0..tasks)
        .into_par_iter()
        .map(|task| {
            let (bi, h) = (task / heads, task % heads);
            let buf = || vec![0.0f32; n * hd];
            let (mut q_raw, mut k_raw, mut v) = (buf(), buf(), buf());
            let (mut scratch, mut q, mut k) = (buf(), buf(), buf());
            let (mut o, mut g) = (buf(), buf());
            let mut acc = vec![0.0f32; 4 * hd];
            let stats = || (vec![0.0f32; n], vec![0.0f32; n]);
            let ((mut qm, mut qr), (mut km, mut kr)) = (stats(), stats());
            l.gather(xs, bi, h, 0, &mut q_raw);
            l.gather(xs, bi, h, 1, &mut k_raw);
            l.gather(xs, bi, h, 2, &mut v);
            // The forward's normalised, rotated q and k, recomputed (with the norms' statistics).
            for (raw, norm, mean, rstd, out) in [
                (&q_raw, qn, &mut qm, &mut qr, &mut q),
                (&k_raw, kn, &mut km, &mut kr, &mut k),
            ] {
                prepare(raw, norm, spec.rope.as_ref(), mean, rstd, &mut scratch, out);
            }
            for i in 0..n {
                let at = (bi * n + i) * l.dim + h * hd;
                o[i * hd..][..hd].copy_from_slice(&os[at..][..hd]);
                g[i * hd..][..hd].copy_from_slice(&dos[at..][..hd]);
            }
            let lse = &s.lse[task * n..][..n];
            let (mut dq, mut dk, mut dv) = (buf(), buf(), buf());
            let saved = HeadSaved {
                q: &q,
                k: &k,
                v: &v,
                o: &o,
                dout: &g,
                lse,
            };
            head_backward(&dims, saved, [&mut dq, &mut dk, &mut dv]);
            // Back through the rotation and the norms, into the raw q and k.
            let (acc_q, acc_k) = acc.split_at_mut(2 * hd);
            for (d, raw, norm, mean, rstd, acc) in [
                (&mut dq, &q_raw, qn, &qm, &qr, acc_q),
                (&mut dk, &k_raw, kn, &km, &kr, acc_k),
            ] {
                if let Some(t) = spec.rope.as_ref() {
                    rotate_sequence(d, &mut scratch, t, true);
                    d.copy_from_slice(&scratch);
                }
                if let Some((gamma, _, _)) = norm {
                    backward_rows(raw, gamma, d, mean, rstd, &mut scratch, acc);
                    d.copy_from_slice(&scratch);
                }
            }
            for (part, grad) in [(0, &dq), (1, &dk), (2, &dv)] {
                for (i, row) in grad.chunks_exact(hd.max(1)).enumerate() {
                    shared.write((bi * n + i) * 3 * l.dim + part * l.dim + h * hd, row);
                }
            }
            acc
        })
        .collect();
    let mut acc = vec![0.0f32; 4 * hd];
    for p in &partial {
        for (a, v) in acc.iter_mut().zip(p) {
            *a += v;
        }
    }
    (bridge::new_tensor(dqkv, s.qkv.shape()), acc)
}

#[derive(Debug)]
struct SelfAttentionBackward;

impl Backward<Flex, 5> for SelfAttentionBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dout = grads.consume::<Flex>(&ops.node);
        let (dqkv, acc) = backward(&ops.state, &dout);
        let hd = acc.len() / 4;
        let [p_qkv, p_gq, p_bq, p_gk, p_bk] = ops.parents;
        if let Some(node) = p_qkv {
            grads.register::<Flex>(node.id, dqkv);
        }
        for (i, parent) in [p_gq, p_bq, p_gk, p_bk].into_iter().enumerate() {
            if let Some(node) = parent {
                let g = acc[i * hd..][..hd].to_vec();
                grads.register::<Flex>(node.id, bridge::new_tensor(g, [hd].into()));
            }
        }
    }
}

fn autodiff<C>(
    qkv: Tensor<3>,
    q_norm: Option<HeadNorm>,
    k_norm: Option<HeadNorm>,
    spec: Spec,
) -> Tensor<3>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let hd = qkv.dims()[2] / 3 / spec.heads;
    let device = qkv.device();
    // Absent norms are constants (no gradient) that the kernel ignores.
    let params = |nm: Option<HeadNorm>| match nm {
        Some(nm) => (nm.gamma, nm.beta),
        None => (Tensor::ones([hd], &device), Tensor::zeros([hd], &device)),
    };
    let ((gq, bq), (gk, bk)) = (params(q_norm), params(k_norm));
    let split = |t: Tensor<1>| bridge::autodiff_parts::<C, _>(t);
    let (xp, xg) = bridge::autodiff_parts::<C, _>(qkv);
    let ((gqp, gqg), (bqp, bqg), (gkp, gkg), (bkp, bkg)) =
        (split(gq), split(bq), split(gk), split(bk));
    let c = bridge::contiguous;
    let norms: Norms = [
        spec.q_eps.map(|_| (c(&gqp), c(&bqp))),
        spec.k_eps.map(|_| (c(&gkp), c(&bkp))),
    ];
    let xc = c(&xp);
    let out = match SelfAttentionBackward
        .prepare::<C>([xg, gqg, bqg, gkg, bkg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let f = forward(&xc, &spec, &norms, true);
            prep.finish(
                State {
                    qkv: xc,
                    out: f.out.clone(),
                    lse: Arc::new(f.lse),
                    norms: Arc::new(norms),
                    spec,
                },
                f.out,
            )
        }
        OpsKind::UnTracked(prep) => prep.finish(forward(&xc, &spec, &norms, false).out),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rope::test_support::{composed as rope_composed, tables};
    use burn::tensor::{Device, Distribution};

    /// The same computation from Burn ops and this crate's single-purpose kernels.
    fn composed(
        qkv: Tensor<3>,
        heads: usize,
        qn: &Option<HeadNorm>,
        kn: &Option<HeadNorm>,
        rope: Option<&RopeTables>,
    ) -> Tensor<3> {
        let [b, n, three_d] = qkv.dims();
        let dim = three_d / 3;
        let hd = dim / heads;
        let x = qkv.reshape([b, n, 3, heads, hd]).permute([2, 0, 3, 1, 4]);
        let part = |i: usize| x.clone().narrow(0, i, 1).reshape([b, heads, n, hd]);
        let (mut q, mut k, v) = (part(0), part(1), part(2));
        let ln = |t: Tensor<4>, nm: &Option<HeadNorm>| match nm {
            Some(nm) => burn::tensor::module::layer_norm(
                t,
                nm.gamma.clone(),
                Some(nm.beta.clone()),
                nm.epsilon,
            ),
            None => t,
        };
        q = ln(q, qn);
        k = ln(k, kn);
        if let Some(t) = rope {
            q = rope_composed(q, t);
            k = rope_composed(k, t);
        }
        let scores = q.matmul(k.swap_dims(2, 3)) / (hd as f64).sqrt();
        burn::tensor::activation::softmax(scores, 3)
            .matmul(v)
            .swap_dims(1, 2)
            .reshape([b, n, dim])
    }

    #[test]
    fn equals_the_composed_attention_with_gradients() {
        let host = Device::flex();
        for (with_norms, with_rope, balanced) in [
            (true, true, false),
            (false, true, false),
            (true, false, true),
            (false, false, false),
        ] {
            let device = if balanced {
                Device::flex().autodiff().gradient_checkpointing()
            } else {
                Device::flex().autodiff()
            };
            let (b, n, heads, hd) = (2, 9, 3, 8);
            let rope = with_rope.then(|| tables(n, hd / 2));
            let x0 = Tensor::<3>::random(
                [b, n, 3 * heads * hd],
                Distribution::Normal(0.0, 1.0),
                &host,
            );
            let g0 = Tensor::<1>::random([hd], Distribution::Normal(1.0, 0.3), &host);
            let b0 = Tensor::<1>::random([hd], Distribution::Normal(0.0, 0.3), &host);
            let w =
                Tensor::<3>::random([b, n, heads * hd], Distribution::Normal(0.0, 1.0), &device);
            let run = |fused: bool| {
                let lift1 =
                    |t: &Tensor<1>| Tensor::<1>::from_data(t.to_data(), &device).require_grad();
                let x = Tensor::<3>::from_data(x0.to_data(), &device).require_grad();
                let (gq, bq, gk, bk) = (lift1(&g0), lift1(&b0), lift1(&b0), lift1(&g0));
                let norm = |g: &Tensor<1>, bb: &Tensor<1>| {
                    with_norms.then(|| HeadNorm {
                        gamma: g.clone(),
                        beta: bb.clone(),
                        epsilon: 1e-6,
                    })
                };
                let (qn, kn) = (norm(&gq, &bq), norm(&gk, &bk));
                let y = if fused {
                    self_attention(
                        x.clone(),
                        heads,
                        qn.clone(),
                        kn.clone(),
                        rope.as_ref(),
                        |_| panic!("flex takes the fused path"),
                    )
                } else {
                    composed(x.clone(), heads, &qn, &kn, rope.as_ref())
                };
                let grads = (y.clone() * w.clone()).sum().backward();
                let mut out = vec![
                    y.inner().flatten::<1>(0, 2),
                    x.grad(&grads).unwrap().flatten::<1>(0, 2),
                ];
                if with_norms {
                    for p in [&gq, &bq, &gk, &bk] {
                        out.push(p.grad(&grads).unwrap());
                    }
                }
                out
            };
            let (a, c) = (run(true), run(false));
            for (i, (x, y)) in a.into_iter().zip(c).enumerate() {
                let d = (x - y).abs().max().into_scalar::<f32>();
                assert!(
                    d < 2e-4,
                    "norms {with_norms} rope {with_rope}: tensor {i} differs by {d}"
                );
            }
        }
        // Inference on flex equals the composed forward too.
        let (b, n, heads, hd) = (1, 5, 2, 4);
        let x = Tensor::<3>::random(
            [b, n, 3 * heads * hd],
            Distribution::Normal(0.0, 1.0),
            &host,
        );
        let t = tables(n, hd / 2);
        let y = self_attention(x.clone(), heads, None, None, Some(&t), |_| unreachable!());
        let d = (y - composed(x, heads, &None, &None, Some(&t)))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
    }
}
