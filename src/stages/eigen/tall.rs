//! Dense kernels on tall `n × p` matrices (the Lanczos basis) and small dense eigenproblems,
//! written so that every result is independent of the number of threads.
//!
//! Rows are cut into chunks of the fixed size [`ROW_CHUNK`]; each chunk is handled by one
//! sequential faer call, and reductions over rows (inner products) sum the per-chunk partial
//! results in chunk order. Row-wise updates need no reduction at all. The small eigenproblem is
//! solved with `Par::Seq`, since faer's global default (`Par::rayon(0)`) follows the pool size.
//!
//! [`Tall`] and [`Dist`] lift these kernels to a basis split by rows over ranks: a [`Tall`]
//! holds one matrix per row block this rank owns (each block its own allocation, so its
//! layout, and thus every faer call on it, is the same whichever rank holds it), and [`Dist`]
//! makes every reduction a per-block partial gathered from all ranks and summed in block
//! order. One rank runs exactly the same code with [`crate::cluster::Local`], so the results
//! are the same bit for bit for any number of ranks.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self, ComputeEigenvectors};
use faer::linalg::matmul::matmul;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::operator::RowSplit;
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

/// A tall `n × c` matrix split by row blocks: this rank's blocks, in block order.
pub(crate) struct Tall {
    pub(crate) parts: Vec<Mat<f64>>,
}

impl Tall {
    /// `w[:, t..t+q] -= a[:, lo..lo+p] · c` (`lo + p ≤ t`), block by block.
    pub(crate) fn sub_mul(&mut self, t: usize, lo: usize, c: MatRef<'_, f64>) {
        let (p, q) = (c.nrows(), c.ncols());
        assert!(lo + p <= t, "sub_mul: the basis lies left of the target");
        self.parts.par_iter_mut().for_each(|m| {
            let (left, right) = m.as_mut().split_at_col_mut(t);
            sub_mul(right.subcols_mut(0, q), left.rb().subcols(lo, p), c);
        });
    }

    /// `v[:, 0..p] = v[:, 0..c] · y` in place (`y` is `c × p`).
    pub(crate) fn rotate(&mut self, y: MatRef<'_, f64>) {
        let c = y.nrows();
        self.parts
            .par_iter_mut()
            .for_each(|m| rotate_in_place(m.as_mut().subcols_mut(0, c), y));
    }

    /// `v[:, c0..c0 + p] = v[:, c0..c0 + p] · y` in place (`y` is `p × p`), block by block.
    pub(crate) fn mul_cols(&mut self, c0: usize, y: MatRef<'_, f64>) {
        let p = y.nrows();
        self.parts
            .par_iter_mut()
            .for_each(|m| rotate_in_place(m.as_mut().subcols_mut(c0, p), y));
    }

    /// Multiply column `j` by `s`.
    pub(crate) fn scale_col(&mut self, j: usize, s: f64) {
        self.parts
            .par_iter_mut()
            .for_each(|m| scale_col(m.as_mut(), j, s));
    }

    /// Copy column `from` over column `to`.
    pub(crate) fn copy_col(&mut self, from: usize, to: usize) {
        for m in &mut self.parts {
            let (lo, hi) = (from.min(to), from.max(to));
            let (left, right) = m.as_mut().split_at_col_mut(hi);
            let (mut left, mut right) = (left, right);
            if from < to {
                right.rb_mut().col_mut(0).copy_from(left.rb().col(lo));
            } else {
                left.rb_mut().col_mut(lo).copy_from(right.rb().col(0));
            }
        }
    }

    /// Mutable views of columns `c0..c0 + w` of every part.
    pub(crate) fn cols_mut(&mut self, c0: usize, w: usize) -> Vec<MatMut<'_, f64>> {
        self.parts
            .iter_mut()
            .map(|m| m.as_mut().subcols_mut(c0, w))
            .collect()
    }
}

