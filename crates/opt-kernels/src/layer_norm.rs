//! LayerNorm over the last axis as one pass forward and one pass backward.
//!
//! burn-autodiff has no LayerNorm of its own: Burn's composes it from about nine elementwise and
//! reduction ops, each with its own saved tensor and backward step. Here the forward saves the
//! per-row mean and reciprocal standard deviation, and the backward gives all three gradients in
//! one pass over the rows.

use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::CheckpointStrategy;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::TensorMetadata;
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

use crate::bridge::{self, Route};
use crate::math::multiversion;

/// LayerNorm of `x` over its last axis: `(x − mean) / √(var + eps) · gamma + beta`, with the
/// biased variance (PyTorch's `nn.LayerNorm`).
///
/// Shapes: `x` `[..., d]`, `gamma` and `beta` `[d]`; output as `x`. On flex (with or without
/// autodiff, float32) it runs the fused kernel; elsewhere Burn's `layer_norm`.
pub fn layer_norm<const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Option<Tensor<1>>,
    epsilon: f64,
) -> Tensor<D> {
    match bridge::layer_route(&x, &gamma, beta.as_ref()) {
        Route::Flex => {
            let beta = beta.map(bridge::flex);
            let out = forward_flex(
                &bridge::flex(x),
                &bridge::flex(gamma),
                beta.as_ref(),
                epsilon,
            );
            bridge::from_flex(out.y)
        }
        Route::FlexAutodiff => autodiff::<NoCkpt, D>(x, gamma, beta, epsilon),
        Route::FlexAutodiffBalanced => autodiff::<BalancedCkpt, D>(x, gamma, beta, epsilon),
        Route::Other => burn::tensor::module::layer_norm(x, gamma, beta, epsilon),
    }
}

type NoCkpt = burn_autodiff::checkpoint::strategy::NoCheckpointing;
type BalancedCkpt = burn_autodiff::checkpoint::strategy::BalancedCheckpointing;

struct Forward {
    y: FlexTensor,
    /// `[rows]` means, then `[rows]` reciprocal standard deviations.
    stats: Vec<f32>,
}

/// Rows handed to one rayon task: enough work to amortise the task, few enough to balance.
fn rows_per_task(rows: usize, d: usize) -> usize {
    (16_384 / d.max(1)).clamp(1, rows.max(1))
}

fn forward_flex(
    x: &FlexTensor,
    gamma: &FlexTensor,
    beta: Option<&FlexTensor>,
    eps: f64,
) -> Forward {
    let shape = x.shape();
    let d = shape[shape.num_dims() - 1];
    let x = bridge::contiguous(x);
    let gamma = bridge::contiguous(gamma);
    let beta = beta.map(bridge::contiguous);
    let xs = bridge::values(&x);
    let g = bridge::values(&gamma);
    let b = beta.as_ref().map(bridge::values);
    let rows = xs.len().checked_div(d).unwrap_or(0);
    let mut y = vec![0.0f32; xs.len()];
    let mut stats = vec![0.0f32; 2 * rows];
    let (means, rstds) = stats.split_at_mut(rows);
    let chunk = rows_per_task(rows, d);
    if d > 0 {
        y.par_chunks_mut(chunk * d)
            .zip(means.par_chunks_mut(chunk))
            .zip(rstds.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(task, ((y, mean), rstd))| {
                let x = &xs[task * chunk * d..][..y.len()];
                forward_rows(x, g, b, eps as f32, y, mean, rstd);
            });
    }
    Forward {
        y: bridge::new_tensor(y, shape),
        stats,
    }
}

multiversion! {
    fn forward_rows(
        x: &[f32],
        g: &[f32],
        b: Option<&[f32]>,
        eps: f32,
        y: &mut [f32],
        mean: &mut [f32],
        rstd: &mut [f32],
    ) {
        let d = g.len();
        for (r, (xr, yr)) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).enumerate() {
            let mu = xr.iter().sum::<f32>() / d as f32;
            let var = xr.iter().map(|&v| (v - mu) * (v - mu)).sum::<f32>() / d as f32;
            let rs = 1.0 / (var + eps).sqrt();
            match b {
                Some(b) => {
                    for i in 0..d {
                        yr[i] = (xr[i] - mu) * rs * g[i] + b[i];
                    }
                }
                None => {
                    for i in 0..d {
                        yr[i] = (xr[i] - mu) * rs * g[i];
                    }
                }
            }
            mean[r] = mu;
            rstd[r] = rs;
        }
    }
}

