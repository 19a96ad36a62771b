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