/// An `n × w` matrix gathered whole, stored row by row (a `w × n` column-major matrix seen
/// transposed): the sparse products read one row of it per non-zero, so a row is one
/// contiguous run of `w` values instead of `w` values a column apart — the difference between
/// one cache line and `w` of them per non-zero, which made the products memory-bound.
pub(crate) struct Gathered(Mat<f64>);

impl Gathered {
    /// The `n × w` matrix.
    pub(crate) fn view(&self) -> MatRef<'_, f64> {
        self.0.as_ref().transpose()
    }

    /// Rows `r0..r0 + len` of the `n × w` matrix.
    fn rows_mut(&mut self, r0: usize, len: usize) -> MatMut<'_, f64> {
        self.0.as_mut().transpose_mut().subrows_mut(r0, len)
    }

    /// The `n × w` matrix, column-major.
    pub(crate) fn to_col_major(&self) -> Mat<f64> {
        self.view().to_owned()
    }
}

/// The ranks' view of a row-split basis: which blocks are here, and the block-ordered
/// reductions and gathers over all ranks (collectives: every rank calls them in the same
/// order).
pub(crate) struct Dist {
    split: RowSplit,
    own: Vec<usize>,
    /// Blocks of each rank, ascending.
    per_rank: Vec<Vec<usize>>,
}

impl Dist {
    pub(crate) fn new(split: RowSplit) -> Dist {
        let per_rank: Vec<Vec<usize>> =
            (0..split.comm.size()).map(|r| split.blocks_of(r)).collect();
        Dist {
            own: per_rank[split.comm.rank()].clone(),
            split,
            per_rank,
        }
    }

    /// Rows `n` of the whole matrix.
    pub(crate) fn n(&self) -> usize {
        self.split.blocks.rows()
    }

    /// The row blocks held here, ascending.
    pub(crate) fn own(&self) -> &[usize] {
        &self.own
    }

    /// The row split.
    pub(crate) fn split(&self) -> &RowSplit {
        &self.split
    }

    /// Rows of block `b`.
    pub(crate) fn block_rows(&self, b: usize) -> usize {
        self.split.blocks.range(b).len()
    }

    /// Rows held here.
    pub(crate) fn own_rows(&self) -> usize {
        self.own
            .iter()
            .map(|&b| self.split.blocks.range(b).len())
            .sum()
    }

    /// This rank's blocks of an `n × c` zero matrix.
    pub(crate) fn zeros(&self, c: usize) -> Tall {
        Tall {
            parts: self
                .own
                .iter()
                .map(|&b| Mat::zeros(self.split.blocks.range(b).len(), c))
                .collect(),
        }
    }

    /// Sum over all blocks, in block order, of per-block partials of length `len` (`parts[i]`
    /// is own block `i`'s).
    fn reduce(&self, parts: &[Vec<f64>], len: usize) -> Vec<f64> {
        debug_assert!(parts.iter().all(|p| p.len() == len));
        let mine: Vec<f64> = parts.concat();
        let counts: Vec<usize> = self.per_rank.iter().map(|b| b.len() * len).collect();
        let all = self.split.comm.allgatherv_f64(&mine, &counts);
        let starts: Vec<usize> = counts
            .iter()
            .scan(0, |acc, &c| {
                let s = *acc;
                *acc += c;
                Some(s)
            })
            .collect();
        let size = self.per_rank.len();
        let mut out = vec![0.0; len];
        for b in 0..self.split.blocks.count() {
            let at = starts[b % size] + (b / size) * len;
            for (o, x) in out.iter_mut().zip(&all[at..at + len]) {
                *o += x;
            }
        }
        out
    }

    /// `a[:, a0..a0+p]ᵀ · a[:, b0..b0+q]` over all rows.
    pub(crate) fn gram(&self, t: &Tall, a0: usize, p: usize, b0: usize, q: usize) -> Mat<f64> {
        let parts: Vec<Vec<f64>> = t
            .parts
            .par_iter()
            .map(|m| {
                let g = gram(m.as_ref().subcols(a0, p), m.as_ref().subcols(b0, q));
                (0..q)
                    .flat_map(|j| (0..p).map(move |i| (i, j)))
                    .map(|(i, j)| g[(i, j)])
                    .collect()
            })
            .collect();
        let sum = self.reduce(&parts, p * q);
        Mat::from_fn(p, q, |i, j| sum[j * p + i])
    }

