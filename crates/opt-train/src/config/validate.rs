//! The range checks of a configuration, one function per section, each error naming its key.

use opt_model::opt_pose::PointSource;

use super::{
    ConfigError, DataSection, ModelSection, OptimSection, RunConfig, TrainConfig, VggtSizes,
};

/// Smallest side of a generated synthetic view: below it no object is visible.
pub const MIN_SYNTHETIC_SIDE: usize = 16;

/// A failed check: the key and what is wrong with it.
type Check = Result<(), (String, String)>;

fn bad(key: impl Into<String>, message: impl Into<String>) -> Check {
    Err((key.into(), message.into()))
}

impl TrainConfig {
    /// Checks ranges, naming the key.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        check_run(&self.run)
            .and_then(|()| check_model(&self.model))
            .and_then(|()| check_data(&self.data))
            .and_then(|()| check_optim(&self.optim))
            .and_then(|()| check_floats(self))
            .map_err(|(key, message)| ConfigError::Invalid {
                origin: origin.to_string(),
                key,
                message,
            })
    }
}

fn check_run(run: &RunConfig) -> Check {
    if run.output_dir.as_os_str().is_empty() {
        return bad(
            "run.output_dir",
            "is empty: name the run folder (an empty path would write the run into the current \
             directory)",
        );
    }
    if (run.steps == 0) == (run.epochs == 0) {
        return bad(
            "run.steps",
            "give exactly one of run.steps and run.epochs (at least 1)",
        );
    }
    if run.batch_size == 0 {
        return bad("run.batch_size", "must be at least 1");
    }
    if let Some(shards) = run.shards
        && (shards == 0 || shards > run.batch_size)
    {
        return bad(
            "run.shards",
            "must be between 1 and run.batch_size (every shard holds at least one sample)",
        );
    }
    if run.collective_timeout_s.is_nan() || run.collective_timeout_s <= 0.0 {
        return bad("run.collective_timeout_s", "must be > 0 seconds");
    }
    Ok(())
}

fn check_model(model: &ModelSection) -> Check {
    if let Some(VggtSizes::Sizes(sizes)) = &model.vggt
        && let Err(message) = sizes.validate()
    {
        return bad("model.vggt", message);
    }
    if model.point_source == PointSource::SensorDepth && model.multi_view_pose == Some(true) {
        return bad(
            "model.multi_view_pose",
            "must be false with point_source = 'sensor_depth' (per-frame points)",
        );
    }
    Ok(())
}

/// Past a window ~10× the object box the object is a few pixels of the crop.
const MAX_CROP_PADDING: f64 = 9.0;

fn check_data(data: &DataSection) -> Check {
    if data.views == 0 {
        return bad("data.views", "must be at least 1");
    }
    if let Some([min, max]) = data.train_views
        && (min == 0 || max < min)
    {
        return bad(
            "data.train_views",
            "must be [min, max] with 1 <= min <= max",
        );
    }
    if data.points == 0 {
        return bad("data.points", "must be at least 1");
    }
    if data.image_size == 0 || !data.image_size.is_multiple_of(14) {
        return bad(
            "data.image_size",
            "must be a positive multiple of the patch size 14",
        );
    }
    if !(0.0..=MAX_CROP_PADDING).contains(&data.crop_padding) {
        return bad(
            "data.crop_padding",
            format!(
                "must be between 0 and {MAX_CROP_PADDING} (the window is the object box × (1 + \
                 padding)); got {}",
                data.crop_padding
            ),
        );
    }
    check_synthetic(data)?;
    check_sources(data)
}