/// Gradients of the LayerNorm: `dx` (shape of x), `dgamma`, `dbeta` (`[d]`).
fn backward_flex(
    x: &FlexTensor,
    gamma: &FlexTensor,
    stats: &[f32],
    dy: &FlexTensor,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let shape = x.shape();
    let d = shape[shape.num_dims() - 1];
    let xs = bridge::values(x);
    let g = bridge::values(gamma);
    let dy = bridge::contiguous(dy);
    let dys = bridge::values(&dy);
    let rows = stats.len() / 2;
    let (means, rstds) = stats.split_at(rows);
    let mut dx = vec![0.0f32; xs.len()];
    let chunk = rows_per_task(rows, d);
    let partial: Vec<Vec<f32>> = if d == 0 {
        Vec::new()
    } else {
        dx.par_chunks_mut(chunk * d)
            .enumerate()
            .map(|(task, dx)| {
                let r0 = task * chunk;
                let n = dx.len() / d;
                let mut acc = vec![0.0f32; 2 * d];
                backward_rows(
                    &xs[r0 * d..][..n * d],
                    g,
                    &dys[r0 * d..][..n * d],
                    &means[r0..r0 + n],
                    &rstds[r0..r0 + n],
                    dx,
                    &mut acc,
                );
                acc
            })
            .collect()
    };
    let mut acc = vec![0.0f32; 2 * d];
    for p in &partial {
        for (a, v) in acc.iter_mut().zip(p) {
            *a += v;
        }
    }
    let dbeta = acc.split_off(d);
    (
        bridge::new_tensor(dx, shape),
        bridge::new_tensor(acc, [d].into()),
        bridge::new_tensor(dbeta, [d].into()),
    )
}

multiversion! {
    /// Rows of the backward; `acc` collects `[dgamma (d), dbeta (d)]`.
    fn backward_rows(
        x: &[f32],
        g: &[f32],
        dy: &[f32],
        mean: &[f32],
        rstd: &[f32],
        dx: &mut [f32],
        acc: &mut [f32],
    ) {
        let d = g.len();
        let (dg, db) = acc.split_at_mut(d);
        let inv_d = 1.0 / d as f32;
        for r in 0..mean.len() {
            let xr = &x[r * d..][..d];
            let dyr = &dy[r * d..][..d];
            let dxr = &mut dx[r * d..][..d];
            let (mu, rs) = (mean[r], rstd[r]);
            // With x̂ = (x − μ)·rstd and ĝ = dy·γ:
            // dx = rstd · (ĝ − mean(ĝ) − x̂ · mean(ĝ·x̂)).
            let mut sum_g = 0.0f32;
            let mut sum_gx = 0.0f32;
            for i in 0..d {
                let xh = (xr[i] - mu) * rs;
                let gh = dyr[i] * g[i];
                sum_g += gh;
                sum_gx += gh * xh;
                dg[i] += dyr[i] * xh;
                db[i] += dyr[i];
            }
            let (mg, mgx) = (sum_g * inv_d, sum_gx * inv_d);
            for i in 0..d {
                let xh = (xr[i] - mu) * rs;
                dxr[i] = rs * (dyr[i] * g[i] - mg - xh * mgx);
            }
        }
    }
}

#[derive(Debug)]
struct LayerNormBackward;

#[derive(Clone, Debug)]
struct LayerNormState {
    x: FlexTensor,
    gamma: FlexTensor,
    stats: std::sync::Arc<Vec<f32>>,
}

impl Backward<Flex, 3> for LayerNormBackward {
    type State = LayerNormState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dy = grads.consume::<Flex>(&ops.node);
        let [px, pg, pb] = ops.parents;
        let s = ops.state;
        let (dx, dg, db) = backward_flex(&s.x, &s.gamma, &s.stats, &dy);
        if let Some(node) = px {
            grads.register::<Flex>(node.id, dx);
        }
        if let Some(node) = pg {
            grads.register::<Flex>(node.id, dg);
        }
        if let Some(node) = pb {
            grads.register::<Flex>(node.id, db);
        }
    }
}

