//! The training loop as one [`Trainer`]: it owns the model, both optimizers and their
//! schedules, the data, the run log and the checkpoints, and runs [`Trainer::step`] (data →
//! OPT-Pose → the paper's objective → the collectives → clipping by module group → AdamW per
//! parameter group, with a NaN guard), [`Trainer::validate`] (pose, depth and camera accuracy
//! on the held-out samples) and [`Trainer::checkpoint`] (atomic, resumable).
//!
//! One process or several (MPI ranks): the step's [`Collective`] is the only difference; rank 0
//! alone writes the run folder (metrics.jsonl, TensorBoard events, plots, checkpoints) and
//! validates; every rank resumes from its checkpoints.

use std::path::PathBuf;
use std::time::Instant;

use burn::module::{Module, ParamId};
use burn::optim::ModuleOptimizer;
use burn::tensor::Device;
use opt_data::pipeline::MultiViewItem;
use opt_kernels::profile::span;
use opt_model::opt_pose::OptPose;

use crate::checkpoint::{LoopState, list_checkpoints, save_checkpoint};
use crate::clipping::ClipGroups;
use crate::collective::{Collective, SingleProcess};
use crate::config::{Stage, TrainConfig};
use crate::data::{BatchLoader, RunData, batch_views};
use crate::error::{TrainError, io_err};
use crate::plan::RunPlan;
use crate::run_lock::RunLock;
use crate::run_log::RunLog;
use crate::schedule::WarmupCosine;
use crate::step::{ShardPlan, StepContext, StepGradients, parameter_hash, step_gradients};
use crate::validation::evaluate;

mod setup;
use setup::{
    check_precision, clip_groups, initial_model, newest_readable_checkpoint, optimizers_and_state,
    prepare_run_folder, refuse_a_step_past_the_run, resumed_line, schedules, shard_count,
};

/// Parameter ids of the head group (paths matching a head pattern) and of the rest.
pub fn optimizer_groups(
    model: &OptPose,
    patterns: &[String],
) -> Result<(Vec<ParamId>, Vec<ParamId>), TrainError> {
    let regexes: Vec<burn::module::ParamGroup> = patterns
        .iter()
        .map(|p| {
            burn::module::ParamGroup::from_regex(p)
                .map_err(|e| TrainError::Setup(format!("optim.head_patterns: {e:?}")))
        })
        .collect::<Result<_, _>>()?;
    let (mut heads, mut rest) = (Vec::new(), Vec::new());
    for (id, path) in crate::clipping::param_paths(model) {
        if regexes.iter().any(|g| g.matches(&id, Some(&path))) {
            heads.push(id);
        } else {
            rest.push(id);
        }
    }
    Ok((heads, rest))
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps done in total (including before a resume).
    pub steps: usize,
    /// Validation at the start of a new run (a resumed run does not validate again).
    pub first_eval: Option<Vec<(String, f64)>>,
    /// The step a resumed run continued from.
    pub resumed_at: Option<usize>,
    /// Validation at the end.
    pub last_eval: Option<Vec<(String, f64)>>,
    /// Loss (objective) of every step run here.
    pub losses: Vec<f32>,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
}

/// A training run: model, optimizers, schedules, data, log and checkpoints.
pub struct Trainer<'a> {
    device: Device,
    collective: &'a dyn Collective,
    data: RunData,
    model: OptPose,
    heads: ModuleOptimizer,
    backbone: ModuleOptimizer,
    heads_lr: WarmupCosine,
    backbone_lr: WarmupCosine,
    head_ids: Vec<ParamId>,
    backbone_ids: Vec<ParamId>,
    clip_groups: ClipGroups,
    /// The configuration and what is derived from it.
    run: RunPlan<'a>,
    plan: ShardPlan,
    loader: BatchLoader,
    state: LoopState,
    steps: usize,
    /// Rank 0's; `None` on the other ranks.
    log: Option<RunLog<'a>>,
    started: Instant,
    start_step: usize,
    losses: Vec<f32>,
    checkpoint: Option<PathBuf>,
    /// Rank 0's hold on the run folder.
    _lock: Option<RunLock>,
    /// The run continues a checkpoint.
    resumed: bool,
}

/// What a run does with its folder (`run.output_dir`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// A new run: refused if the folder already holds one.
    New,
    /// Continue from the folder's newest checkpoint that reads back whole.
    Resume,
    /// A new run in a folder that may hold one: its run files are deleted first.
    Overwrite,
}

