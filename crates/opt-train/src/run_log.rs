//! The run folder's log: metrics.jsonl (one write per line), TensorBoard events, and the
//! caller's view of every line.

use std::io::Write;
use std::path::PathBuf;

use crate::checkpoint::{trim_metrics, write_atomically};
use crate::config::TrainConfig;
use crate::error::{TrainError, io_err};
use crate::tensorboard::{EventWriter, scalars_of_line};

/// The run folder's log (rank 0): every line goes to metrics.jsonl, its numbers to
/// TensorBoard, and the whole line to the caller's `on_log`.
pub(crate) struct RunLog<'a> {
    metrics: std::fs::File,
    metrics_path: PathBuf,
    events: EventWriter,
    on_log: &'a mut dyn FnMut(&serde_json::Value),
}

impl<'a> RunLog<'a> {
    /// Opens the run folder's logs (rank 0): writes the resolved configuration — once the run
    /// has started, so a resume that fails does not rewrite it, and atomically — and appends to
    /// metrics.jsonl, cut back to `resumed_at` when resuming.
    pub(crate) fn open(
        config: &TrainConfig,
        resumed_at: Option<usize>,
        on_log: &'a mut dyn FnMut(&serde_json::Value),
    ) -> Result<Self, TrainError> {
        let run_dir = &config.run.output_dir;
        std::fs::create_dir_all(run_dir).map_err(|e| io_err(run_dir, e))?;
        write_atomically(&run_dir.join("config.toml"), config.to_toml().as_bytes())?;
        let metrics_path = run_dir.join("metrics.jsonl");
        if let Some(step) = resumed_at {
            trim_metrics(&metrics_path, step)?;
        }
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(|e| io_err(&metrics_path, e))?;
        let events = EventWriter::create(run_dir).map_err(|e| io_err(run_dir, e))?;
        Ok(RunLog {
            metrics,
            metrics_path,
            events,
            on_log,
        })
    }

    pub(crate) fn write(&mut self, line: serde_json::Value) -> Result<(), TrainError> {
        // One write of the whole line: a kill leaves at most a torn last line (which readers
        // skip), never a fragment merged into the next record.
        self.metrics
            .write_all(format!("{line}\n").as_bytes())
            .map_err(|e| io_err(&self.metrics_path, e))?;
        if let Some(step) = line["step"].as_u64() {
            self.events
                .scalars(step, &scalars_of_line(&line))
                .map_err(|e| io_err(self.events.path(), e))?;
        }
        (self.on_log)(&line);
        Ok(())
    }
}
