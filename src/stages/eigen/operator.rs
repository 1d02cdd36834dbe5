//! The operator the eigensolver sees: `y = S x` for a block of vectors at once.
//!
//! On the real problem `S = D^{-1/2} M D^{-1/2}` (docs/method.md §6, paper §4.3) lives on
//! disk in row-block chunks, and every application streams it once. Applying `S` to `b`
//! vectors in one pass is what makes block Lanczos cheap in passes, so the trait takes a block,
//! and it is fallible because reading the disk is. faer's `LinOp` is infallible and works one
//! vector at a time, hence a trait of our own.
//!
//! [`CsrOperator`] is the in-memory version, for tests and for problems small enough to hold.
//!
//! Under MPI the Lanczos basis is split by rows over the ranks ([`RowSplit`]): the rows are
//! cut into fixed blocks ([`RowBlocks`]; the kernel's chunks on the real problem) that do not
//! depend on the number of ranks, block `b` lives on rank [`owner`]`(b, R)`, and
//! [`BlockOperator::apply_own`] computes only this rank's rows of `S x`.

use std::sync::Arc;

use faer::{Mat, MatMut, MatRef};
use rayon::prelude::*;

use crate::cluster::{owner, Comm, Local};
use crate::error::{Error, Result};

/// Rows per block of the default partition ([`RowBlocks::uniform`]) of operators that have
/// no natural one.
pub const DEFAULT_BLOCK_ROWS: usize = 1024;

/// A fixed partition of the rows `0..n` into contiguous blocks. Every sum over rows the
/// eigensolver makes is a per-block partial result (one sequential computation per block)
/// added in block order, so it depends on the partition only, never on the ranks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowBlocks {
    /// `bounds[b]..bounds[b + 1]` are the rows of block `b`; `bounds[0] = 0`, last `= n`.
    bounds: Vec<usize>,
}

impl RowBlocks {
    /// Blocks of `rows` rows (the last one shorter) over `0..n`.
    pub fn uniform(n: usize, rows: usize) -> RowBlocks {
        let rows = rows.max(1);
        let mut bounds: Vec<usize> = (0..n.div_ceil(rows)).map(|b| b * rows).collect();
        bounds.push(n);
        RowBlocks { bounds }
    }

    /// Blocks of the given sizes, in order (empty blocks allowed).
    pub fn from_sizes(sizes: impl IntoIterator<Item = usize>) -> RowBlocks {
        let mut bounds = vec![0];
        for s in sizes {
            bounds.push(bounds.last().expect("bounds start with 0") + s);
        }
        RowBlocks { bounds }
    }

    /// Number of rows `n`.
    pub fn rows(&self) -> usize {
        *self.bounds.last().expect("bounds start with 0")
    }

    /// Number of blocks.
    pub fn count(&self) -> usize {
        self.bounds.len() - 1
    }

    /// The rows of block `b`.
    pub fn range(&self, b: usize) -> std::ops::Range<usize> {
        self.bounds[b]..self.bounds[b + 1]
    }
}

/// The row blocks of an operator and the ranks that share them: block `b` belongs to rank
/// [`owner`]`(b, comm.size())`.
#[derive(Clone)]
pub struct RowSplit {
    /// The fixed partition of the rows.
    pub blocks: RowBlocks,
    /// The ranks.
    pub comm: Arc<dyn Comm>,
}

impl RowSplit {
    /// All blocks on one process.
    pub fn local(blocks: RowBlocks) -> RowSplit {
        RowSplit {
            blocks,
            comm: Arc::new(Local),
        }
    }

    /// The blocks rank `rank` owns, ascending.
    pub fn blocks_of(&self, rank: usize) -> Vec<usize> {
        let size = self.comm.size();
        (0..self.blocks.count())
            .filter(|&b| owner(b, size) == rank)
            .collect()
    }

    /// The blocks this rank owns, ascending.
    pub fn own_blocks(&self) -> Vec<usize> {
        self.blocks_of(self.comm.rank())
    }

