//! Tests of the eigen stage against faer's dense self-adjoint eigendecomposition.

use std::sync::atomic::{AtomicUsize, Ordering};

use faer::{Mat, MatMut, MatRef, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::error::{Error, Result};

// ---------------------------------------------------------------- test problems

/// A random sparse symmetric matrix, about `2 per_row` entries a row, scaled to norm ≲ 1.
fn random_symmetric(n: usize, per_row: usize, seed: u64) -> CsrOperator {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = 1.0 / (3.0 * (per_row as f64).sqrt());
    let mut t = Vec::new();
    for i in 0..n as u32 {
        t.push((i, i, scale * (rng.random::<f64>() * 2.0 - 1.0)));
        for _ in 0..per_row {
            let j = rng.random_range(0..n as u32);
            let v = scale * (rng.random::<f64>() * 2.0 - 1.0);
            t.push((i, j, v));
            t.push((j, i, v));
        }
    }
    CsrOperator::from_triplets(n, &t).unwrap()
}

/// `W` of a random graph made of connected components of the given sizes: a ring inside each
/// component (so it is connected) plus random non-negative edges inside it.
fn graph_weights(sizes: &[usize], per_row: usize, seed: u64) -> (usize, Vec<(u32, u32, f64)>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Vec::new();
    let mut base = 0u32;
    for &s in sizes {
        let s32 = s as u32;
        let edge = |i: u32, j: u32, w: f64, t: &mut Vec<_>| {
            t.push((base + i, base + j, w));
            t.push((base + j, base + i, w));
        };
        for i in 0..s32 {
            let w = 0.5 + 0.5 * rng.random::<f64>();
            edge(i, (i + 1) % s32, w, &mut t);
            for _ in 0..per_row {
                let j = rng.random_range(0..s32);
                if j != i {
                    let w = rng.random::<f64>();
                    edge(i, j, w, &mut t);
                }
            }
        }
        base += s32;
    }
    (base as usize, t)
}

/// `S = D^{-1/2} W D^{-1/2}` of a random graph with the given component sizes.
pub(super) fn normalized_graph(sizes: &[usize], per_row: usize, seed: u64) -> CsrOperator {
    let (n, t) = graph_weights(sizes, per_row, seed);
    CsrOperator::from_triplets(n, &t)
        .unwrap()
        .normalized()
        .unwrap()
}

/// A nearly bipartite graph: strong edges between the two halves, weak ones inside a half,
/// so the bottom eigenvalue of `S` is close to −1.
fn near_bipartite(n: usize, seed: u64) -> CsrOperator {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let h = (n / 2) as u32;
    let mut t = Vec::new();
    let mut edge = |i: u32, j: u32, w: f64| {
        t.push((i, j, w));
        t.push((j, i, w));
    };
    for i in 0..h {
        edge(i, h + i, 1.0);
        edge(i, h + (i + 1) % h, 1.0);
        for _ in 0..4 {
            edge(i, h + rng.random_range(0..h), rng.random::<f64>());
        }
        let j = rng.random_range(0..h);
        if j != i {
            edge(i, j, 2e-3 * rng.random::<f64>());
            edge(h + i, h + j, 2e-3 * rng.random::<f64>());
        }
    }
    CsrOperator::from_triplets(2 * h as usize, &t)
        .unwrap()
        .normalized()
        .unwrap()
}

/// `A = G diag(spectrum) Gᵀ` with `G` two layers of disjoint random Givens rotations: sparse
/// (≤ 16 entries a row) with exactly the prescribed eigenvalues.
fn rotated_diagonal(spectrum: &[f64], seed: u64) -> CsrOperator {
    let n = spectrum.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Mat::<f64>::identity(n, n);
    for _ in 0..2 {
        let mut perm: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            perm.swap(i, rng.random_range(0..=i));
        }
        let mut layer = Mat::<f64>::identity(n, n);
        for p in perm.chunks_exact(2) {
            let a = rng.random::<f64>() * std::f64::consts::PI;
            let (s, c) = a.sin_cos();
            layer[(p[0], p[0])] = c;
            layer[(p[0], p[1])] = -s;
            layer[(p[1], p[0])] = s;
            layer[(p[1], p[1])] = c;
        }
        g = &layer * &g;
    }
    let d = Mat::<f64>::from_fn(n, n, |i, j| if i == j { spectrum[i] } else { 0.0 });
    let a = &(&g * &d) * g.transpose();
    let mut t = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let v = 0.5 * (a[(i, j)] + a[(j, i)]);
            if v != 0.0 {
                t.push((i as u32, j as u32, v));
            }
        }
    }
    CsrOperator::from_triplets(n, &t).unwrap()
}

