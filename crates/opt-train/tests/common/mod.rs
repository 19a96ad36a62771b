//! The tiny run configuration the loop tests share.

use opt_train::TrainConfig;

const CONFIG: &str = r#"
[run]
output_dir = "OUT"
steps = 6
batch_size = 2
log_every = 2
eval_every = 3
checkpoint_every = 3
keep_last = 2
[model]
preset = "tiny"
point_source = "sensor_depth"
[data]
views = 2
points = 64
image_size = 56
workers = 2
eval_samples = 2
[data.synthetic]
train_scenes = 4
val_scenes = 2
width = 96
height = 72
[loss]
pose_soft_min_temperature = 0.0
[optim]
heads_lr = 2e-3
backbone_lr = 2e-5
warmup = 0.0
"#;

pub fn config(out: &std::path::Path, overrides: &[String]) -> TrainConfig {
    TrainConfig::from_toml_str(
        &CONFIG.replace("OUT", out.to_str().unwrap()),
        "test",
        overrides,
    )
    .unwrap()
}

/// The multi-view items of `scenes` synthetic scenes (seed `seed`) as the loop tests use them:
/// 72 × 96 renders of 2 views, no distractors, 56² crops, K = 64 pixels.
#[allow(dead_code)]
pub fn synthetic_items(scenes: usize, seed: u64) -> Vec<opt_data::pipeline::MultiViewItem> {
    use opt_data::crop::CropConfig;
    use opt_data::pipeline::{MultiViewDataset, SyntheticSource, group_consecutive};
    use opt_data::synth::SynthConfig;
    let synth = SynthConfig {
        size: opt_geometry::ImageSize::new(72, 96),
        views: 2,
        distractors: 0,
        ..SynthConfig::default()
    };
    let source = std::sync::Arc::new(SyntheticSource::new(synth, scenes, seed));
    let groups = group_consecutive(source.as_ref(), 2).unwrap();
    let set = MultiViewDataset::new(
        source,
        groups,
        CropConfig {
            size: 56,
            ..CropConfig::default()
        },
        64,
        None,
        0,
    );
    (0..set.len()).map(|i| set.get(i, 0).unwrap()).collect()
}
