//! Loading weights saved by the reference PyTorch code (`.safetensors` state dicts with the
//! reference key names) into Burn modules.
//!
//! PyTorch layouts are adapted on the way in (`PyTorchToBurnAdapter`: linear weights transposed,
//! norm `weight`/`bias` → `gamma`/`beta`); conv layouts already agree.

use std::path::{Path, PathBuf};

use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
use thiserror::Error;

/// What a load applied and what did not line up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// Tensors copied into the module.
    pub applied: usize,
    /// Module parameters the file did not provide.
    pub missing: Vec<String>,
    /// File tensors (after renaming) that match no parameter.
    pub unused: Vec<String>,
}

/// A checkpoint that could not be loaded.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// The file is unreadable or not safetensors.
    #[error("cannot load {path}: {message}")]
    Read { path: PathBuf, message: String },
    /// A tensor exists on both sides with another shape or dtype.
    #[error("{path}: {count} tensor(s) do not fit the model:\n{details}")]
    Incompatible {
        path: PathBuf,
        count: usize,
        details: String,
    },
}

/// Loads a safetensors state dict into `module`, renaming keys with the `(regex, replacement)`
/// pairs first (e.g. `("^aggregator\\.", "")` to load the aggregator of a full VGGT file).
/// Missing and unused tensors are reported, not fatal; shape or dtype mismatches are errors
/// that list every offending tensor.
pub fn load_safetensors<M: ModuleSnapshot>(
    module: &mut M,
    path: &Path,
    renames: &[(&str, &str)],
) -> Result<LoadReport, CheckpointError> {
    if !path.is_file() {
        return Err(CheckpointError::Read {
            path: path.to_path_buf(),
            message: "no such file".into(),
        });
    }
    let mut store = SafetensorsStore::from_file(path)
        .with_from_adapter(PyTorchToBurnAdapter)
        .allow_partial(true)
        .validate(true);
    for (from, to) in renames {
        store = store.with_key_remapping(*from, *to);
    }
    let result = module
        .load_from(&mut store)
        .map_err(|e| CheckpointError::Read {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    if !result.errors.is_empty() {
        let details = result
            .errors
            .iter()
            .map(|e| format!("  {e:?}"))
            .collect::<Vec<_>>()
            .join("\n");
        return Err(CheckpointError::Incompatible {
            path: path.to_path_buf(),
            count: result.errors.len(),
            details,
        });
    }
    Ok(LoadReport {
        applied: result.applied.len(),
        missing: result.missing.into_iter().map(|(p, _)| p).collect(),
        unused: result.unused,
    })
}