/// Trains per `config` on `device` (an autodiff device), in this process alone, starting as
/// `start` says. `on_log` receives every log line (JSON).
pub fn train(
    config: &TrainConfig,
    device: &Device,
    start: Start,
    data: RunData,
    on_log: &mut dyn FnMut(&serde_json::Value),
) -> Result<TrainSummary, TrainError> {
    Trainer::new(config, device, start, data, &SingleProcess, on_log)?.run()
}

impl<'a> Trainer<'a> {
    /// Builds the model (initial weights, `model.init`, `model.reinit`, frozen modules), the
    /// optimizers and the data order; with [`Start::Resume`], from the run folder's newest
    /// checkpoint that reads back whole. Rank 0 takes the run folder's lock (held until the
    /// trainer is dropped) and prepares the folder; `on_log` is called on rank 0 only.
    pub fn new(
        config: &'a TrainConfig,
        device: &Device,
        start: Start,
        data: RunData,
        collective: &'a dyn Collective,
        on_log: &'a mut dyn FnMut(&serde_json::Value),
    ) -> Result<Self, TrainError> {
        let (rank, world) = (collective.rank(), collective.world_size());
        check_precision(config, device)?;
        collective.set_timeout(config.run.collective_timeout_s);
        let run_dir = config.run.output_dir.clone();
        let resume = start == Start::Resume;
        let lock = prepare_run_folder(&run_dir, start, collective)?;
        let run = RunPlan::new(config)?;
        let mut model = initial_model(config, &run.model, device)?;
        // The step's memory, before the first step allocates it (callers of `run_data` check
        // before the data too, as the CLI does: `memory::check_run`).
        crate::memory::check(
            config,
            &run.model,
            model.num_params(),
            crate::memory::Moment::AfterTheData,
        )?;
        // Resumed weights keep the parameter ids they were saved with (burn-store restores
        // them), and the optimizer state is keyed by those ids: load before the groups are
        // formed.
        let (resumed, unreadable) = if resume {
            newest_readable_checkpoint(&mut model, &run_dir, data.train_samples())?
        } else {
            (None, Vec::new())
        };
        let names: Vec<&str> = config.model.freeze.iter().map(String::as_str).collect();
        model = model.freeze(&names).map_err(TrainError::Setup)?;
        let (head_ids, backbone_ids) = optimizer_groups(&model, &config.optim.head_patterns)?;
        let clip_groups = clip_groups(config, &model)?;
        let (heads, backbone, mut state, resumed_from) =
            optimizers_and_state(config, resumed, world);
        let shards = shard_count(config, &state, world)?;
        let resumed_shape = (state.ranks, state.shards);
        state.ranks = world;
        state.shards = shards;
        let plan = ShardPlan::new(config.run.batch_size, shards, rank, world);
        let steps = config.total_steps(data.train_samples());
        if let Some(ckpt) = &resumed_from {
            refuse_a_step_past_the_run(ckpt, state.step, steps)?;
        }
        let (heads_lr, backbone_lr) = schedules(config, steps)?;
        let log = match rank {
            0 => Some(RunLog::open(config, resume.then_some(state.step), on_log)?),
            _ => None,
        };
        let loader = BatchLoader::new(&data, config, &state, plan.items());
        let mut trainer = Self {
            device: device.clone(),
            collective,
            data,
            model,
            heads,
            backbone,
            heads_lr,
            backbone_lr,
            head_ids,
            backbone_ids,
            clip_groups,
            run,
            plan,
            loader,
            state,
            steps,
            log,
            started: Instant::now(),
            start_step: state.step,
            losses: Vec::new(),
            checkpoint: None,
            _lock: lock,
            resumed: resume,
        };
        if let Some(ckpt) = resumed_from {
            let line = resumed_line(config, &ckpt, &unreadable, resumed_shape, (world, shards));
            trainer.write_log(line)?;
        }
        Ok(trainer)
    }

    /// The model as trained so far.
    pub fn model(&self) -> &OptPose {
        &self.model
    }

    /// Where the run is.
    pub fn state(&self) -> &LoopState {
        &self.state
    }

    /// Steps the run makes in total.
    pub fn total_steps(&self) -> usize {
        self.steps
    }

    fn write_log(&mut self, line: serde_json::Value) -> Result<(), TrainError> {
        match &mut self.log {
            Some(log) => log.write(line),
            None => Ok(()),
        }
    }

