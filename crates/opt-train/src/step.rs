//! One training step's gradients, as the reference's DDP computes them, on any number of ranks.
//!
//! The global batch (`run.batch_size` samples, the same for any number of ranks) is split into
//! `run.shards` contiguous shards ([`ShardPlan`]); rank r computes the shards
//! `r·k .. (r+1)·k` (k = shards / ranks), one after the other on its device. Each shard is one
//! reference GPU: its forward, its objective over its own samples, its InfoNCE term over the
//! object latents of **every** shard (its own rows with their graph, the others' as constants —
//! the reference's `all_gather`, which carries no gradient), and its backward of the objective
//! scaled by its share of the batch. The shards' gradients are summed on the rank, then over
//! the ranks by a bucketed all-reduce ([`Collective`]): the gradient of the share-weighted mean
//! of the shard objectives, on every rank, so every replica takes the same optimizer step.
//!
//! Because a shard's computation depends only on the shard, a run's numbers depend on
//! `run.shards`, not on how many ranks compute them: one process with `shards = 2` gives the
//! weights of `mpirun -np 2` (tests/mpi.rs checks it).

use std::collections::HashMap;

use burn::data::dataloader::batcher::Batcher;
use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use opt_data::pipeline::OptPoseBatch;
use opt_data::pipeline::{MultiViewItem, OptPoseBatcher};
use opt_kernels::host::values_f32 as host;
use opt_kernels::profile::span;
use opt_losses::{GatheredLatents, Objective};
use opt_model::opt_pose::{ForwardMode, OptPose, OptPoseOutput};
use serde::{Deserialize, Serialize};

use crate::collective::{Collective, CollectiveError};
use crate::config::Stage;
use crate::objective::{geometry_objective, model_input, objective_with};
use crate::plan::RunPlan;

/// Floats per all-reduce bucket (25 MiB, DDP's default bucket size).
pub const BUCKET_FLOATS: usize = 25 * 1024 * 1024 / 4;

/// What one step computed (identical on every rank).
pub struct StepGradients {
    /// Gradients of the head group, summed over every shard.
    pub heads: GradientsParams,
    /// Gradients of the rest.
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

/// Which shards of a global batch a rank computes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardPlan {
    /// Samples of every shard of the batch, in order.
    pub sizes: Vec<usize>,
    /// This rank's shards.
    pub local: std::ops::Range<usize>,
}

impl ShardPlan {
    /// `shards` shards of a batch of `batch` samples over `world` ranks (`shards` a multiple of
    /// `world`, at most `batch`: checked by the trainer).
    pub fn new(batch: usize, shards: usize, rank: usize, world: usize) -> Self {
        let per_rank = shards / world;
        Self {
            sizes: shard_sizes(batch, shards),
            local: rank * per_rank..(rank + 1) * per_rank,
        }
    }

    /// The items of the global batch this rank holds.
    pub fn items(&self) -> std::ops::Range<usize> {
        let start: usize = self.sizes[..self.local.start].iter().sum();
        let len: usize = self.sizes[self.local.clone()].iter().sum();
        start..start + len
    }
}

/// What a rank tells the others about its shards' latents (for InfoNCE). Floats travel as
/// their bit patterns: exact, and NaN survives (JSON has no NaN).
#[derive(Serialize, Deserialize)]
struct SharedLatents {
    /// Per shard: rows, then the rows × width values.
    shards: Vec<(usize, Vec<u32>)>,
    width: usize,
    seq_ids: Vec<i64>,
    categories: Vec<String>,
}

/// What a rank tells the others about its shards' objectives.
#[derive(Serialize, Deserialize)]
struct SharedObjective {
    finite: bool,
    objective: u32,
    /// Logged terms (diagnostics may be NaN where undefined).
    scalars: Vec<(String, u32)>,
}

fn mismatch(c: &dyn Collective, operation: &str, message: String) -> CollectiveError {
    CollectiveError::Mismatch {
        rank: c.rank(),
        world: c.world_size(),
        operation: operation.into(),
        message,
    }
}

/// What every step of a run shares: the plan, this rank's shards, the device, the optimizer
/// groups (head and backbone parameter ids) and the ranks' collective.
pub struct StepContext<'a> {
    /// The run's configuration and model.
    pub run: &'a RunPlan<'a>,
    /// This rank's shards of a step's global batch.
    pub shards: &'a ShardPlan,
    /// The training (autodiff) device.
    pub device: &'a Device,
    /// Parameter ids of the head and the backbone groups.
    pub groups: (&'a [ParamId], &'a [ParamId]),
    /// The ranks.
    pub collective: &'a dyn Collective,
    /// The objective's factor before the backward, divided out of the gradients (float16's
    /// loss scale, [`crate::loss_scale`]; `None`: 1).
    pub loss_scale: Option<f32>,
}

