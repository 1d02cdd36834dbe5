//! Measured peak heap of the memory-hungry steps against the estimates the runner budgets
//! with. Its own test binary because it installs a counting global allocator: every
//! allocation of every thread is counted, so the tests here run one at a time (`SERIAL`).
//!
//! A step whose estimate is below what it really allocates would let a job exceed its memory
//! budget; one far above it would refuse jobs that fit. Each test bounds both sides.

use std::sync::Mutex;

use medial_stream::stages::eigen::{
    block_lanczos, estimate_bytes, BlockOperator, CsrOperator, LanczosParams,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[path = "support/counting.rs"]
mod counting;
use counting::{peak_of, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The tests here measure the whole process: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// `S` of a random sparse symmetric graph with a ring through all points (connected).
fn operator(n: usize, seed: u64) -> CsrOperator {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Vec::new();
    for i in 0..n as u32 {
        let ring = (i + 1) % n as u32;
        t.push((i, ring, 1.0));
        t.push((ring, i, 1.0));
        for _ in 0..4 {
            let j = rng.random_range(0..n as u32);
            if j != i {
                let w: f64 = rng.random();
                t.push((i, j, w));
                t.push((j, i, w));
            }
        }
    }
    CsrOperator::from_triplets(n, &t)
        .unwrap()
        .normalized()
        .unwrap()
}

#[test]
fn block_lanczos_allocates_within_its_estimate() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let op = operator(6000, 7);
    for (count, block_size) in [(40, 4), (80, 8)] {
        let params = LanczosParams {
            count,
            block_size,
            tolerance: 1e-8,
            seed: 1,
            ..Default::default()
        };
        let (peak, result) = peak_of(|| block_lanczos(&op, &params).unwrap());
        // Converged through a verification cycle: two true-residual checks, whose Ritz
        // vectors must not both be alive.
        assert!(
            result.converged && result.restarts >= 2,
            "{} restarts",
            result.restarts
        );
        drop(result);
        let estimate = estimate_bytes(op.dim(), &params) as usize;
        assert!(
            peak <= estimate,
            "k {count}, b {block_size}: the solver allocated {peak} bytes, over its estimate {estimate}"
        );
        assert!(
            peak as f64 >= 0.9 * estimate as f64,
            "k {count}, b {block_size}: the solver allocated {peak} bytes, far below its estimate {estimate}"
        );
    }
}