// ---------------------------------------------------------------- the oracle and the checks

fn dense(op: &CsrOperator) -> Mat<f64> {
    let n = op.dim();
    let mut a = Mat::<f64>::zeros(n, n);
    for i in 0..n {
        let (c, v) = op.row(i);
        for (&j, &x) in c.iter().zip(v) {
            a[(i, j as usize)] += x;
        }
    }
    a
}

/// All eigenpairs of `a`, eigenvalues descending.
fn oracle(a: &Mat<f64>) -> (Vec<f64>, Mat<f64>) {
    let n = a.nrows();
    let e = a.self_adjoint_eigen(Side::Lower).unwrap();
    let values = (0..n).rev().map(|i| e.S().column_vector()[i]).collect();
    let vectors = Mat::from_fn(n, n, |i, j| e.U()[(i, n - 1 - j)]);
    (values, vectors)
}

fn params(count: usize, block_size: usize, tolerance: f64) -> LanczosParams {
    LanczosParams {
        count,
        block_size,
        tolerance,
        seed: 7,
        ..LanczosParams::default()
    }
}

/// Frobenius norm of a column range of `m`.
fn frob(m: MatRef<'_, f64>) -> f64 {
    let mut s = 0.0;
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            s += m[(i, j)] * m[(i, j)];
        }
    }
    s.sqrt()
}

/// Check `res` against the dense oracle: values, independent residuals, orthonormality, and
/// the subspace of every group of eigenvalues separated by `group_gap` from the rest (Davis–
/// Kahan: `‖sin Θ‖_F ≤ ‖A X − X Θ‖_F / δ`). Returns the oracle values.
fn check(op: &CsrOperator, res: &EigenResult, k: usize, tol: f64, value_tol: f64) -> Vec<f64> {
    let a = dense(op);
    let n = a.nrows();
    let (ev, evec) = oracle(&a);
    assert!(
        res.converged,
        "not converged: residuals {:?}",
        res.residuals
    );
    assert_eq!(res.values.len(), k);
    assert_eq!(res.vectors.nrows(), n);
    assert_eq!(res.vectors.ncols(), k);
    for (i, (&got, &want)) in res.values.iter().zip(&ev).enumerate() {
        assert!(
            (got - want).abs() <= value_tol,
            "value {i}: got {got} expected {want} (diff {:e})",
            got - want
        );
    }
    let x = &res.vectors;
    let r = &(&a * x)
        - &(x * Mat::<f64>::from_fn(k, k, |i, j| if i == j { res.values[i] } else { 0.0 }));
    for j in 0..k {
        let rj = frob(r.as_ref().subcols(j, 1));
        assert!(rj <= tol, "pair {j}: residual {rj:e} > {tol:e}");
        assert!(
            (rj - res.residuals[j]).abs() <= 1e-12 + 1e-6 * rj,
            "pair {j}: reported residual {:e} but it is {rj:e}",
            res.residuals[j]
        );
    }
    let gram = x.transpose() * x;
    let ortho = frob((&gram - Mat::<f64>::identity(k, k)).as_ref());
    assert!(
        ortho <= 1e-12,
        "vectors not orthonormal: ‖XᵀX − I‖ = {ortho:e}"
    );

    // Groups of the top k separated from their neighbours by at least `group_gap`.
    let group_gap = 1e-3;
    let mut start = 0;
    for end in 1..=n {
        if end < n && ev[end - 1] - ev[end] < group_gap {
            continue;
        }
        if end <= k {
            let g = start..end;
            let u = evec.as_ref().subcols(start, end - start);
            let xg = x.as_ref().subcols(start, end - start);
            let sin = frob((xg - u * (u.transpose() * xg)).as_ref());
            let delta = g
                .clone()
                .flat_map(|j| {
                    ev.iter()
                        .enumerate()
                        .filter(|(i, _)| !g.contains(i))
                        .map(move |(_, &l)| (res.values[j] - l).abs())
                })
                .fold(f64::INFINITY, f64::min);
            let bound = frob(r.as_ref().subcols(start, end - start)) / delta;
            assert!(
                sin <= 1.01 * bound + 1e-13,
                "group {start}..{end}: sin Θ = {sin:e} above the Davis–Kahan bound {bound:e}"
            );
        }
        start = end;
    }
    ev
}

