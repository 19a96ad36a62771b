//! Checkpoints: written atomically (a temporary folder renamed into place), listed, checked
//! and read back to resume; and the run folder's files a new run would mix with.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{ModuleOptimizer, OptimizerRecord};
use burn::store::{BurnpackStore, ModuleSnapshot};
use opt_model::opt_pose::OptPose;
use serde::{Deserialize, Serialize};

use crate::error::{TrainError, io_err};
use crate::loss_scale::LossScale;

/// The state a checkpoint restores besides the weights and optimizers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoopState {
    /// Optimizer steps done.
    pub step: usize,
    /// Data epoch.
    pub epoch: u64,
    /// Samples of the epoch's order consumed.
    pub position: usize,
    /// Consecutive non-finite steps.
    pub bad_steps: usize,
    /// Ranks that wrote the checkpoint (0: a checkpoint of before multi-process training).
    #[serde(default)]
    pub ranks: usize,
    /// Shards the global batch was split into ([`crate::step::ShardPlan`]; 0: unknown).
    #[serde(default)]
    pub shards: usize,
    /// The loss scale of a `run.precision = "f16"` run (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scale: Option<LossScale>,
}

/// The checksum manifest of a checkpoint folder, in `sha256sum`'s format (`sha256sum -c
/// SHA256SUMS` checks it by hand), written last.
pub const CHECKSUMS: &str = "SHA256SUMS";

/// The files of a checkpoint the manifest covers.
const CHECKPOINT_FILES: [&str; 5] = [
    "model.bpk",
    "optim_heads.bin",
    "optim_backbone.bin",
    "state.json",
    "config.toml",
];

/// The SHA-256 of a file, as lowercase hex.
fn sha256_of(path: &Path) -> Result<String, TrainError> {
    use sha2::Digest;
    use std::io::Read;
    let mut file = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let mut hasher = sha2::Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buffer).map_err(|e| io_err(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Writes `dir/SHA256SUMS` over the checkpoint's files.
fn write_checksums(dir: &Path) -> Result<(), TrainError> {
    let mut manifest = String::new();
    for name in CHECKPOINT_FILES {
        manifest.push_str(&format!("{}  {name}\n", sha256_of(&dir.join(name))?));
    }
    let p = dir.join(CHECKSUMS);
    std::fs::write(&p, manifest).map_err(|e| io_err(&p, e))
}

/// The checksums `dir/SHA256SUMS` records, by file name; `None` for a checkpoint written before
/// checkpoints carried them.
fn recorded_checksums(
    dir: &Path,
) -> Result<Option<std::collections::BTreeMap<String, String>>, TrainError> {
    let p = dir.join(CHECKSUMS);
    let text = match std::fs::read_to_string(&p) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err(&p, e)),
    };
    let mut sums = std::collections::BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let parsed = line
            .split_once("  ")
            .filter(|(hex, name)| {
                hex.len() == 64 && hex.bytes().all(|b| b.is_ascii_hexdigit()) && !name.is_empty()
            })
            .ok_or_else(|| {
                io_err(
                    &p,
                    format!(
                        "line {}: not '<sha256>  <file>': the manifest is damaged",
                        i + 1
                    ),
                )
            })?;
        sums.insert(parsed.1.to_string(), parsed.0.to_ascii_lowercase());
    }
    Ok(Some(sums))
}

/// Checks the files `names` of checkpoint folder `dir` against its SHA256SUMS: an error names
/// the first damaged or missing file. A checkpoint without a manifest (written by an earlier
/// version) passes unchecked.
pub fn verify_checkpoint_files(dir: &Path, names: &[&str]) -> Result<(), TrainError> {
    let Some(sums) = recorded_checksums(dir)? else {
        return Ok(());
    };
    for name in names {
        let file = dir.join(name);
        let Some(recorded) = sums.get(*name) else {
            return Err(io_err(
                &dir.join(CHECKSUMS),
                format!("records no checksum of {name}: the manifest is damaged"),
            ));
        };
        let actual = sha256_of(&file)?;
        if &actual != recorded {
            return Err(io_err(
                &file,
                format!(
                    "damaged: its SHA-256 is {actual}, but the checkpoint's {CHECKSUMS} records \
                     {recorded} (the file changed after it was written: a bad disk, a partial \
                     copy or an edit)"
                ),
            ));
        }
    }
    Ok(())
}

