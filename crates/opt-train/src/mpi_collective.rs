//! [`Collective`] over MPI (rsmpi on the system's MPI: OpenMPI, MPICH, a cluster's own), one
//! process per rank — what `mpirun -np N opt train …` and Slurm's `srun --mpi=pmix` launch.
//!
//! A rank that dies (error exit or signal) is noticed by the launcher, which stops the job and
//! names the rank; a rank that hangs is caught here: a watchdog thread ends this process with
//! an error naming the collective when one waits past `run.collective_timeout_s`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mpi::datatype::PartitionMut;
use mpi::environment::Universe;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;

use crate::collective::{Collective, CollectiveError};

/// Exit status of a rank stopped by the watchdog.
pub const TIMEOUT_EXIT: i32 = 75;

struct Watch {
    /// Start of the collective in flight (ms since `epoch`, 0 = none).
    since_ms: AtomicU64,
    timeout_ms: AtomicU64,
    operation: Mutex<String>,
    epoch: Instant,
}

/// This process's place in an MPI job.
pub struct MpiCollective {
    world: SimpleCommunicator,
    rank: usize,
    size: usize,
    local_rank: usize,
    watch: Arc<Watch>,
    spent_ns: AtomicU64,
    // Dropped last: finalizes MPI.
    _universe: Universe,
}

impl MpiCollective {
    /// Initialises MPI (once per process); `None` when it already was.
    pub fn init() -> Option<Self> {
        let universe = mpi::initialize()?;
        let world = universe.world();
        let rank = world.rank() as usize;
        let size = world.size() as usize;
        let local_rank = world.split_shared(world.rank()).rank() as usize;
        let watch = Arc::new(Watch {
            since_ms: AtomicU64::new(0),
            timeout_ms: AtomicU64::new(1_800_000),
            operation: Mutex::new(String::new()),
            epoch: Instant::now(),
        });
        let w = watch.clone();
        std::thread::Builder::new()
            .name("collective-watchdog".into())
            .spawn(move || {
                loop {
                    std::thread::sleep(Duration::from_millis(200));
                    let since = w.since_ms.load(Ordering::SeqCst);
                    if since == 0 {
                        continue;
                    }
                    let now = w.epoch.elapsed().as_millis() as u64;
                    let waited = now.saturating_sub(since);
                    if waited > w.timeout_ms.load(Ordering::SeqCst) {
                        let operation = w.operation.lock().map(|o| o.clone()).unwrap_or_default();
                        let e = CollectiveError::Timeout {
                            rank,
                            world: size,
                            operation,
                            seconds: waited as f64 / 1000.0,
                        };
                        eprintln!("error: {e}; stopping");
                        std::process::exit(TIMEOUT_EXIT);
                    }
                }
            })
            .expect("the watchdog thread starts");
        Some(Self {
            world,
            rank,
            size,
            local_rank,
            watch,
            spent_ns: AtomicU64::new(0),
            _universe: universe,
        })
    }

    /// This rank's index among the ranks of its node (which local GPU it drives).
    pub fn local_rank(&self) -> usize {
        self.local_rank
    }

    /// Ends every rank of the job (after an error on this one).
    pub fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }

    fn watched<T>(&self, operation: &str, f: impl FnOnce() -> T) -> T {
        if let Ok(mut o) = self.watch.operation.lock() {
            operation.clone_into(&mut o);
        }
        let started = Instant::now();
        let since = (self.watch.epoch.elapsed().as_millis() as u64).max(1);
        self.watch.since_ms.store(since, Ordering::SeqCst);
        let out = f();
        self.watch.since_ms.store(0, Ordering::SeqCst);
        self.spent_ns
            .fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        out
    }
}

impl Collective for MpiCollective {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.size
    }

    fn all_gather_bytes(
        &self,
        operation: &str,
        local: &[u8],
    ) -> Result<Vec<Vec<u8>>, CollectiveError> {
        // One trailing byte on every message: MPI rejects the empty buffers of a barrier.
        let mut send = Vec::with_capacity(local.len() + 1);
        send.extend_from_slice(local);
        send.push(0);
        let n = i32::try_from(send.len()).map_err(|_| CollectiveError::Mismatch {
            rank: self.rank,
            world: self.size,
            operation: operation.into(),
            message: format!("{} bytes are past MPI's 2 GiB count", local.len()),
        })?;
        self.watched(operation, || {
            let mut counts = vec![0i32; self.size];
            self.world.all_gather_into(&n, &mut counts[..]);
            let displs: Vec<i32> = counts
                .iter()
                .scan(0i32, |acc, &c| {
                    let d = *acc;
                    *acc += c;
                    Some(d)
                })
                .collect();
            let total: usize = counts.iter().map(|&c| c as usize).sum();
            let mut all = vec![0u8; total];
            {
                let mut partition = PartitionMut::new(&mut all[..], &counts[..], &displs[..]);
                self.world
                    .all_gather_varcount_into(&send[..], &mut partition);
            }
            Ok(counts
                .iter()
                .zip(&displs)
                .map(|(&c, &d)| all[d as usize..(d + c - 1) as usize].to_vec())
                .collect())
        })
    }

    fn all_reduce_sum(&self, operation: &str, values: &mut [f32]) -> Result<(), CollectiveError> {
        self.watched(operation, || {
            let send = values.to_vec();
            self.world
                .all_reduce_into(&send[..], values, mpi::collective::SystemOperation::sum());
        });
        Ok(())
    }

    fn seconds_in_collectives(&self) -> f64 {
        self.spent_ns.load(Ordering::Relaxed) as f64 * 1e-9
    }

    fn set_timeout(&self, seconds: f64) {
        self.watch
            .timeout_ms
            .store((seconds * 1000.0).max(1.0) as u64, Ordering::SeqCst);
    }
}
