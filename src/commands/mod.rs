//! One module per `opt` subcommand.

pub mod bench;
pub mod data;
pub mod geometry;
pub mod synth;
