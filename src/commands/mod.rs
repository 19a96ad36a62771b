//! One module per `opt` subcommand.

pub mod bench;
pub mod data;
pub mod eval;
pub mod eval_relative;
pub mod export;
pub mod geometry;
pub mod infer;
pub mod metrics;
pub mod plots;
pub mod synth;
pub mod train;
