//! [`MpiComm`]: the [`Comm`] of a process started by `mpirun` or `srun --mpi=pmix` (the
//! `mpi` crate over the system's MPI library; cargo feature `mpi`).
//!
//! [`init`] starts MPI only when the process was launched by an MPI launcher, so an `mpi`
//! build run by hand is still one plain process. It also installs a panic hook that calls
//! `MPI_Abort`: without it a panic on one rank leaves the others blocked in a collective
//! forever (rsmpi#197); with it the launcher ends every rank and exits non-zero.

use std::sync::{Arc, Mutex};

use mpi::collective::SystemOperation;
use mpi::datatype::PartitionMut;
use mpi::environment::Universe;
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use mpi::{Count, Threading};

use super::Comm;

/// Environment variables set by the launchers we support: Open MPI's `mpirun`, PMIx (Slurm's
/// `srun --mpi=pmix`, `prterun`) and PMI-1/2 (MPICH's Hydra, `srun --mpi=pmi2`).
const LAUNCHER_VARS: [&str; 4] = ["OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_RANK", "PMI_SIZE"];

/// Whether this process was started by an MPI launcher.
pub fn launched_by_mpi() -> bool {
    LAUNCHER_VARS.iter().any(|v| std::env::var_os(v).is_some())
}

/// MPI for the life of the process: dropping it calls `MPI_Finalize`. Keep it in `main`
/// until the very end.
pub struct MpiSession {
    _universe: Universe,
}

/// The world communicator. Collectives are serialised by the mutex: MPI is initialised at
/// `MPI_THREAD_SERIALIZED`, so any thread may call MPI, one at a time.
pub struct MpiComm {
    world: Mutex<SimpleCommunicator>,
    rank: usize,
    size: usize,
}

// SAFETY: the communicator is a handle to MPI_COMM_WORLD; MPI runs at
// MPI_THREAD_SERIALIZED and every call through `world` holds the mutex, so calls from
// different threads never overlap. `abort` goes around the mutex on purpose: MPI_Abort is
// the one call that must work while another thread is blocked in a collective.
unsafe impl Send for MpiComm {}
// SAFETY: as above.
unsafe impl Sync for MpiComm {}

/// Start MPI if launched by an MPI launcher: install [`MpiComm`] as the world
/// ([`super::set_world`]) and the aborting panic hook. `None` (and nothing started) for a
/// plain process.
///
/// # Panics
/// When the MPI library cannot be initialised, or provides less than serialised threading.
pub fn init() -> Option<MpiSession> {
    if !launched_by_mpi() {
        return None;
    }
    let (universe, threading) =
        mpi::initialize_with_threading(Threading::Serialized).expect("MPI was initialised twice");
    assert!(
        threading >= Threading::Serialized,
        "the MPI library offers only {threading:?} threading; medial-stream needs Serialized"
    );
    let world = universe.world();
    let comm = Arc::new(MpiComm {
        rank: world.rank() as usize,
        size: world.size() as usize,
        world: Mutex::new(world),
    });
    install_abort_hook(comm.rank);
    super::set_world(comm);
    Some(MpiSession {
        _universe: universe,
    })
}

/// Chain a panic hook that, after the usual message, aborts the whole MPI job.
fn install_abort_hook(rank: usize) {
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        previous(info);
        eprintln!("medial-stream: rank {rank} panicked: aborting the MPI job");
        abort_world(101);
    }));
}

fn abort_world(code: i32) -> ! {
    // SAFETY: MPI is initialised (this is only reachable through an MpiComm or its hook);
    // MPI_Abort on MPI_COMM_WORLD does not return.
    unsafe {
        mpi::ffi::MPI_Abort(mpi::ffi::RSMPI_COMM_WORLD, code);
    }
    std::process::exit(code)
}

impl MpiComm {
    fn lock(&self) -> std::sync::MutexGuard<'_, SimpleCommunicator> {
        // A poisoned lock means a panic, which has aborted the job already.
        self.world.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Comm for MpiComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn barrier(&self) {
        self.lock().barrier();
    }
    fn allreduce_sum_f64(&self, buf: &mut [f64]) {
        let send = buf.to_vec();
        self.lock()
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
    }
    fn allgatherv_f64(&self, local: &[f64], counts: &[usize]) -> Vec<f64> {
        assert_eq!(counts.len(), self.size, "allgatherv: one count per rank");
        assert_eq!(counts[self.rank], local.len(), "allgatherv: own count");
        let c: Vec<Count> = counts
            .iter()
            .map(|&n| Count::try_from(n).expect("allgatherv: a slice above 2^31 elements"))
            .collect();
        let displs: Vec<Count> = c
            .iter()
            .scan(0 as Count, |acc, &n| {
                let d = *acc;
                *acc += n;
                Some(d)
            })
            .collect();
        let mut out = vec![0.0f64; counts.iter().sum()];
        {
            let mut part = PartitionMut::new(&mut out[..], &c[..], &displs[..]);
            self.lock().all_gather_varcount_into(local, &mut part);
        }
        out
    }
    fn broadcast_bytes(&self, root: usize, buf: &mut Vec<u8>) {
        let world = self.lock();
        let proc = world.process_at_rank(root as i32);
        let mut len = buf.len() as u64;
        proc.broadcast_into(&mut len);
        buf.resize(len as usize, 0);
        if len > 0 {
            proc.broadcast_into(&mut buf[..]);
        }
    }
    fn abort(&self, code: i32) -> ! {
        abort_world(code)
    }
    fn describe(&self) -> String {
        format!("rank {} of {} (MPI)", self.rank, self.size)
    }
}
