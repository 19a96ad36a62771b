//! The error every dataset reader returns: it names the file and says what is wrong.

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::pickle::PickleFileError;

/// A dataset file that could not be used.
#[derive(Debug, Error)]
pub enum DataError {
    /// Missing or unreadable file.
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// An image that does not decode, or has the wrong layout.
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
    /// A text or JSON file with bad content.
    #[error("{path}: line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// A pickle that does not decode.
    #[error(transparent)]
    Pickle(#[from] PickleFileError),
    /// Files that disagree with each other or with the format.
    #[error("{path}: {message}")]
    Inconsistent { path: PathBuf, message: String },
}

impl DataError {
    /// The file the error is about.
    pub fn path(&self) -> PathBuf {
        match self {
            DataError::Io { path, .. }
            | DataError::Image { path, .. }
            | DataError::Parse { path, .. }
            | DataError::Inconsistent { path, .. } => path.clone(),
            DataError::Pickle(e) => PathBuf::from(&e.path),
        }
    }
}

pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

pub(crate) fn inconsistent(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Inconsistent {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

pub(crate) fn parse(path: &Path, line: usize, message: impl Into<String>) -> DataError {
    DataError::Parse {
        path: path.to_path_buf(),
        line,
        message: message.into(),
    }
}
