//! [`RunPlan`]: a run's configuration with what is derived from it, computed once and passed
//! whole (the model it describes, and from that the point source and the multi-view pose).

use opt_model::opt_pose::{OptPoseConfig, PointSource};

use crate::config::TrainConfig;
use crate::error::TrainError;

/// The model a configuration describes.
pub fn model_config(config: &TrainConfig) -> Result<OptPoseConfig, TrainError> {
    let mut m = config.model.preset.config();
    if let Some(sizes) = &config.model.vggt {
        m.vggt = sizes
            .resolve()
            .map_err(|e| TrainError::Setup(e.to_string()))?;
    }
    m.point_source = config.model.point_source;
    m.pose.multi_view_aggregation = config
        .model
        .multi_view_pose
        .unwrap_or(m.point_source == PointSource::PointMap);
    if let Some(on) = config.model.keypoint_augmentation {
        m.keypoint_augmentation = on;
    }
    if let Some(k) = config.model.num_keypoints {
        m.num_keypoints = k;
    }
    if let Some(kind) = config.model.geometric_encoder {
        m.geometric_encoder = kind;
    }
    if let Some(lookup) = config.model.sonata_point_lookup {
        m.sonata_point_lookup = lookup;
    }
    if let Some(layers) = config.model.visual_layer_idx {
        m.visual_layer_idx = Some(layers);
    }
    if let Some(channels) = config.model.visual_out_channels {
        m.visual_out_channels = Some(channels);
    }
    if m.point_source == PointSource::SensorDepth {
        // Per-frame metric poses: the embedding stays per frame as well.
        m.cross_frame_z_obj = config.model.multi_view_pose.unwrap_or(false);
    }
    m.validate().map_err(TrainError::Setup)?;
    Ok(m)
}

/// A run's configuration and the model configuration it describes.
#[derive(Debug, Clone)]
pub struct RunPlan<'a> {
    /// The run's configuration.
    pub config: &'a TrainConfig,
    /// The model it describes ([`model_config`]).
    pub model: OptPoseConfig,
}

impl<'a> RunPlan<'a> {
    /// Derives the plan; an invalid model configuration is an error.
    pub fn new(config: &'a TrainConfig) -> Result<Self, TrainError> {
        Ok(Self {
            config,
            model: model_config(config)?,
        })
    }

    /// Where the object branch takes its points from.
    pub fn point_source(&self) -> PointSource {
        self.model.point_source
    }

    /// Whether the pose head pools every view into one canonical → frame-0 pose.
    pub fn multi_view(&self) -> bool {
        self.model.pose.multi_view_aggregation
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::tests::MINIMAL;
    use opt_model::vggt::VggtConfig;

    /// The NOCS visual extractor's layers and widths are the run's to set (the reference's
    /// `nocs_kwargs`), checked against the aggregator's depth.
    #[test]
    fn the_visual_extractor_takes_its_own_layers() {
        let set = |layers: &str| {
            let keys = [
                format!("model.visual_layer_idx={layers}"),
                "model.visual_out_channels=[8, 16, 16, 32]".to_string(),
            ];
            TrainConfig::from_toml_str(MINIMAL, "test", &keys).map(|c| model_config(&c))
        };
        let depth = OptPoseConfig::tiny().vggt.depth;
        let m = set(&format!("[0, 1, 1, {}]", depth - 1)).unwrap().unwrap();
        assert_eq!(m.visual_layer_idx, Some([0, 1, 1, depth - 1]));
        assert_eq!(m.visual_out_channels, Some([8, 16, 16, 32]));
        let e = set(&format!("[0, 1, 1, {depth}]")).unwrap().unwrap_err();
        assert!(e.to_string().contains("visual_layer_idx"), "{e}");
    }

    #[test]
    fn model_keys_reach_the_model_config() {
        let small = ["model.preset=\"small\"".to_string()];
        let c = TrainConfig::from_toml_str(MINIMAL, "test", &small).unwrap();
        let m = model_config(&c).unwrap();
        assert_eq!(m.num_keypoints, OptPoseConfig::small().num_keypoints);
        assert_eq!(m.feature_dim, OptPoseConfig::small().feature_dim);
        assert!(
            m.keypoint_augmentation,
            "the reference's augmentation by default"
        );
        let c = TrainConfig::from_toml_str(
            MINIMAL,
            "test",
            &["model.keypoint_augmentation=false".into()],
        )
        .unwrap();
        let m = model_config(&c).unwrap();
        assert!(!m.keypoint_augmentation);
        assert_eq!(m.num_keypoints, OptPoseConfig::tiny().num_keypoints);
        let small_vggt = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../configs/models/vggt-small.toml"
        );
        let c =
            TrainConfig::from_toml_str(MINIMAL, "test", &[format!("model.vggt=\"{small_vggt}\"")])
                .unwrap();
        let m = model_config(&c).unwrap();
        assert_eq!(
            m.vggt,
            VggtConfig::from_toml_file(small_vggt.as_ref()).unwrap()
        );
        assert_ne!(m.vggt, VggtConfig::tiny());
        // The run folder's config.toml carries the sizes, not the path: it loads without the file.
        let saved = c.to_toml();
        assert!(!saved.contains("vggt-small.toml"), "{saved}");
        let reloaded = TrainConfig::from_toml_str(&saved, "config.toml", &[]).unwrap();
        assert_eq!(reloaded, c);
        assert_eq!(model_config(&reloaded).unwrap().vggt, m.vggt);
        let e =
            TrainConfig::from_toml_str(MINIMAL, "test", &["model.vggt=\"no/such.toml\"".into()])
                .unwrap_err()
                .to_string();
        assert!(
            e.contains("no/such.toml") && e.contains("model.vggt"),
            "{e}"
        );
        let bad = saved.replace("num_heads = 4\n", "num_heads = 0\n");
        assert_ne!(bad, saved, "the small VGGT has 4 heads: {saved}");
        let e = TrainConfig::from_toml_str(&bad, "config.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.vggt"), "{e}");
    }
}
