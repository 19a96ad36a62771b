//! Why a run stopped.

use std::path::{Path, PathBuf};

use thiserror::Error;

/// Why a run stopped.
#[derive(Debug, Error)]
pub enum TrainError {
    /// Bad data under the fail-fast policy, or a source that cannot be opened.
    #[error(transparent)]
    Data(#[from] opt_data::formats::DataError),
    /// A file of the run folder.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// Too many consecutive non-finite losses.
    #[error(
        "{0} consecutive steps had a non-finite loss or gradient (last at step {1}): the run \
         diverged, stopping without a checkpoint of it (lower optim.heads_lr / \
         optim.backbone_lr, or resume from the last good checkpoint)"
    )]
    Diverged(usize, usize),
    /// A stop signal: the checkpoint of `step` is written.
    #[error(
        "stopped by {signal} at step {step}, its checkpoint written: continue with \
         `opt train --resume {}`", run_dir.display()
    )]
    Stopped {
        signal: String,
        step: usize,
        run_dir: PathBuf,
    },
    /// A configuration that does not build a model or a dataset.
    #[error("{0}")]
    Setup(String),
    /// A collective of a multi-process run.
    #[error(transparent)]
    Collective(#[from] crate::collective::CollectiveError),
    /// The replicas of a multi-process run no longer agree.
    #[error(
        "rank {rank}'s parameters differ from rank 0's after step {step} (parameter hash \
         {theirs:016x} vs {ours:016x}): the replicas diverged"
    )]
    ReplicasDiverged {
        rank: usize,
        step: usize,
        theirs: u64,
        ours: u64,
    },
}

pub(crate) fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}