    /// Rows this rank owns.
    pub fn own_rows(&self) -> usize {
        self.own_blocks()
            .iter()
            .map(|&b| self.blocks.range(b).len())
            .sum()
    }
}

/// A symmetric linear operator applied to blocks of vectors.
///
/// Implementations must be deterministic: the same `x` gives the same `y`, bit for bit,
/// whatever the number of threads, or the solver loses its own determinism.
pub trait BlockOperator: Sync {
    /// The dimension `n` (the operator is `n × n`).
    fn dim(&self) -> usize;

    /// `y = S x` for an `n × b` block `x`; `y` is `n × b` too and is overwritten.
    /// Any `b ≥ 1` may be passed; one call is one pass over the operator's data.
    fn apply(&self, x: MatRef<'_, f64>, y: MatMut<'_, f64>) -> Result<()>;

    /// How the rows are split into blocks and over ranks. Default: blocks of
    /// [`DEFAULT_BLOCK_ROWS`] rows, all on this process.
    fn rows(&self) -> RowSplit {
        RowSplit::local(RowBlocks::uniform(self.dim(), DEFAULT_BLOCK_ROWS))
    }

    /// This rank's rows of `S x` for the whole `n × b` block `x`: `y[i]` is block
    /// `rows().own_blocks()[i]`'s rows (`rows × b`), overwritten. The eigensolver gathers `x`
    /// itself, so an implementation needs no communication. Default: [`BlockOperator::apply`]
    /// (which must then not be a collective), then the own rows.
    fn apply_own(&self, x: MatRef<'_, f64>, y: &mut [MatMut<'_, f64>]) -> Result<()> {
        let split = self.rows();
        let mut full = Mat::<f64>::zeros(self.dim(), x.ncols());
        self.apply(x, full.as_mut())?;
        for (part, b) in y.iter_mut().zip(split.own_blocks()) {
            let r = split.blocks.range(b);
            part.copy_from(full.as_ref().subrows(r.start, r.len()));
        }
        Ok(())
    }
}

/// Rows per parallel task in [`CsrOperator::apply`]. Each output entry is summed over its row
/// in storage order, so the result does not depend on how rows are split among threads.
const APPLY_ROWS: usize = 256;

/// An in-memory sparse symmetric matrix in CSR form (row pointers, `u32` column indices,
/// `f64` values). Symmetry is the caller's promise ([`CsrOperator::is_symmetric`] checks it).
#[derive(Debug, Clone, PartialEq)]
pub struct CsrOperator {
    n: usize,
    row_ptr: Vec<usize>,
    cols: Vec<u32>,
    vals: Vec<f64>,
    /// The row partition reported by [`BlockOperator::rows`] (`None`: the default one).
    blocks: Option<RowBlocks>,
}

fn bad(reason: String) -> Error {
    Error::Numerical {
        stage: "eigen".into(),
        reason,
    }
}

