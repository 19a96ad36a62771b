//! Setting up a run: the run folder (lock, overwrite, refusal of a used folder), the initial or
//! resumed model, and the values derived once from the configuration (precision check, shards,
//! clipping groups, schedules, the resume's log line).

use std::path::PathBuf;

use burn::optim::{ModuleOptimizer, OptimizerRecord};
use burn::tensor::Device;
use opt_model::opt_pose::{OptPose, OptPoseConfig};

use crate::checkpoint::{LoopState, list_checkpoints, load_weights, read_checkpoint, run_files};
use crate::clipping::ClipGroups;
use crate::collective::Collective;
use crate::config::TrainConfig;
use crate::error::{TrainError, io_err};
use crate::run_lock::RunLock;
use crate::schedule::WarmupCosine;

use super::Start;

/// Deletes the run files of `run_dir` (what `--overwrite` clears; the lock is held).
fn clear_run_folder(run_dir: &std::path::Path) -> Result<(), TrainError> {
    for f in run_files(run_dir) {
        let removed = if f.is_dir() {
            std::fs::remove_dir_all(&f)
        } else {
            std::fs::remove_file(&f)
        };
        removed.map_err(|e| io_err(&f, format!("cannot remove it to overwrite the run: {e}")))?;
    }
    Ok(())
}

/// Refuses a run folder that already holds a run (checkpoints, metrics, events, plots).
fn refuse_a_used_folder(run_dir: &std::path::Path) -> Result<(), TrainError> {
    match run_files(run_dir).first() {
        Some(found) => Err(io_err(
            run_dir,
            format!(
                "already holds a run ({} exists): resume it with --resume, start over with \
                 --overwrite, or choose another run.output_dir",
                found.display()
            ),
        )),
        None => Ok(()),
    }
}

/// The model a run starts from, on `device`: initial weights, `model.init`, `model.reinit`.
///
/// Initial weights depend on the seed only: drawn on the host (the same on every rank and every
/// backend), then placed on the device. Burn initialises a parameter lazily, at its first use,
/// so `place` draws every value still unset in the model's order, whatever a rank runs first.
/// Each step re-seeds, so a resumed run draws what the uninterrupted one would have.
pub(super) fn initial_model(
    config: &TrainConfig,
    mcfg: &OptPoseConfig,
    device: &Device,
) -> Result<OptPose, TrainError> {
    let host = opt_kernels::host::device_for(device);
    opt_kernels::host::seed(device, config.run.seed);
    let mut model = mcfg.init(&host);
    if let Some(init) = &config.model.init {
        if init.is_dir() || init.extension().and_then(|e| e.to_str()) == Some("bpk") {
            load_weights(&mut model, init)?;
        } else {
            model
                .load_reference(init, opt_model::checkpoint::LoadMode::Lenient)
                .map_err(|e| TrainError::Setup(e.to_string()))?;
        }
    }
    if !config.model.reinit.is_empty() {
        let names: Vec<&str> = config.model.reinit.iter().map(String::as_str).collect();
        model = model
            .reinit(&names, mcfg.init(&host))
            .map_err(TrainError::Setup)?;
    }
    Ok(opt_kernels::host::place(model, device))
}

/// A checkpoint read back: both optimizer records, the loop state and its folder.
type Resumed = (OptimizerRecord, OptimizerRecord, LoopState, PathBuf);

/// Reads the newest checkpoint of `run_dir` that reads back whole into `model`; an unreadable one
/// (a damaged disk, a tampered file) falls back to the one before, and its error is returned
/// beside it for the log. An error when there are checkpoints and none reads.
pub(super) fn newest_readable_checkpoint(
    model: &mut OptPose,
    run_dir: &std::path::Path,
    epoch_len: usize,
) -> Result<(Option<Resumed>, Vec<String>), TrainError> {
    let mut unreadable = Vec::new();
    for ckpt in list_checkpoints(run_dir).into_iter().rev() {
        match read_checkpoint(model, &ckpt, epoch_len) {
            Ok((h, b, s)) => return Ok((Some((h, b, s, ckpt)), unreadable)),
            Err(e) => unreadable.push(e.to_string()),
        }
    }
    if unreadable.is_empty() {
        return Ok((None, unreadable));
    }
    Err(TrainError::Setup(format!(
        "no checkpoint of {} can be resumed: {}",
        run_dir.display(),
        unreadable.join("; ")
    )))
}

/// Both AdamW optimizers and the loop state: fresh, or those of the `resumed` checkpoint (with
/// its folder). A float16 run keeps its loss scale across a resume and starts one after a
/// float32 run.
pub(super) fn optimizers_and_state(
    config: &TrainConfig,
    resumed: Option<Resumed>,
    world: usize,
) -> (ModuleOptimizer, ModuleOptimizer, LoopState, Option<PathBuf>) {
    let adamw = |decay: f64| crate::adamw::adamw(decay as f32);
    let mut heads = adamw(config.optim.heads_weight_decay);
    let mut backbone = adamw(config.optim.backbone_weight_decay);
    let mut state = LoopState {
        ranks: world,
        ..LoopState::default()
    };
    let mut resumed_from = None;
    if let Some((heads_record, backbone_record, loop_state, ckpt)) = resumed {
        heads = heads.load_record(heads_record);
        backbone = backbone.load_record(backbone_record);
        state = loop_state;
        resumed_from = Some(ckpt);
    }
    state.loss_scale = match config.run.precision.scales_the_loss() {
        true => Some(state.loss_scale.unwrap_or_default()),
        false => None,
    };
    (heads, backbone, state, resumed_from)
}

