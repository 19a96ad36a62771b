//! Hostile inputs: every corrupted file, bad value or broken state here is made by the test
//! itself, and each must end in a clear error that names the file or key — never a panic, an
//! abort, a hang or silently wrong numbers. `cargo test --test robustness` runs them all; add the
//! next hostile case to the module of its kind.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::Arc;

use opt_data::formats::{DataError, NocsDataset, NocsSource, read_ply};
use opt_data::pickle::parse_pickle;
use opt_data::pipeline::{BadDataPolicy, FrameSource, MultiViewDataset, Prefetcher, ViewGroup};
use opt_data::record::FrameRecord;

mod cluster;
#[path = "../common/mod.rs"]
mod common;
mod inputs;
mod pickles;
mod runs;
mod silent;

use common::{assert_succeeded, logged_objectives, nocs_copy, opt, tiny_run};

/// The command failed with a message containing every one of `needles`, without a panic.
fn assert_clear_failure(out: &Output, needles: &[&str]) {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.status.success(), "succeeded: {text}");
    assert!(!text.contains("panicked"), "panicked: {text}");
    for n in needles {
        assert!(text.contains(n), "no '{n}' in: {text}");
    }
}