/// Forward, objective and backward of this rank's shards of a step's global batch (`items`
/// are this rank's, [`ShardPlan::items`]), then the gradients summed over every rank. `None`
/// when an objective of any shard is not finite (every rank skips the step).
pub fn step_gradients(
    model: &OptPose,
    items: Vec<MultiViewItem>,
    seed: u64,
    ctx: &StepContext<'_>,
) -> Result<Option<StepGradients>, CollectiveError> {
    // The forwards under the run's precision (the backward replays their casts).
    let compute = ctx.run.config.run.precision.compute_dtype();
    opt_kernels::autocast::with(compute, || {
        shards_forward_and_backward(model, items, seed, ctx)
    })
}

fn shards_forward_and_backward(
    model: &OptPose,
    items: Vec<MultiViewItem>,
    seed: u64,
    ctx: &StepContext<'_>,
) -> Result<Option<StepGradients>, CollectiveError> {
    let (plan, device, config) = (ctx.shards, ctx.device, ctx.run.config);
    let total_items: usize = plan.sizes.iter().sum();
    let mut rest = items;
    let mut shards = Vec::with_capacity(plan.local.len());
    for &n in &plan.sizes[plan.local.clone()] {
        let tail = rest.split_off(n.min(rest.len()));
        shards.push(std::mem::replace(&mut rest, tail));
    }
    if config.run.stage == Stage::Geometry {
        // VGGT alone: no latents to exchange.
        let mut objectives = Vec::with_capacity(shards.len());
        for (shard, index) in shards.into_iter().zip(plan.local.clone()) {
            let batch = span("batch to the device", device, || {
                OptPoseBatcher.batch(shard, device)
            });
            opt_kernels::host::seed(device, seed.wrapping_add(index as u64));
            let out = span("forward: backbone (VGGT)", device, || {
                model.forward_geometry(&model_input(&batch))
            });
            let share = plan.sizes[index] as f32 / total_items as f32;
            let objective = span("losses", device, || {
                geometry_objective(&out, &batch, config)
            });
            objectives.push((objective, share));
        }
        return reduce_step(model, objectives, ctx);
    }
    // Forward every shard first: each shard's InfoNCE needs every shard's latents.
    let mut runs = Vec::with_capacity(shards.len());
    for (shard, index) in shards.into_iter().zip(plan.local.clone()) {
        let batch = span("batch to the device", device, || {
            OptPoseBatcher.batch(shard, device)
        });
        let shard_seed = seed.wrapping_add(index as u64);
        opt_kernels::host::seed(device, shard_seed);
        let out = model.forward(model_input(&batch), ForwardMode::Train { seed: shard_seed });
        runs.push((batch, out));
    }
    let gathered = gather_latents(&runs, ctx)?;
    let mut objectives = Vec::with_capacity(runs.len());
    for (i, (shard, (batch, out))) in plan.local.clone().zip(runs.iter()).enumerate() {
        let latents = gathered.as_ref().map(|g| g.for_shard(i));
        let objective = span("losses", device, || {
            objective_with(out, batch, ctx.run, latents)
        });
        let share = plan.sizes[shard] as f32 / total_items as f32;
        objectives.push((objective, share));
    }
    reduce_step(model, objectives, ctx)
}

/// Every shard's object latents of a step, in shard order: this rank's as live tensors, the
/// other ranks' (all-gathered) as values, with the instance and category of each row.
struct StepLatents {
    /// Every shard's rows; `None` where the shard is this rank's.
    all_rows: Vec<Option<Tensor<2>>>,
    /// This rank's shards' rows (live).
    local: Vec<Tensor<2>>,
    /// Index in `all_rows` of this rank's first shard.
    local_first: usize,
    seq_ids: Vec<i64>,
    categories: Vec<String>,
}

