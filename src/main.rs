//! `opt`: the command-line interface of opt-pose.

mod commands;
mod device;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Keeps freed memory in the process for a while instead of returning it to the OS after
/// mimalloc's default 10 ms: a training step frees and reallocates the same large buffers, and
/// returned pages come back zero-filled by the kernel on first touch (docs/benchmarks.md).
/// `MIMALLOC_PURGE_DELAY` (milliseconds, -1 = never) overrides it.
fn keep_freed_memory() {
    // `mi_option_purge_delay`, at the same index in mimalloc v2 and v3 (v3 is linked).
    const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: setting an option is thread-safe and takes effect at the next purge decision.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS) };
    }
}

/// Milliseconds freed memory stays resident before mimalloc returns it: long enough to cover a
/// training step's reuse, short enough that a long forward (VGGT-1B) peaks below PyTorch.
const PURGE_DELAY_MS: std::ffi::c_long = 1000;

/// Runs `command` on a thread of rayon's global pool (`RAYON_NUM_THREADS` threads, default one
/// per core), so the kernels' parallel loops start from inside the pool: an outside thread hands
/// each loop to the pool and sleeps until it ends, two context switches per loop — thousands per
/// training step at the quickstart's sizes (docs/benchmarks.md). The pool's threads get the main
/// thread's 8 MiB stack. The command's own threads (data loaders, synth workers) are plain
/// threads that never use the pool: a thread the command waits on must not wait on the pool,
/// which under `RAYON_NUM_THREADS=1` is the waiting thread itself.
fn on_a_worker_thread<T: Send>(command: impl FnOnce() -> T + Send) -> T {
    const STACK_BYTES: usize = 8 << 20;
    // Fails only when the pool already exists, which then serves as it is.
    let _ = rayon::ThreadPoolBuilder::new()
        .stack_size(STACK_BYTES)
        .build_global();
    rayon::scope(|_| command())
}

/// OPT-Pose (Object Pose Transformer) on Burn: train, evaluate and run category-level and
/// relative object pose estimation.
#[derive(Parser, Debug)]
#[command(name = "opt", version, about)]
struct Cli {
    /// Backend to run on: flex, ndarray, cpu, wgpu, vulkan or cuda (must be compiled in).
    /// Defaults to the first compiled backend, GPUs first.
    #[arg(long, global = true, env = "OPT_DEVICE")]
    device: Option<String>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the compiled backends and the device a run would use.
    Devices,
    /// Run VGGT on images: cameras, depth, point maps and every aggregator layer.
    Geometry(commands::geometry::GeometryArgs),
    /// Write synthetic multi-view scenes with exact ground truth in the NOCS REAL layout.
    Synth(commands::synth::SynthArgs),
    /// Train from a configuration file (or resume a run).
    Train(commands::train::TrainArgs),
    /// Fine-tune from a checkpoint (opt-pose or reference weights) on a new dataset.
    Finetune(commands::train::FinetuneArgs),
    /// Export a checkpoint: reference-named `.safetensors`, or Burn's `.bpk` record.
    Export(commands::export::ExportArgs),
    /// Evaluate a checkpoint on a configuration's held-out data (NOCS / HouseCat6D mAP).
    Eval(commands::eval::EvalArgs),
    /// Run a checkpoint on views of one object: poses, cameras, relative poses, overlays.
    Infer(commands::infer::InferArgs),
    /// Evaluate result files of any method with a standard protocol (docs/evaluation.md).
    Metrics(commands::metrics::MetricsArgs),
    /// Redraw the PNG curves of a run from its metrics.jsonl.
    Plots(commands::plots::PlotsArgs),
    /// Inspect datasets on disk.
    #[command(subcommand)]
    Data(commands::data::DataCommand),
    /// Micro-benchmarks (numbers for docs/benchmarks.md).
    #[command(subcommand)]
    Bench(commands::bench::BenchCommand),
}

fn main() -> Result<()> {
    keep_freed_memory();
    let cli = Cli::parse();
    let result = on_a_worker_thread(move || run(cli));
    if let Err(error) = &result
        && commands::train::stopped_by_signal(error)
    {
        eprintln!("{error:#}");
        std::process::exit(opt_train::stop::EXIT_STOPPED);
    }
    result
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Devices => {
            let backends = device::compiled_backends();
            println!("compiled backends: {}", backends.join(", "));
            let chosen = device::select_device(cli.device.as_deref())?;
            println!("selected device: {chosen:?}");
            Ok(())
        }
        Command::Synth(args) => commands::synth::run(args),
        Command::Data(command) => commands::data::run(command),
        Command::Plots(args) => commands::plots::run(args),
        Command::Metrics(args) => commands::metrics::run(args),
        Command::Eval(args) => {
            let device = device::select_device(cli.device.as_deref())?;
            commands::eval::run(args, &device)
        }
        Command::Infer(args) => {
            let device = device::select_device(cli.device.as_deref())?;
            commands::infer::run(args, &device)
        }
        Command::Train(args) => commands::train::run(args, cli.device.as_deref()),
        Command::Finetune(args) => commands::train::finetune(args, cli.device.as_deref()),
        Command::Export(args) => {
            let device = device::select_device(cli.device.as_deref())?;
            commands::export::run(args, &device)
        }
        Command::Geometry(args) => {
            let device = device::select_device(cli.device.as_deref())?;
            commands::geometry::run(args, &device)
        }
        Command::Bench(bench) => {
            let device = device::select_device(cli.device.as_deref())?;
            commands::bench::run(bench, &device)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_run_on_a_thread_of_the_global_pool() {
        let index = on_a_worker_thread(rayon::current_thread_index);
        assert!(index.is_some(), "the command ran outside rayon's pool");
    }
}
