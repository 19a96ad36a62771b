//! A model whose geometric encoder is Sonata (tiny sizes) trains end to end on synthetic
//! scenes: a few dozen optimizer steps on a fixed batch lower the loss, and gradients reach
//! Sonata's weights through the sparse convolution, the window attention and the pooling.
//!
//! Alone in its binary: the initialisation is seeded through the device's global RNG.

use burn::data::dataloader::batcher::Batcher;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use opt_data::pipeline::OptPoseBatcher;
use opt_model::opt_pose::{ForwardMode, GeometricEncoderKind};
use opt_train::{RunPlan, model_input, objective};

mod common;
use common::{config, synthetic_items};

#[test]
fn a_sonata_model_trains_and_its_loss_falls() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), &["model.geometric_encoder=\"sonata\"".into()]);
    let items = synthetic_items(2, 11);
    let device = Device::flex().autodiff();
    let batch = OptPoseBatcher.batch(items, &device);
    let plan = RunPlan::new(&cfg).unwrap();
    let mcfg = plan.model.clone();
    assert_eq!(mcfg.geometric_encoder, GeometricEncoderKind::Sonata);
    device.seed(5);
    // Sonata trains here (from scratch); the backbone and dense heads stay frozen.
    let mut model = mcfg
        .init(&device)
        .freeze(&["aggregator", "depth_head", "point_head"])
        .unwrap();
    assert!(model.sonata_backbone.is_some() && model.geometric_encoder.is_none());
    let mut optim = AdamWConfig::new().with_weight_decay(1e-2).init();
    let mut losses = Vec::new();
    for step in 0..30 {
        let out = model.forward(model_input(&batch), ForwardMode::Train { seed: step });
        let obj = objective(&out, &batch, &plan);
        let total = obj.total().unwrap();
        let value = total.clone().into_scalar::<f32>();
        assert!(value.is_finite(), "step {step}: loss {value}");
        losses.push(value);
        let grads = total.backward();
        if step == 0 {
            let sonata = &model.sonata_backbone.as_ref().unwrap().model;
            let block = &sonata.enc[0].blocks[0];
            for (name, g) in [
                (
                    "cpe.conv",
                    block.cpe.conv.weight.grad(&grads).map(|g| g.abs().sum()),
                ),
                (
                    "attn.qkv",
                    block.attn.qkv.weight.grad(&grads).map(|g| g.abs().sum()),
                ),
                (
                    "enc.1.down.proj",
                    sonata.enc[1]
                        .down
                        .as_ref()
                        .unwrap()
                        .proj
                        .weight
                        .grad(&grads)
                        .map(|g| g.abs().sum()),
                ),
            ] {
                let g = g.unwrap_or_else(|| panic!("{name} gets no gradient"));
                assert!(g.into_scalar::<f32>() > 0.0, "{name}: zero gradient");
            }
        }
        let grads = GradientsParams::from_grads(grads, &model);
        model = optim.step(2e-3, model, grads);
    }
    let first: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    println!("loss {first:.3} → {last:.3}");
    assert!(last < 0.8 * first, "loss {first} → {last}: {losses:?}");
}