impl StepLatents {
    /// The latents local shard `i`'s InfoNCE contrasts: its own rows live, every other shard's
    /// detached.
    fn for_shard(&self, i: usize) -> GatheredLatents {
        let parts: Vec<Tensor<2>> = self
            .all_rows
            .iter()
            .enumerate()
            .map(|(j, z)| match z {
                Some(z) => z.clone(),
                None if j - self.local_first == i => self.local[i].clone(),
                None => self.local[j - self.local_first].clone().detach(),
            })
            .collect();
        let before: usize = parts[..self.local_first + i]
            .iter()
            .map(|z| z.dims()[0])
            .sum();
        let rows = self.local[i].dims()[0];
        GatheredLatents {
            z: Tensor::cat(parts, 0),
            local: before..before + rows,
            seq_ids: Some(self.seq_ids.clone()),
            categories: Some(self.categories.clone()),
        }
    }
}

/// The step's latents over every shard; `None` with a single shard (its batch alone).
fn gather_latents(
    runs: &[(OptPoseBatch, OptPoseOutput)],
    ctx: &StepContext<'_>,
) -> Result<Option<StepLatents>, CollectiveError> {
    if ctx.shards.sizes.len() <= 1 {
        return Ok(None);
    }
    let (collective, device) = (ctx.collective, ctx.device);
    let local: Vec<Tensor<2>> = runs
        .iter()
        .map(|(_, out)| {
            let [b, s, d] = out.object.z_obj.dims();
            out.object.z_obj.clone().reshape([b * s, d])
        })
        .collect();
    let seq_ids: Vec<i64> = runs.iter().flat_map(|(b, _)| b.seq_ids.clone()).collect();
    let categories: Vec<String> = runs
        .iter()
        .flat_map(|(b, _)| b.categories.clone())
        .collect();
    if collective.world_size() == 1 {
        // Every shard is here: its rows are the live tensors, nothing to exchange.
        return Ok(Some(StepLatents {
            all_rows: local.iter().map(|_| None).collect(),
            local,
            local_first: 0,
            seq_ids,
            categories,
        }));
    }
    let width = local.first().map_or(0, |z| z.dims()[1]);
    let mine = SharedLatents {
        shards: local
            .iter()
            .map(|z| {
                let values = host(z.clone().detach());
                (z.dims()[0], values.into_iter().map(f32::to_bits).collect())
            })
            .collect(),
        width,
        seq_ids,
        categories,
    };
    const OP: &str = "all-gather of the object latents";
    let bytes = serde_json::to_vec(&mine).expect("latents serialise");
    let gathered = collective.all_gather_bytes(OP, &bytes)?;
    let mut latents = StepLatents {
        all_rows: Vec::new(),
        local,
        local_first: 0,
        seq_ids: Vec::new(),
        categories: Vec::new(),
    };
    for (rank, bytes) in gathered.iter().enumerate() {
        let theirs: SharedLatents = serde_json::from_slice(bytes)
            .map_err(|e| mismatch(collective, OP, format!("rank {rank} sent {e}")))?;
        if theirs.width != width {
            return Err(mismatch(
                collective,
                OP,
                format!(
                    "rank {rank}'s latents are {} wide, this rank's {width}",
                    theirs.width
                ),
            ));
        }
        if rank == collective.rank() {
            latents.local_first = latents.all_rows.len();
            latents.all_rows.extend(latents.local.iter().map(|_| None));
        } else {
            latents
                .all_rows
                .extend(theirs.shards.into_iter().map(|(rows, values)| {
                    let values: Vec<f32> = values.into_iter().map(f32::from_bits).collect();
                    Some(Tensor::<2>::from_data(
                        TensorData::new(values, [rows, width]),
                        device,
                    ))
                }));
        }
        latents.seq_ids.extend(theirs.seq_ids);
        latents.categories.extend(theirs.categories);
    }
    Ok(Some(latents))
}

/// Back-propagates a skipped step's objectives and discards the gradients. Burn's autodiff
/// keeps the graph of a dropped objective — every activation its forward saved — until a later
/// backward reaches a node it shares, so each consecutive skipped step would otherwise hold one
/// more step's activations (docs/experiments.md, 2026-12-25). The parameters and the optimizer
/// are untouched: the run is the same either way.
fn release_graphs(objectives: &[(Objective, f32)], device: &Device) {
    span("backward", device, || {
        for (objective, _) in objectives {
            if let Some(total) = objective.total() {
                drop(total.backward());
            }
        }
    });
}

