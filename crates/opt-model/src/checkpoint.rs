//! Importing weights saved by the reference PyTorch code — `.safetensors` files and PyTorch
//! `.pt`/`.pth` state dicts with the reference key names — into Burn modules.
//!
//! PyTorch layouts are adapted on the way in (`PyTorchToBurnAdapter`: linear weights transposed,
//! norm `weight`/`bias` → `gamma`/`beta`); conv and conv-transpose layouts already agree. Keys
//! Rust cannot spell are renamed first (e.g. [`crate::vggt::REFERENCE_RENAMES`]).

use std::path::{Path, PathBuf};

use burn::store::{
    ApplyResult, ModuleAdapter, ModuleContext, ModuleSnapshot, PyTorchToBurnAdapter, PytorchStore,
    SafetensorsStore,
};
use burn::tensor::{DType, Shape, TensorData};
use thiserror::Error;

/// How strictly a checkpoint must match the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoadMode {
    /// Every parameter must be provided and every (non-ignored) file tensor used.
    Strict,
    /// Load what matches; report the rest.
    Lenient,
}

/// What an import applied and what did not line up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// Tensors copied into the module.
    pub applied: usize,
    /// Module parameters the file did not provide (they keep their initial values).
    pub missing: Vec<String>,
    /// File tensors (after renaming) that match no parameter.
    pub unexpected: Vec<String>,
    /// File tensors skipped on purpose (e.g. VGGT's track head).
    pub ignored: Vec<String>,
}

/// A checkpoint that could not be imported.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// The file is missing, unreadable, or of an unknown format.
    #[error("cannot load {path}: {message}")]
    Read { path: PathBuf, message: String },
    /// The file (or the temporary file it is written through) cannot be written.
    #[error("cannot write {path}: {message}")]
    Write { path: PathBuf, message: String },
    /// A tensor exists on both sides with another shape or dtype.
    #[error("{path}: {count} tensor(s) do not fit the model:\n{details}")]
    Incompatible {
        path: PathBuf,
        count: usize,
        details: String,
    },
    /// Strict mode: keys that do not line up, every one listed.
    #[error("{path} does not match the model (strict load): {} missing, {} unexpected\nmissing:\n{}\nunexpected:\n{}",
        missing.len(), unexpected.len(), list(missing), list(unexpected))]
    Mismatch {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
    },
}

fn list(keys: &[String]) -> String {
    if keys.is_empty() {
        "  (none)".into()
    } else {
        keys.iter()
            .map(|k| format!("  {k}"))
            .collect::<Vec<_>>()
            .join("\n")
    }
}

fn read_err(path: &Path, message: impl ToString) -> CheckpointError {
    CheckpointError::Read {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// Suffix of BatchNorm's step counter, a PyTorch buffer unused in evaluation and absent from
/// Burn's BatchNorm; skipped on import (reported as ignored).
pub const BATCH_NORM_COUNTER: &str = "num_batches_tracked";

/// Turns 0-d tensors (PyTorch scalars such as `obj_encoder.z_obj_mix_logit`) into `[1]`, the
/// shape Burn parameters take.
#[derive(Debug, Clone, Default)]
pub struct ScalarAsVectorAdapter;

impl ModuleAdapter for ScalarAsVectorAdapter {
    fn adapt(
        &self,
        tensor: burn::store::burn_pack::Tensor,
        _ctx: ModuleContext<'_>,
    ) -> burn::store::burn_pack::Tensor {
        if !tensor.shape.is_empty() || tensor.dtype != DType::F32 {
            return tensor;
        }
        let name = tensor.name.clone();
        burn::store::bridge::map_data(tensor, name, DType::F32, Shape::new([1]), |data| {
            let v = data.try_to_vec::<f32>().unwrap_or_default();
            TensorData::new(v, [1])
        })
    }

    fn clone_box(&self) -> Box<dyn ModuleAdapter> {
        Box::new(self.clone())
    }
}

/// Parameters the reference stores 0-d and this crate as `[1]`.
pub const SCALAR_PARAMETERS: &[&str] = &["obj_encoder.z_obj_mix_logit"];

/// On export: writes the [`SCALAR_PARAMETERS`] 0-d again, as PyTorch's `load_state_dict`
/// expects them.
#[derive(Debug, Clone, Default)]
pub struct VectorAsScalarAdapter;

impl ModuleAdapter for VectorAsScalarAdapter {
    fn adapt(
        &self,
        tensor: burn::store::burn_pack::Tensor,
        _ctx: ModuleContext<'_>,
    ) -> burn::store::burn_pack::Tensor {
        let scalar = SCALAR_PARAMETERS.iter().any(|p| tensor.name.ends_with(p));
        if !scalar || tensor.shape.as_slice() != [1] || tensor.dtype != DType::F32 {
            return tensor;
        }
        let name = tensor.name.clone();
        burn::store::bridge::map_data(tensor, name, DType::F32, Shape::new([0usize; 0]), |data| {
            let v = data.try_to_vec::<f32>().unwrap_or_default();
            TensorData::new(v, Shape::new([0usize; 0]))
        })
    }

    fn clone_box(&self) -> Box<dyn ModuleAdapter> {
        Box::new(self.clone())
    }
}

/// Writes `module` as a `.safetensors` state dict under the reference key names and PyTorch
/// layouts: linear weights `[out, in]`, the reference's 0-d parameters 0-d, our paths turned
/// into reference keys by `renames` (`(regex, replacement)`, applied in order). Written to a
/// temporary file, then renamed into place.
pub fn export_reference<M: ModuleSnapshot>(
    module: &M,
    path: &Path,
    renames: &[(String, String)],
) -> Result<(), CheckpointError> {
    use burn::store::{BurnToPyTorchAdapter, SafetensorsStore};
    let tmp = path.with_extension("safetensors.tmp");
    let mut store = SafetensorsStore::from_file(&tmp)
        .with_to_adapter(BurnToPyTorchAdapter.chain(VectorAsScalarAdapter))
        .skip_enum_variants(true)
        .overwrite(true);
    for (from, to) in renames {
        store = store.with_key_remapping(from.as_str(), to.as_str());
    }
    let written = module
        .save_into(&mut store)
        .map_err(|e| CheckpointError::Write {
            path: path.to_path_buf(),
            message: format!("{e} (writing it through {})", tmp.display()),
        });
    let moved = written.and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|e| CheckpointError::Write {
            path: path.to_path_buf(),
            message: format!("cannot move {} into place: {e}", tmp.display()),
        })
    });
    if moved.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    moved
}

