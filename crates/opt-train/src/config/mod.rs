//! The training configuration: one TOML file, `--set a.b=v` overrides, validation with errors
//! naming the key, and the resolved file saved in the run folder.

mod sections;
mod validate;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use sections::*;
pub use validate::MIN_SYNTHETIC_SIDE;

/// A configuration that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file is missing or unreadable.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// TOML syntax or a key of the wrong type / unknown key.
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    /// A `--set` that is not `key.path=value`.
    #[error("--set '{0}': expected key.path=value")]
    Override(String),
    /// A value outside its range.
    #[error("{origin}: {key}: {message}")]
    Invalid {
        origin: String,
        key: String,
        message: String,
    },
}

/// The whole training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Run control.
    pub run: RunConfig,
    /// Model.
    pub model: ModelSection,
    /// Data.
    pub data: DataSection,
    /// Optimizer.
    #[serde(default)]
    pub optim: OptimSection,
    /// Losses.
    #[serde(default)]
    pub loss: LossSection,
}

/// Applies `key.path=value` overrides to a TOML tree (the value is parsed as TOML, falling back
/// to a string).
pub fn apply_overrides(
    mut root: toml::Value,
    overrides: &[String],
) -> Result<toml::Value, ConfigError> {
    for item in overrides {
        let (key, value) = item
            .split_once('=')
            .ok_or_else(|| ConfigError::Override(item.clone()))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|t| t.get("v").cloned())
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parts: Vec<&str> = key.split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(ConfigError::Override(item.clone()));
        }
        let mut node = &mut root;
        for p in &parts[..parts.len() - 1] {
            let table = node
                .as_table_mut()
                .ok_or_else(|| ConfigError::Override(item.clone()))?;
            node = table
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        }
        node.as_table_mut()
            .ok_or_else(|| ConfigError::Override(item.clone()))?
            .insert(parts[parts.len() - 1].to_string(), value);
    }
    Ok(root)
}