/// Writes a checkpoint atomically: everything goes to a temporary folder renamed into place;
/// its SHA256SUMS is written last. A failed write removes the temporary folder.
pub(crate) fn save_checkpoint(
    dir: &Path,
    model: &OptPose,
    heads: &ModuleOptimizer,
    backbone: &ModuleOptimizer,
    state: &LoopState,
    config_toml: &str,
    keep_last: usize,
) -> Result<PathBuf, TrainError> {
    let root = dir.join("checkpoints");
    std::fs::create_dir_all(&root).map_err(|e| io_err(&root, e))?;
    let final_dir = root.join(format!("step_{:08}", state.step));
    let tmp = root.join(format!(".step_{:08}.tmp", state.step));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    if let Err(e) = write_checkpoint_files(&tmp, model, heads, backbone, state, config_toml) {
        // A full disk must not stay full of a checkpoint that will never be complete.
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if final_dir.exists() {
        std::fs::remove_dir_all(&final_dir).map_err(|e| io_err(&final_dir, e))?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(|e| io_err(&final_dir, e))?;
    let mut all = list_checkpoints(dir);
    while all.len() > keep_last.max(1) {
        let old = all.remove(0);
        let _ = std::fs::remove_dir_all(&old);
    }
    Ok(final_dir)
}

/// The files of a checkpoint, into the temporary folder `tmp`; SHA256SUMS last.
fn write_checkpoint_files(
    tmp: &Path,
    model: &OptPose,
    heads: &ModuleOptimizer,
    backbone: &ModuleOptimizer,
    state: &LoopState,
    config_toml: &str,
) -> Result<(), TrainError> {
    // Burn's `RunningState` (BatchNorm statistics) keeps a forward's newest value pending until
    // the next forward or a `valid()`/`train()` folds it in, and a record reads the folded
    // value: fold it now, or the checkpoint would hold the statistics one update out of date.
    // (The fold is what the next forward would do anyway, so the run itself is unchanged.)
    drop(model.valid());
    let model_path = tmp.join("model.bpk");
    model
        .save_into(&mut BurnpackStore::from_file(&model_path).overwrite(true))
        .map_err(|e| io_err(&model_path, e))?;
    for (name, optim) in [("optim_heads.bin", heads), ("optim_backbone.bin", backbone)] {
        let p = tmp.join(name);
        optim
            .to_record()
            .save(&p)
            .map_err(|e| io_err(&p, format!("{e:?}")))?;
    }
    let p = tmp.join("state.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(state).expect("state serialises"),
    )
    .map_err(|e| io_err(&p, e))?;
    let p = tmp.join("config.toml");
    std::fs::write(&p, config_toml).map_err(|e| io_err(&p, e))?;
    write_checksums(tmp)
}

/// Complete checkpoints of a run, oldest first.
pub fn list_checkpoints(run_dir: &Path) -> Vec<PathBuf> {
    let root = run_dir.join("checkpoints");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .map(|r| {
            r.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("step_"))
                        && p.join("state.json").is_file()
                })
                .collect()
        })
        .unwrap_or_default();
    dirs.sort();
    dirs
}

/// The `model.bpk` of a checkpoint folder, of a run folder's last checkpoint, or `path` itself.
pub fn weights_file(path: &Path) -> PathBuf {
    if !path.is_dir() {
        return path.to_path_buf();
    }
    if path.join("model.bpk").is_file() {
        return path.join("model.bpk");
    }
    list_checkpoints(path)
        .pop()
        .unwrap_or_else(|| path.to_path_buf())
        .join("model.bpk")
}

