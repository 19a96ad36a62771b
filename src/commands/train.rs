//! `opt train`: train from a configuration file, or resume a run.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use opt_train::{Collective, SingleProcess, Start, TrainConfig, TrainError, Trainer, run_data};

use opt_train::open_configured;

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Training configuration (TOML). With --resume, defaults to the run folder's config.toml.
    /// Repeated: stages run in order (`--config configs/pretrain-geometry.toml --config
    /// configs/quickstart-object.toml`), each starting from the previous stage's last checkpoint
    /// unless its `model.init` says otherwise; a stage whose run folder already holds a run is
    /// resumed (a finished one only validates again), so the same command continues a killed
    /// run.
    #[arg(long)]
    config: Vec<PathBuf>,
    /// Override a configuration key: `--set run.steps=1000` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<PathBuf>,
    /// Start over in a run folder that already holds a run: its checkpoints, metrics,
    /// TensorBoard events and plots are deleted first.
    #[arg(long, conflicts_with = "resume")]
    overwrite: bool,
    /// Removed: data-parallel training runs one process per device under MPI.
    #[arg(long, hide = true)]
    devices: Option<usize>,
}

#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// Training configuration (TOML) of the new dataset.
    #[arg(long)]
    config: PathBuf,
    /// Initial weights: an opt-pose checkpoint folder (or its `model.bpk`) or a reference
    /// `.safetensors`/`.pt` state dict.
    #[arg(long, value_name = "CKPT")]
    from: PathBuf,
    /// Heads re-initialised after loading (`pose_head`, `nocs_head`, ...; repeatable).
    #[arg(long, value_name = "MODULE")]
    reinit: Vec<String>,
    /// Override a configuration key (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Start over in a run folder that already holds a run (see `opt train --overwrite`).
    #[arg(long)]
    overwrite: bool,
    /// Removed: data-parallel training runs one process per device under MPI.
    #[arg(long, hide = true)]
    devices: Option<usize>,
}

/// `opt finetune`: `opt train` with `model.init` and `model.reinit` set from the arguments.
pub fn finetune(args: FinetuneArgs, device: Option<&str>) -> Result<()> {
    if !args.from.exists() {
        bail!("{}: no such checkpoint", args.from.display());
    }
    let mut overrides = vec![format!("model.init={:?}", args.from.display().to_string())];
    if !args.reinit.is_empty() {
        overrides.push(format!("model.reinit={:?}", args.reinit));
    }
    overrides.extend(args.overrides);
    run(
        TrainArgs {
            config: vec![args.config],
            overrides,
            resume: None,
            overwrite: args.overwrite,
            devices: args.devices,
        },
        device,
    )
}

/// This process's place in the job: a rank of an MPI job when a launcher started it (a build
/// with the `mpi` feature), else a single process.
enum World {
    Single(SingleProcess),
    #[cfg(feature = "mpi")]
    Mpi(opt_train::mpi_collective::MpiCollective),
}

impl World {
    fn join() -> Result<Self> {
        let launched = opt_train::collective::launcher_world_size();
        #[cfg(feature = "mpi")]
        if launched.is_some() {
            return opt_train::mpi_collective::MpiCollective::init()
                .map(World::Mpi)
                .context("MPI was already initialised in this process");
        }
        #[cfg(not(feature = "mpi"))]
        if let Some(n) = launched
            && n > 1
        {
            bail!(
                "started as one of {n} MPI ranks, but this binary was built without the `mpi` \
                 feature: every rank would train alone into the same run folder. Rebuild with \
                 `cargo build --release --features mpi` (docs/training.md)"
            );
        }
        Ok(World::Single(SingleProcess))
    }

    fn collective(&self) -> &dyn Collective {
        match self {
            World::Single(c) => c,
            #[cfg(feature = "mpi")]
            World::Mpi(c) => c,
        }
    }