impl CsrOperator {
    /// Wrap CSR arrays after checking them: `row_ptr` has `n + 1` non-decreasing entries from 0
    /// to `cols.len()`, `cols.len() == vals.len()`, every column is `< n`, every value finite.
    /// Columns within a row need not be sorted; duplicates are summed by `apply`.
    pub fn new(n: usize, row_ptr: Vec<usize>, cols: Vec<u32>, vals: Vec<f64>) -> Result<Self> {
        if row_ptr.len() != n + 1 {
            return Err(bad(format!(
                "CSR matrix of dimension {n}: row_ptr has {} entries, expected {}",
                row_ptr.len(),
                n + 1
            )));
        }
        if cols.len() != vals.len() {
            return Err(bad(format!(
                "CSR matrix: {} column indices but {} values",
                cols.len(),
                vals.len()
            )));
        }
        if row_ptr[0] != 0 || row_ptr[n] != cols.len() {
            return Err(bad(format!(
                "CSR matrix: row_ptr runs from {} to {}, expected 0 to {}",
                row_ptr[0],
                row_ptr[n],
                cols.len()
            )));
        }
        if let Some(i) = row_ptr.windows(2).position(|w| w[0] > w[1]) {
            return Err(bad(format!("CSR matrix: row_ptr decreases at row {i}")));
        }
        if let Some(e) = cols.iter().position(|&c| c as usize >= n) {
            return Err(bad(format!(
                "CSR matrix: entry {e} has column {} >= dimension {n}",
                cols[e]
            )));
        }
        if let Some(e) = vals.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "CSR matrix: entry {e} is not finite ({})",
                vals[e]
            )));
        }
        Ok(CsrOperator {
            n,
            row_ptr,
            cols,
            vals,
            blocks: None,
        })
    }

    /// Build from `(row, col, value)` triplets; duplicates are summed, columns sorted per row.
    /// Only the given triplets are stored: pass both `(i, j)` and `(j, i)` for a symmetric matrix.
    pub fn from_triplets(n: usize, triplets: &[(u32, u32, f64)]) -> Result<Self> {
        if let Some(e) = triplets
            .iter()
            .position(|&(i, j, _)| i as usize >= n || j as usize >= n)
        {
            return Err(bad(format!(
                "triplet {e} ({}, {}) is outside a {n} x {n} matrix",
                triplets[e].0, triplets[e].1
            )));
        }
        let mut sorted = triplets.to_vec();
        sorted.sort_by_key(|&(i, j, _)| (i, j));
        let mut row_ptr = vec![0usize; n + 1];
        let mut cols = Vec::with_capacity(sorted.len());
        let mut vals: Vec<f64> = Vec::with_capacity(sorted.len());
        let mut last: Option<(u32, u32)> = None;
        for &(i, j, v) in &sorted {
            if last == Some((i, j)) {
                *vals.last_mut().expect("a previous entry exists") += v;
            } else {
                cols.push(j);
                vals.push(v);
                row_ptr[i as usize + 1] += 1;
                last = Some((i, j));
            }
        }
        for i in 0..n {
            row_ptr[i + 1] += row_ptr[i];
        }
        CsrOperator::new(n, row_ptr, cols, vals)
    }

    /// The symmetric normalisation `D^{-1/2} A D^{-1/2}`, `D = diag(row sums)` (docs/method.md §6).
    /// Fails on a row whose sum is not positive: such a point has no medial evidence and must
    /// be kept out of the eigenproblem by the caller.
    pub fn normalized(&self) -> Result<Self> {
        let mut inv_sqrt = Vec::with_capacity(self.n);
        for i in 0..self.n {
            let d: f64 = self.vals[self.row_ptr[i]..self.row_ptr[i + 1]].iter().sum();
            if d.is_nan() || d <= 0.0 {
                return Err(bad(format!(
                    "row {i} sums to {d}: cannot normalise (isolated point)"
                )));
            }
            inv_sqrt.push(1.0 / d.sqrt());
        }
        let mut vals = self.vals.clone();
        for i in 0..self.n {
            for e in self.row_ptr[i]..self.row_ptr[i + 1] {
                vals[e] *= inv_sqrt[i] * inv_sqrt[self.cols[e] as usize];
            }
        }
        Ok(CsrOperator {
            vals,
            ..self.clone()
        })
    }

    /// The same operator reporting `blocks` as its row partition ([`BlockOperator::rows`]),
    /// e.g. the kernel's chunks, so that it computes what a split operator over the same
    /// chunks computes, bit for bit.
    ///
    /// # Panics
    /// When `blocks` does not cover the `n` rows (a broken invariant of the caller).
    pub fn with_row_blocks(mut self, blocks: RowBlocks) -> Self {
        assert_eq!(
            blocks.rows(),
            self.n,
            "row blocks cover the operator's rows"
        );
        self.blocks = Some(blocks);
        self
    }

    /// The matrix as a `sprs` CSR view over the same arrays, without copying, for code that
    /// speaks sprs (the library's hand-out format; the eigensolver keeps its own block
    /// multiply, docs/dependencies.md).
    ///
    /// # Errors
    /// sprs's structure error when a row's columns are not sorted or repeat (this operator
    /// allows both; sprs does not).
    pub fn as_sprs(
        &self,
    ) -> std::result::Result<sprs::CsMatViewI<'_, f64, u32, usize>, sprs::errors::StructureError>
    {
        sprs::CsMatViewI::try_new(
            (self.n, self.n),
            &self.row_ptr[..],
            &self.cols[..],
            &self.vals[..],
        )
        .map_err(|(_, _, _, e)| e)
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.vals.len()
    }

    /// The stored entries of row `i` as `(columns, values)`.
    pub fn row(&self, i: usize) -> (&[u32], &[f64]) {
        let r = self.row_ptr[i]..self.row_ptr[i + 1];
        (&self.cols[r.clone()], &self.vals[r])
    }

    /// Whether `A[i][j] == A[j][i]` for every stored entry, within `tol` (absolute).
    pub fn is_symmetric(&self, tol: f64) -> bool {
        let t = self.transposed();
        (0..self.n).all(|i| {
            let (ca, va) = self.row(i);
            let (cb, vb) = t.row(i);
            let mut a: Vec<(u32, f64)> = ca.iter().copied().zip(va.iter().copied()).collect();
            let mut b: Vec<(u32, f64)> = cb.iter().copied().zip(vb.iter().copied()).collect();
            a.sort_by_key(|e| e.0);
            b.sort_by_key(|e| e.0);
            merge_diff(&a, &b) <= tol
        })
    }

    fn transposed(&self) -> CsrOperator {
        let trip: Vec<(u32, u32, f64)> = (0..self.n)
            .flat_map(|i| {
                let (c, v) = self.row(i);
                c.iter()
                    .zip(v)
                    .map(move |(&j, &x)| (j, i as u32, x))
                    .collect::<Vec<_>>()
            })
            .collect();
        CsrOperator::from_triplets(self.n, &trip).expect("transpose of a valid matrix is valid")
    }
}

