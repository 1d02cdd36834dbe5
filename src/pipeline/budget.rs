//! The job's memory budget ([`MemoryBudget`]): what the stages computing at the same time
//! reserve and the runner holds, the allocator tuning that makes freed memory leave the
//! process so that the budget bounds the process and not only the reservations, and the
//! process's peak resident set as the run report gives it.

use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};

use crate::error::{Error, Result};

/// The process's peak resident set size so far (`VmHWM` of /proc/self/status), in bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The job's memory budget, shared by the stages that compute at the same time and the
/// values the runner keeps for later stages.
///
/// The budget is split three ways ([`plan_share`], [`process_share`]): budget-derived plans
/// (the kernel's blocks; the eigen stage's basis and operator) take at most three quarters;
/// an eighth is held throughout for the process itself (its heap before the job, the stage
/// threads' stacks, the allocator's free lists: 15 MiB beside a 79 MiB heap at 128 MiB); the
/// last eighth is room for the stage values the runner holds ([`Runner::hold`]).
pub(super) struct MemoryBudget {
    total: u64,
    usage: Mutex<Usage>,
    freed: Condvar,
}

/// Bytes of a [`MemoryBudget`] in use.
#[derive(Debug, Default)]
struct Usage {
    /// Reserved by the stages computing now.
    computing: u64,
    /// Held: the process's share (until the run ends) and the values kept for the stages that
    /// read them (until the last of them has ended).
    held: u64,
}

/// Bytes of a [`MemoryBudget`] held by a computing stage, given back on drop.
pub(super) struct Reservation<'a> {
    budget: &'a MemoryBudget,
    bytes: u64,
}

/// What a budget-derived plan may take of a budget of `total` bytes (see `MemoryBudget`).
pub fn plan_share(total: u64) -> u64 {
    total / 4 * 3
}

/// What the budget keeps for the process outside any stage (see `MemoryBudget`).
pub fn process_share(total: u64) -> u64 {
    total / 8
}

impl MemoryBudget {
    pub(super) fn new(total: u64) -> MemoryBudget {
        MemoryBudget {
            total,
            usage: Mutex::new(Usage {
                computing: 0,
                held: process_share(total),
            }),
            freed: Condvar::new(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Usage> {
        self.usage.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Reserve `bytes` for `stage`, waiting while the stages computing now hold too much;
    /// an error when the budget, less what is held until the end, cannot give them at all.
    pub(super) fn reserve(&self, stage: &str, bytes: u64) -> Result<Reservation<'_>> {
        // What earlier stages freed is given back before this one counts on its share.
        return_freed_memory();
        let mut usage = self.lock();
        loop {
            let available = self.total.saturating_sub(usage.held);
            if bytes > available {
                return Err(Error::Budget {
                    stage: stage.into(),
                    requested: bytes,
                    available,
                });
            }
            if usage.computing + bytes <= available {
                break;
            }
            usage = self
                .freed
                .wait(usage)
                .unwrap_or_else(PoisonError::into_inner);
        }
        usage.computing += bytes;
        Ok(Reservation {
            budget: self,
            bytes,
        })
    }

    /// The budget less what is held now: the most a stage can reserve.
    pub(super) fn available(&self) -> u64 {
        self.total.saturating_sub(self.lock().held)
    }

    /// Count `bytes` as held, until [`MemoryBudget::release`] gives them back.
    pub(super) fn hold(&self, bytes: u64) {
        self.lock().held += bytes;
        // A waiting stage may now never fit: wake it to find out.
        self.freed.notify_all();
    }

    /// Stop counting `bytes` of what [`MemoryBudget::hold`] counted: the value was dropped.
    pub(super) fn release(&self, bytes: u64) {
        {
            let mut usage = self.lock();
            usage.held = usage.held.saturating_sub(bytes);
        }
        // A waiting stage may fit now.
        self.freed.notify_all();
    }
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        self.budget.lock().computing -= self.bytes;
        self.budget.freed.notify_all();
    }
}

/// Hand the memory that finished stages freed back to the system. glibc keeps freed blocks
/// in its per-thread arenas (the rayon workers each have one), so without this the resident
/// set after a stage can stay near that stage's peak, under the next stage's reservation,
/// and the budget would bound the reservations but not the process.
pub(super) fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `malloc_trim` only releases free memory of the allocator's arenas; it has no
    // preconditions.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Make glibc give freed memory back to the system promptly, process-wide.
///
/// Left alone, glibc raises its mmap threshold to the size of each large block freed (up to
/// 32 MiB) and its trim threshold to twice that (64 MiB), so after the first few row-block
/// buffers come and go, freed memory stays resident in the arenas under the next stage's
/// reservation. Setting the mmap threshold explicitly turns that adjustment off and keeps
/// the trim threshold at its 128 KiB default. 32 MiB, the most the adjustment would reach,
/// keeps the blocks below it in the arenas, where fresh `mmap`s would fault their pages in
/// again on every use (at 1 MiB that tripled the system time). Measured at 20k points and a
/// 128 MiB budget: peak anonymous memory 117 -> 94 MiB for a live heap peak of 79 MiB, wall
/// ratio 1.01; 2M points, 4 GiB: peak RSS 394 -> 378 MiB, wall ratio 0.98
/// (`benches/README.md`).
pub(super) fn return_large_blocks_on_free() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only changes the allocator's tuning; M_MMAP_THRESHOLD accepts any value
    // up to 32 MiB.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
    }
}

#[cfg(test)]
mod budget_tests {
    use super::*;

    #[test]
    fn a_reservation_gets_the_budget_less_what_is_held() {
        let budget = MemoryBudget::new(800);
        // The process's share (an eighth) is held from the start.
        let err = budget
            .reserve("kernel", 701)
            .err()
            .expect("over the budget");
        assert!(
            matches!(
                err,
                Error::Budget {
                    requested: 701,
                    available: 700,
                    ..
                }
            ),
            "{err}"
        );
        drop(budget.reserve("kernel", 700).expect("fits"));
        budget.hold(200);
        let err = budget.reserve("eigen", 501).err().expect("over the budget");
        assert!(matches!(err, Error::Budget { available: 500, .. }), "{err}");
        drop(budget.reserve("eigen", 500).expect("fits"));
        // A released value leaves its room to the next stage.
        budget.release(200);
        drop(budget.reserve("segment", 700).expect("fits once released"));
    }

    #[test]
    fn a_waiting_stage_fails_once_what_is_held_leaves_it_no_room() {
        let budget = MemoryBudget::new(800);
        let first = budget.reserve("kernel", 400).unwrap();
        std::thread::scope(|s| {
            // 400 + 550 > 700: it waits for the kernel, if it starts before the hold.
            let waiting = s.spawn(|| budget.reserve("eigen", 550).map(|r| r.bytes));
            budget.hold(200);
            drop(first);
            let got = waiting.join().unwrap();
            assert!(
                matches!(
                    got,
                    Err(Error::Budget {
                        requested: 550,
                        available: 500,
                        ..
                    })
                ),
                "{got:?}"
            );
        });
        assert_eq!(budget.lock().computing, 0);
    }
}
