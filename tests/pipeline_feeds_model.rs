//! Synthetic scenes on disk → the NOCS reader → object-centric multi-view samples → the Burn
//! batcher → a tiny OPT-Pose forward/backward with the keypoint NOCS loss.

use std::sync::Arc;

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::Device;
use opt_data::crop::{Augmentations, CropConfig};
use opt_data::formats::{NocsDataset, NocsSource};
use opt_data::pipeline::{
    BadDataPolicy, MultiViewDataset, OptPoseBatcher, Prefetcher, group_consecutive,
};
use opt_data::synth::{SynthConfig, generate_sample, write_nocs_scene};
use opt_geometry::ImageSize;
use opt_losses::{NocsLossConfig, nocs_loss};
use opt_model::opt_pose::{ForwardMode, OptPoseConfig, OptPoseInput};

#[test]
fn a_loaded_batch_runs_through_the_model() {
    let config = SynthConfig {
        size: ImageSize::new(120, 160),
        views: 2,
        ..SynthConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    for scene in 0..2 {
        write_nocs_scene(
            dir.path(),
            "train",
            scene,
            &generate_sample(&config, scene as u64),
        )
        .unwrap();
    }
    let source = Arc::new(NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap());
    let groups = group_consecutive(source.as_ref(), 2).unwrap();
    let set = Arc::new(MultiViewDataset::new(
        source,
        groups,
        CropConfig {
            size: 56,
            ..CropConfig::default()
        },
        48,
        Some(Augmentations::default()),
        0,
    ));
    let items: Vec<_> = Prefetcher::new(set, vec![0, 1], 0, 2, 2, BadDataPolicy::FailFast)
        .map(|r| r.unwrap())
        .collect();
    let device = Device::flex().autodiff();
    let batch = OptPoseBatcher.batch(items, &device);
    let model = OptPoseConfig::tiny().init(&device);
    let mut input = OptPoseInput::new(batch.images.clone());
    input.masks = Some(batch.masks.clone());
    input.choose = Some(batch.choose.clone());
    input.sensor_depth = Some(batch.depth.clone());
    input.nocs_map = batch.nocs.clone();
    input.crop_boxes = Some(batch.crop_boxes.clone());
    let out = model.forward(input, ForwardMode::Train { seed: 0 });
    assert_eq!(out.points.choose.dims(), [2, 2, 48]);
    let loss = nocs_loss(
        out.object.nocs.clone(),
        out.object.kpt_nocs_gt.clone().unwrap(),
        Some(&batch.symmetry),
        &NocsLossConfig::new(),
    );
    let value = loss.reg.clone().into_scalar::<f32>();
    assert!(value.is_finite() && value > 0.0, "{value}");
    let grads = loss.reg.backward();
    assert!(
        model
            .keypoint_detector
            .kpt_query
            .val()
            .grad(&grads)
            .is_some()
    );
}