/// Largest absolute difference between two sparse rows given as sorted `(col, val)` lists
/// (duplicates summed first).
fn merge_diff(a: &[(u32, f64)], b: &[(u32, f64)]) -> f64 {
    let dedup = |r: &[(u32, f64)]| {
        let mut out: Vec<(u32, f64)> = Vec::new();
        for &(c, v) in r {
            match out.last_mut() {
                Some(l) if l.0 == c => l.1 += v,
                _ => out.push((c, v)),
            }
        }
        out
    };
    let (a, b) = (dedup(a), dedup(b));
    let (mut i, mut j, mut worst) = (0, 0, 0.0f64);
    while i < a.len() || j < b.len() {
        if j >= b.len() || (i < a.len() && a[i].0 < b[j].0) {
            worst = worst.max(a[i].1.abs());
            i += 1;
        } else if i >= a.len() || b[j].0 < a[i].0 {
            worst = worst.max(b[j].1.abs());
            j += 1;
        } else {
            worst = worst.max((a[i].1 - b[j].1).abs());
            i += 1;
            j += 1;
        }
    }
    worst
}

impl BlockOperator for CsrOperator {
    fn dim(&self) -> usize {
        self.n
    }

    fn rows(&self) -> RowSplit {
        RowSplit::local(
            self.blocks
                .clone()
                .unwrap_or_else(|| RowBlocks::uniform(self.n, DEFAULT_BLOCK_ROWS)),
        )
    }

    fn apply(&self, x: MatRef<'_, f64>, y: MatMut<'_, f64>) -> Result<()> {
        assert_eq!(
            x.nrows(),
            self.n,
            "CsrOperator::apply: x has the wrong number of rows"
        );
        assert_eq!(
            y.nrows(),
            self.n,
            "CsrOperator::apply: y has the wrong number of rows"
        );
        assert_eq!(
            x.ncols(),
            y.ncols(),
            "CsrOperator::apply: x and y widths differ"
        );
        self.apply_rows(x, 0, y);
        Ok(())
    }

