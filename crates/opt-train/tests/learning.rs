//! It learns: a few dozen optimizer steps on a fixed synthetic batch reduce the pose error
//! (measured with the NOCS rotation/translation errors, not only the loss).
//!
//! Alone in its binary: the initialisation is seeded through the device's global RNG, which
//! tests running in parallel in one process would share.

use burn::data::dataloader::batcher::Batcher;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use opt_data::pipeline::OptPoseBatcher;
use opt_eval::PoseAccuracy;
use opt_model::opt_pose::ForwardMode;
use opt_train::{RunPlan, model_input, objective, pose_accuracy};

mod common;
use common::{config, synthetic_items};

/// Checked by hand with the seeds 0–9: the assertions below hold for every one of them.
const SEED: u64 = 7;

#[test]
fn a_few_dozen_steps_reduce_the_pose_error_on_a_fixed_batch() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), &[]);
    let items = synthetic_items(2, 11);
    let device = Device::flex().autodiff();
    let batch = OptPoseBatcher.batch(items, &device);
    let plan = RunPlan::new(&cfg).unwrap();
    let mcfg = plan.model.clone();
    device.seed(SEED);
    // The backbone and the dense heads stay frozen as in the paper's recipe: the one learning
    // rate of this loop (the heads' 2e-3) makes a randomly initialised aggregator diverge.
    let mut model = mcfg
        .init(&device)
        .freeze(opt_model::opt_pose::DEFAULT_FROZEN)
        .unwrap();
    let error = |model: &opt_model::opt_pose::OptPose| {
        let out = model.forward(model_input(&batch), ForwardMode::Eval { seed: 0 });
        let mut acc = PoseAccuracy::new();
        pose_accuracy(&out, &batch, mcfg.point_source, &mut acc);
        acc.mean()
    };
    let (rot0, trans0) = error(&model);
    let mut optim = AdamWConfig::new().with_weight_decay(1e-2).init();
    let mut losses = Vec::new();
    for step in 0..40 {
        let out = model.forward(model_input(&batch), ForwardMode::Eval { seed: step });
        let obj = objective(&out, &batch, &plan);
        let bad: Vec<_> = obj
            .scalars()
            .into_iter()
            .filter(|(_, v)| !v.is_finite())
            .collect();
        assert!(bad.is_empty(), "step {step}: non-finite terms {bad:?}");
        let total = obj.total().unwrap();
        losses.push(total.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(total.backward(), &model);
        model = optim.step(2e-3, model, grads);
    }
    let (rot1, trans1) = error(&model);
    assert!(
        losses.last().unwrap() < &losses[0],
        "loss {} → {}",
        losses[0],
        losses.last().unwrap()
    );
    assert!(
        trans1 < 0.5 * trans0 && rot1 < rot0,
        "pose error before {rot0:.1}° {trans0:.2} cm, after {rot1:.1}° {trans1:.2} cm"
    );
}
