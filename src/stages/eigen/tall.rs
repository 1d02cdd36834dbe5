//! Dense kernels on tall `n × p` matrices (the Lanczos basis) and small dense eigenproblems,
//! written so that every result is independent of the number of threads.
//!
//! Rows are cut into chunks of the fixed size [`ROW_CHUNK`]; each chunk is handled by one
//! sequential faer call, and reductions over rows (inner products) sum the per-chunk partial
//! results in chunk order. Row-wise updates need no reduction at all. The small eigenproblem is
//! solved with `Par::Seq`, since faer's global default (`Par::rayon(0)`) follows the pool size.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self, ComputeEigenvectors};
use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Rows per task. Fixed, so the partition (and thus every floating-point sum) depends only on
/// `n`. Inner products keep one `p × q` partial per chunk: `⌈n / ROW_CHUNK⌉ · p · q` doubles.
pub(crate) const ROW_CHUNK: usize = 1024;

/// `aᵀ b` (`p × q`), partial products per row chunk summed in chunk order.
pub(crate) fn gram(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    assert_eq!(a.nrows(), b.nrows(), "gram: row counts differ");
    let (p, q) = (a.ncols(), b.ncols());
    let mut out = Mat::<f64>::zeros(p, q);
    if p == 0 || q == 0 || a.nrows() == 0 {
        return out;
    }
    let parts: Vec<Mat<f64>> = a
        .par_row_chunks(ROW_CHUNK)
        .zip(b.par_row_chunks(ROW_CHUNK))
        .map(|(ac, bc)| {
            let mut g = Mat::<f64>::zeros(p, q);
            matmul(
                g.as_mut(),
                Accum::Replace,
                ac.transpose(),
                bc,
                1.0,
                Par::Seq,
            );
            g
        })
        .collect();
    for g in &parts {
        for j in 0..q {
            for i in 0..p {
                out[(i, j)] += g[(i, j)];
            }
        }
    }
    out
}

/// `w -= a c` with `a` `n × p`, `c` `p × q`, `w` `n × q`.
pub(crate) fn sub_mul(w: MatMut<'_, f64>, a: MatRef<'_, f64>, c: MatRef<'_, f64>) {
    assert_eq!(w.nrows(), a.nrows(), "sub_mul: row counts differ");
    if a.ncols() == 0 || w.ncols() == 0 {
        return;
    }
    w.par_row_chunks_mut(ROW_CHUNK)
        .zip(a.par_row_chunks(ROW_CHUNK))
        .for_each(|(wc, ac)| matmul(wc, Accum::Add, ac, c, -1.0, Par::Seq));
}

/// `v[:, 0..p] = v · y` in place, for `v` `n × c` and `y` `c × p` with `p ≤ c`; the other
/// columns of `v` are left alone. Needs one `ROW_CHUNK × p` temporary per running task.
pub(crate) fn rotate_in_place(v: MatMut<'_, f64>, y: MatRef<'_, f64>) {
    assert_eq!(v.ncols(), y.nrows(), "rotate_in_place: shapes differ");
    let p = y.ncols();
    assert!(p <= v.ncols(), "rotate_in_place: more outputs than inputs");
    v.par_row_chunks_mut(ROW_CHUNK).for_each(|vc| {
        let mut t = Mat::<f64>::zeros(vc.nrows(), p);
        matmul(t.as_mut(), Accum::Replace, vc.rb(), y, 1.0, Par::Seq);
        vc.subcols_mut(0, p).copy_from(&t);
    });
}

/// Euclidean norms of the columns of `a`.
pub(crate) fn col_norms(a: MatRef<'_, f64>) -> Vec<f64> {
    let q = a.ncols();
    let parts: Vec<Vec<f64>> = a
        .par_row_chunks(ROW_CHUNK)
        .map(|ac| {
            (0..q)
                .map(|j| ac.col(j).iter().map(|x| x * x).sum::<f64>())
                .collect()
        })
        .collect();
    let mut out = vec![0.0; q];
    for part in &parts {
        for (o, s) in out.iter_mut().zip(part) {
            *o += s;
        }
    }
    out.into_iter().map(f64::sqrt).collect()
}

/// Norms `‖sx[:, j] − θ_j x[:, j]‖` (true eigen-residuals once `sx = S x`).
pub(crate) fn residual_norms(sx: MatRef<'_, f64>, x: MatRef<'_, f64>, theta: &[f64]) -> Vec<f64> {
    assert_eq!(sx.ncols(), theta.len(), "residual_norms: widths differ");
    assert_eq!(x.ncols(), theta.len(), "residual_norms: widths differ");
    let q = theta.len();
    let parts: Vec<Vec<f64>> = sx
        .par_row_chunks(ROW_CHUNK)
        .zip(x.par_row_chunks(ROW_CHUNK))
        .map(|(sc, xc)| {
            (0..q)
                .map(|j| {
                    sc.col(j)
                        .iter()
                        .zip(xc.col(j).iter())
                        .map(|(s, x)| {
                            let r = s - theta[j] * x;
                            r * r
                        })
                        .sum::<f64>()
                })
                .collect()
        })
        .collect();
    let mut out = vec![0.0; q];
    for part in &parts {
        for (o, s) in out.iter_mut().zip(part) {
            *o += s;
        }
    }
    out.into_iter().map(f64::sqrt).collect()
}

/// Multiply column `j` of `v` by `s`.
pub(crate) fn scale_col(mut v: MatMut<'_, f64>, j: usize, s: f64) {
    v.rb_mut()
        .col_mut(j)
        .try_as_col_major_mut()
        .expect("basis columns are contiguous")
        .as_slice_mut()
        .par_chunks_mut(ROW_CHUNK)
        .for_each(|c| c.iter_mut().for_each(|x| *x *= s));
}

/// Eigendecomposition of the symmetric `h` (lower triangle read), eigenvalues in
/// **descending** order with the matching eigenvector columns. Sequential, so deterministic.
pub(crate) fn eigh_desc(h: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>)> {
    let n = h.nrows();
    assert_eq!(n, h.ncols(), "eigh_desc: matrix is not square");
    if let Some(bad) = (0..n)
        .flat_map(|j| (j..n).map(move |i| (i, j)))
        .find(|&(i, j)| !h[(i, j)].is_finite())
    {
        return Err(Error::Numerical {
            stage: "eigen".into(),
            reason: format!(
                "projected matrix has a non-finite entry at ({}, {}): the operator returned \
                 NaN or infinity",
                bad.0, bad.1
            ),
        });
    }
    let mut s = faer::diag::Diag::<f64>::zeros(n);
    let mut u = Mat::<f64>::zeros(n, n);
    let req = evd::self_adjoint_evd_scratch::<f64>(
        n,
        ComputeEigenvectors::Yes,
        Par::Seq,
        Default::default(),
    );
    let mut buf = MemBuffer::new(req);
    evd::self_adjoint_evd(
        h,
        s.as_mut(),
        Some(u.as_mut()),
        Par::Seq,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|e| Error::Numerical {
        stage: "eigen".into(),
        reason: format!("dense symmetric eigensolver failed on a {n} x {n} matrix: {e:?}"),
    })?;
    let values: Vec<f64> = (0..n).rev().map(|i| s.column_vector()[i]).collect();
    let vectors = Mat::from_fn(n, n, |i, j| u[(i, n - 1 - j)]);
    Ok((values, vectors))
}
