//! One process per run folder: an advisory lock on `<run>/.lock` that train, resume and
//! overwrite take before they look at the folder (docs/training.md, "One run per folder").
//!
//! The lock is `flock(2)` on an open file (Linux also honours it on NFS), so the kernel releases
//! it when its holder exits for any reason, `kill -9` included: a dead run never leaves a stale
//! lock. The file holds the holder's pid and host for the refusal message; its content is only
//! informative, the lock itself is what excludes.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};

use crate::error::{TrainError, io_err};

/// The lock file's name inside a run folder.
pub const LOCK_FILE: &str = ".lock";

/// The run folders this process holds, by canonical path: acquiring one again in the same
/// process (the CLI before it reads the data, then the trainer) shares the hold.
static HELD: Mutex<Vec<(PathBuf, Weak<File>)>> = Mutex::new(Vec::new());

/// A run folder held by this process; released when the last handle is dropped (or by the
/// kernel at exit).
#[derive(Debug, Clone)]
pub struct RunLock {
    _file: Arc<File>,
    path: PathBuf,
}

impl RunLock {
    /// Takes `run_dir`'s lock, creating the folder if needed. Refused, naming the holder's pid
    /// and host, while another process (on any host that shares the folder) holds it; shared
    /// with this process's own hold.
    pub fn acquire(run_dir: &Path) -> Result<Self, TrainError> {
        std::fs::create_dir_all(run_dir).map_err(|e| io_err(run_dir, e))?;
        let key = run_dir.canonicalize().map_err(|e| io_err(run_dir, e))?;
        let path = run_dir.join(LOCK_FILE);
        let mut held = HELD.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        held.retain(|(_, file)| file.strong_count() > 0);
        if let Some(file) = held
            .iter()
            .find(|(k, _)| *k == key)
            .and_then(|(_, f)| f.upgrade())
        {
            return Ok(Self { _file: file, path });
        }
        let file = Arc::new(lock_file(run_dir, &path)?);
        held.push((key, Arc::downgrade(&file)));
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Opens and locks `path`, then writes this process's pid and host into it.
fn lock_file(run_dir: &Path, path: &Path) -> Result<File, TrainError> {
    // Not truncated on open: the holder's note must survive a refused attempt.
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| io_err(path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = match holder.trim() {
                "" => "another process".to_string(),
                note => note.to_string(),
            };
            return Err(io_err(
                run_dir,
                format!(
                    "the run folder is in use by {holder} (lock {}): wait for that run to end \
                     or stop it, or choose another run.output_dir",
                    path.display()
                ),
            ));
        }
        Err(TryLockError::Error(e)) => {
            return Err(io_err(path, format!("cannot lock the run folder: {e}")));
        }
    }
    let note = format!(
        "pid {} on host {} (since unix time {})\n",
        std::process::id(),
        host_name(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs())
    );
    let written = file
        .set_len(0)
        .and_then(|()| file.rewind())
        .and_then(|()| file.write_all(note.as_bytes()));
    written.map_err(|e| io_err(path, e))?;
    Ok(file)
}

/// This machine's host name (`/proc/sys/kernel/hostname`, else `$HOSTNAME`, else `unknown`).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `flock -n LOCK true` in another process: whether it could take the lock.
    fn free_for_another_process(lock: &Path) -> bool {
        std::process::Command::new("flock")
            .arg("-n")
            .arg(lock)
            .arg("true")
            .status()
            .expect("flock(1) runs")
            .success()
    }

    #[test]
    fn a_held_folder_excludes_other_processes_until_the_last_handle_drops() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let held = RunLock::acquire(&run).unwrap();
        let lock = run.join(LOCK_FILE);
        assert!(!free_for_another_process(&lock));
        let note = std::fs::read_to_string(&lock).unwrap();
        assert!(
            note.starts_with(&format!("pid {} on host ", std::process::id())),
            "{note}"
        );
        // This process acquires it again (the trainer after the CLI): shared, not refused.
        let again = RunLock::acquire(&run).unwrap();
        drop(held);
        assert!(!free_for_another_process(&lock));
        drop(again);
        assert!(free_for_another_process(&lock));
    }

    #[test]
    fn a_folder_another_process_holds_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        let lock = run.join(LOCK_FILE);
        std::fs::write(&lock, "pid 4242 on host node07 (since unix time 0)\n").unwrap();
        // `-o`: the lock stays with flock(1) itself, not with the `sleep` it runs.
        let mut holder = std::process::Command::new("flock")
            .arg("-o")
            .arg(&lock)
            .args(["sleep", "20"])
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while free_for_another_process(&lock) && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let e = RunLock::acquire(&run).unwrap_err().to_string();
        holder.kill().unwrap();
        holder.wait().unwrap();
        assert!(
            e.contains("in use by pid 4242 on host node07") && e.contains(".lock"),
            "{e}"
        );
        // The holder died: the kernel releases its lock, nothing stale remains. (flock(1)'s
        // child closes its inherited copy just before it execs `sleep`: wait for that moment.)
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while !free_for_another_process(&lock) && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        RunLock::acquire(&run).unwrap();
    }
}