impl TrainConfig {
    /// Parses TOML text with overrides; `origin` names the source in errors.
    pub fn from_toml_str(
        text: &str,
        origin: &str,
        overrides: &[String],
    ) -> Result<Self, ConfigError> {
        let tree: toml::Value = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        let tree = apply_overrides(tree, overrides)?;
        let mut config: TrainConfig =
            tree.try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: origin.to_string(),
                    message: e.to_string(),
                })?;
        if let Some(file @ VggtSizes::File(_)) = &config.model.vggt {
            let sizes = file.resolve().map_err(|e| ConfigError::Invalid {
                origin: origin.to_string(),
                key: "model.vggt".into(),
                message: e.to_string(),
            })?;
            config.model.vggt = Some(VggtSizes::Sizes(sizes));
        }
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads a TOML file with overrides.
    pub fn from_file(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string(), overrides)
    }

    /// Optimizer steps of the run: `run.steps`, or `run.epochs` passes over
    /// `samples_per_epoch` training samples in batches of `run.batch_size`.
    pub fn total_steps(&self, samples_per_epoch: usize) -> usize {
        if self.run.steps > 0 {
            self.run.steps
        } else {
            self.run
                .epochs
                .saturating_mul(samples_per_epoch.div_ceil(self.run.batch_size))
                .max(1)
        }
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration serialises")
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The smallest valid configuration (the crate's tests start from it).
    pub(crate) const MINIMAL: &str = r#"
[run]
output_dir = "runs/x"
steps = 10
batch_size = 2
[model]
preset = "tiny"
[data]
views = 2
points = 64
image_size = 56
[data.synthetic]
train_scenes = 4
val_scenes = 2
"#;

    /// The multipliers of docs/design.md §5, read from the losses' own defaults.
    #[test]
    fn loss_weights_default_to_the_papers() {
        let w = LossSection::default();
        assert_eq!(
            [
                w.camera,
                w.depth,
                w.point,
                w.nocs,
                w.keypoint,
                w.reconstruction,
                w.pose,
                w.infonce,
                w.absolute_scale,
                w.relative_scale
            ],
            [5.0, 1.0, 1.0, 2.0, 0.4, 10.0, 1.0, 1.0, 1.0, 1.0]
        );
    }

    #[test]
    fn defaults_overrides_and_round_trip() {
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "test",
            &["run.steps=20".into(), "optim.heads_lr=1e-3".into()],
        )
        .unwrap();
        assert_eq!(c.run.steps, 20);
        assert_eq!(c.optim.heads_lr, 1e-3);
        assert_eq!(c.loss.nocs, 2.0);
        assert_eq!(c.optim.backbone_weight_decay, 0.05);
        let again = TrainConfig::from_toml_str(&c.to_toml(), "resolved", &[]).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn errors_name_the_key() {
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["data.image_size=50".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cfg.toml") && e.contains("data.image_size"),
            "{e}"
        );
        let e =
            TrainConfig::from_toml_str(&format!("{MINIMAL}\n[loss]\nnoc = 1.0\n"), "cfg.toml", &[])
                .unwrap_err()
                .to_string();
        assert!(e.contains("noc"), "unknown key named: {e}");
        for (set, key) in [
            ("data.crop_padding=-0.5", "data.crop_padding"),
            ("data.crop_padding=nan", "data.crop_padding"),
            ("data.background=\"none\"", "background"),
        ] {
            let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[set.into()])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{set}: {e}");
        }
        let kept = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &[
                "data.background=\"kept\"".into(),
                "data.crop_padding=1.5".into(),
            ],
        )
        .unwrap();
        let crop = crate::data::crop_config(&kept);
        assert_eq!(
            (crop.background, crop.padding),
            (opt_data::crop::Background::Kept, 1.5)
        );
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.steps".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.steps"), "{e}");
        let e = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &[
                "model.point_source=\"sensor_depth\"".into(),
                "model.multi_view_pose=true".into(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("model.multi_view_pose"), "{e}");
        let quickstart =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quickstart.toml");
        for weights in [
            "[1.0]",
            "[1.0, 1.0, 1.0, 1.0, 1.0, -1.0]",
            "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        ] {
            let set = format!("data.synthetic.train_family_weights={weights}");
            let e = TrainConfig::from_file(&quickstart, &[set])
                .unwrap_err()
                .to_string();
            assert!(e.contains("data.synthetic.train_family_weights"), "{e}");
        }
        let set = "data.synthetic.train_family_weights=[1.0, 1.0, 3.0, 1.0, 3.0, 3.0]".to_string();
        assert!(TrainConfig::from_file(&quickstart, &[set]).is_ok());
        for turn in ["-1.0", "190.0", "nan"] {
            let set = format!("data.synthetic.view_turn_deg={turn}");
            let e = TrainConfig::from_file(&quickstart, &[set])
                .unwrap_err()
                .to_string();
            assert!(e.contains("data.synthetic.view_turn_deg"), "{e}");
        }
        let set = "data.synthetic.view_turn_deg=30.0".to_string();
        assert!(TrainConfig::from_file(&quickstart, &[set]).is_ok());
        for (key, value) in [
            ("loss.geometry_pixels", "\"mask\""),
            ("loss.rotation_distance", "\"cosine\""),
            ("run.stage", "\"objects\""),
            ("run.shards", "0"),
            ("run.collective_timeout_s", "0"),
            ("model.geometric_encoder", "\"ptv3\""),
            ("model.sonata_point_lookup", "\"local\""),
            ("data.train_views", "[0, 2]"),
            ("data.train_views", "[3, 2]"),
        ] {
            let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[format!("{key}={value}")])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{e}");
        }
        for (value, precision) in [("f16", Precision::F16), ("bf16", Precision::Bf16)] {
            let set = format!("run.precision=\"{value}\"");
            let c = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[set]).unwrap();
            assert_eq!(c.run.precision, precision);
        }
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.precision=\"f8\"".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("precision"), "{e}");
        let e = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &["run.epochs=2".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("run.epochs"), "steps and epochs together: {e}");
        let e = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["data.synthetic.families=[\"mug\", \"teapot\"]".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("data.synthetic.families") && e.contains("'teapot'"),
            "{e}"
        );
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["data.synthetic.families=[\"mug\", \"laptop\"]".into()],
        )
        .unwrap();
        assert_eq!(c.data.synthetic.unwrap().families, ["mug", "laptop"]);
    }

    #[test]
    fn epochs_give_the_step_count() {
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "cfg.toml",
            &["run.steps=0".into(), "run.epochs=3".into()],
        )
        .unwrap();
        let per_epoch = 10usize.div_ceil(c.run.batch_size);
        assert_eq!(c.total_steps(10), 3 * per_epoch);
        let c = TrainConfig::from_toml_str(MINIMAL, "cfg.toml", &[]).unwrap();
        assert_eq!(c.total_steps(10), c.run.steps);
    }
}