fn check_synthetic(data: &DataSection) -> Check {
    let Some(synthetic) = &data.synthetic else {
        return Ok(());
    };
    if let Some(f) = synthetic
        .families
        .iter()
        .find(|f| opt_data::synth::Family::from_name(f).is_none())
    {
        return bad(
            "data.synthetic.families",
            format!("unknown family '{f}' (known: bottle, bowl, camera, can, laptop, mug)"),
        );
    }
    let w = &synthetic.train_family_weights;
    if !w.is_empty() {
        let families = if synthetic.families.is_empty() {
            opt_data::synth::Family::CATEGORIES.len()
        } else {
            synthetic.families.len()
        };
        if w.len() != families
            || w.iter().any(|x| !x.is_finite() || *x < 0.0)
            || w.iter().sum::<f64>() <= 0.0
        {
            return bad(
                "data.synthetic.train_family_weights",
                format!("needs one weight ≥ 0 per family ({families}), not all 0; got {w:?}"),
            );
        }
    }
    for (key, v) in [
        ("data.synthetic.width", synthetic.width),
        ("data.synthetic.height", synthetic.height),
    ] {
        if v < MIN_SYNTHETIC_SIDE {
            return bad(
                key,
                format!("must be at least {MIN_SYNTHETIC_SIDE} pixels, got {v}"),
            );
        }
    }
    if synthetic.train_scenes == 0 {
        return bad("data.synthetic.train_scenes", "must be at least 1");
    }
    if let Some(turn) = synthetic.view_turn_deg
        && !(0.0..=180.0).contains(&turn)
    {
        return bad(
            "data.synthetic.view_turn_deg",
            format!("must be within 0–180 degrees, got {turn}"),
        );
    }
    Ok(())
}

fn check_sources(data: &DataSection) -> Check {
    if data.synthetic.is_none() && data.sources.is_empty() {
        return bad(
            "data",
            "needs [data.synthetic] or at least one [[data.sources]]",
        );
    }
    for (i, s) in data.sources.iter().enumerate() {
        if s.weight.is_nan() || s.weight < 0.0 {
            return bad(
                format!("data.sources[{i}].weight"),
                "must be ≥ 0 (0 = validation only)",
            );
        }
        if s.weight == 0.0 && s.val_split.is_none() {
            return bad(
                format!("data.sources[{i}].weight"),
                "0 (validation only) needs a val_split",
            );
        }
    }
    if data.synthetic.is_none() && data.sources.iter().all(|s| s.weight == 0.0) {
        return bad(
            "data.sources",
            "no training data: add a source with a weight > 0",
        );
    }
    Ok(())
}

fn check_optim(optim: &OptimSection) -> Check {
    let non_negative = |x: f64| x >= 0.0;
    if !non_negative(optim.clip_norm) || optim.clip.iter().any(|c| !non_negative(c.max_norm)) {
        return bad(
            "optim.clip_norm",
            "maximal norms must be ≥ 0 (0 = no clipping)",
        );
    }
    if !(0.0..1.0).contains(&optim.warmup) {
        return bad("optim.warmup", "must be in [0, 1)");
    }
    for (key, v) in [
        ("optim.heads_lr", optim.heads_lr),
        ("optim.backbone_lr", optim.backbone_lr),
    ] {
        if v.is_nan() || v < 0.0 {
            return bad(key, "must be non-negative");
        }
    }
    for p in &optim.head_patterns {
        if burn::module::ParamGroup::from_regex(p).is_err() {
            return bad(
                "optim.head_patterns",
                format!("'{p}' is not a regular expression"),
            );
        }
    }
    Ok(())
}

/// Every float key finite; loss weights and optimizer values not negative (a negative weight
/// would silently turn its term into a reward; a temperature of 0 is the hard minimum).
fn check_floats(config: &TrainConfig) -> Check {
    let mut floats = Vec::new();
    float_leaves(
        "",
        &toml::Value::try_from(config).expect("the configuration serialises"),
        &mut floats,
    );
    for (key, v) in floats {
        if !v.is_finite() {
            return bad(key, format!("must be a finite number, got {v}"));
        }
        if (key.starts_with("loss.") || key.starts_with("optim.")) && v < 0.0 {
            return bad(key, "must not be negative");
        }
    }
    Ok(())
}

/// The float values of a configuration tree with their dotted keys (`optim.clip[0].max_norm`).
fn float_leaves(prefix: &str, v: &toml::Value, out: &mut Vec<(String, f64)>) {
    match v {
        toml::Value::Float(x) => out.push((prefix.to_string(), *x)),
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                float_leaves(&key, v, out);
            }
        }
        toml::Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                float_leaves(&format!("{prefix}[{i}]"), v, out);
            }
        }
        _ => {}
    }
}
