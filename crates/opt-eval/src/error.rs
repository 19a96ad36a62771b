//! The error of the result readers and of the protocols that check what they read.

use std::path::PathBuf;

use thiserror::Error;

/// A result file that cannot be used.
#[derive(Debug, Error)]
pub enum ResultsError {
    /// The file or folder cannot be read.
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
    /// A field is missing or has the wrong shape or type.
    #[error("{path}: field '{field}': {message}")]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
}
