//! The processes of a data-parallel run: MPI's when this build has the `mpi` feature and an MPI
//! launcher (`mpirun`, `srun`) started the process, else this process alone.

use decisionnce::dist::{Collective, Single};
use decisionnce::{AdapterChoice, Result};
use std::io::Write;

pub struct Ranks {
    #[cfg(feature = "mpi")]
    mpi: Option<decisionnce::dist::mpi::Mpi>,
}

/// The number of processes a launcher says it started, when one did.
#[cfg(not(feature = "mpi"))]
fn launched_size() -> Option<usize> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_NTASKS"]
        .iter()
        .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

impl Ranks {
    /// Joins the job's MPI world when launched by MPI, else stands alone.
    pub fn start() -> Result<Ranks> {
        #[cfg(feature = "mpi")]
        {
            use decisionnce::dist::mpi::Mpi;
            let mpi = if Mpi::launched() { Some(Mpi::init()?) } else { None };
            Ok(Ranks { mpi })
        }
        #[cfg(not(feature = "mpi"))]
        match launched_size() {
            // Several copies of a build without MPI would each train alone on the same folder.
            Some(n) if n > 1 => Err(decisionnce::Error::invalid(
                "train",
                format!(
                    "started as one of {n} MPI processes, but this build has no MPI; build with `cargo build --release --features mpi`"
                ),
            )),
            _ => Ok(Ranks {}),
        }
    }

    pub fn group(&self) -> &dyn Collective {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            return m;
        }
        &Single
    }

    /// Whether this process prints and writes the run's files.
    pub fn lead(&self) -> bool {
        self.group().rank() == 0
    }

    /// The adapter of this process: `auto` becomes the GPU of its rank on its machine.
    pub fn adapter(&self, choice: AdapterChoice) -> AdapterChoice {
        #[cfg(feature = "mpi")]
        if let (Some(m), AdapterChoice::Auto) = (&self.mpi, choice)
            && self.group().size() > 1
        {
            return AdapterChoice::Local(m.node_rank());
        }
        choice
    }

    /// Ends the process after `result`: alone, as usual; one of several, an error is printed with
    /// this rank's name and stops every rank (no rank is left waiting in a collective).
    pub fn finish<T>(&self, result: Result<T>) -> Result<T> {
        match result {
            Err(e) if self.group().size() > 1 => {
                let _ = writeln!(std::io::stderr(), "error on {}: {e}", self.group().describe());
                let _ = std::io::stderr().flush();
                self.abort()
            }
            r => r,
        }
    }

    #[cfg(feature = "mpi")]
    fn abort(&self) -> ! {
        match &self.mpi {
            Some(m) => m.abort(1),
            None => std::process::exit(1),
        }
    }
    #[cfg(not(feature = "mpi"))]
    fn abort(&self) -> ! {
        std::process::exit(1)
    }
}