/// Loads the weights of a checkpoint folder, a run folder (its last checkpoint) or a
/// `model.bpk` into `model`.
pub fn load_weights(model: &mut OptPose, path: &Path) -> Result<(), TrainError> {
    let file = weights_file(path);
    if !file.is_file() {
        return Err(io_err(
            &file,
            "no such checkpoint (expected a checkpoint folder with model.bpk, a run folder with \
             checkpoints/step_*, or a .bpk file)",
        ));
    }
    if let Some(dir) = file.parent()
        && let Some(name) = file.file_name().and_then(|n| n.to_str())
        && dir.join(CHECKSUMS).is_file()
    {
        verify_checkpoint_files(dir, &[name])?;
    }
    let (from, to) = opt_model::opt_pose::NEST_VGGT_KEYS;
    let mut store = BurnpackStore::from_file(&file).with_remap_pattern(from, to);
    let result = model.load_from(&mut store).map_err(|e| io_err(&file, e))?;
    if !result.errors.is_empty() {
        return Err(io_err(
            &file,
            format!(
                "{} tensors do not fit the model: {:?}",
                result.errors.len(),
                result.errors
            ),
        ));
    }
    Ok(())
}

/// The files of a run already in `run_dir` (checkpoints, metrics, TensorBoard events, plots;
/// not the configuration, which may be the one a new run starts from): what a new run there
/// would mix with, and what `--overwrite` removes.
pub fn run_files(run_dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(run_dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                matches!(n, "checkpoints" | "metrics.jsonl" | "plots")
                    || n.starts_with("events.out.tfevents.")
            })
        })
        .collect();
    found.sort();
    found
}

/// Every state tensor of an optimizer record belongs to a parameter of the model and has its
/// shape (AdamW's moments do): Burn would otherwise drop a mismatched state silently and train
/// on with fresh moments. The error names the tensor and the parameter.
fn check_optimizer_state(
    file: &Path,
    params: &std::collections::HashMap<u64, (String, Vec<usize>)>,
) -> Result<(), TrainError> {
    let reader = burn_pack::Reader::from_file(file).map_err(|e| io_err(file, format!("{e:?}")))?;
    let tensors = reader
        .into_tensors()
        .map_err(|e| io_err(file, format!("{e:?}")))?;
    for t in &tensors {
        let Some(id) = t.param_id else {
            return Err(io_err(
                file,
                format!("state tensor '{}' has no parameter id", t.name),
            ));
        };
        let Some((path, shape)) = params.get(&id) else {
            return Err(io_err(
                file,
                format!(
                    "state tensor '{}' belongs to parameter {id}, which the model does not \
                     have: an optimizer state of another model",
                    t.name
                ),
            ));
        };
        if t.shape.as_slice() != shape.as_slice() {
            return Err(io_err(
                file,
                format!(
                    "state tensor '{}' has shape {:?}, but its parameter {path} is {shape:?}",
                    t.name,
                    t.shape.as_slice()
                ),
            ));
        }
    }
    Ok(())
}

/// Drops the records a killed run logged after the checkpoint it resumes from (`step` past
/// `resumed_step`; the steps run again) and any torn or unreadable line, so the resumed run's
/// metrics read as the uninterrupted run's. Rewritten atomically; no file is no work.
pub(crate) fn trim_metrics(path: &Path, resumed_step: usize) -> Result<(), TrainError> {
    let Ok(bytes) = std::fs::read(path) else {
        return Ok(());
    };
    let text = String::from_utf8_lossy(&bytes);
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .is_ok_and(|v| v["step"].as_u64().is_none_or(|s| s <= resumed_step as u64))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    if kept.as_bytes() == bytes.as_slice() {
        return Ok(());
    }
    write_atomically(path, kept.as_bytes())
}

