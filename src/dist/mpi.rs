//! [`Collective`] over MPI (OpenMPI, MPICH, ...) through the `mpi` crate (rsmpi): the processes
//! `mpirun -np N` or Slurm's `srun` started, one per adapter.
//!
//! MPI's default error handler aborts the whole job on a failed call, and a rank that dies makes
//! the launcher stop the others, so no operation here hangs on a lost peer; a rank that meets an
//! error of its own calls [`Mpi::abort`] for the same effect.

use super::collective::{Collective, check_root, part_len};
use crate::error::{Error, Result};
use mpi::collective::SystemOperation;
use mpi::environment::Universe;
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::{CommunicatorCollectives, Root};

/// The MPI world of this job; MPI is finalised when it is dropped.
pub struct Mpi {
    // Dropped after `world` (field order), finalising MPI last.
    world: SimpleCommunicator,
    node_rank: usize,
    _universe: Universe,
}

/// The environment variables a launcher sets in each rank it starts (OpenMPI's mpirun, MPICH's
/// Hydra and Slurm's PMI/PMIx): without one, the process was not started by a launcher.
const LAUNCHER_VARS: [&str; 4] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK", "PMI_RANK"];

impl Mpi {
    /// Whether this process was started by an MPI launcher.
    pub fn launched() -> bool {
        LAUNCHER_VARS.iter().any(|v| std::env::var_os(v).is_some())
    }

    /// Initialises MPI (once per process).
    pub fn init() -> Result<Mpi> {
        let universe = mpi::initialize()
            .ok_or_else(|| Error::invalid("mpi", "MPI is already initialised in this process"))?;
        let world = universe.world();
        // The ranks on this machine, for the default adapter of each.
        let node_rank = world.split_shared(world.rank()).rank() as usize;
        Ok(Mpi { world, node_rank, _universe: universe })
    }

    /// This rank's index among the ranks on its machine (the default `--adapter gpu:K`).
    pub fn node_rank(&self) -> usize {
        self.node_rank
    }

    /// Stops every rank of the job with `code` (after this rank's own message was printed).
    pub fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
}

impl Collective for Mpi {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn all_reduce_sum(&self, buf: &mut [f32]) -> Result<()> {
        let send = buf.to_vec();
        self.world.all_reduce_into(&send[..], buf, SystemOperation::sum());
        Ok(())
    }
    fn all_gather(&self, local: &[f32]) -> Result<Vec<f32>> {
        let mut out = vec![0f32; local.len() * self.size()];
        self.world.all_gather_into(local, &mut out[..]);
        Ok(out)
    }
    fn reduce_scatter_sum(&self, buf: &[f32]) -> Result<Vec<f32>> {
        let mut out = vec![0f32; part_len(buf.len(), self.size())?];
        self.world.reduce_scatter_block_into(buf, &mut out[..], SystemOperation::sum());
        Ok(out)
    }
    fn broadcast(&self, buf: &mut [f32], root: usize) -> Result<()> {
        check_root(root, self.size())?;
        self.world.process_at_rank(root as i32).broadcast_into(buf);
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        self.world.barrier();
        Ok(())
    }
}
