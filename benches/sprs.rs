//! The eigensolver's block multiply against sprs (issue 18: does sprs earn a place in the
//! product's hot loop?). One pass of `y = S x` for a block of 8 vectors, the Lanczos block
//! size, on an in-memory CSR matrix: ours (`CsrOperator::apply`, row blocks on the job's
//! rayon pool, fixed summation order) against sprs's `mul_acc_mat_vec_csr` over the same
//! arrays through `CsrOperator::as_sprs` (no copy), once per vector, and against sprs's own
//! threads (`multi_thread`, 8 vectors one after another). Prints each time and the ratio
//! sprs / ours (> 1: ours is faster).
//!
//! `cargo bench --bench sprs`; `MS_SPRS_N` rows (20000), `MS_SPRS_PER_ROW` random partners
//! per row (140, so ~280 entries a row, the medial kernel's density at 20k points), runs
//! `MS_BENCH_RUNS` (7).

mod common;

use faer::Mat;
use medial_stream::stages::eigen::{BlockOperator, CsrOperator};
use rand::{Rng, SeedableRng};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    common::print_machine("sprs");
    let n = env("MS_SPRS_N", 20_000);
    let per_row = env("MS_SPRS_PER_ROW", 140);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut t = Vec::with_capacity(n * (2 * per_row + 1));
    for i in 0..n as u32 {
        t.push((i, i, 1.0));
        for _ in 0..per_row {
            let j = rng.random_range(0..n as u32);
            let v: f64 = rng.random();
            t.push((i, j, v));
            t.push((j, i, v));
        }
    }
    let op = CsrOperator::from_triplets(n, &t).unwrap();
    drop(t);
    let view = op.as_sprs().expect("sorted rows");
    let b = 8;
    let x = Mat::<f64>::from_fn(n, b, |i, j| ((i * 7 + j * 13) % 101) as f64 / 101.0);
    let columns: Vec<Vec<f64>> = (0..b)
        .map(|j| (0..n).map(|i| x[(i, j)]).collect())
        .collect();
    let mut y = Mat::<f64>::zeros(n, b);
    let runs = common::runs(7);
    println!("n {n}, {} entries, block of {b} vectors", op.nnz());

    let (ours, ()) = common::time(runs, || op.apply(x.as_ref(), y.as_mut()).unwrap());
    let mut out = vec![vec![0.0; n]; b];
    let (theirs, ()) = common::time(runs, || {
        for (xj, yj) in columns.iter().zip(out.iter_mut()) {
            yj.iter_mut().for_each(|v| *v = 0.0);
            sprs::prod::mul_acc_mat_vec_csr(view, &xj[..], &mut yj[..]);
        }
    });
    // The same products, so that the times compare the same work.
    let worst = (0..b)
        .flat_map(|j| (0..n).map(move |i| (i, j)))
        .map(|(i, j)| (out[j][i] - y[(i, j)]).abs())
        .fold(0.0, f64::max);
    println!(
        "ours  (CsrOperator::apply, 8 vectors a pass):   {}",
        ours.show()
    );
    println!(
        "sprs  (mul_acc_mat_vec_csr, one vector a call): {}",
        theirs.show()
    );
    println!(
        "ratio sprs / ours: {:.2} (median wall); largest difference {worst:.1e}",
        theirs.median() / ours.median()
    );
}