    fn local_rank(&self) -> usize {
        match self {
            World::Single(_) => 0,
            #[cfg(feature = "mpi")]
            World::Mpi(c) => c.local_rank(),
        }
    }

    /// Ends the job after an error on this rank: the other ranks must not wait for it. A stop
    /// by a signal is every rank's, agreed on: it ends normally.
    fn fail(&self, error: anyhow::Error) -> anyhow::Error {
        if stopped_by_signal(&error) {
            return error;
        }
        match self {
            World::Single(_) => error,
            #[cfg(feature = "mpi")]
            World::Mpi(c) => {
                eprintln!(
                    "error on rank {} of {}: {error:#}",
                    c.rank(),
                    c.world_size()
                );
                c.abort(1)
            }
        }
    }
}

/// The run was stopped by a signal after writing its checkpoint (`main` exits with
/// [`opt_train::stop::EXIT_STOPPED`]).
pub fn stopped_by_signal(error: &anyhow::Error) -> bool {
    error
        .chain()
        .any(|e| matches!(e.downcast_ref(), Some(TrainError::Stopped { .. })))
}

pub fn run(args: TrainArgs, device: Option<&str>) -> Result<()> {
    if args.devices.is_some() {
        bail!(
            "--devices was removed: data-parallel training runs one process per device under \
             MPI, `mpirun -np N opt train --config C.toml` with a build of `--features mpi` \
             (docs/training.md)"
        );
    }
    let world = World::join()?;
    run_rank(args, device, &world).map_err(|e| world.fail(e))
}

fn run_rank(args: TrainArgs, device: Option<&str>, world: &World) -> Result<()> {
    let collective = world.collective();
    let (rank, ranks) = (collective.rank(), collective.world_size());
    let device = crate::device::select_training_device_at(device, world.local_rank())?;
    if ranks > 1 {
        eprintln!(
            "rank {rank} of {ranks}: pid {}, device {device:?}",
            std::process::id()
        );
    }
    if args.config.len() > 1 {
        if args.resume.is_some() {
            bail!("--resume continues one run folder: give at most one --config with it");
        }
        let mut previous: Option<PathBuf> = None;
        for (i, path) in args.config.iter().enumerate() {
            let mut config = TrainConfig::from_file(path, &args.overrides)?;
            if config.model.init.is_none()
                && let Some(previous) = &previous
            {
                config.model.init = Some(previous.clone());
            }
            let resume =
                !args.overwrite && !opt_train::run_files(&config.run.output_dir).is_empty();
            if rank == 0 {
                eprintln!(
                    "stage {} of {}: {}{}{}",
                    i + 1,
                    args.config.len(),
                    path.display(),
                    config
                        .model
                        .init
                        .as_ref()
                        .map(|p| format!(", from {}", p.display()))
                        .unwrap_or_default(),
                    if resume {
                        ", continuing its run folder"
                    } else {
                        ""
                    }
                );
            }
            let checkpoint = run_stage(config, resume, args.overwrite, &device, world)?;
            previous = Some(checkpoint.with_context(|| {
                format!("stage {} ({}) wrote no checkpoint", i + 1, path.display())
            })?);
        }
        return Ok(());
    }
    let config_path = match (args.config.first(), &args.resume) {
        (Some(c), _) => c.clone(),
        (None, Some(run)) => run.join("config.toml"),
        (None, None) => bail!("give --config FILE (or --resume RUN_DIR)"),
    };
    let mut overrides = args.overrides.clone();
    if let Some(run) = &args.resume {
        overrides.push(format!("run.output_dir={:?}", run.display().to_string()));
    }
    let config = TrainConfig::from_file(&config_path, &overrides)?;
    run_stage(
        config,
        args.resume.is_some(),
        args.overwrite,
        &device,
        world,
    )
    .map(|_| ())
}

