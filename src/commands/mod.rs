//! One module per `opt` subcommand.

pub mod bench;
pub mod synth;
