use std::path::Path;

use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::{AggregatorConfig, CameraHeadConfig, DptActivation, DptHeadConfig, Vggt};

/// The released VGGT-1B sizes, `configs/models/vggt-1b.toml` (the one copy of these numbers).
const VGGT_1B_TOML: &str = include_str!("../../../../configs/models/vggt-1b.toml");

/// The largest value of any size of a VGGT configuration.
pub const MAX_SIZE: usize = 1 << 16;

/// A model config that cannot be used.
#[derive(Debug, Error)]
pub enum ModelConfigError {
    /// The file could not be read.
    #[error("cannot read model config {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or lacks one.
    #[error("model config {path}: {message}")]
    Parse { path: String, message: String },
    /// The sizes are inconsistent.
    #[error("model config {path}: {message}")]
    Invalid { path: String, message: String },
}

/// The sizes of a VGGT model, exactly the fields of `fixtures/vggt-tiny/config.toml`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VggtConfig {
    /// Image size the DINOv2 position embedding was learnt for.
    pub img_size: usize,
    /// Patch size.
    pub patch_size: usize,
    /// Token width C (aggregated tokens have 2C channels).
    pub embed_dim: usize,
    /// Frame blocks = global blocks.
    pub depth: usize,
    /// Heads of the frame/global blocks.
    pub num_heads: usize,
    /// Register tokens.
    pub num_register_tokens: usize,
    /// DINOv2 blocks.
    pub dino_depth: usize,
    /// DINOv2 heads.
    pub dino_num_heads: usize,
    /// Camera trunk blocks.
    pub camera_trunk_depth: usize,
    /// Camera trunk heads.
    pub camera_num_heads: usize,
    /// Camera refinement iterations.
    pub camera_iterations: usize,
    /// DPT fusion width.
    pub dpt_features: usize,
    /// DPT projection widths.
    pub dpt_out_channels: [usize; 4],
    /// Aggregator layers the DPT heads read.
    pub dpt_layer_idx: [usize; 4],
}

impl VggtConfig {
    /// The released VGGT-1B (embed 1024, 24 layers, 16 heads, DINOv2 ViT-L/14 with registers).
    pub fn vggt_1b() -> Self {
        Self::from_toml_str(VGGT_1B_TOML, "configs/models/vggt-1b.toml")
            .expect("the VGGT-1B preset is valid")
    }

    /// A tiny model for tests (the layout of the vggt-tiny fixture).
    pub fn tiny() -> Self {
        Self {
            img_size: 518,
            patch_size: 14,
            embed_dim: 64,
            depth: 2,
            num_heads: 4,
            num_register_tokens: 4,
            dino_depth: 2,
            dino_num_heads: 4,
            camera_trunk_depth: 1,
            camera_num_heads: 4,
            camera_iterations: 4,
            dpt_features: 32,
            dpt_out_channels: [16, 32, 64, 64],
            dpt_layer_idx: [0, 1, 0, 1],
        }
    }