    /// Each block straight into its output: no `n × b` staging matrix (the solver applies
    /// `S` to all `k` Ritz vectors at once in its true-residual check).
    fn apply_own(&self, x: MatRef<'_, f64>, y: &mut [MatMut<'_, f64>]) -> Result<()> {
        let split = self.rows();
        for (part, b) in y.iter_mut().zip(split.own_blocks()) {
            let r = split.blocks.range(b);
            self.apply_rows(x, r.start, part.as_mut());
        }
        Ok(())
    }
}

/// `acc += s · x[j, ..]`: the inner step of every sparse product. A row of a block the
/// solver gathered ([`super::tall::Gathered`]) is contiguous and is read as one slice; any
/// other layout is read entry by entry. Either way the same operations in the same order.
#[inline]
pub(crate) fn add_scaled_row(acc: &mut [f64], s: f64, x: MatRef<'_, f64>, j: usize) {
    let row = x.row(j);
    match row.transpose().try_as_col_major() {
        Some(r) => {
            for (a, &v) in acc.iter_mut().zip(r.as_slice()) {
                *a += s * v;
            }
        }
        None => {
            for (c, a) in acc.iter_mut().enumerate() {
                *a += s * row[c];
            }
        }
    }
}

/// `acc = Σ_e vals[e] · x[cols[e], ..]` for one sparse row (`acc.len() == x.ncols()`), each
/// entry summed in storage order from zero. Block widths the solver uses (1, 2, 4, 8, 16) keep
/// the sums in registers ([`csr_row_fixed`]); any other width goes through
/// [`add_scaled_row`]. Both make the same operations in the same order, so the bits do not
/// depend on the width's path.
#[inline]
pub(crate) fn csr_row(acc: &mut [f64], cols: &[u32], vals: &[f64], x: MatRef<'_, f64>) {
    match acc.len() {
        1 => csr_row_fixed::<1>(acc, cols, vals, x),
        2 => csr_row_fixed::<2>(acc, cols, vals, x),
        4 => csr_row_fixed::<4>(acc, cols, vals, x),
        8 => csr_row_fixed::<8>(acc, cols, vals, x),
        16 => csr_row_fixed::<16>(acc, cols, vals, x),
        _ => {
            acc.fill(0.0);
            match packed(x) {
                Some(xs) => wide::sum_rows_any(acc, cols, vals, xs),
                None => {
                    for (&j, &v) in cols.iter().zip(vals) {
                        add_scaled_row(acc, v, x, j as usize);
                    }
                }
            }
        }
    }
}

/// [`csr_row`] for a width known at compile time. When the rows of `x` are contiguous and
/// `B` apart (the solver's gathered blocks), the whole of `x` is one slice and a row is a
/// fixed-size window of it: the layout is checked once per sparse row, not once per entry.
#[inline]
fn csr_row_fixed<const B: usize>(out: &mut [f64], cols: &[u32], vals: &[f64], x: MatRef<'_, f64>) {
    let mut acc = [0.0f64; B];
    match packed_rows::<B>(x) {
        Some(xs) => wide::sum_rows::<B>(&mut acc, cols, vals, xs),
        None => {
            for (&j, &v) in cols.iter().zip(vals) {
                let row = x.row(j as usize);
                for (c, a) in acc.iter_mut().enumerate() {
                    *a += v * row[c];
                }
            }
        }
    }
    out.copy_from_slice(&acc);
}