    /// Norms of columns `c0..c0 + w` over all rows.
    pub(crate) fn col_norms(&self, t: &Tall, c0: usize, w: usize) -> Vec<f64> {
        let parts: Vec<Vec<f64>> = t
            .parts
            .par_iter()
            .map(|m| {
                let sub = m.as_ref().subcols(c0, w);
                (0..w)
                    .map(|j| sub.col(j).iter().map(|x| x * x).sum::<f64>())
                    .collect()
            })
            .collect();
        self.reduce(&parts, w).into_iter().map(f64::sqrt).collect()
    }

    /// `‖sx[:, j] − θ_j x[:, j]‖` over all rows (`sx` has `θ.len()` columns, `x` at least).
    pub(crate) fn residual_norms(&self, sx: &Tall, x: &Tall, theta: &[f64]) -> Vec<f64> {
        let q = theta.len();
        let parts: Vec<Vec<f64>> = sx
            .parts
            .par_iter()
            .zip(x.parts.par_iter())
            .map(|(s, v)| {
                let (s, v) = (s.as_ref(), v.as_ref().subcols(0, q));
                (0..q)
                    .map(|j| {
                        s.col(j)
                            .iter()
                            .zip(v.col(j).iter())
                            .map(|(a, b)| {
                                let r = a - theta[j] * b;
                                r * r
                            })
                            .sum::<f64>()
                    })
                    .collect()
            })
            .collect();
        self.reduce(&parts, q).into_iter().map(f64::sqrt).collect()
    }

    /// Columns `c0..c0 + w` of the whole matrix, on every rank, stored row by row
    /// ([`Gathered`]).
    pub(crate) fn gather(&self, t: &Tall, c0: usize, w: usize) -> Gathered {
        let blocks = &self.split.blocks;
        let mut out = Gathered(Mat::<f64>::zeros(w, self.n()));
        if self.per_rank.len() == 1 {
            // One rank holds every block: copy straight into the result, without the two
            // `n × w` staging buffers of the collective (the gathered Ritz vectors are the
            // largest transient of the solver).
            for (m, &b) in t.parts.iter().zip(&self.own) {
                let r = blocks.range(b);
                out.rows_mut(r.start, r.len())
                    .copy_from(m.as_ref().subcols(c0, w));
            }
            return out;
        }
        let mut mine = Vec::with_capacity(self.own_rows() * w);
        for m in &t.parts {
            for j in 0..w {
                mine.extend(m.as_ref().col(c0 + j).iter());
            }
        }
        let counts: Vec<usize> = self
            .per_rank
            .iter()
            .map(|bs| bs.iter().map(|&b| blocks.range(b).len() * w).sum())
            .collect();
        let all = self.split.comm.allgatherv_f64(&mine, &counts);
        drop(mine);
        let mut at = 0;
        for bs in &self.per_rank {
            for &b in bs {
                let r = blocks.range(b);
                let mut rows = out.rows_mut(r.start, r.len());
                for j in 0..w {
                    for i in 0..r.len() {
                        rows[(i, j)] = all[at];
                        at += 1;
                    }
                }
            }
        }
        out
    }

    /// Own rows of the whole `n × w` matrix `full` into columns `c0..c0 + w` of `t`.
    pub(crate) fn scatter(&self, full: MatRef<'_, f64>, t: &mut Tall, c0: usize) {
        let w = full.ncols();
        for (m, &b) in t.parts.iter_mut().zip(&self.own) {
            let r = self.split.blocks.range(b);
            m.as_mut()
                .subcols_mut(c0, w)
                .copy_from(full.subrows(r.start, r.len()));
        }
    }
}