/// The step after the shards' objectives: every rank learns whether all are finite and the
/// batch's logged terms, back-propagates its shards, and the gradients are summed over the
/// ranks.
fn reduce_step(
    model: &OptPose,
    objectives: Vec<(Objective, f32)>,
    ctx: &StepContext<'_>,
) -> Result<Option<StepGradients>, CollectiveError> {
    let (device, collective) = (ctx.device, ctx.collective);
    let (head_ids, backbone_ids) = ctx.groups;
    // Every rank learns whether every shard is finite, and the batch's logged terms.
    let mine = span("losses", device, || {
        let finite = objectives.iter().all(|(o, _)| o.is_finite());
        let mut value = 0.0f32;
        let mut scalars: Vec<(String, f32)> = Vec::new();
        if finite {
            for (o, share) in &objectives {
                value += share * o.total().expect("terms").into_scalar::<f32>();
                for (k, v) in o.scalars() {
                    match scalars.iter_mut().find(|(name, _)| *name == k) {
                        Some((_, acc)) => *acc += share * v,
                        None => scalars.push((k, share * v)),
                    }
                }
            }
        }
        (finite, value, scalars)
    });
    let (finite, value, scalars) = if collective.world_size() > 1 {
        const OP: &str = "all-gather of the shard objectives";
        let shared = SharedObjective {
            finite: mine.0,
            objective: mine.1.to_bits(),
            scalars: mine.2.into_iter().map(|(k, v)| (k, v.to_bits())).collect(),
        };
        let bytes = serde_json::to_vec(&shared).expect("objective serialises");
        let mut finite = true;
        let mut value = 0.0f32;
        let mut scalars: Vec<(String, f32)> = Vec::new();
        for (rank, bytes) in collective.all_gather_bytes(OP, &bytes)?.iter().enumerate() {
            let theirs: SharedObjective = serde_json::from_slice(bytes)
                .map_err(|e| mismatch(collective, OP, format!("rank {rank} sent {e}")))?;
            finite &= theirs.finite;
            value += f32::from_bits(theirs.objective);
            for (k, v) in theirs.scalars {
                let v = f32::from_bits(v);
                match scalars.iter_mut().find(|(name, _)| *name == k) {
                    Some((_, acc)) => *acc += v,
                    None => scalars.push((k, v)),
                }
            }
        }
        (finite, value, scalars)
    } else {
        mine
    };
    if !finite {
        release_graphs(&objectives, device);
        return Ok(None);
    }
    let mut heads: Option<GradientsParams> = None;
    let mut backbone: Option<GradientsParams> = None;
    let scale = ctx.loss_scale.unwrap_or(1.0);
    for (objective, share) in &objectives {
        let (h, b) = span("backward", device, || {
            let total = objective.total().expect("terms") * (*share * scale);
            let mut grads = total.backward();
            let mut h = GradientsParams::from_params(&mut grads, model, head_ids);
            let mut b = GradientsParams::from_params(&mut grads, model, backbone_ids);
            if scale != 1.0 {
                unscale(&mut h, model, scale);
                unscale(&mut b, model, scale);
            }
            (h, b)
        });
        match (&mut heads, &mut backbone) {
            (Some(heads), Some(backbone)) => {
                accumulate(heads, h, model);
                accumulate(backbone, b, model);
            }
            _ => (heads, backbone) = (Some(h), Some(b)),
        }
    }
    let (mut heads, mut backbone) = (heads.unwrap_or_default(), backbone.unwrap_or_default());
    if collective.world_size() > 1 {
        all_reduce_gradients(model, &mut heads, head_ids, device, collective)?;
        all_reduce_gradients(model, &mut backbone, backbone_ids, device, collective)?;
    }
    Ok(Some(StepGradients {
        heads,
        backbone,
        objective: value,
        scalars,
    }))
}

/// Each gradient divided by the loss scale (a power of two: exact unless it underflows).
fn unscale<M: Module>(grads: &mut GradientsParams, model: &M, scale: f32) {
    struct Unscale<'a> {
        grads: &'a mut GradientsParams,
        inverse: f32,
    }
    impl ModuleVisitor for Unscale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g * self.inverse);
            }
        }
    }
    model.visit(&mut Unscale {
        grads,
        inverse: 1.0 / scale,
    });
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