    /// One step: the next global batch, this rank's shards forward and backward, the
    /// gradients summed over every rank, clipped, and both optimizers' steps. A non-finite
    /// objective or gradient skips the step (every rank alike); too many in a row stop the run.
    pub fn step(&mut self) -> Result<(), TrainError> {
        let step_started = Instant::now();
        let in_collectives = self.collective.seconds_in_collectives();
        let local = span("data loading", &self.device.clone(), || {
            self.next_local_batch()
        })?;
        let views = local.first().map_or(0, |item| item.views.len());
        let seed =
            self.run.config.run.seed ^ (self.state.step as u64).wrapping_mul(0x2545_F491_4F6C_DD1D);
        let ctx = StepContext {
            run: &self.run,
            shards: &self.plan,
            device: &self.device,
            groups: (&self.head_ids, &self.backbone_ids),
            collective: self.collective,
            loss_scale: self.state.loss_scale.map(|s| s.factor()),
        };
        let step = step_gradients(&self.model, local, seed, &ctx)?;
        let (lr_h, lr_b) = (
            self.heads_lr.lr(self.state.step),
            self.backbone_lr.lr(self.state.step),
        );
        let Some(StepGradients {
            heads: mut head_grads,
            backbone: mut backbone_grads,
            objective: value,
            scalars,
        }) = step
        else {
            return self.skip("non-finite loss");
        };
        self.state.bad_steps = 0;
        let norms = span("clipping", &self.device, || {
            self.clip_groups
                .clip(&self.model, &mut [&mut head_grads, &mut backbone_grads])
        });
        if !norms.iter().all(|n| n.is_finite()) {
            if let Some(scale) = &mut self.state.loss_scale
                && scale.back_off()
            {
                return self.skip_overflow(value);
            }
            return self.skip("non-finite gradient");
        }
        if let Some(scale) = &mut self.state.loss_scale {
            scale.after_finite_step();
        }
        self.model = span("optimizer (AdamW)", &self.device.clone(), || {
            let model = self.heads.step(lr_h, self.model.clone(), head_grads);
            self.backbone.step(lr_b, model, backbone_grads)
        });
        self.state.step += 1;
        self.losses.push(value);
        let world = self.collective.world_size();
        if world > 1
            && self.run.config.run.check_replicas_every > 0
            && (self
                .state
                .step
                .is_multiple_of(self.run.config.run.check_replicas_every)
                || self.state.step == self.steps)
        {
            self.check_replicas()?;
        }
        if self
            .state
            .step
            .is_multiple_of(self.run.config.run.log_every.max(1))
            || self.state.step == self.steps
        {
            let spent = self.collective.seconds_in_collectives() - in_collectives;
            // This step's share of rank 0's time spent in collectives (waiting included).
            let collective_fraction =
                (world > 1).then(|| spent / step_started.elapsed().as_secs_f64().max(1e-9));
            let line = self.step_line(views, (lr_h, lr_b), &norms, scalars, collective_fraction);
            self.write_log(line)?;
        }
        Ok(())
    }

    /// This rank's items of the next global batch, cut to the step's view count (the groups
    /// hold the most a batch can have). A bad sample is logged and replaced.
    fn next_local_batch(&mut self) -> Result<Vec<MultiViewItem>, TrainError> {
        let state_step = self.state.step;
        let log = &mut self.log;
        let mut local =
            self.loader
                .next_batch(
                    self.run.config.run.batch_size,
                    &mut self.state,
                    &mut |e| match log {
                        Some(log) => {
                            log.write(serde_json::json!({"step": state_step, "bad_sample": e}))
                        }
                        None => Ok(()),
                    },
                )?;
        let draw = batch_views(self.run.config, state_step);
        for item in &mut local {
            item.keep_views(draw);
        }
        Ok(local)
    }