    /// Parses and validates TOML; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ModelConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ModelConfigError::Parse {
            path: origin.into(),
            message: e.to_string(),
        })?;
        config
            .validate()
            .map_err(|message| ModelConfigError::Invalid {
                path: origin.into(),
                message,
            })?;
        Ok(config)
    }

    /// Reads and validates a TOML file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ModelConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks the sizes fit together; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let nonzero = [
            ("img_size", self.img_size),
            ("patch_size", self.patch_size),
            ("embed_dim", self.embed_dim),
            ("depth", self.depth),
            ("num_heads", self.num_heads),
            ("dino_depth", self.dino_depth),
            ("dino_num_heads", self.dino_num_heads),
            ("camera_trunk_depth", self.camera_trunk_depth),
            ("camera_num_heads", self.camera_num_heads),
            ("camera_iterations", self.camera_iterations),
            ("dpt_features", self.dpt_features),
        ];
        if let Some((name, _)) = nonzero.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{name} must be positive"));
        }
        // Far above any released model, low enough that no shape product overflows and building
        // the (lazily initialised) model allocates little: the run's memory estimate then
        // judges the sizes (docs/training.md).
        let bounded = nonzero
            .iter()
            .copied()
            .chain([("num_register_tokens", self.num_register_tokens)])
            .chain(self.dpt_out_channels.map(|c| ("dpt_out_channels", c)));
        for (name, value) in bounded {
            if value > MAX_SIZE {
                return Err(format!(
                    "{name} = {value} is beyond {MAX_SIZE}, the largest size a model may have \
                     (VGGT-1B's largest is 1024)"
                ));
            }
        }
        if !self.img_size.is_multiple_of(self.patch_size) {
            return Err(format!(
                "img_size {} is not a multiple of patch_size {}",
                self.img_size, self.patch_size
            ));
        }
        for (name, heads) in [
            ("num_heads", self.num_heads),
            ("dino_num_heads", self.dino_num_heads),
        ] {
            if !self.embed_dim.is_multiple_of(heads) {
                return Err(format!(
                    "embed_dim {} is not divisible by {name} {heads}",
                    self.embed_dim
                ));
            }
        }
        if !(self.embed_dim / self.num_heads).is_multiple_of(4) {
            return Err(format!(
                "the head dimension embed_dim/num_heads = {} must be a multiple of 4 for 2D RoPE",
                self.embed_dim / self.num_heads
            ));
        }
        if !(2 * self.embed_dim).is_multiple_of(self.camera_num_heads) {
            return Err(format!(
                "2·embed_dim {} is not divisible by camera_num_heads {}",
                2 * self.embed_dim,
                self.camera_num_heads
            ));
        }
        if let Some(i) = self.dpt_layer_idx.iter().find(|i| **i >= self.depth) {
            return Err(format!(
                "dpt_layer_idx {i} is not below depth {}",
                self.depth
            ));
        }
        if !self.dpt_features.is_multiple_of(2) || self.dpt_out_channels.contains(&0) {
            return Err("dpt_features must be even and dpt_out_channels positive".into());
        }
        Ok(())
    }

    /// The aggregator's config.
    pub fn aggregator(&self) -> AggregatorConfig {
        AggregatorConfig::new(
            self.embed_dim,
            self.depth,
            self.num_heads,
            self.dino_depth,
            self.dino_num_heads,
        )
        .with_img_size(self.img_size)
        .with_patch_size(self.patch_size)
        .with_num_register_tokens(self.num_register_tokens)
    }

    /// The camera head's config.
    pub fn camera_head(&self) -> CameraHeadConfig {
        CameraHeadConfig::new(2 * self.embed_dim)
            .with_trunk_depth(self.camera_trunk_depth)
            .with_num_heads(self.camera_num_heads)
    }

    /// A DPT head's config (`output_dim` 2 for depth, 4 for the point map).
    pub fn dpt_head(&self, output_dim: usize, activation: DptActivation) -> DptHeadConfig {
        DptHeadConfig::new(2 * self.embed_dim, output_dim, activation)
            .with_features(self.dpt_features)
            .with_out_channels(self.dpt_out_channels)
            .with_layer_idx(self.dpt_layer_idx)
            .with_patch_size(self.patch_size)
    }

    /// Builds the whole model with random weights.
    pub fn init(&self, device: &Device) -> Vggt {
        Vggt::new(self, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_1b_preset_has_the_released_sizes() {
        let c = VggtConfig::vggt_1b();
        assert_eq!(
            (c.embed_dim, c.depth, c.num_heads, c.dino_depth),
            (1024, 24, 16, 24)
        );
        assert_eq!(c.dpt_layer_idx, [4, 11, 17, 23]);
        VggtConfig::tiny().validate().unwrap();
    }

    #[test]
    fn sizes_beyond_the_bound_are_refused_before_a_model_is_built() {
        for (name, set) in [
            (
                "embed_dim",
                (|c: &mut VggtConfig| c.embed_dim = 1 << 40) as fn(&mut VggtConfig),
            ),
            ("num_register_tokens", |c| {
                c.num_register_tokens = MAX_SIZE + 1
            }),
            ("dpt_out_channels", |c| c.dpt_out_channels[2] = usize::MAX),
        ] {
            let mut c = VggtConfig::tiny();
            set(&mut c);
            let e = c.validate().unwrap_err();
            assert!(e.contains(name) && e.contains("beyond 65536"), "{e}");
        }
        assert!(VggtConfig::vggt_1b().validate().is_ok());
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let mut text = toml::to_string(&VggtConfig::tiny()).unwrap();
        assert!(VggtConfig::from_toml_str(&text, "t").is_ok());
        text.push_str("unknown_key = 3\n");
        let err = VggtConfig::from_toml_str(&text, "my.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("my.toml") && err.contains("unknown_key"),
            "{err}"
        );
        let bad = VggtConfig {
            num_heads: 5,
            ..VggtConfig::tiny()
        };
        assert!(bad.validate().unwrap_err().contains("num_heads"));
        let bad = VggtConfig {
            dpt_layer_idx: [0, 1, 0, 2],
            ..VggtConfig::tiny()
        };
        assert!(bad.validate().unwrap_err().contains("dpt_layer_idx"));
    }
}