/// The packed sum of [`csr_row_fixed`], compiled also for the wider vector units and picked
/// at run time. Only separate multiplies and adds are used (no fused multiply-add, which rounds
/// once instead of twice), so every unit gives the same bits and a job's bytes do not depend
/// on the machine; the wider units only do more of the same operations at once.
mod wide {
    /// `acc[c] += v · xs[j·B + c]` over the entries `(j, v)`, in order.
    #[inline(always)]
    fn plain<const B: usize>(acc: &mut [f64; B], cols: &[u32], vals: &[f64], xs: &[f64]) {
        for (&j, &v) in cols.iter().zip(vals) {
            let r: &[f64; B] = xs[j as usize * B..][..B]
                .try_into()
                .expect("a row of B values");
            for c in 0..B {
                acc[c] += v * r[c];
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512<const B: usize>(acc: &mut [f64; B], cols: &[u32], vals: &[f64], xs: &[f64]) {
        plain::<B>(acc, cols, vals, xs)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    fn avx<const B: usize>(acc: &mut [f64; B], cols: &[u32], vals: &[f64], xs: &[f64]) {
        plain::<B>(acc, cols, vals, xs)
    }

    /// `acc[c] += v · xs[j·w + c]` over the entries `(j, v)`, in order, `w = acc.len()`:
    /// [`super::add_scaled_row`]'s operations on a packed block.
    #[inline(always)]
    fn plain_any(acc: &mut [f64], cols: &[u32], vals: &[f64], xs: &[f64]) {
        let w = acc.len();
        for (&j, &v) in cols.iter().zip(vals) {
            let r = &xs[j as usize * w..][..w];
            for (a, &x) in acc.iter_mut().zip(r) {
                *a += v * x;
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512_any(acc: &mut [f64], cols: &[u32], vals: &[f64], xs: &[f64]) {
        plain_any(acc, cols, vals, xs)
    }

    /// [`plain_any`] on the widest unit there is (the true-residual check's `k` columns).
    #[inline]
    pub(super) fn sum_rows_any(acc: &mut [f64], cols: &[u32], vals: &[f64], xs: &[f64]) {
        #[cfg(target_arch = "x86_64")]
        {
            if acc.len() >= 8 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the feature was detected on this processor.
                return unsafe { avx512_any(acc, cols, vals, xs) };
            }
        }
        plain_any(acc, cols, vals, xs)
    }

    #[inline]
    pub(super) fn sum_rows<const B: usize>(
        acc: &mut [f64; B],
        cols: &[u32],
        vals: &[f64],
        xs: &[f64],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if B >= 8 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the feature was detected on this processor.
                return unsafe { avx512::<B>(acc, cols, vals, xs) };
            }
            if B >= 4 && std::arch::is_x86_feature_detected!("avx") {
                // SAFETY: as above.
                return unsafe { avx::<B>(acc, cols, vals, xs) };
            }
        }
        plain::<B>(acc, cols, vals, xs)
    }

    /// Every variant this processor can run against the plain loop, bit for bit (the
    /// dispatching caller is tested with the solver's layouts in `eigen::tests`).
    #[cfg(test)]
    mod tests {
        use rand::{Rng, SeedableRng};

        fn each_width<const B: usize>(rng: &mut rand_chacha::ChaCha8Rng) {
            let n = 300;
            let xs: Vec<f64> = (0..n * B).map(|_| rng.random::<f64>() - 0.5).collect();
            for _ in 0..50 {
                let len = rng.random_range(0..200);
                let cols: Vec<u32> = (0..len).map(|_| rng.random_range(0..n as u32)).collect();
                let vals: Vec<f64> = (0..len).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect();
                let mut want = [0.0f64; B];
                for (&j, &v) in cols.iter().zip(&vals) {
                    for (c, w) in want.iter_mut().enumerate() {
                        *w += v * xs[j as usize * B + c];
                    }
                }
                let bits = |a: &[f64; B]| a.map(f64::to_bits);
                let mut got = [0.0f64; B];
                super::plain::<B>(&mut got, &cols, &vals, &xs);
                assert_eq!(bits(&got), bits(&want), "plain, width {B}");
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx") {
                        let mut got = [0.0f64; B];
                        // SAFETY: detected.
                        unsafe { super::avx::<B>(&mut got, &cols, &vals, &xs) };
                        assert_eq!(bits(&got), bits(&want), "avx, width {B}");
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        let mut got = [0.0f64; B];
                        // SAFETY: detected.
                        unsafe { super::avx512::<B>(&mut got, &cols, &vals, &xs) };
                        assert_eq!(bits(&got), bits(&want), "avx512, width {B}");
                    }
                }
                let mut got = [0.0f64; B];
                super::sum_rows::<B>(&mut got, &cols, &vals, &xs);
                assert_eq!(bits(&got), bits(&want), "dispatched, width {B}");
            }
        }

        #[test]
        fn any_width_on_every_unit_gives_the_bits_of_the_plain_loop() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
            let n = 150;
            for w in [3, 5, 9, 23, 100] {
                let xs: Vec<f64> = (0..n * w).map(|_| rng.random::<f64>() - 0.5).collect();
                let len = rng.random_range(0..120);
                let cols: Vec<u32> = (0..len).map(|_| rng.random_range(0..n as u32)).collect();
                let vals: Vec<f64> = (0..len).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect();
                let mut want = vec![0.0f64; w];
                for (&j, &v) in cols.iter().zip(&vals) {
                    for (c, x) in want.iter_mut().enumerate() {
                        *x += v * xs[j as usize * w + c];
                    }
                }
                let bits = |a: &[f64]| a.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                let mut got = vec![0.0f64; w];
                super::sum_rows_any(&mut got, &cols, &vals, &xs);
                assert_eq!(bits(&got), bits(&want), "dispatched, width {w}");
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx512f") {
                    let mut got = vec![0.0f64; w];
                    // SAFETY: detected.
                    unsafe { super::avx512_any(&mut got, &cols, &vals, &xs) };
                    assert_eq!(bits(&got), bits(&want), "avx512, width {w}");
                }
            }
        }

        #[test]
        fn every_vector_unit_gives_the_bits_of_the_plain_loop() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
            each_width::<1>(&mut rng);
            each_width::<2>(&mut rng);
            each_width::<4>(&mut rng);
            each_width::<8>(&mut rng);
            each_width::<16>(&mut rng);
        }
    }
}

