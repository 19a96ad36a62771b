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
    /// Loading a sample panicked (a bug, reported as that sample's error).
    #[error("loading sample {sample} panicked: {message}")]
    Panic { sample: usize, message: String },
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
            DataError::Panic { .. } => PathBuf::new(),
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

/// Every object of a frame's annotation file passes [`crate::record::ObjectRecord::check`];
/// the error names the file and the instance.
pub(crate) fn check_objects(
    path: &Path,
    objects: &[crate::record::ObjectRecord],
) -> Result<(), DataError> {
    for o in objects {
        o.check().map_err(|m| {
            inconsistent(
                path,
                format!("object {} ({}): {m}", o.instance_id, o.class_name),
            )
        })?;
    }
    Ok(())
}

/// An integer id read from a file as `u32`, or an error naming the file and the field.
pub(crate) fn id_u32(path: &Path, what: &str, v: i64) -> Result<u32, DataError> {
    u32::try_from(v)
        .map_err(|_| inconsistent(path, format!("'{what}' value {v} is not an id in 0..2³²")))
}

/// [`id_u32`] of a number stored as a float (a pickled float array of ids or pixel
/// coordinates): it must be a whole number in range.
pub(crate) fn id_u32_of_float(path: &Path, what: &str, v: f64) -> Result<u32, DataError> {
    whole_u32(v)
        .ok_or_else(|| inconsistent(path, format!("'{what}' value {v} is not an id in 0..2³²")))
}

/// A whole number in `0..2³²` stored as a float (ids, counts, indices), or `None`.
pub(crate) fn whole_u32(v: f64) -> Option<u32> {
    (v.fract() == 0.0 && (0.0..=u32::MAX as f64).contains(&v)).then_some(v as u32)
}