// ---------------------------------------------------------------- the operator

#[test]
fn csr_apply_matches_dense() {
    let op = random_symmetric(300, 5, 1);
    assert!(op.is_symmetric(0.0));
    let a = dense(&op);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for b in [1, 3, 8] {
        let x = Mat::<f64>::from_fn(300, b, |_, _| rng.random::<f64>() - 0.5);
        let mut y = Mat::<f64>::zeros(300, b);
        op.apply(x.as_ref(), y.as_mut()).unwrap();
        let diff = frob((&y - &a * &x).as_ref());
        assert!(diff <= 1e-13, "width {b}: ‖y − A x‖ = {diff:e}");
    }
}

/// The fixed-width sums ([`super::operator::csr_row`]) against the plain loop, bit for bit, on
/// the two layouts the solver passes (a gathered, row-major block and a column-major one).
#[test]
fn sparse_rows_of_every_width_have_the_bits_of_the_plain_loop() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let n = 200;
    for b in 1..=17 {
        let col_major = Mat::<f64>::from_fn(n, b, |_, _| rng.random::<f64>() - 0.5);
        let row_major = col_major.transpose().to_owned();
        for x in [col_major.as_ref(), row_major.as_ref().transpose()] {
            for _ in 0..20 {
                let len = rng.random_range(0..40);
                let cols: Vec<u32> = (0..len).map(|_| rng.random_range(0..n as u32)).collect();
                let vals: Vec<f64> = (0..len).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect();
                let mut plain = vec![0.0f64; b];
                for (&j, &v) in cols.iter().zip(&vals) {
                    for (c, p) in plain.iter_mut().enumerate() {
                        *p += v * x[(j as usize, c)];
                    }
                }
                let mut fast = vec![f64::NAN; b];
                super::operator::csr_row(&mut fast, &cols, &vals, x);
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&fast), bits(&plain), "width {b}, {len} entries");
            }
        }
    }
}

#[test]
fn csr_sums_duplicates_and_checks_symmetry() {
    let op = CsrOperator::from_triplets(3, &[(0, 1, 1.0), (0, 1, 2.0), (1, 0, 3.0), (2, 2, 1.0)])
        .unwrap();
    assert_eq!(op.nnz(), 3);
    assert_eq!(op.row(0), (&[1u32][..], &[3.0][..]));
    assert!(op.is_symmetric(0.0));
    let skew = CsrOperator::from_triplets(2, &[(0, 1, 1.0), (1, 0, 1.5)]).unwrap();
    assert!(!skew.is_symmetric(0.1));
    assert!(skew.is_symmetric(0.5));
}