/// Sums `grads` (the parameters `ids`) over every rank, in buckets of at most
/// [`BUCKET_FLOATS`] floats: one flat host buffer per bucket, one all-reduce per bucket. Each
/// parameter carries a presence flag, so a parameter no shard of any rank reached stays without
/// a gradient (as in one process), and one reached anywhere gets the sum everywhere.
fn all_reduce_gradients(
    model: &OptPose,
    grads: &mut GradientsParams,
    ids: &[ParamId],
    device: &Device,
    collective: &dyn Collective,
) -> Result<(), CollectiveError> {
    /// The group's parameters in the model's order (the same on every rank): id, shape and,
    /// where this rank has one, the flat gradient.
    struct Flatten<'a> {
        grads: &'a mut GradientsParams,
        ids: &'a std::collections::HashSet<ParamId>,
        params: Vec<(ParamId, Vec<usize>, Option<Vec<f32>>)>,
    }
    impl ModuleVisitor for Flatten<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !self.ids.contains(&param.id) {
                return;
            }
            let shape = param.val().dims().to_vec();
            let values = self.grads.remove::<D>(param.id).map(|g| {
                g.into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .expect("f32 gradient")
            });
            self.params.push((param.id, shape, values));
        }
    }
    let wanted: std::collections::HashSet<ParamId> = ids.iter().copied().collect();
    let mut flat = Flatten {
        grads,
        ids: &wanted,
        params: Vec::new(),
    };
    model.visit(&mut flat);
    let params = flat.params;
    let mut summed: HashMap<ParamId, (Vec<usize>, Vec<f32>)> = HashMap::new();
    let mut start = 0;
    while start < params.len() {
        // A bucket: whole parameters (and their flags) up to the bucket size, at least one.
        let mut end = start;
        let mut floats = 0;
        while end < params.len() {
            let n: usize = params[end].1.iter().product::<usize>() + 1;
            if end > start && floats + n > BUCKET_FLOATS {
                break;
            }
            floats += n;
            end += 1;
        }
        let mut buffer = Vec::with_capacity(floats);
        for (_, shape, values) in &params[start..end] {
            buffer.push(f32::from(u8::from(values.is_some())));
            match values {
                Some(v) => buffer.extend_from_slice(v),
                None => buffer.extend(std::iter::repeat_n(0.0, shape.iter().product())),
            }
        }
        collective.all_reduce_sum(
            &format!("all-reduce of gradient bucket {start}..{end} ({floats} floats)",),
            &mut buffer,
        )?;
        let mut at = 0;
        for (id, shape, _) in &params[start..end] {
            let n: usize = shape.iter().product();
            if buffer[at] > 0.0 {
                summed.insert(*id, (shape.clone(), buffer[at + 1..at + 1 + n].to_vec()));
            }
            at += n + 1;
        }
        start = end;
    }
    struct Register<'a> {
        grads: &'a mut GradientsParams,
        summed: &'a mut HashMap<ParamId, (Vec<usize>, Vec<f32>)>,
        device: Device,
    }
    impl ModuleVisitor for Register<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some((shape, values)) = self.summed.remove(&param.id) {
                let g = Tensor::<D>::from_data(TensorData::new(values, shape), &self.device);
                self.grads.register(param.id, g);
            }
        }
    }
    model.visit(&mut Register {
        grads,
        summed: &mut summed,
        device: device.clone().inner(),
    });
    Ok(())
}

/// A hash of every trainable parameter's values (bit patterns, in the model's order): equal on
/// every rank while the replicas agree. BatchNorm statistics are left out: each rank's follow
/// its own shards (as each GPU's do under the reference's DDP without SyncBatchNorm).
pub fn parameter_hash(model: &OptPose) -> u64 {
    struct Hash(u64);
    impl ModuleVisitor for Hash {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // Running statistics are visited as parameters without a gradient.
            if !param.is_require_grad() {
                return;
            }
            let values = param
                .val()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("f32 parameter");
            for v in values {
                for byte in v.to_bits().to_le_bytes() {
                    // FNV-1a, 64-bit.
                    self.0 ^= u64::from(byte);
                    self.0 = self.0.wrapping_mul(0x0000_0100_0000_01B3);
                }
            }
        }
    }
    let mut h = Hash(0xcbf2_9ce4_8422_2325);
    model.visit(&mut h);
    h.0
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

    #[test]
    fn each_rank_holds_a_contiguous_slice_of_the_batch() {
        let plan = |rank| ShardPlan::new(7, 4, rank, 2);
        assert_eq!(plan(0).sizes, [2, 2, 2, 1]);
        assert_eq!((plan(0).local, plan(0).items()), (0..2, 0..4));
        assert_eq!((plan(1).local, plan(1).items()), (2..4, 4..7));
        let one = ShardPlan::new(7, 4, 0, 1);
        assert_eq!((one.local.clone(), one.items()), (0..4, 0..7));
    }
}