/// Writes `contents` to a temporary file beside `path` and renames it into place, so a kill
/// leaves either the old file or the new one.
pub(crate) fn write_atomically(path: &Path, contents: &[u8]) -> Result<(), TrainError> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    std::fs::write(&tmp, contents).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// Reads a checkpoint to resume from: its weights into `model`, both optimizer records and the
/// loop state (checked against the run's `epoch_len`, its samples per epoch). Fails naming the
/// file that does not read back.
pub(crate) fn read_checkpoint(
    model: &mut OptPose,
    ckpt: &Path,
    epoch_len: usize,
) -> Result<(OptimizerRecord, OptimizerRecord, LoopState), TrainError> {
    verify_checkpoint_files(ckpt, &CHECKPOINT_FILES)?;
    load_weights(model, ckpt)?;
    let shapes = crate::clipping::param_shapes(model);
    let load = |name: &str| -> Result<OptimizerRecord, TrainError> {
        let p = ckpt.join(name);
        check_optimizer_state(&p, &shapes)?;
        OptimizerRecord::load(&p).map_err(|e| io_err(&p, format!("{e:?}")))
    };
    let (heads, backbone) = (load("optim_heads.bin")?, load("optim_backbone.bin")?);
    let p = ckpt.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| io_err(&p, e))?;
    let state: LoopState = serde_json::from_str(&text).map_err(|e| io_err(&p, e))?;
    if state.position > epoch_len {
        return Err(io_err(
            &p,
            format!(
                "position {} is past the end of epoch {} ({epoch_len} samples): not a \
                 checkpoint of this run's data",
                state.position, state.epoch
            ),
        ));
    }
    Ok((heads, backbone, state))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_of_a_run_folder_are_its_last_checkpoint() {
        let run = tempfile::tempdir().unwrap();
        for step in ["step_00000002", "step_00000010"] {
            let dir = run.path().join("checkpoints").join(step);
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("state.json"), "{}").unwrap();
            std::fs::write(dir.join("model.bpk"), "").unwrap();
        }
        let last = run.path().join("checkpoints/step_00000010");
        assert_eq!(weights_file(run.path()), last.join("model.bpk"));
        assert_eq!(weights_file(&last), last.join("model.bpk"));
        let file = last.join("model.bpk");
        assert_eq!(weights_file(&file), file);
        // A folder that is neither: the error names the file it looked for.
        let empty = tempfile::tempdir().unwrap();
        assert_eq!(weights_file(empty.path()), empty.path().join("model.bpk"));
    }

    /// Writes every tensor under its path with the `vggt.` prefix dropped: the earlier layout.
    #[derive(Clone)]
    struct EarlierLayout;

    impl burn::store::ModuleAdapter for EarlierLayout {
        fn adapt(
            &self,
            tensor: burn::store::burn_pack::Tensor,
            _ctx: burn::store::ModuleContext<'_>,
        ) -> burn::store::burn_pack::Tensor {
            let Some(name) = tensor.name.strip_prefix("vggt.").map(str::to_string) else {
                return tensor;
            };
            let (dtype, shape) = (tensor.dtype, tensor.shape.clone());
            burn::store::bridge::map_data(tensor, name, dtype, shape, |d| d)
        }

        fn clone_box(&self) -> Box<dyn burn::store::ModuleAdapter> {
            Box::new(self.clone())
        }
    }

    /// A `model.bpk` of the earlier layout (VGGT's modules at the top, `aggregator.*`) loads
    /// into today's model, whose VGGT lives under `vggt`.
    #[test]
    fn weights_of_the_earlier_layout_load() {
        use burn::store::ModuleStore;
        use burn::tensor::Device;
        let device = Device::flex();
        let config = opt_model::opt_pose::OptPoseConfig::tiny();
        let saved = config.init(&device);
        opt_kernels::host::materialise(&saved);
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("model.bpk");
        saved
            .save_into(
                &mut BurnpackStore::from_file(&file)
                    .with_to_adapter(EarlierLayout)
                    .overwrite(true),
            )
            .unwrap();
        let names: Vec<String> = BurnpackStore::from_file(&file)
            .get_all_tensors()
            .unwrap()
            .keys()
            .cloned()
            .collect();
        assert!(names.iter().any(|n| n.starts_with("aggregator.")));
        assert!(!names.iter().any(|n| n.starts_with("vggt.")));
        let mut loaded = config.init(&device);
        load_weights(&mut loaded, &file).unwrap();
        let token = |m: &OptPose| {
            m.vggt
                .aggregator
                .camera_token
                .val()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        assert_eq!(token(&loaded), token(&saved));
    }
}