    /// The log line of a step just made: its view count, learning rates `(heads, backbone)`,
    /// gradient norms (total and per clip group), the objective's scalars, the time estimate
    /// and, with several ranks, the share of the step spent in collectives.
    fn step_line(
        &self,
        views: usize,
        (lr_h, lr_b): (f64, f64),
        norms: &[f64],
        scalars: Vec<(String, f32)>,
        collective_fraction: Option<f64>,
    ) -> serde_json::Value {
        let mut line = serde_json::Map::new();
        line.insert("step".into(), serde_json::json!(self.state.step));
        line.insert("views".into(), serde_json::json!(views));
        line.insert("lr_heads".into(), serde_json::json!(lr_h));
        line.insert("lr_backbone".into(), serde_json::json!(lr_b));
        let total: f64 = norms.iter().map(|n| n * n).sum();
        line.insert("grad_norm".into(), serde_json::json!(total.sqrt()));
        for (name, n) in self.clip_groups.names().iter().zip(norms) {
            let name: String = name
                .chars()
                .filter(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            line.insert(format!("grad_norm_{name}"), serde_json::json!(n));
        }
        for (k, v) in scalars {
            line.insert(k, serde_json::json!(v));
        }
        if let Some(scale) = self.state.loss_scale {
            line.insert("loss_scale".into(), serde_json::json!(scale.factor()));
        }
        let done = (self.state.step - self.start_step) as f64;
        let eta =
            self.started.elapsed().as_secs_f64() / done * (self.steps - self.state.step) as f64;
        line.insert("eta_s".into(), serde_json::json!(eta));
        if let Some(fraction) = collective_fraction {
            line.insert("collective_fraction".into(), serde_json::json!(fraction));
        }
        serde_json::Value::Object(line)
    }

    /// A float16 step whose scaled gradients overflowed: skipped with the scale halved (as
    /// PyTorch's `GradScaler` does), not counted as a non-finite step. Its line keeps the
    /// step's (finite) objective and the new scale.
    fn skip_overflow(&mut self, objective: f32) -> Result<(), TrainError> {
        let scale = self.state.loss_scale.map_or(1.0, |s| s.factor());
        let line = serde_json::json!({
            "step": self.state.step,
            "skipped": "float16 gradient overflow",
            "objective": objective,
            "loss_scale": scale,
        });
        self.write_log(line)?;
        self.state.step += 1;
        Ok(())
    }

    fn skip(&mut self, reason: &str) -> Result<(), TrainError> {
        self.state.bad_steps += 1;
        let line = serde_json::json!({
            "step": self.state.step,
            "skipped": reason,
            "consecutive": self.state.bad_steps,
        });
        self.write_log(line)?;
        if self.state.bad_steps >= self.run.config.run.max_bad_steps {
            return Err(TrainError::Diverged(self.state.bad_steps, self.state.step));
        }
        self.state.step += 1;
        Ok(())
    }

    /// Every rank's parameter hash against rank 0's; an error names the first that differs.
    fn check_replicas(&self) -> Result<(), TrainError> {
        let ours = parameter_hash(&self.model);
        let all = self
            .collective
            .all_gather_bytes("all-gather of the parameter hashes", &ours.to_le_bytes())?;
        let hash = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or([0; 8]));
        let first = hash(&all[0]);
        if let Some((rank, theirs)) = all
            .iter()
            .map(|b| hash(b))
            .enumerate()
            .find(|&(_, h)| h != first)
        {
            return Err(TrainError::ReplicasDiverged {
                rank,
                step: self.state.step,
                theirs,
                ours: first,
            });
        }
        Ok(())
    }

