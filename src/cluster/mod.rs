//! Running one job as several processes ("ranks") of an MPI job, launched by `mpirun` or by
//! Slurm's `srun`.
//!
//! The pipeline talks to the other ranks only through the small [`Comm`] trait. Its default,
//! [`Local`], is one process: every collective is a no-op and nothing here needs MPI. The
//! `mpi` cargo feature adds `mpi::MpiComm` (the `mpi` crate on the system's OpenMPI);
//! [`threads::ThreadComm`] runs ranks as threads of one process, for tests.
//!
//! How the work is split (the design SLEPc and Trilinos use for distributed Lanczos):
//! - the kernel's row block `b` is evaluated by rank [`owner`]`(b, R)`; every rank publishes
//!   its chunks by rename into the shared run directory; rank 0 alone writes the manifest and
//!   assembles the full rows after a barrier;
//! - the eigen stage's operator rows and Lanczos basis rows are split the same way: each rank
//!   holds and multiplies the rows of its own chunks; the small projected problems are
//!   replicated; every sum over rows (Gram blocks, norms, residuals) is a per-chunk partial,
//!   gathered ([`Comm::allgatherv_f64`]) and added in chunk order
//!   ([`crate::stages::eigen::lanczos`]);
//! - every other stage runs on rank 0; the others wait and then load its committed outputs.
//!
//! So no floating-point sum depends on the number of ranks: a row's value is one rank's
//! sequential sum, and a sum over rows is added in the fixed order of the chunks, whoever
//! holds them; the outputs are the same bits for any number of ranks.
//! [`Comm::allreduce_sum_f64`] is only used where each element has at most one non-zero
//! contribution (or integer values), where the sum is exact in any order.

mod gather;
pub mod submit;
pub mod threads;

pub use gather::{gather_owned, split_rows, SPLIT_BLOCK};

#[cfg(feature = "mpi")]
pub mod mpi;

#[cfg(test)]
mod split_tests;

use std::sync::{Arc, OnceLock};

use serde::de::DeserializeOwned;
use serde::Serialize;

/// The collectives the pipeline needs. Every rank must call the same collectives in the same
/// order (the MPI rule); [`Comm::rank`] and [`Comm::size`] are local.
pub trait Comm: Send + Sync {
    /// This process's rank, `0..size`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn size(&self) -> usize;
    /// Wait until every rank has arrived.
    fn barrier(&self);
    /// Element-wise sum over all ranks, in place. Exact (order-independent) only when each
    /// element has at most one non-zero contribution or all values are small integers.
    fn allreduce_sum_f64(&self, buf: &mut [f64]);
    /// Every rank's `local` concatenated in rank order; `counts[r]` is rank `r`'s length
    /// (the same `counts` on every rank, `counts[rank] == local.len()`).
    fn allgatherv_f64(&self, local: &[f64], counts: &[usize]) -> Vec<f64>;
    /// Replace `buf` on every rank by rank `root`'s `buf` (lengths may differ beforehand).
    fn broadcast_bytes(&self, root: usize, buf: &mut Vec<u8>);
    /// End the whole job now with exit code `code` (`MPI_Abort`); callable from any thread,
    /// also while another thread is inside a collective.
    fn abort(&self, code: i32) -> !;
    /// A short description for logs, e.g. `rank 2 of 3 (MPI)`.
    fn describe(&self) -> String {
        format!("rank {} of {}", self.rank(), self.size())
    }
}

/// One process: rank 0 of 1.
#[derive(Debug, Clone, Copy, Default)]
pub struct Local;

impl Comm for Local {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn barrier(&self) {}
    fn allreduce_sum_f64(&self, _buf: &mut [f64]) {}
    fn allgatherv_f64(&self, local: &[f64], counts: &[usize]) -> Vec<f64> {
        assert_eq!(counts, [local.len()], "allgatherv: counts of a single rank");
        local.to_vec()
    }
    fn broadcast_bytes(&self, root: usize, _buf: &mut Vec<u8>) {
        assert_eq!(root, 0, "broadcast: a single rank has only rank 0");
    }
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
    fn describe(&self) -> String {
        "one process".into()
    }
}

static WORLD: OnceLock<Arc<dyn Comm>> = OnceLock::new();

/// Install the process's communicator (once, at start-up, before any run).
/// Returns `false` if one was installed already (the first one stays).
pub fn set_world(comm: Arc<dyn Comm>) -> bool {
    WORLD.set(comm).is_ok()
}

/// The process's communicator: the one given to [`set_world`], else [`Local`].
pub fn world() -> Arc<dyn Comm> {
    WORLD.get().cloned().unwrap_or_else(|| Arc::new(Local))
}

/// The rank that owns row block (or chunk) `block` among `size` ranks: round robin, so that
/// blocks of similar cost (neighbouring rows) are spread over all ranks.
pub fn owner(block: usize, size: usize) -> usize {
    block % size.max(1)
}

/// Rank `root`'s `value` on every rank (others pass `None`), through JSON bytes.
///
/// # Panics
/// When `root` passes `None` or the bytes do not decode: both broken invariants.
pub fn broadcast_json<T: Serialize + DeserializeOwned>(
    comm: &dyn Comm,
    root: usize,
    value: Option<T>,
) -> T {
    if comm.size() == 1 {
        return value.expect("the root rank provides the value");
    }
    let mut buf = if comm.rank() == root {
        serde_json::to_vec(value.as_ref().expect("the root rank provides the value"))
            .expect("broadcast values serialise")
    } else {
        Vec::new()
    };
    comm.broadcast_bytes(root, &mut buf);
    match value {
        Some(v) if comm.rank() == root => v,
        _ => serde_json::from_slice(&buf).expect("broadcast bytes decode"),
    }
}

/// Rank 0's outcome of a step only it runs, on every rank: `Ok` everywhere, or on the other
/// ranks `Err(wrap(message))` of rank 0's error (rank 0 keeps its own error).
///
/// # Errors
/// Rank 0's error.
pub fn share_outcome<T>(
    comm: &dyn Comm,
    outcome: crate::Result<T>,
    wrap: impl FnOnce(String) -> crate::Error,
) -> crate::Result<T> {
    if comm.size() == 1 {
        return outcome;
    }
    let msg = match (&outcome, comm.rank()) {
        (Err(e), 0) => Some(Some(e.to_string())),
        (Ok(_), 0) => Some(None),
        _ => None,
    };
    let shared: Option<String> = broadcast_json(comm, 0, msg);
    match (outcome, shared) {
        (Err(e), _) => Err(e),
        (Ok(v), None) => Ok(v),
        (Ok(_), Some(m)) => Err(wrap(format!("rank 0 failed: {m}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_is_one_rank_and_collectives_are_identities() {
        let c = Local;
        assert_eq!((c.rank(), c.size()), (0, 1));
        let mut v = vec![1.5, -2.0];
        c.allreduce_sum_f64(&mut v);
        assert_eq!(v, [1.5, -2.0]);
        assert_eq!(c.allgatherv_f64(&v, &[2]), v);
        assert_eq!(broadcast_json(&c, 0, Some(7u32)), 7);
        assert_eq!(owner(5, 1), 0);
    }

    #[test]
    fn owner_is_round_robin() {
        let owners: Vec<usize> = (0..7).map(|b| owner(b, 3)).collect();
        assert_eq!(owners, [0, 1, 2, 0, 1, 2, 0]);
    }
}