/// The shards of a step: the configuration's, else the resumed run's where this world size can
/// compute them (so a resume on another number of ranks computes the same steps), else one per
/// rank; an error unless they are a multiple of the ranks and at most the batch.
pub(super) fn shard_count(
    config: &TrainConfig,
    state: &LoopState,
    world: usize,
) -> Result<usize, TrainError> {
    let batch = config.run.batch_size;
    let shards = match config.run.shards {
        Some(s) => s,
        None if state.shards > 0 && state.shards.is_multiple_of(world) && state.shards <= batch => {
            state.shards
        }
        None => world,
    };
    if !shards.is_multiple_of(world) || shards > batch {
        return Err(TrainError::Setup(format!(
            "run.shards = {shards} with {world} ranks and run.batch_size = {batch}: the shards \
             must be a multiple of the ranks and at most the batch (one sample each)"
        )));
    }
    Ok(shards)
}

/// Rank 0 takes the run folder's lock and prepares the folder as `start` says; every rank
/// waits until it has.
pub(super) fn prepare_run_folder(
    run_dir: &std::path::Path,
    start: Start,
    collective: &dyn Collective,
) -> Result<Option<RunLock>, TrainError> {
    let lock = match collective.rank() {
        0 => {
            let lock = RunLock::acquire(run_dir)?;
            match start {
                Start::New => refuse_a_used_folder(run_dir)?,
                Start::Overwrite => clear_run_folder(run_dir)?,
                Start::Resume => {}
            }
            Some(lock)
        }
        _ => None,
    };
    collective.all_gather_bytes("barrier before the run folder is written", &[])?;
    Ok(lock)
}

/// A checkpoint whose step is past the run's last is not this run's (or the run was shortened).
pub(super) fn refuse_a_step_past_the_run(
    ckpt: &std::path::Path,
    step: usize,
    steps: usize,
) -> Result<(), TrainError> {
    if step <= steps {
        return Ok(());
    }
    Err(io_err(
        &ckpt.join("state.json"),
        format!(
            "step {step} is past this run's last step {steps} (run.steps / run.epochs): not a \
             checkpoint of this run, or raise run.steps to continue it"
        ),
    ))
}

/// A mixed-precision run on a device that computes its type (`opt_kernels::autocast::check`).
pub(super) fn check_precision(config: &TrainConfig, device: &Device) -> Result<(), TrainError> {
    let precision = config.run.precision;
    match precision.compute_dtype() {
        Some(dtype) => opt_kernels::autocast::check(device, dtype).map_err(|e| {
            TrainError::Setup(format!("run.precision = \"{}\": {e}", precision.name()))
        }),
        None => Ok(()),
    }
}

/// The gradient-clipping groups: `optim.clip`'s modules, each with its own norm, and the rest
/// under `optim.clip_norm`.
pub(super) fn clip_groups(config: &TrainConfig, model: &OptPose) -> Result<ClipGroups, TrainError> {
    let modules: Vec<(String, f64)> = config
        .optim
        .clip
        .iter()
        .map(|c| (c.pattern.clone(), c.max_norm))
        .collect();
    ClipGroups::new(model, &modules, config.optim.clip_norm).map_err(TrainError::Setup)
}

/// The heads' and the backbone's learning-rate schedules over `steps`: warm-up from 1 % of the
/// peak, cosine down to 1 %.
pub(super) fn schedules(
    config: &TrainConfig,
    steps: usize,
) -> Result<(WarmupCosine, WarmupCosine), TrainError> {
    let sched = |peak: f64| {
        WarmupCosine::new(peak / 100.0, peak, peak / 100.0, config.optim.warmup, steps)
            .map_err(|e| TrainError::Setup(e.to_string()))
    };
    Ok((
        sched(config.optim.heads_lr)?,
        sched(config.optim.backbone_lr)?,
    ))
}

/// The log line of a resume: the checkpoint, the unreadable newer ones, and the ranks and shards
/// before and `now` when they changed.
pub(super) fn resumed_line(
    config: &TrainConfig,
    ckpt: &std::path::Path,
    unreadable: &[String],
    before: (usize, usize),
    now: (usize, usize),
) -> serde_json::Value {
    let mut line = serde_json::json!({
        "resumed_from": ckpt.display().to_string(),
        "unreadable_checkpoints": unreadable,
    });
    if before.0 > 0 && before != now {
        // Another number of ranks: the global batch stays run.batch_size.
        line["resumed_ranks"] = serde_json::json!({
            "checkpoint": before.0, "now": now.0,
            "shards_before": before.1, "shards_now": now.1,
            "batch_size": config.run.batch_size,
        });
    }
    line
}
