//! [`RunPlan`]: a run's configuration with what is derived from it, computed once and passed
//! whole (the model it describes, and from that the point source and the multi-view pose).

use opt_model::opt_pose::{OptPoseConfig, PointSource};

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::trainer::model_config;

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