fn autodiff<C, const D: usize>(
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Option<Tensor<1>>,
    eps: f64,
) -> Tensor<D>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let d = gamma.dims()[0];
    // A missing beta is a constant zero: it takes no gradient.
    let beta = beta.unwrap_or_else(|| Tensor::zeros([d], &gamma.device()));
    let (xp, xg) = bridge::autodiff_parts::<C, D>(x);
    let (gp, gg) = bridge::autodiff_parts::<C, 1>(gamma);
    let (bp, bg) = bridge::autodiff_parts::<C, 1>(beta);
    let xc = bridge::contiguous(&xp);
    let gc = bridge::contiguous(&gp);
    let fwd = forward_flex(&xc, &gc, Some(&bp), eps);
    let out = match LayerNormBackward
        .prepare::<C>([xg, gg, bg])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            LayerNormState {
                x: xc,
                gamma: gc,
                stats: std::sync::Arc::new(fwd.stats),
            },
            fwd.y,
        ),
        OpsKind::UnTracked(prep) => prep.finish(fwd.y),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn reference<const D: usize>(
        x: Tensor<D>,
        g: Tensor<1>,
        b: Option<Tensor<1>>,
        eps: f64,
    ) -> Tensor<D> {
        burn::tensor::module::layer_norm(x, g, b, eps)
    }

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn forward_matches_burn_on_flex() {
        let device = Device::flex();
        let x = Tensor::<3>::random([3, 7, 33], Distribution::Normal(1.0, 2.0), &device);
        let g = Tensor::<1>::random([33], Distribution::Normal(1.0, 0.5), &device);
        let b = Tensor::<1>::random([33], Distribution::Normal(0.0, 0.5), &device);
        let want = reference(x.clone(), g.clone(), Some(b.clone()), 1e-6);
        let got = layer_norm(x.clone(), g.clone(), Some(b), 1e-6);
        assert!(max_diff(got, want) < 1e-5);
        let want = reference(x.clone(), g.clone(), None, 1e-5);
        assert!(max_diff(layer_norm(x, g, None, 1e-5), want) < 1e-5);
    }

    #[test]
    fn gradients_match_burns_composed_layer_norm() {
        for balanced in [false, true] {
            let device = if balanced {
                Device::flex().autodiff().gradient_checkpointing()
            } else {
                Device::flex().autodiff()
            };
            let x0 =
                Tensor::<3>::random([2, 5, 19], Distribution::Normal(0.5, 1.5), &Device::flex());
            let g0 = Tensor::<1>::random([19], Distribution::Normal(1.0, 0.5), &Device::flex());
            let b0 = Tensor::<1>::random([19], Distribution::Normal(0.0, 0.5), &Device::flex());
            let w = Tensor::<3>::random([2, 5, 19], Distribution::Normal(0.0, 1.0), &device);
            let run = |fused: bool| {
                let x = Tensor::from_data(x0.to_data(), &device).require_grad();
                let g = Tensor::from_data(g0.to_data(), &device).require_grad();
                let b = Tensor::from_data(b0.to_data(), &device).require_grad();
                // Non-contiguous input: the kernel must read it in logical order.
                let xt = x.clone().swap_dims(0, 1).swap_dims(0, 1);
                let y = if fused {
                    layer_norm(xt, g.clone(), Some(b.clone()), 1e-5)
                } else {
                    reference(xt, g.clone(), Some(b.clone()), 1e-5)
                };
                let grads = (y.clone() * w.clone()).sum().backward();
                (
                    y.inner(),
                    x.grad(&grads).unwrap(),
                    g.grad(&grads).unwrap(),
                    b.grad(&grads).unwrap(),
                )
            };
            let (y1, dx1, dg1, db1) = run(true);
            let (y2, dx2, dg2, db2) = run(false);
            assert!(max_diff(y1, y2) < 1e-5);
            assert!(max_diff(dx1, dx2) < 1e-4);
            assert!(max_diff(dg1, dg2) < 1e-4);
            assert!(max_diff(db1, db2) < 1e-4);
        }
    }
}
