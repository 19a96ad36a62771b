//! The collectives a data-parallel step calls, behind one trait: a single process is the
//! identity ([`SingleProcess`]); several processes talk over MPI (`MpiCollective`, cargo
//! feature `mpi`). The step (crate::step) is the same code for both.
//!
//! Only two operations are needed, as in the reference's DDP: an **all-gather** (the object
//! latents, instance ids and categories for InfoNCE's negatives, and the per-rank loss
//! summaries) and a **sum all-reduce** (the gradients, in flat buckets).

use thiserror::Error;

/// Why a collective failed.
#[derive(Debug, Error)]
pub enum CollectiveError {
    /// The other ranks did not arrive in time.
    #[error(
        "rank {rank} of {world}: {operation} waited {seconds:.0} s for the other ranks \
         (run.collective_timeout_s): a rank has failed or hangs"
    )]
    Timeout {
        rank: usize,
        world: usize,
        operation: String,
        seconds: f64,
    },
    /// What the ranks sent does not fit together (a different model or configuration).
    #[error("rank {rank} of {world}: {operation}: {message}")]
    Mismatch {
        rank: usize,
        world: usize,
        operation: String,
        message: String,
    },
}

/// The communication of one rank with the others. Every rank calls the same operations in the
/// same order (the step is deterministic in the configuration), so no call carries a tag.
pub trait Collective {
    /// This process's rank, 0-based.
    fn rank(&self) -> usize;

    /// Number of ranks.
    fn world_size(&self) -> usize;

    /// Every rank's `local` bytes, in rank order (lengths may differ). `operation` names the
    /// call in errors.
    fn all_gather_bytes(
        &self,
        operation: &str,
        local: &[u8],
    ) -> Result<Vec<Vec<u8>>, CollectiveError>;

    /// Element-wise sum over the ranks, in place (every rank's `values` has the same length).
    fn all_reduce_sum(&self, operation: &str, values: &mut [f32]) -> Result<(), CollectiveError>;

    /// Seconds this rank spent inside collectives so far (waiting included).
    fn seconds_in_collectives(&self) -> f64;

    /// Bounds how long a collective waits for the other ranks.
    fn set_timeout(&self, _seconds: f64) {}
}

/// One process, one rank: every collective is the identity.
#[derive(Debug, Clone, Copy, Default)]
pub struct SingleProcess;

impl Collective for SingleProcess {
    fn rank(&self) -> usize {
        0
    }

    fn world_size(&self) -> usize {
        1
    }

    fn all_gather_bytes(&self, _: &str, local: &[u8]) -> Result<Vec<Vec<u8>>, CollectiveError> {
        Ok(vec![local.to_vec()])
    }

    fn all_reduce_sum(&self, _: &str, _: &mut [f32]) -> Result<(), CollectiveError> {
        Ok(())
    }

    fn seconds_in_collectives(&self) -> f64 {
        0.0
    }
}

/// The world size a launcher (mpirun/mpiexec of OpenMPI or MPICH, Slurm's srun with PMI/PMIx)
/// announces in the environment of this process, if any.
pub fn launcher_world_size() -> Option<usize> {
    let var = |k: &str| std::env::var(k).ok()?.parse::<usize>().ok();
    var("OMPI_COMM_WORLD_SIZE")
        .or_else(|| var("PMI_SIZE"))
        // Slurm's srun --mpi=pmix: PMIx names the rank, Slurm the task count.
        .or_else(|| std::env::var_os("PMIX_RANK").and_then(|_| var("SLURM_NTASKS")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_single_process_is_the_identity() {
        let c = SingleProcess;
        assert_eq!((c.rank(), c.world_size()), (0, 1));
        assert_eq!(
            c.all_gather_bytes("x", b"abc").unwrap(),
            vec![b"abc".to_vec()]
        );
        let mut v = [1.0, -2.0];
        c.all_reduce_sum("y", &mut v).unwrap();
        assert_eq!(v, [1.0, -2.0]);
    }
}