#[test]
fn csr_rejects_bad_input() {
    let err = |r: Result<CsrOperator>| r.unwrap_err().to_string();
    assert!(err(CsrOperator::new(2, vec![0, 1], vec![0], vec![1.0])).contains("row_ptr"));
    assert!(err(CsrOperator::new(2, vec![0, 2, 1], vec![0], vec![1.0])).contains("row_ptr"));
    assert!(err(CsrOperator::new(2, vec![0, 1, 1], vec![5], vec![1.0])).contains("column 5"));
    assert!(err(CsrOperator::new(2, vec![0, 1, 1], vec![0], vec![f64::NAN])).contains("entry 0"));
    assert!(err(CsrOperator::new(2, vec![0, 1, 1], vec![0], vec![])).contains("values"));
    assert!(err(CsrOperator::from_triplets(2, &[(0, 2, 1.0)])).contains("triplet 0"));
}

#[test]
fn normalized_rejects_isolated_row() {
    let op = CsrOperator::from_triplets(3, &[(0, 1, 1.0), (1, 0, 1.0)]).unwrap();
    let e = op.normalized().unwrap_err().to_string();
    assert!(e.contains("row 2"), "{e}");
}

// ---------------------------------------------------------------- accuracy

#[test]
fn random_symmetric_top_k() {
    let op = random_symmetric(400, 6, 11);
    let res = block_lanczos(&op, &params(20, 4, 1e-8)).unwrap();
    assert!(!res.dense_fallback);
    check(&op, &res, 20, 1e-8, 1e-9);
}

#[test]
fn normalized_graph_top_60() {
    let op = normalized_graph(&[1000], 4, 12);
    let res = block_lanczos(&op, &params(60, 8, 1e-8)).unwrap();
    let ev = check(&op, &res, 60, 1e-8, 1e-9);
    assert!(
        (ev[0] - 1.0).abs() < 1e-12,
        "a connected graph has top eigenvalue 1"
    );
}

#[test]
fn tight_tolerance() {
    let op = normalized_graph(&[600], 4, 13);
    let res = block_lanczos(&op, &params(12, 4, 1e-11)).unwrap();
    check(&op, &res, 12, 1e-11, 1e-12);
}

#[test]
fn eigenvalue_one_once_per_component() {
    // The last case (b = 1) misses one copy of eigenvalue 1 without the verification cycle.
    let cases: [(&[usize], u64, &[usize]); 3] = [
        (&[150, 120, 90], 21, &[2, 8]),
        (&[90, 80, 70, 60, 50], 22, &[2, 8]),
        (&[400, 300, 200, 100, 100], 23, &[1]),
    ];
    for (sizes, seed, blocks) in cases {
        let op = normalized_graph(sizes, 3, seed);
        let c = sizes.len();
        for &b in blocks {
            let k = c + 3;
            let res = block_lanczos(&op, &params(k, b, 1e-8)).unwrap();
            let ev = check(&op, &res, k, 1e-8, 1e-9);
            for i in 0..c {
                assert!(
                    (res.values[i] - 1.0).abs() <= 1e-9,
                    "c={c} b={b}: {:?}",
                    res.values
                );
            }
            assert!(ev[c] < 1.0 - 1e-3, "the graph has exactly {c} components");
        }
    }
}

#[test]
fn close_cluster() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let mut spectrum = vec![0.99, 0.95, 0.9, 0.9 + 1e-10, 0.9 + 2e-10, 0.85];
    while spectrum.len() < 400 {
        spectrum.push(-1.0 + 1.8 * rng.random::<f64>());
    }
    let op = rotated_diagonal(&spectrum, 32);
    assert!(op.is_symmetric(0.0));
    for b in [2, 4] {
        let res = block_lanczos(&op, &params(6, b, 1e-8)).unwrap();
        check(&op, &res, 6, 1e-8, 1e-9);
        for (got, want) in res
            .values
            .iter()
            .zip([0.99, 0.95, 0.9 + 2e-10, 0.9 + 1e-10, 0.9, 0.85])
        {
            assert!((got - want).abs() <= 1e-9, "b={b}: {:?}", res.values);
        }
    }
}

