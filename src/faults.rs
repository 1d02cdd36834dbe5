//! Fault injection for the crash tests (issue #6 "Must show"; docs/method.md §12).
//!
//! The code calls [`checkpoint`] at the points where a crash matters: around the rename of
//! every atomic write, around every manifest save, between stages, after each kernel block,
//! inside the Lanczos loop, after each reconstruction tile. Checkpoints are numbered from 1
//! in the order the process reaches them; with `MEDIAL_STREAM_KILL_AT=N` in the environment
//! the process sends itself SIGKILL at checkpoint `N` — the hardest crash there is (no
//! destructor, no flush, no signal handler), and at a point that is the same in every run of
//! the same job, so a test needs no sleeps. `MEDIAL_STREAM_CHECKPOINTS=1` prints every
//! checkpoint as `checkpoint N LABEL` on stderr, so that a test can see where each number
//! falls.
//!
//! With neither variable set a checkpoint costs one read of an initialised `OnceLock` and a
//! branch: the environment is read once per process.
//!
//! Checkpoints are only placed where the calling code is sequential, so the numbering does not
//! depend on the thread count; and while fault injection is on, the stages run one at a time
//! ([`active`]), so it does not depend on the schedule either.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// Environment variable: kill the process at this checkpoint number (1-based).
pub const KILL_AT_VAR: &str = "MEDIAL_STREAM_KILL_AT";
/// Environment variable: print every checkpoint on stderr when set to `1`.
pub const TRACE_VAR: &str = "MEDIAL_STREAM_CHECKPOINTS";
/// Environment variable `RANK:N`: panic at checkpoint `N` on MPI rank `RANK` only (the other
/// ranks go on, into a collective the panicking rank never reaches): what the `MPI_Abort`
/// panic hook of [`crate::cluster`] is for, tested by `.ci/cluster`.
pub const PANIC_AT_VAR: &str = "MEDIAL_STREAM_PANIC_AT";

/// Environment variable: stop the process with SIGSTOP at this checkpoint number, so that a
/// test can act while a run is part-way (and holds its run directory's lock), then let it go
/// on with SIGCONT.
pub const STOP_AT_VAR: &str = "MEDIAL_STREAM_STOP_AT";

#[derive(Debug, Clone, Copy)]
struct Plan {
    kill_at: Option<u64>,
    stop_at: Option<u64>,
    panic_at: Option<(usize, u64)>,
    trace: bool,
}

static PLAN: OnceLock<Option<Plan>> = OnceLock::new();
static COUNT: AtomicU64 = AtomicU64::new(0);

fn plan() -> Option<Plan> {
    *PLAN.get_or_init(|| {
        let number = |var: &str| {
            std::env::var(var)
                .ok()
                .and_then(|v| v.trim().parse::<u64>().ok())
                .filter(|&n| n > 0)
        };
        let (kill_at, stop_at) = (number(KILL_AT_VAR), number(STOP_AT_VAR));
        let trace = std::env::var(TRACE_VAR).is_ok_and(|v| v == "1");
        let panic_at = std::env::var(PANIC_AT_VAR).ok().and_then(|v| {
            let (rank, n) = v.trim().split_once(':')?;
            Some((rank.parse().ok()?, n.parse().ok()?))
        });
        (kill_at.is_some() || stop_at.is_some() || panic_at.is_some() || trace).then_some(Plan {
            kill_at,
            stop_at,
            panic_at,
            trace,
        })
    })
}

/// A point where a crash is interesting; `label` says where (for the trace).
///
/// Kills the process with SIGKILL when this is checkpoint number `MEDIAL_STREAM_KILL_AT`.
#[inline]
pub fn checkpoint(label: &str) {
    if let Some(p) = plan() {
        hit(p, label);
    }
}

/// [`checkpoint`] about a file: the trace names the file as well.
#[inline]
pub fn checkpoint_file(label: &str, path: &std::path::Path) {
    if let Some(p) = plan() {
        hit(p, &format!("{label} {}", path.display()));
    }
}

#[cold]
fn hit(p: Plan, label: &str) {
    let n = COUNT.fetch_add(1, Ordering::SeqCst) + 1;
    if p.trace {
        eprintln!("checkpoint {n} {label}");
    }
    if p.kill_at == Some(n) {
        if p.trace {
            eprintln!("checkpoint {n}: killing the process");
        }
        kill_self();
    }
    if p.stop_at == Some(n) {
        stop_self();
    }
    if let Some((rank, at)) = p.panic_at {
        if at == n && crate::cluster::world().rank() == rank {
            panic!("fault injection: rank {rank} panics at checkpoint {n} ({label})");
        }
    }
}

/// Whether fault injection (or its trace) is on in this process. The stage graph then runs
/// its stages one at a time ([`crate::pipeline::dag`]), so that checkpoint numbers, which
/// count across the whole process, stay the same from run to run.
pub fn active() -> bool {
    plan().is_some()
}

/// Checkpoints reached so far by this process (0 while fault injection is off).
pub fn count() -> u64 {
    COUNT.load(Ordering::SeqCst)
}

#[cfg(unix)]
fn kill_self() -> ! {
    // SAFETY: getpid and kill have no preconditions; SIGKILL cannot be caught, so kill does
    // not return when it succeeds.
    unsafe {
        libc::kill(libc::getpid(), libc::SIGKILL);
    }
    std::process::abort()
}

#[cfg(not(unix))]
fn kill_self() -> ! {
    std::process::abort()
}

#[cfg(unix)]
fn stop_self() {
    // SAFETY: as in `kill_self`; SIGSTOP suspends the process until a SIGCONT.
    unsafe {
        libc::kill(libc::getpid(), libc::SIGSTOP);
    }
}

#[cfg(not(unix))]
fn stop_self() {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoints_are_free_and_silent_without_the_variables() {
        // The test binary runs without MEDIAL_STREAM_KILL_AT (a set variable would kill it).
        if std::env::var_os(KILL_AT_VAR).is_some() || std::env::var_os(TRACE_VAR).is_some() {
            return;
        }
        for _ in 0..1000 {
            checkpoint("test");
        }
        assert_eq!(count(), 0, "nothing is counted when fault injection is off");
    }
}