    /// Validation on the held-out samples (rank 0; `None` elsewhere or without validation
    /// data), logged.
    pub fn validate(&mut self) -> Result<Option<Vec<(String, f64)>>, TrainError> {
        if self.log.is_none() {
            return Ok(None);
        }
        let Some(val) = &self.data.val else {
            return Ok(None);
        };
        let (acc, geometry, skipped) = evaluate(
            &self.model.clone().valid(),
            val,
            self.run.config.run.batch_size,
            self.run.point_source(),
            self.run.config.run.stage == Stage::Geometry,
            &self.device,
        )?;
        let mut summary = if acc.is_empty() {
            Vec::new()
        } else {
            acc.summary()
        };
        summary.extend(geometry.summary());
        let fields: serde_json::Map<String, serde_json::Value> = summary
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::json!(v)))
            .collect();
        let mut line =
            serde_json::json!({"step": self.state.step, "eval": fields, "objects": acc.len()});
        if !acc.is_empty() {
            line["per_class"] = acc.per_class_json();
        }
        if let Some(first) = skipped.first() {
            // Unreadable validation samples shrink what the figures average over: say so.
            line["unreadable_samples"] = serde_json::json!(skipped.len());
            line["first_unreadable"] = serde_json::json!(first);
        }
        self.write_log(line)?;
        Ok(Some(summary))
    }

    /// Writes a checkpoint of the current step (rank 0; `None` elsewhere).
    pub fn checkpoint(&mut self) -> Result<Option<PathBuf>, TrainError> {
        if self.log.is_none() {
            return Ok(None);
        }
        let path = save_checkpoint(
            &self.run.config.run.output_dir,
            &self.model,
            &self.heads,
            &self.backbone,
            &self.state,
            &self.run.config.to_toml(),
            self.run.config.run.keep_last,
        )?;
        self.checkpoint = Some(path.clone());
        Ok(Some(path))
    }

    /// Runs to `run.steps`: validation first (not on a resume: the run validated there
    /// already, or did not, and its log stays the uninterrupted run's), then steps with the
    /// configured validations and checkpoints, then the last validation, the plots and the
    /// skipped-sample count. A stop signal ([`crate::stop`]) ends it after the current step
    /// with a checkpoint and [`TrainError::Stopped`].
    pub fn run(mut self) -> Result<TrainSummary, TrainError> {
        let run = &self.run.config.run;
        let resumed_at = self.resumed.then_some(self.state.step);
        let first_eval = match self.resumed {
            false => self.validate()?,
            true => None,
        };
        while self.state.step < self.steps {
            if let Some(signal) = self.stop_requested()? {
                return Err(self.stop(signal)?);
            }
            self.step()?;
            let step = self.state.step;
            if run.eval_every > 0 && step.is_multiple_of(run.eval_every) && step < self.steps {
                self.validate()?;
            }
            if (run.checkpoint_every > 0 && step.is_multiple_of(run.checkpoint_every))
                || step == self.steps
            {
                self.refuse_a_diverged_end()?;
                self.checkpoint()?;
            }
        }
        let last_eval = self.validate()?;
        if self.log.is_some() {
            let dir = &run.output_dir;
            crate::plots::write_plots(dir).map_err(|e| io_err(&dir.join("plots"), e))?;
            if self.loader.skipped_total > 0 {
                let line = serde_json::json!({
                    "skipped_samples": self.loader.skipped_total,
                    "first": self.loader.first_skipped,
                });
                self.write_log(line)?;
            }
        }
        Ok(TrainSummary {
            steps: self.state.step,
            first_eval,
            resumed_at,
            last_eval,
            losses: self.losses,
            checkpoint: self.checkpoint,
        })
    }

    /// A stop signal received by any rank (every rank agrees on the step it stops at).
    fn stop_requested(&self) -> Result<Option<i32>, TrainError> {
        let ours = crate::stop::requested().unwrap_or(0);
        if self.collective.world_size() == 1 {
            return Ok((ours != 0).then_some(ours));
        }
        let all = self
            .collective
            .all_gather_bytes("all-gather of the stop requests", &ours.to_le_bytes())?;
        Ok(all
            .iter()
            .map(|b| i32::from_le_bytes(b.as_slice().try_into().unwrap_or([0; 4])))
            .find(|&s| s != 0))
    }

    /// Ends the run on `signal`: a checkpoint of the current step (unless one was just
    /// written), a `stopped_by` record, and the error saying how to resume.
    fn stop(&mut self, signal: i32) -> Result<TrainError, TrainError> {
        let step = self.state.step;
        let written = list_checkpoints(&self.run.config.run.output_dir)
            .last()
            .is_some_and(|c| c.ends_with(format!("step_{step:08}")));
        if self.log.is_some() && !written {
            self.checkpoint()?;
        }
        let checkpoint = list_checkpoints(&self.run.config.run.output_dir).pop();
        let name = crate::stop::signal_name(signal);
        // No `step` key: a resume keeps the record (it trims by step).
        self.write_log(serde_json::json!({
            "stopped_by": name,
            "at_step": step,
            "checkpoint": checkpoint.as_ref().map(|c| c.display().to_string()),
        }))?;
        // Rank 0 has written the checkpoint before any rank exits.
        self.collective
            .all_gather_bytes("barrier after the stop checkpoint", &[])?;
        Ok(TrainError::Stopped {
            signal: name,
            step,
            run_dir: self.run.config.run.output_dir.clone(),
        })
    }

    /// A run that ends (or checkpoints) in a streak of skipped steps as long as half of the
    /// steps it ran has diverged: its weights are not a model, so they are not written over
    /// the good checkpoints (with fewer steps than `run.max_bad_steps`, the streak never
    /// reaches that bound).
    fn refuse_a_diverged_end(&self) -> Result<(), TrainError> {
        let ran = self.state.step - self.start_step;
        let streak = self.state.bad_steps;
        if streak > 0 && streak >= ran.div_ceil(2).min(self.run.config.run.max_bad_steps) {
            return Err(TrainError::Diverged(streak, self.state.step));
        }
        Ok(())
    }
}
