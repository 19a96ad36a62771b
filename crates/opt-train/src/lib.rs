//! The training framework of OPT-Pose (docs/design.md §6): configuration, optimizer parameter groups,
//! learning-rate schedule, per-module gradient clipping, checkpoints and the loop.
//!
//! [`config`] reads the TOML run configuration, [`data`] builds the run's samples, [`objective`]
//! is the paper's loss on a batch, [`step`] one data-parallel step over the [`collective`]s,
//! [`schedule`] the warm-up + cosine schedule of the reference configs, [`checkpoint`] the
//! atomic, resumable checkpoints, [`validation`] the held-out metrics and [`trainer`] the
//! [`Trainer`] that runs them (docs/training.md).

pub mod adamw;
pub mod checkpoint;
pub mod clipping;
pub mod collective;
pub mod config;
pub mod data;
pub mod error;
pub mod geometry_metrics;
pub mod loss_scale;
pub mod memory;
#[cfg(feature = "mpi")]
pub mod mpi_collective;
pub mod objective;
pub mod open;
pub mod plan;
pub mod plots;
pub mod relative;
pub mod run_lock;
mod run_log;
pub mod schedule;
pub mod step;
pub mod stop;
pub mod tensorboard;
pub mod trainer;
pub mod validation;

pub use checkpoint::{LoopState, list_checkpoints, load_weights, run_files};
pub use clipping::ClipGroups;
pub use collective::{Collective, CollectiveError, SingleProcess};
pub use config::{ConfigError, TrainConfig, VggtSizes, apply_overrides};
pub use data::{RunData, crop_config, epoch_order, run_data, validation_data, validation_sources};
pub use error::TrainError;
pub use objective::{model_input, objective, objective_with};
pub use open::{load_model, open_configured, open_source};
pub use plan::{RunPlan, model_config};
pub use run_lock::RunLock;
pub use schedule::{ScheduleError, WarmupCosine};
pub use trainer::{Start, TrainSummary, Trainer, optimizer_groups, train};
pub use validation::{evaluate, pose_accuracy, pose_errors, predicted_poses, predicted_sa3};
