//! [`ThreadComm`]: `R` ranks as threads of one process, so that the rank split of the
//! pipeline can be tested (`R = 1, 2, 3` give identical bytes) without MPI.
//!
//! Every collective is "deposit, wait, read, wait": each rank puts its contribution in its
//! slot, a barrier makes all slots visible, each rank reads what it needs, and a second barrier
//! frees the slots for the next collective.

use std::sync::{Arc, Barrier, Mutex};

use super::Comm;

struct Shared {
    barrier: Barrier,
    slots: Mutex<Vec<Vec<u8>>>,
}

/// One rank of an in-process group made by [`ThreadComm::group`].
pub struct ThreadComm {
    rank: usize,
    size: usize,
    shared: Arc<Shared>,
}

impl ThreadComm {
    /// `size` communicators, one per rank (hand each to its own thread).
    pub fn group(size: usize) -> Vec<ThreadComm> {
        assert!(size >= 1, "a group has at least one rank");
        let shared = Arc::new(Shared {
            barrier: Barrier::new(size),
            slots: Mutex::new(vec![Vec::new(); size]),
        });
        (0..size)
            .map(|rank| ThreadComm {
                rank,
                size,
                shared: shared.clone(),
            })
            .collect()
    }

    /// Deposit `mine`, then hand every rank's deposit (in rank order) to `read`.
    fn exchange<T>(&self, mine: Vec<u8>, read: impl FnOnce(&[Vec<u8>]) -> T) -> T {
        self.shared.slots.lock().expect("slots lock")[self.rank] = mine;
        self.shared.barrier.wait();
        let out = read(&self.shared.slots.lock().expect("slots lock"));
        self.shared.barrier.wait();
        out
    }
}

fn to_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_bytes(b: &[u8]) -> impl Iterator<Item = f64> + '_ {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
}

impl Comm for ThreadComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn barrier(&self) {
        self.shared.barrier.wait();
    }
    fn allreduce_sum_f64(&self, buf: &mut [f64]) {
        let summed = self.exchange(to_bytes(buf), |slots| {
            let mut acc = vec![0.0; buf.len()];
            for s in slots {
                for (a, x) in acc.iter_mut().zip(from_bytes(s)) {
                    *a += x;
                }
            }
            acc
        });
        buf.copy_from_slice(&summed);
    }
    fn allgatherv_f64(&self, local: &[f64], counts: &[usize]) -> Vec<f64> {
        assert_eq!(counts.len(), self.size, "allgatherv: one count per rank");
        assert_eq!(counts[self.rank], local.len(), "allgatherv: own count");
        self.exchange(to_bytes(local), |slots| {
            slots.iter().flat_map(|s| from_bytes(s)).collect()
        })
    }
    fn broadcast_bytes(&self, root: usize, buf: &mut Vec<u8>) {
        let mine = if self.rank == root {
            buf.clone()
        } else {
            Vec::new()
        };
        *buf = self.exchange(mine, |slots| slots[root].clone());
    }
    fn abort(&self, code: i32) -> ! {
        panic!(
            "rank {} aborted the thread group with code {code}",
            self.rank
        )
    }
}

/// Run `f(comm)` on `size` threads, one per rank, and return the results in rank order.
pub fn run_ranks<T: Send>(size: usize, f: impl Fn(Arc<dyn Comm>) -> T + Sync) -> Vec<T> {
    let comms = ThreadComm::group(size);
    std::thread::scope(|s| {
        let handles: Vec<_> = comms
            .into_iter()
            .map(|c| {
                let f = &f;
                s.spawn(move || f(Arc::new(c)))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("rank thread panicked"))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cluster::{broadcast_json, share_outcome};

    #[test]
    fn collectives_agree_on_every_rank() {
        for size in 1..=3 {
            let out = run_ranks(size, |c| {
                let r = c.rank() as f64;
                let mut sum = vec![r, 1.0];
                c.allreduce_sum_f64(&mut sum);
                let counts: Vec<usize> = (0..c.size()).map(|q| q + 1).collect();
                let local = vec![r; c.rank() + 1];
                let gathered = c.allgatherv_f64(&local, &counts);
                let b: String =
                    broadcast_json(c.as_ref(), 0, (c.rank() == 0).then(|| "hello".to_string()));
                c.barrier();
                (sum, gathered, b)
            });
            let n = size as f64;
            let want_gather: Vec<f64> = (0..size).flat_map(|q| vec![q as f64; q + 1]).collect();
            for (sum, gathered, b) in out {
                assert_eq!(sum, [n * (n - 1.0) / 2.0, n]);
                assert_eq!(gathered, want_gather);
                assert_eq!(b, "hello");
            }
        }
    }

    #[test]
    fn a_root_failure_reaches_every_rank() {
        let out = run_ranks(3, |c| {
            let mine: crate::Result<()> = if c.rank() == 0 {
                Err(crate::Error::config("x", "broken"))
            } else {
                Ok(())
            };
            share_outcome(c.as_ref(), mine, |m| crate::Error::config("y", m))
                .unwrap_err()
                .to_string()
        });
        assert!(out[0].contains("`x`: broken"), "{}", out[0]);
        for o in &out[1..] {
            assert!(o.contains("rank 0 failed") && o.contains("broken"), "{o}");
        }
    }
}