#[test]
fn near_bipartite_returns_the_top() {
    let op = near_bipartite(600, 41);
    let a = dense(&op);
    let (ev, _) = oracle(&a);
    let bottom = *ev.last().unwrap();
    assert!(
        bottom < -0.99 && bottom > -1.0,
        "bottom eigenvalue {bottom}"
    );
    let res = block_lanczos(&op, &params(10, 4, 1e-8)).unwrap();
    check(&op, &res, 10, 1e-8, 1e-9);
    assert!(res.values.iter().all(|&v| v > 0.5), "{:?}", res.values);
}

#[test]
fn explicit_small_basis() {
    let op = normalized_graph(&[500], 4, 14);
    let p = LanczosParams {
        max_basis: Some(24),
        ..params(8, 4, 1e-8)
    };
    let res = block_lanczos(&op, &p).unwrap();
    check(&op, &res, 8, 1e-8, 1e-9);
}

/// `S = I`: every new block lies in the span of the basis, so every column must be replaced.
#[test]
fn identity_operator_forces_rank_replacement() {
    let n = 200;
    let t: Vec<(u32, u32, f64)> = (0..n as u32).map(|i| (i, i, 1.0)).collect();
    let op = CsrOperator::from_triplets(n, &t).unwrap();
    let res = block_lanczos(&op, &params(10, 4, 1e-10)).unwrap();
    assert!(!res.dense_fallback);
    check(&op, &res, 10, 1e-10, 1e-12);
}

/// Rank 3: the Krylov space is exhausted after one block of 4.
#[test]
fn low_rank_operator() {
    let mut spectrum = vec![1.0, 0.8, 0.6];
    spectrum.resize(300, 0.0);
    let op = rotated_diagonal(&spectrum, 33);
    let res = block_lanczos(&op, &params(5, 4, 1e-10)).unwrap();
    check(&op, &res, 5, 1e-10, 1e-12);
    for (got, want) in res.values.iter().zip([1.0, 0.8, 0.6, 0.0, 0.0]) {
        assert!((got - want).abs() <= 1e-12, "{:?}", res.values);
    }
}

// ---------------------------------------------------------------- determinism

fn same_bits(a: &EigenResult, b: &EigenResult) -> bool {
    let bits = |r: &EigenResult| {
        let mut v: Vec<u64> = r.values.iter().map(|x| x.to_bits()).collect();
        v.extend(r.residuals.iter().map(|x| x.to_bits()));
        for j in 0..r.vectors.ncols() {
            v.extend(r.vectors.col(j).iter().map(|x| x.to_bits()));
        }
        v
    };
    a.applications == b.applications && a.restarts == b.restarts && bits(a) == bits(b)
}

#[test]
fn same_seed_same_bits() {
    let op = normalized_graph(&[700], 4, 51);
    let p = params(10, 4, 1e-8);
    let a = block_lanczos(&op, &p).unwrap();
    let b = block_lanczos(&op, &p).unwrap();
    assert!(same_bits(&a, &b));
    let c = block_lanczos(&op, &LanczosParams { seed: 8, ..p }).unwrap();
    assert!(!same_bits(&a, &c), "another seed starts elsewhere");
    for (x, y) in a.values.iter().zip(&c.values) {
        assert!((x - y).abs() <= 1e-9);
    }
}

#[test]
fn thread_count_does_not_change_bits() {
    // n spans several row chunks, so the ordered reductions are exercised.
    let op = normalized_graph(&[2600], 3, 52);
    let p = params(8, 4, 1e-8);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| block_lanczos(&op, &p).unwrap())
    };
    let one = run(1);
    let two = run(2);
    assert!(one.converged);
    assert!(same_bits(&one, &two));
}

// ---------------------------------------------------------------- small problems and errors