/// Trains one run (`resume`: continue its run folder; `overwrite`: clear it first) and
/// returns its last checkpoint.
fn run_stage(
    config: TrainConfig,
    resume: bool,
    overwrite: bool,
    device: &burn::tensor::Device,
    world: &World,
) -> Result<Option<PathBuf>> {
    let collective = world.collective();
    let rank = collective.rank();
    let start = match (resume, overwrite) {
        (true, _) => Start::Resume,
        (false, true) => Start::Overwrite,
        (false, false) => Start::New,
    };
    // One process per run folder, refused before the data is read; the trainer shares the hold.
    let _lock = match rank {
        0 => Some(opt_train::RunLock::acquire(&config.run.output_dir)?),
        _ => None,
    };
    // Sizes checked before anything is allocated (docs/training.md, "On a shared cluster").
    let (estimate, budget) = opt_train::memory::check_run(&config, device)?;
    if rank == 0 {
        eprintln!(
            "memory: about {} estimated{}",
            opt_train::memory::human(estimate.total()),
            budget
                .map(|b| format!(
                    ", {} allowed by {}",
                    opt_train::memory::human(b.bytes as f64),
                    b.source
                ))
                .unwrap_or_default()
        );
    }
    // From here a stop signal saves a checkpoint after the current step (docs/training.md).
    opt_train::stop::install(config.run.save_on_signal)?;
    let data = run_data(&config, &open_configured).context("cannot prepare the data")?;
    let device = device.clone().autodiff();
    let total = config.total_steps(data.train_samples()) as u64;
    let mut progress = Progress::new(total, config.run.log_every, rank == 0);
    let summary = Trainer::new(
        &config,
        &device,
        start,
        data,
        collective,
        &mut |line: &serde_json::Value| progress.on_log(line),
    )
    .and_then(Trainer::run)
    .with_context(|| format!("training run {}", config.run.output_dir.display()))?;
    progress.bar.finish();
    // Every rank can read the last checkpoint once rank 0 has written it.
    collective.all_gather_bytes("barrier after the run", &[])?;
    let last = opt_train::list_checkpoints(&config.run.output_dir).pop();
    if rank == 0 {
        print_summary(&config, &summary);
    }
    Ok(last)
}

/// The run's progress on stderr: a bar on a terminal; plain lines, as tqdm prints them, for a
/// cluster job, `nohup` or a pipe (indicatif hides the bar when stderr is not a terminal).
struct Progress {
    bar: ProgressBar,
    plain: bool,
    total: u64,
    log_every: u64,
    started: Instant,
    /// The step before the first this process logged (a resumed run starts mid-way).
    first_step: Option<u64>,
}

