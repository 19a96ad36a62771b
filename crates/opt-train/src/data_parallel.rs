//! One training step's gradients, on one device or data-parallel over several devices of one
//! backend.
//!
//! Data parallelism as the reference's DDP does it, built from what Burn 0.22 offers on every
//! backend: the batch is split into one shard per device, each device runs a replica
//! (`Module::fork`, same parameter ids) on its shard, the InfoNCE term of each device sees the
//! object latents of **all** devices (its own rows with their graph, the other devices' rows
//! detached — the reference's `all_gather`, which carries no gradient), each device
//! back-propagates its own loss scaled by its share of the batch, and the gradients are summed
//! on the first device (DDP's averaging all-reduce, done as a reduce to device 0 followed by the
//! optimizer step there; the next step forks the updated weights again — a broadcast).
//! Collective all-reduce kernels (`burn-collective`, CUDA/NCCL) would overlap the reduction
//! with the backward pass; this path works on any backend and any device count.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use opt_data::pipeline::{MultiViewItem, OptPoseBatcher};
use opt_losses::GatheredLatents;
use opt_model::opt_pose::{ForwardMode, OptPose, PointSource};

use burn::data::dataloader::batcher::Batcher;

use crate::config::TrainConfig;
use crate::trainer::{model_input, objective_with};

/// What one step computed.
pub struct StepGradients {
    /// Gradients of the head group (on the first device).
    pub heads: GradientsParams,
    /// Gradients of the rest (on the first device).
    pub backbone: GradientsParams,
    /// The objective of the whole batch (shard objectives weighted by their share).
    pub objective: f32,
    /// Every logged term, weighted the same way.
    pub scalars: Vec<(String, f32)>,
}

/// Splits `n` items into `parts` contiguous shards as even as possible (earlier shards take the
/// remainder); every shard is non-empty when `n ≥ parts`.
pub fn shard_sizes(n: usize, parts: usize) -> Vec<usize> {
    (0..parts)
        .map(|i| n / parts + usize::from(i < n % parts))
        .collect()
}

/// Forward, objective and backward of one batch over `devices` (the first holds `model`; one
/// device is the plain single-device step). `None` when an objective is not finite (the step
/// is skipped by the caller).
#[allow(clippy::too_many_arguments)]
pub fn step_gradients(
    model: &OptPose,
    items: Vec<MultiViewItem>,
    devices: &[Device],
    seed: u64,
    config: &TrainConfig,
    point_source: PointSource,
    multi_view: bool,
    (head_ids, backbone_ids): (&[ParamId], &[ParamId]),
) -> Option<StepGradients> {
    let total_items = items.len();
    let sizes = shard_sizes(total_items, devices.len().min(total_items).max(1));
    let mut rest = items;
    let mut shards = Vec::with_capacity(sizes.len());
    for &n in &sizes {
        let tail = rest.split_off(n);
        shards.push(std::mem::replace(&mut rest, tail));
    }
    // Forward every shard first: each device's InfoNCE needs every device's latents.
    let mut runs = Vec::with_capacity(shards.len());
    for (i, shard) in shards.into_iter().enumerate() {
        let device = &devices[i];
        let replica = if i == 0 {
            model.clone()
        } else {
            model.clone().fork(device)
        };
        let batch = OptPoseBatcher.batch(shard, device);
        let shard_seed = seed.wrapping_add(i as u64);
        device.seed(shard_seed);
        let out = replica.forward(model_input(&batch), ForwardMode::Train { seed: shard_seed });
        runs.push((replica, batch, out));
    }
    let multi = runs.len() > 1;
    let latents: Vec<Tensor<2>> = runs
        .iter()
        .map(|(_, _, out)| {
            let [b, s, d] = out.z_obj.dims();
            out.z_obj.clone().reshape([b * s, d])
        })
        .collect();
    let seq_ids: Vec<i64> = runs
        .iter()
        .flat_map(|(_, b, _)| b.seq_ids.clone())
        .collect();
    let categories: Vec<String> = runs
        .iter()
        .flat_map(|(_, b, _)| b.categories.clone())
        .collect();
    let mut row = 0;
    let mut heads = GradientsParams::new();
    let mut backbone = GradientsParams::new();
    let mut value = 0.0f32;
    let mut scalars: Vec<(String, f32)> = Vec::new();
    for (i, (replica, batch, out)) in runs.iter().enumerate() {
        let device = &devices[i];
        let gathered = multi.then(|| {
            let z = Tensor::cat(
                latents
                    .iter()
                    .enumerate()
                    .map(|(j, z)| {
                        if j == i {
                            z.clone()
                        } else {
                            z.clone().detach().to_device(device)
                        }
                    })
                    .collect(),
                0,
            );
            let rows = latents[i].dims()[0];
            let local = row..row + rows;
            row += rows;
            GatheredLatents {
                z,
                local,
                seq_ids: Some(seq_ids.clone()),
                categories: Some(categories.clone()),
            }
        });
        let objective = objective_with(out, batch, config, point_source, multi_view, gathered);
        if !objective.is_finite() {
            return None;
        }
        let share = sizes[i] as f32 / total_items as f32;
        let total = objective.total().expect("terms") * share;
        value += total.clone().into_scalar::<f32>();
        for (k, v) in objective.scalars() {
            match scalars.iter_mut().find(|(name, _)| *name == k) {
                Some((_, acc)) => *acc += share * v,
                None => scalars.push((k, share * v)),
            }
        }
        let mut grads = total.backward();
        let h = GradientsParams::from_params(&mut grads, replica, head_ids);
        let b = GradientsParams::from_params(&mut grads, replica, backbone_ids);
        if i == 0 {
            heads = h;
            backbone = b;
        } else {
            accumulate(&mut heads, h.to_device(&devices[0], model), model);
            accumulate(&mut backbone, b.to_device(&devices[0], model), model);
        }
    }
    Some(StepGradients {
        heads,
        backbone,
        objective: value,
        scalars,
    })
}

/// `into += from`, parameter by parameter.
fn accumulate<M: Module>(into: &mut GradientsParams, mut from: GradientsParams, model: &M) {
    struct Add<'a> {
        into: &'a mut GradientsParams,
        from: &'a mut GradientsParams,
    }
    impl ModuleVisitor for Add<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.from.remove::<D>(param.id) {
                let sum = match self.into.remove::<D>(param.id) {
                    Some(acc) => acc + g,
                    None => g,
                };
                self.into.register(param.id, sum);
            }
        }
    }
    model.visit(&mut Add {
        into,
        from: &mut from,
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_batch_evenly() {
        assert_eq!(shard_sizes(5, 2), [3, 2]);
        assert_eq!(shard_sizes(4, 4), [1, 1, 1, 1]);
        assert_eq!(shard_sizes(7, 3), [3, 2, 2]);
        assert_eq!(shard_sizes(3, 1), [3]);
    }
}