/// Every tensor [`export_reference`] writes for `module` with `renames`: reference name and
/// PyTorch shape, sorted by name.
pub fn reference_shapes<M: ModuleSnapshot>(
    module: &M,
    renames: &[(String, String)],
) -> Vec<(String, Vec<usize>)> {
    use burn::store::BurnToPyTorchAdapter;
    let renames: Vec<(regex::Regex, &str)> = renames
        .iter()
        .map(|(from, to)| {
            (
                regex::Regex::new(from).expect("a valid pattern"),
                to.as_str(),
            )
        })
        .collect();
    let mut out: Vec<(String, Vec<usize>)> = module
        .collect(
            None,
            Some(Box::new(BurnToPyTorchAdapter.chain(VectorAsScalarAdapter))),
            true,
        )
        .into_iter()
        .map(|t| {
            let name = renames.iter().fold(t.name.clone(), |k, (re, to)| {
                re.replace_all(&k, *to).into_owned()
            });
            (name, t.shape.to_vec())
        })
        .collect();
    out.sort();
    out
}

/// Imports a reference checkpoint into `module`.
///
/// `renames` are `(regex, replacement)` pairs applied to the file's keys in order;
/// file keys starting with one of `ignored_prefixes` are skipped and reported as ignored.
/// The format follows the extension: `.safetensors`, or `.pt`/`.pth`/`.bin` (a PyTorch state
/// dict, possibly under a top-level `"state_dict"` or `"model"` key).
pub fn import_checkpoint<M: ModuleSnapshot>(
    module: &mut M,
    path: &Path,
    renames: &[(&str, &str)],
    ignored_prefixes: &[&str],
    mode: LoadMode,
) -> Result<LoadReport, CheckpointError> {
    if !path.is_file() {
        return Err(read_err(path, "no such file"));
    }
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let result: ApplyResult = match extension.as_str() {
        "safetensors" => {
            let mut store = SafetensorsStore::from_file(path)
                .with_from_adapter(PyTorchToBurnAdapter.chain(ScalarAsVectorAdapter))
                .allow_partial(true)
                .validate(true);
            for (from, to) in renames {
                store = store.with_key_remapping(*from, *to);
            }
            module
                .load_from(&mut store)
                .map_err(|e| read_err(path, e))?
        }
        "pt" | "pth" | "bin" => {
            let open = |top: Option<&str>| {
                let mut store = PytorchStore::from_file(path)
                    .allow_partial(true)
                    .validate(true)
                    .map_indices_contiguous(false);
                if let Some(top) = top {
                    store = store.with_top_level_key(top);
                }
                for (from, to) in renames {
                    store = store.with_key_remapping(*from, *to);
                }
                store
            };
            // Plain state dicts, or the common wrappers of training checkpoints.
            let mut last_error = String::new();
            let mut applied = None;
            for top in [None, Some("state_dict"), Some("model")] {
                match module.load_from(&mut open(top)) {
                    Ok(r) if !r.applied.is_empty() || top == Some("model") => {
                        applied = Some(r);
                        break;
                    }
                    Ok(_) => {}
                    Err(e) => last_error = e.to_string(),
                }
            }
            applied.ok_or_else(|| read_err(path, format!("no state dict found ({last_error})")))?
        }
        other => {
            return Err(read_err(
                path,
                format!(
                    "unknown checkpoint format '.{other}' (expected .safetensors, .pt, .pth or .bin)"
                ),
            ));
        }
    };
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
    let (ignored, unexpected): (Vec<String>, Vec<String>) =
        result.unused.into_iter().partition(|k| {
            k.ends_with(BATCH_NORM_COUNTER) || ignored_prefixes.iter().any(|p| k.starts_with(p))
        });
    let missing: Vec<String> = result.missing.into_iter().map(|(p, _)| p).collect();
    if mode == LoadMode::Strict && (!missing.is_empty() || !unexpected.is_empty()) {
        return Err(CheckpointError::Mismatch {
            path: path.to_path_buf(),
            missing,
            unexpected,
        });
    }
    Ok(LoadReport {
        applied: result.applied.len(),
        missing,
        unexpected,
        ignored,
    })
}