impl Progress {
    /// Progress over `total` steps, logged every `log_every`; hidden unless `shown`.
    fn new(total: u64, log_every: usize, shown: bool) -> Self {
        let plain = !std::io::stderr().is_terminal();
        let bar = if plain || !shown {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(total)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
            )
            .expect("template"),
        );
        Progress {
            bar,
            plain,
            total,
            log_every: log_every.max(1) as u64,
            started: Instant::now(),
            first_step: None,
        }
    }

    fn say(&self, text: String) {
        if self.plain {
            eprintln!("{text}");
        } else {
            self.bar.println(text);
        }
    }

    /// Shows what a person reads of a log line.
    fn on_log(&mut self, line: &serde_json::Value) {
        if let Some(step) = line["step"].as_u64() {
            self.bar.set_position(step);
        }
        if let Some(obj) = line["objective"].as_f64() {
            self.on_step(line, obj);
        }
        if line.get("eval").is_some() {
            self.say(validation_text(line));
        }
        if let Some(reason) = line.get("skipped") {
            self.say(format!("step {}: skipped ({reason})", line["step"]));
        }
        if let Some(from) = line["resumed_from"].as_str() {
            for e in line["unreadable_checkpoints"]
                .as_array()
                .into_iter()
                .flatten()
            {
                self.say(format!(
                    "skipped an unreadable checkpoint: {}",
                    e.as_str().unwrap_or("")
                ));
            }
            self.say(format!("resuming from {from}"));
        }
        if let Some(n) = line["unreadable_samples"].as_u64() {
            self.say(format!(
                "validation skipped {n} unreadable samples (first: {})",
                line["first_unreadable"].as_str().unwrap_or("")
            ));
        }
        if let Some(error) = line["bad_sample"].as_str() {
            self.say(format!(
                "step {}: bad sample skipped: {error}",
                line["step"]
            ));
        }
        if let Some(n) = line["skipped_samples"].as_u64() {
            self.say(format!("{n} bad samples skipped in this run"));
        }
        if let Some(r) = line.get("resumed_ranks") {
            self.say(format!(
                "the checkpoint was written by {} ranks ({} shards), this run has {} ranks \
                 ({} shards); the global batch stays {} samples",
                r["checkpoint"], r["shards_before"], r["now"], r["shards_now"], r["batch_size"]
            ));
        }
    }

    /// A step's loss line: the bar's message, or a plain line with the time estimate.
    fn on_step(&mut self, line: &serde_json::Value, objective: f64) {
        let lr = line["lr_heads"].as_f64().unwrap_or(0.0);
        self.bar
            .set_message(format!("loss {objective:.4}  lr {lr:.2e}"));
        if self.plain
            && let Some(step) = line["step"].as_u64()
        {
            // The ETA from the steps this process ran: the first line comes `log_every` steps
            // after the start.
            let first = *self
                .first_step
                .get_or_insert(step.saturating_sub(self.log_every));
            let elapsed = self.started.elapsed().as_secs_f64();
            let per_step = elapsed / (step - first).max(1) as f64;
            let eta = per_step * self.total.saturating_sub(step) as f64;
            eprintln!(
                "step {step}/{}  loss {objective:.4}  lr {lr:.2e}  elapsed {}  eta {}",
                self.total,
                clock(elapsed),
                clock(eta)
            );
        }
    }
}

/// What a person reads of a validation line: the geometry's headline figures and the per-class
/// pose table (every figure is in metrics.jsonl).
fn validation_text(line: &serde_json::Value) -> String {
    let eval = &line["eval"];
    let headline = [
        ("camera_rot_deg", "camera rotation", 1, "°"),
        ("depth_delta_1.25", "depth δ<1.25", 1, " %"),
        ("depth_abs_rel", "depth AbsRel", 3, ""),
    ]
    .iter()
    .filter_map(|&(key, name, precision, unit)| {
        Some(format!("{name} {:.precision$}{unit}", eval[key].as_f64()?))
    })
    .collect::<Vec<_>>()
    .join(", ");
    let mut text = format!("step {}: validation: {headline}", line["step"]);
    if let Some(table) = opt_eval::class_accuracy::table_from_json(&line["per_class"], eval) {
        text.push('\n');
        text.push_str(&table);
    }
    text
}

/// The run folder, the validation before and after, and the last checkpoint, on stdout.
fn print_summary(config: &TrainConfig, summary: &opt_train::TrainSummary) {
    let show = |e: &Option<Vec<(String, f64)>>| {
        e.as_ref()
            .map(|v| {
                v.iter()
                    .map(|(k, x)| format!("{k} {x:.2}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_else(|| "no validation data".into())
    };
    println!("run: {}", config.run.output_dir.display());
    match summary.resumed_at {
        // The run validated there before it stopped (or was not told to): metrics.jsonl has it.
        Some(step) => println!("validation before: not repeated (resumed at step {step})"),
        None => println!("validation before: {}", show(&summary.first_eval)),
    }
    println!("validation after:  {}", show(&summary.last_eval));
    if let Some(c) = &summary.checkpoint {
        println!("checkpoint: {}", c.display());
    }
}

/// `h:mm:ss` of a duration in seconds.
fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}