#[test]
fn dense_fallback_for_tiny_problems() {
    let op = normalized_graph(&[30], 3, 61);
    for k in [30, 50] {
        let res = block_lanczos(&op, &params(k, 4, 1e-8)).unwrap();
        assert!(res.dense_fallback);
        check(&op, &res, 30, 1e-8, 1e-9);
    }
    // k < n but no room for a basis of k + 2b vectors.
    let op = normalized_graph(&[40], 3, 62);
    let res = block_lanczos(&op, &params(30, 8, 1e-8)).unwrap();
    assert!(res.dense_fallback);
    check(&op, &res, 30, 1e-8, 1e-9);
}

#[test]
fn bad_params_are_errors() {
    let op = normalized_graph(&[50], 3, 63);
    let bad = |p: LanczosParams| match block_lanczos(&op, &p) {
        Err(Error::Config { key, .. }) => key,
        other => panic!("expected a config error, got {other:?}"),
    };
    assert_eq!(bad(params(0, 4, 1e-8)), "eigen.count");
    assert_eq!(bad(params(5, 0, 1e-8)), "eigen.block_size");
    assert_eq!(bad(params(5, 4, 0.0)), "eigen.tolerance");
    assert_eq!(bad(params(5, 4, f64::NAN)), "eigen.tolerance");
    let small = LanczosParams {
        max_basis: Some(8),
        ..params(5, 4, 1e-8)
    };
    assert_eq!(bad(small), "eigen.max_basis");
}

/// Fails on its `fail_at`-th application, or returns NaN when `nan` is set.
struct Faulty {
    inner: CsrOperator,
    calls: AtomicUsize,
    fail_at: usize,
    nan: bool,
}

impl BlockOperator for Faulty {
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    fn apply(&self, x: MatRef<'_, f64>, mut y: MatMut<'_, f64>) -> Result<()> {
        if self.calls.fetch_add(1, Ordering::SeqCst) + 1 == self.fail_at {
            if self.nan {
                y.fill(f64::NAN);
                return Ok(());
            }
            return Err(Error::corrupt(
                "kernel/chunk-0003.msch",
                "checksum mismatch",
            ));
        }
        self.inner.apply(x, y)
    }
}

#[test]
fn operator_failures_surface() {
    for nan in [false, true] {
        let op = Faulty {
            inner: normalized_graph(&[300], 3, 64),
            calls: AtomicUsize::new(0),
            fail_at: 3,
            nan,
        };
        let e = block_lanczos(&op, &params(5, 4, 1e-8))
            .unwrap_err()
            .to_string();
        let want = if nan { "not finite" } else { "chunk-0003" };
        assert!(e.contains(want), "{e}");
    }
}

#[test]
fn unconverged_run_reports_true_residuals() {
    let op = normalized_graph(&[800], 4, 65);
    let p = LanczosParams {
        max_restarts: 0,
        ..params(30, 4, 1e-8)
    };
    let res = block_lanczos(&op, &p).unwrap();
    let a = dense(&op);
    for j in 0..30 {
        let x = res.vectors.as_ref().subcols(j, 1);
        let r = frob((&a * x - x * faer::Scale(res.values[j])).as_ref());
        assert!((r - res.residuals[j]).abs() <= 1e-12 + 1e-6 * r);
    }
    assert_eq!(res.converged, res.residuals.iter().all(|&r| r <= 1e-8));
    assert_eq!(res.restarts, 0);
}

