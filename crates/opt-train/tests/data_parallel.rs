//! Data-parallel steps in one process: the per-shard backward passes, summed, give the gradient
//! of the whole batch's sharded objective (the reference's DDP: each shard's loss over its own
//! samples, InfoNCE over every shard's latents with the other shards' as constants); and the
//! loop trains with `run.shards = 2`. The multi-process (MPI) side is tests/mpi.rs.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use opt_data::pipeline::OptPoseBatcher;
use opt_losses::GatheredLatents;
use opt_model::opt_pose::ForwardMode;
use opt_train::step::{ShardPlan, StepContext, shard_sizes, step_gradients};
use opt_train::{
    RunPlan, SingleProcess, Start, model_input, objective_with, optimizer_groups, run_data, train,
};

use burn::data::dataloader::batcher::Batcher;

mod common;
use common::{config, synthetic_items};

// One test function: the device RNG is process-global, and the two parts would race for it.
#[test]
fn data_parallel_training() {
    per_device_gradients_sum_to_the_batch_gradient();
    the_loop_trains_over_two_shards();
}

fn per_device_gradients_sum_to_the_batch_gradient() {
    let dir = tempfile::tempdir().unwrap();
    // The scale heads use dropout, whose masks come from the device RNG in the order the lazy
    // backend evaluates them, which differs between the two computations: leave them out.
    let cfg = config(
        dir.path(),
        &[
            "loss.absolute_scale=0".into(),
            "loss.relative_scale=0".into(),
        ],
    );
    let items = synthetic_items(3, 5);
    assert_eq!(items.len(), 3);
    let device = Device::flex().autodiff();
    let run = RunPlan::new(&cfg).unwrap();
    let model = run.model.init(&device);
    let (heads, backbone) = optimizer_groups(&model, &cfg.optim.head_patterns).unwrap();
    let seed = 17;
    let plan = ShardPlan::new(3, 2, 0, 1);
    let ctx = StepContext {
        run: &run,
        shards: &plan,
        device: &device,
        groups: (&heads, &backbone),
        collective: &SingleProcess,
        loss_scale: None,
    };
    let dp = step_gradients(&model, items.clone(), seed, &ctx)
        .unwrap()
        .expect("finite");

    // The same objective in one graph and one backward pass.
    let sizes = shard_sizes(3, 2);
    let shards = [items[..sizes[0]].to_vec(), items[sizes[0]..].to_vec()];
    let runs: Vec<_> = shards
        .iter()
        .enumerate()
        .map(|(i, shard)| {
            let batch = OptPoseBatcher.batch(shard.clone(), &device);
            device.seed(seed + i as u64);
            let out = model.forward(
                model_input(&batch),
                ForwardMode::Train {
                    seed: seed + i as u64,
                },
            );
            (batch, out)
        })
        .collect();
    let z: Vec<Tensor<2>> = runs
        .iter()
        .map(|(_, o)| {
            let [b, s, d] = o.object.z_obj.dims();
            o.object.z_obj.clone().reshape([b * s, d])
        })
        .collect();
    let seq_ids: Vec<i64> = runs.iter().flat_map(|(b, _)| b.seq_ids.clone()).collect();
    let cats: Vec<String> = runs
        .iter()
        .flat_map(|(b, _)| b.categories.clone())
        .collect();
    let rows0 = z[0].dims()[0];
    let mut total: Option<Tensor<1>> = None;
    for (i, (batch, out)) in runs.iter().enumerate() {
        let all = if i == 0 {
            Tensor::cat(vec![z[0].clone(), z[1].clone().detach()], 0)
        } else {
            Tensor::cat(vec![z[0].clone().detach(), z[1].clone()], 0)
        };
        let local = if i == 0 {
            0..rows0
        } else {
            rows0..rows0 + z[1].dims()[0]
        };
        let gathered = GatheredLatents {
            z: all,
            local,
            seq_ids: Some(seq_ids.clone()),
            categories: Some(cats.clone()),
        };
        let obj = objective_with(out, batch, &run, Some(gathered));
        let term = obj.total().unwrap() * (sizes[i] as f32 / 3.0);
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    let total = total.unwrap();
    let value = total.clone().into_scalar::<f32>();
    assert!(
        (value - dp.objective).abs() < 1e-4 * dp.objective.abs(),
        "{value} vs {}",
        dp.objective
    );
    let mut grads = total.backward();
    let reference = GradientsParams::from_params(&mut grads, &model, &heads);

    struct Compare<'a> {
        a: &'a GradientsParams,
        b: &'a GradientsParams,
        compared: usize,
        worst: f32,
    }
    impl ModuleVisitor for Compare<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let (Some(a), Some(b)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) else {
                assert!(
                    self.a.get::<D>(param.id).is_none() && self.b.get::<D>(param.id).is_none(),
                    "a gradient exists on one side only"
                );
                return;
            };
            let scale = a.clone().abs().max().into_scalar::<f32>().max(1e-6);
            let diff = (a - b).abs().max().into_scalar::<f32>() / scale;
            self.worst = self.worst.max(diff);
            self.compared += 1;
        }
    }
    let mut c = Compare {
        a: &reference,
        b: &dp.heads,
        compared: 0,
        worst: 0.0,
    };
    model.visit(&mut c);
    assert!(c.compared > 50, "{} head gradients compared", c.compared);
    assert!(c.worst < 1e-3, "relative difference {}", c.worst);

    // A loss scale (float16's, here in float32) multiplies the objective by a power of two and
    // divides it out of the gradients: the same gradients (exactly, but for subnormals).
    let scaled_ctx = StepContext {
        loss_scale: Some(1024.0),
        ..ctx
    };
    let scaled = step_gradients(&model, items, seed, &scaled_ctx)
        .unwrap()
        .expect("finite");
    assert_eq!(
        scaled.objective, dp.objective,
        "the logged objective is unscaled"
    );
    let mut c = Compare {
        a: &dp.heads,
        b: &scaled.heads,
        compared: 0,
        worst: 0.0,
    };
    model.visit(&mut c);
    assert!(c.compared > 50, "{} head gradients compared", c.compared);
    assert!(
        c.worst < 1e-6,
        "loss-scaled gradients differ by {}",
        c.worst
    );
}

fn the_loop_trains_over_two_shards() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(
        dir.path(),
        &[
            "run.steps=3".into(),
            "run.eval_every=0".into(),
            "run.shards=2".into(),
        ],
    );
    let device = Device::flex().autodiff();
    let data = run_data(&cfg, &|_, _| unreachable!()).unwrap();
    let summary = train(&cfg, &device, Start::New, data, &mut |_| {}).unwrap();
    assert_eq!(summary.losses.len(), 3);
    assert!(summary.losses.iter().all(|l| l.is_finite()));
    let ckpt = summary.checkpoint.expect("a checkpoint");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json")).unwrap()).unwrap();
    assert_eq!(
        (state["ranks"].as_u64(), state["shards"].as_u64()),
        (Some(1), Some(2))
    );

    // More shards than samples is refused with the key's name.
    let too_many = format!("run.shards={}", cfg.run.batch_size + 1);
    let err =
        opt_train::TrainConfig::from_toml_str(&cfg.to_toml(), "test", &[too_many]).unwrap_err();
    assert!(err.to_string().contains("run.shards"), "{err}");
}