/// All of `x` (`n × B`) as one row-major slice, if that is its layout.
#[inline]
fn packed_rows<const B: usize>(x: MatRef<'_, f64>) -> Option<&[f64]> {
    if x.ncols() != B {
        return None;
    }
    packed(x)
}

/// All of `x` (`n × w`) as one row-major slice, if that is its layout: rows contiguous and
/// `w` apart (the solver's gathered blocks).
#[inline]
fn packed(x: MatRef<'_, f64>) -> Option<&[f64]> {
    let w = x.ncols();
    if w == 0 || x.nrows() == 0 || x.col_stride() != 1 || x.row_stride() != w as isize {
        return None;
    }
    // SAFETY: `x` is `nrows × w` with unit column stride and row stride `w`, so its elements
    // are exactly the `nrows · w` consecutive values from its first element, all borrowed by
    // `x` for the slice's lifetime.
    Some(unsafe { std::slice::from_raw_parts(x.as_ptr(), x.nrows() * w) })
}

impl CsrOperator {
    /// Rows `first..first + y.nrows()` of `S x` into `y` (each row summed in column order, so
    /// a row's bits do not depend on which call computes it).
    fn apply_rows(&self, x: MatRef<'_, f64>, first: usize, y: MatMut<'_, f64>) {
        let b = x.ncols();
        y.par_row_chunks_mut(APPLY_ROWS)
            .enumerate()
            .for_each(|(chunk, mut yc)| {
                let mut acc = vec![0.0f64; b];
                for r in 0..yc.nrows() {
                    let i = first + chunk * APPLY_ROWS + r;
                    let (cols, vals) = self.row(i);
                    csr_row(&mut acc, cols, vals, x);
                    for (c, &a) in acc.iter().enumerate() {
                        yc[(r, c)] = a;
                    }
                }
            });
    }
}