#[test]
fn estimate_covers_the_basis() {
    let p = params(300, 8, 1e-8);
    let n = 1_000_000;
    let basis_bytes = (n * (600 + 8) * 8) as u64;
    let est = estimate_bytes(n, &p);
    // The basis, this rank's rows of S X and the gathered Ritz vectors of the residual check.
    let ritz = (n * 300 * 8) as u64;
    assert!(est >= basis_bytes + 2 * ritz, "{est}");
    assert!(est < basis_bytes + 2 * ritz + basis_bytes / 10, "{est}");
    assert!(estimate_bytes(20, &p) >= 20 * 20 * 8);
    // Three ranks: a third of the rows of the basis each, the gathered vectors whole.
    let blocks = n.div_ceil(1000);
    let third = estimate_rank_bytes(n, n.div_ceil(3), blocks, &p);
    // Beside the result, the residual check stages the gathered vectors and the split
    // operator's products (this rank's, S X, all ranks'): 2 + 2/3 n × k in all.
    let held = basis_bytes / 3 + 2 * ritz + 2 * ritz / 3;
    assert!(third >= held, "{third}");
    assert!(third < held + basis_bytes / 10, "{third}");
}

// ---------------------------------------------------------------- basis split over ranks

/// `op` with its rows in fixed `blocks` split over the ranks of a communicator; each rank
/// computes its own rows through the default [`BlockOperator::apply_own`].
struct Split<'a> {
    op: &'a CsrOperator,
    split: RowSplit,
}

impl BlockOperator for Split<'_> {
    fn dim(&self) -> usize {
        self.op.dim()
    }
    fn apply(&self, x: MatRef<'_, f64>, y: MatMut<'_, f64>) -> Result<()> {
        self.op.apply(x, y)
    }
    fn rows(&self) -> RowSplit {
        self.split.clone()
    }
}

/// R = 1, 2, 3 ranks (threads), each holding only its blocks of the basis: the same bits as
/// one process, which is right against the dense oracle; a checkpoint saved on one process
/// (gathered from the split basis) resumes on any number of ranks to the same bits.
#[test]
fn basis_split_over_ranks_is_bit_identical_to_one_process() {
    use crate::cluster::threads::run_ranks;
    use lanczos::block_lanczos_resumable;
    // Two components: the verification cycle runs too. Uneven blocks, one empty.
    let op = normalized_graph(&[300, 250], 4, 61);
    let blocks = RowBlocks::from_sizes([97, 0, 130, 61, 200, 62]);
    let p = LanczosParams {
        max_basis: Some(30),
        ..params(8, 3, 1e-9)
    };
    let local = Split {
        op: &op,
        split: RowSplit::local(blocks.clone()),
    };
    let mut saved = vec![];
    let want = block_lanczos_resumable(&local, &p, None, &mut |s| {
        saved.push(s.to_resume());
        Ok(())
    })
    .unwrap();
    check(&op, &want, 8, 1e-9, 1e-9);
    assert!(saved.len() >= 3, "only {} restarts", saved.len());
    let mid = &saved[saved.len() / 2];
    let one_rank = estimate_op_bytes(&local, &p);
    for ranks in 1..=3 {
        let out = run_ranks(ranks, |c| {
            let rank = c.rank();
            let s = Split {
                op: &op,
                split: RowSplit {
                    blocks: blocks.clone(),
                    comm: c,
                },
            };
            let full = block_lanczos(&s, &p).unwrap();
            // Only rank 0 gathers the checkpoints; the solver completes the others' part.
            // Every other state is skipped by all ranks alike: no gather, no deadlock.
            let mut states = 0;
            let resumed = block_lanczos_resumable(&s, &p, Some(mid.clone()), &mut |st| {
                if st.header.restarts % 2 == 1 {
                    st.skip_columns();
                    return Ok(());
                }
                if rank == 0 {
                    let whole = st.to_resume();
                    let rows: usize = whole.parts.iter().map(|m| m.nrows()).sum();
                    assert_eq!((whole.blocks.len(), rows), (6, 550));
                    states += 1;
                }
                Ok(())
            })
            .unwrap();
            (full, resumed, states, estimate_op_bytes(&s, &p))
        });
        for (rank, (full, resumed, states, bytes)) in out.iter().enumerate() {
            let what = format!("{ranks} ranks, rank {rank}");
            assert!(same_bits(full, &want), "{what}: uninterrupted");
            assert!(same_bits(resumed, &want), "{what}: resumed");
            if rank == 0 {
                let even = (mid.header.restarts + 1..=want.restarts)
                    .filter(|r| r % 2 == 0)
                    .count();
                assert_eq!(*states, even, "{what}");
            }
            if ranks > 1 {
                assert!(*bytes < one_rank, "{what}: {bytes} >= {one_rank} bytes");
            }
        }
    }
}

