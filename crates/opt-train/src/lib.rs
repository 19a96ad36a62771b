//! The training framework of OPT-Pose (DESIGN.md §6): configuration, optimizer parameter groups,
//! learning-rate schedule, per-module gradient clipping, checkpoints and the loop.
//!
//! [`config`] reads the TOML run configuration, [`schedule`] is the warm-up + cosine schedule of
//! the reference configs and [`trainer`] the loop with its checkpoints (docs/training.md).

pub mod clipping;
pub mod config;
pub mod data_parallel;
pub mod geometry_metrics;
pub mod plots;
pub mod schedule;
pub mod tensorboard;
pub mod trainer;

pub use clipping::ClipGroups;
pub use config::{ConfigError, TrainConfig, apply_overrides};
pub use schedule::{ScheduleError, WarmupCosine};
pub use trainer::{
    LoopState, RunData, TrainError, TrainSummary, epoch_order, evaluate, list_checkpoints,
    load_weights, model_config, model_input, objective, objective_with, optimizer_groups,
    pose_accuracy, predicted_poses, predicted_sa3, run_data, train, train_on_devices,
    validation_sources,
};
