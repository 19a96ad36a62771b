//! The training framework of OPT-Pose (DESIGN.md §6): configuration, optimizer parameter groups,
//! learning-rate schedule, per-module gradient clipping, checkpoints and the loop.
//!
//! Present so far: [`schedule`], the warm-up + cosine learning-rate schedule of the reference
//! configs. The rest is added by the training issue.

pub mod schedule;

pub use schedule::{ScheduleError, WarmupCosine};