/// Issue #4: the heat kernel (docs/method.md §10) of the demo plates has its top
/// eigenvalues clustered just below 1 (gaps down to ~1e-5); with the former default basis
/// `k + 8b` the 32 pairs `eigen.count = "auto"` starts with needed more than the default 200
/// restarts. The default basis converges within them, to the dense oracle. A few seconds;
/// it runs with every `cargo test`, because it is the case a change to the restart policy
/// gets wrong: keeping `k + (m − k)/4` Ritz vectors instead of `/2` took it from about 450
/// passes to 2258 (186 restarts) and past the orthonormality bound.
#[test]
fn heat_kernel_of_the_plates_converges_within_the_default_restarts() {
    use crate::stages::kernel::{HeatEngine, HeatParams, KernelInput};
    let n = 1500;
    let (points, normals) = crate::demo::sample_surface("plates", n, 1);
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let diagonal = (0..3).map(|a| (hi[a] - lo[a]).powi(2)).sum::<f64>().sqrt();
    let params =
        HeatParams::from_config(&crate::config::KernelConfig::default(), diagonal).unwrap();
    let input = KernelInput {
        points: &points,
        normals: &normals,
    };
    let upper = HeatEngine::new(input, params)
        .unwrap()
        .evaluate_upper_block(0..n as u32)
        .triplets();
    let mut t = Vec::with_capacity(2 * upper.len());
    for &(i, j, v) in &upper {
        t.push((i, j, v));
        if i != j {
            t.push((j, i, v));
        }
    }
    let op = CsrOperator::from_triplets(n, &t)
        .unwrap()
        .normalized()
        .unwrap();
    let p = LanczosParams {
        count: 32,
        seed: 1,
        ..LanczosParams::default()
    };
    let res = block_lanczos(&op, &p).unwrap();
    println!(
        "heat plates n {n}: {} passes, {} restarts",
        res.applications, res.restarts
    );
    assert!(res.restarts < p.max_restarts, "{} restarts", res.restarts);
    check(&op, &res, 32, 1e-8, 1e-9);
    let old = LanczosParams {
        max_basis: Some(32 + 8 * 8),
        ..p
    };
    let before = block_lanczos(&op, &old).unwrap();
    println!(
        "with basis k + 8b: {} passes, {} restarts, converged {}",
        before.applications, before.restarts, before.converged
    );
}

#[test]
fn the_sprs_view_is_the_same_matrix_and_multiplies_the_same() {
    let op = random_symmetric(300, 9, 11);
    let view = op
        .as_sprs()
        .expect("from_triplets rows are sorted and merged");
    assert_eq!(view.nnz(), op.nnz());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let x = Mat::<f64>::from_fn(300, 3, |_, _| rng.random::<f64>() - 0.5);
    let mut y = Mat::<f64>::zeros(300, 3);
    op.apply(x.as_ref(), y.as_mut()).unwrap();
    for j in 0..3 {
        let xj: Vec<f64> = (0..300).map(|i| x[(i, j)]).collect();
        let mut yj = vec![0.0; 300];
        sprs::prod::mul_acc_mat_vec_csr(view, &xj[..], &mut yj[..]);
        for i in 0..300 {
            assert!((yj[i] - y[(i, j)]).abs() <= 1e-12, "({i}, {j})");
        }
    }
    // Unsorted rows are refused by sprs, not viewed wrongly.
    let unsorted = CsrOperator::new(2, vec![0, 2, 2], vec![1, 0], vec![1.0, 2.0]).unwrap();
    assert!(unsorted.as_sprs().is_err());
}
