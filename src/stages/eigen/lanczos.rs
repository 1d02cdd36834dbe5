//! Block Lanczos with thick restarts for the top-`k` largest-**algebraic** eigenpairs of a
//! symmetric operator (docs/method.md §6, §11.2;
//! paper §4.3).
//!
//! # Method
//!
//! The basis `V` (`n × (m + b)`, `m` = [`LanczosParams::max_basis`], `b` = block size) grows
//! one block at a time: `W = S V_j` (one operator application, i.e. one pass over the disk),
//! then `W` is orthogonalised against the whole basis by two passes of block classical
//! Gram–Schmidt ("twice is enough"), and orthonormalised inside the block by Cholesky QR, also
//! twice (a block that would lose rank or cancel heavily goes column by column instead, two
//! Gram–Schmidt passes per column). The coefficients of the first step are exactly the entries of the
//! projected matrix `H = Vᵀ S V`, so `H` is filled column block by column block and its
//! eigenpairs (Rayleigh–Ritz, faer's dense self-adjoint solver) are the Ritz pairs. A column
//! that loses rank (its remainder is below `1e-10` of `‖S v‖`: the Krylov space is locally
//! exhausted) is replaced by a fresh random vector orthogonal to the basis, drawn from the
//! seeded ChaCha8 stream, so the basis always keeps full rank.
//!
//! When `m` vectors have been applied the basis is restarted thickly: the `keep` Ritz vectors
//! of the largest Ritz values (`keep = k + (m − k)/2`, at most `m − b`) are kept with
//! `H = diag(θ)`, and the last, not yet applied block (the residual directions) becomes the
//! next block, so the Krylov–Schur relation `S V = V H + Q R Eᵀ` survives and
//! `‖R · y_last‖` is the residual estimate of a Ritz vector `V y`. The smallest Ritz values
//! (near −1 on a nearly bipartite kernel) are dropped at every restart: this is what makes the
//! solver largest-algebraic, not largest-magnitude.
//!
//! # Convergence and multiplicities
//!
//! Stopping takes the **true** residuals `‖S v − θ v‖` of the Ritz vectors (`S` applied to
//! all `k` of them at once), and they are what [`EigenResult::residuals`] reports. A Krylov
//! space started from `b` vectors holds at most `b` directions of any eigenspace, so an
//! eigenvalue of multiplicity above `b` (e.g. eigenvalue 1 once per connected component) could
//! be missed. Therefore the first time every estimate of the `k` wanted pairs is ≤
//! `tolerance`, the solver runs one verification cycle: it keeps only the `k` Ritz vectors,
//! adds a fresh random block orthogonal to them and fills the basis again. When the estimates
//! pass after it, the true residuals are taken; it stops only when the `k` wanted values came
//! out of the cycle unchanged (within `2 · tolerance`) with all true residuals passing. A value
//! that changed means a missing eigenvalue was found, and verification repeats; a true
//! residual that fails sends it back to thick restarts. One verification costs about
//! `(m − k)/b + 1` applications. The true residuals are not taken before the first
//! verification: stopping needs one anyway, and they cost as much as `k / b` applications.
//!
//! # The basis split over ranks
//!
//! The rows of the operator come in fixed blocks ([`BlockOperator::rows`]: the kernel's
//! chunks on the real problem) and block `b` lives on rank `b % R` (the SLEPc / Trilinos
//! layout). A rank holds only its rows of the basis and of `S V_j`; the small problems (`H`,
//! the block QR's `R`, the Ritz pairs) are replicated. Every inner product (Gram blocks,
//! norms, residuals) is a per-block partial, gathered from all ranks and summed in block
//! order, and orthogonalisation is Gram–Schmidt through these reductions, so nothing depends
//! on `R`: one process runs the very same code with [`crate::cluster::Local`] and the results
//! are the same bit for bit for any number of ranks. Each application gathers its input
//! block whole (`n × b`, one allgatherv) and computes the own rows
//! ([`BlockOperator::apply_own`]); random vectors are drawn whole on every rank (the same
//! stream) and each keeps its rows. The true-residual check gathers the `k` Ritz vectors on
//! every rank (they are the result, [`EigenResult::vectors`], on every rank).
//!
//! # Determinism
//!
//! Everything depends only on the operator, its row blocks, the parameters and the seed: the
//! random blocks come from `ChaCha8Rng::seed_from_u64(seed)` in a fixed order, each row block
//! is its own allocation (so faer sees the same shapes and alignment on whichever rank holds
//! it), cut into fixed row chunks whose partial sums are added in order, and dense
//! eigenproblems are solved sequentially, so the result is bit-identical whatever the number
//! of rayon threads or of ranks.
//!
//! # Checkpoints at restarts
//!
//! Right after every restart (thick or verification) the whole state of the iteration is
//! small and explicit: the `cur + b` basis columns, `H = diag(θ)`, the position in the
//! random stream, the values of a pending verification and the counters ([`RestartState`]).
//! [`block_lanczos_resumable`] hands it to a callback (the eigen stage writes some of them
//! into the run directory) and can start from one ([`Resume`]) instead of the random start block: because
//! nothing else carries over a restart (the rest of `H` and of the basis is overwritten before
//! it is read again, `R` of the last block is recomputed by the first expansion), the
//! resumed iteration is the uninterrupted one, bit for bit.
//!
//! Under MPI the columns are gathered to rank 0, one block of `b` columns at a time
//! ([`RestartState::gather_columns`]; every rank takes part, the solver completes the gather
//! where the callback did not ask for it, unless every rank's callback said it wants no
//! columns of that state, [`RestartState::skip_columns`]), and rank 0 alone streams them into one file, the
//! same bytes as one process writes. The file does not depend on `R`, so a run may resume on
//! any number of ranks: each rank streams the file and keeps only its row blocks, already
//! laid out as the solver's basis, which the solver takes over ([`Resume`]), so resuming
//! costs no more memory than running.
//!
//! # Small problems
//!
//! When `k ≥ n`, or when a basis of `k + 2b` vectors does not fit in `ℝⁿ`, the solver builds
//! `S` densely (applying it to identity blocks of width `max(b, 64)`) and uses the dense
//! eigendecomposition; [`EigenResult::dense_fallback`] says so. With `k > n` only `n` pairs
//! exist and `n` are returned.

use std::cell::Cell;
use std::rc::Rc;

use faer::linalg::matmul::matmul;
use faer::MatRef;
use faer::{Accum, Mat, MatMut, Par};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::operator::BlockOperator;
use super::tall::{eigh_desc, residual_norms, Dist, Gathered, Tall, ROW_CHUNK};
use crate::error::{Error, Result};

/// A column whose remainder after orthogonalisation is below this fraction of its original
/// norm is numerically in the span of the basis and is replaced by a random vector.
const RANK_TOL: f64 = 1e-10;

/// Another Gram–Schmidt pass is made when a pass shrinks a column below this fraction of its
/// norm (Kahan–Parlett / DGKS criterion).
const REORTH: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// Width of the identity blocks in the dense fallback.
const DENSE_WIDTH: usize = 64;

/// Parameters of [`block_lanczos`].
#[derive(Debug, Clone, PartialEq)]
pub struct LanczosParams {
    /// Number `k` of largest-algebraic eigenpairs wanted (paper: 300).
    pub count: usize,
    /// Vectors per block `b`: `S` is applied to `b` vectors per pass. Use at least the largest
    /// expected multiplicity of a wanted eigenvalue (e.g. the number of connected components)
    /// for speed; smaller blocks still find multiplicities, through the verification cycle.
    pub block_size: usize,
    /// Every returned pair satisfies `‖S v − λ v‖ ≤ tolerance` when `converged`. Absolute:
    /// `S` is normalised, `‖S‖ = 1`. Values much below `1e-13` are not reachable in `f64`.
    pub tolerance: f64,
    /// Give up after this many restarts (thick and verification restarts both count).
    pub max_restarts: usize,
    /// Basis vectors `m` that the Rayleigh–Ritz step works on. The basis storage is
    /// `m + block_size` vectors of `n` doubles (see [`estimate_bytes`]). Default
    /// `max(2k, k + 16b)`; always clamped to `n − b`; must be at least `k + b`. A larger basis
    /// means fewer applications (and restarts) for more memory.
    pub max_basis: Option<usize>,
    /// Seed of the ChaCha8 stream of the start block and of every replacement vector.
    pub seed: u64,
}

impl Default for LanczosParams {
    fn default() -> Self {
        LanczosParams {
            count: 300,
            block_size: 8,
            tolerance: 1e-8,
            max_restarts: 200,
            max_basis: None,
            seed: 0,
        }
    }
}

impl LanczosParams {
    /// Parameters from the `[eigen]` table, for an already resolved `count` (the table may
    /// say `"auto"`, which the caller turns into a number).
    pub fn from_config(cfg: &crate::config::EigenConfig, count: usize, seed: u64) -> Self {
        LanczosParams {
            count,
            block_size: cfg.block_size,
            tolerance: cfg.tolerance,
            max_restarts: cfg.max_restarts,
            max_basis: None,
            seed,
        }
    }
}

/// The eigenpairs found by [`block_lanczos`].
#[derive(Debug, Clone)]
pub struct EigenResult {
    /// Eigenvalues, descending (largest algebraic first); `min(k, n)` of them.
    pub values: Vec<f64>,
    /// Eigenvectors as columns (`n × values.len()`), orthonormal; column `j` goes with
    /// `values[j]`. Signs are arbitrary but deterministic.
    pub vectors: Mat<f64>,
    /// True residuals `‖S v_j − λ_j v_j‖` of the returned pairs.
    pub residuals: Vec<f64>,
    /// Operator applications, i.e. passes over the operator's data.
    pub applications: usize,
    /// Restarts made (thick and verification restarts).
    pub restarts: usize,
    /// Whether every residual is within the tolerance.
    pub converged: bool,
    /// Whether the problem was small enough to be solved densely instead.
    pub dense_fallback: bool,
}

/// Where block Lanczos stands right after a restart, besides the basis columns: enough to
/// continue bit for bit (see the module docs, "Checkpoints at restarts").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RestartHeader {
    /// Operator dimension `n`.
    pub n: usize,
    /// Wanted pairs `k`.
    pub count: usize,
    /// Block size `b`.
    pub block_size: usize,
    /// Rayleigh–Ritz basis size `m`.
    pub basis: usize,
    /// Ritz vectors kept at a thick restart.
    pub keep: usize,
    /// Seed of the random stream.
    pub seed: u64,
    /// Tolerance (it decides when the iteration stops, so a resume must use the same).
    pub tolerance: f64,
    /// Columns already applied (`H` is `cur × cur`); the next block follows them.
    pub cur: usize,
    /// `H = diag(theta)`, `theta.len() == cur`.
    pub theta: Vec<f64>,
    /// Position (in 32-bit words) in the ChaCha8 stream.
    pub rng_word_pos: u128,
    /// The values of the last verification cycle's start, if one is pending.
    pub verified: Option<Vec<f64>>,
    /// Operator applications so far.
    pub applications: usize,
    /// Restarts so far.
    pub restarts: usize,
}

/// The restart callback of [`block_lanczos_resumable`].
type OnRestart<'c> = &'c mut dyn FnMut(RestartState<'_>) -> Result<()>;

/// The state handed to the restart callback of [`block_lanczos_resumable`].
///
/// The basis columns are split over the ranks: [`RestartState::gather_columns`] brings
/// them together. It is a collective that the solver completes itself on every rank after
/// the callback, so a callback may call it once or not at all, on any rank — unless it calls
/// [`RestartState::skip_columns`], which every rank must then call for the same state.
pub struct RestartState<'a> {
    /// Everything but the basis.
    pub header: RestartHeader,
    columns: Rc<Columns<'a>>,
}

/// The split basis columns `0..width` of a restart.
struct Columns<'a> {
    dist: &'a Dist,
    v: &'a Tall,
    width: usize,
    /// Columns gathered at once.
    group: usize,
    gathered: Cell<bool>,
}

impl Columns<'_> {
    fn gather(&self, sink: &mut dyn FnMut(MatRef<'_, f64>) -> Result<()>) -> Result<()> {
        assert!(
            !self.gathered.replace(true),
            "restart columns are gathered once"
        );
        let mut first_err = None;
        let mut c0 = 0;
        while c0 < self.width {
            let w = self.group.min(self.width - c0);
            let g = self.dist.gather(self.v, c0, w);
            if first_err.is_none() {
                first_err = sink(g.view()).err();
            }
            c0 += w;
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Mark the columns as not wanted (see [`RestartState::skip_columns`]).
    fn skip(&self) {
        assert!(
            !self.gathered.replace(true),
            "restart columns are gathered or skipped once"
        );
    }

    /// Gather now if the callback did not (the other ranks may have).
    fn finish(&self) {
        if !self.gathered.get() {
            self.gather(&mut |_| Ok(()))
                .expect("a no-op sink cannot fail");
        }
    }
}

impl<'a> RestartState<'a> {
    fn clone_view(&self) -> RestartState<'a> {
        RestartState {
            header: self.header.clone(),
            columns: self.columns.clone(),
        }
    }

    /// Dimension `n` and number of basis columns (`cur + b`) of the state.
    pub fn shape(&self) -> (usize, usize) {
        (self.header.n, self.columns.width)
    }

    /// Hand the basis columns `0..cur + b` (all `n` rows) to `sink` in order, a few columns
    /// (one block) at a time, so that no rank ever holds the whole basis. A collective: the
    /// ranks gather together (also after `sink` failed: its first error is returned at the
    /// end). At most once per state.
    ///
    /// # Errors
    /// The first error of `sink`.
    pub fn gather_columns(
        &self,
        sink: &mut dyn FnMut(MatRef<'_, f64>) -> Result<()>,
    ) -> Result<()> {
        self.columns.gather(sink)
    }

    /// Tell the solver that no rank wants this state's columns, so that it does not gather
    /// them (the gather is a collective it otherwise completes after the callback). Every
    /// rank's callback must skip the same states: decide from the header, which is the same
    /// on every rank. Instead of [`RestartState::gather_columns`], at most once per state.
    pub fn skip_columns(&self) {
        self.columns.skip();
    }

    /// The state as a [`Resume`] of every row block, gathering the whole basis on every rank
    /// (for tests and small problems).
    pub fn to_resume(&self) -> Resume {
        let (n, width) = self.shape();
        let mut columns = Mat::<f64>::zeros(n, width);
        let mut c0 = 0;
        self.gather_columns(&mut |g| {
            columns.as_mut().subcols_mut(c0, g.ncols()).copy_from(g);
            c0 += g.ncols();
            Ok(())
        })
        .expect("copying cannot fail");
        let blocks = &self.columns.dist.split().blocks;
        Resume {
            header: self.header.clone(),
            blocks: (0..blocks.count()).collect(),
            parts: (0..blocks.count())
                .map(|b| {
                    let r = blocks.range(b);
                    columns.as_ref().subrows(r.start, r.len()).to_owned()
                })
                .collect(),
        }
    }
}

/// A saved [`RestartState`] to start [`block_lanczos_resumable`] from: the header and the
/// basis columns `0..cur + b` of some of the operator's row blocks ([`BlockOperator::rows`]),
/// at least those of the resuming rank. A reader keeps only the blocks of its rank (see the
/// eigen stage), so that no rank ever holds the whole basis.
#[derive(Debug, Clone)]
pub struct Resume {
    /// Everything but the basis.
    pub header: RestartHeader,
    /// The row blocks held, ascending.
    pub blocks: Vec<usize>,
    /// `parts[i]`: the rows of block `blocks[i]` of the basis columns `0..cur + b`. A part
    /// may be wider: with `basis + b` columns (the solver's own layout) the solver takes the
    /// parts over as its basis without copying them.
    pub parts: Vec<Mat<f64>>,
}

/// The parts (of the ascending `blocks`) of the blocks `own`, if all of them are there with
/// the block's rows and at least `width` columns each.
fn own_parts<'p>(
    dist: &Dist,
    blocks: &[usize],
    parts: &'p [Mat<f64>],
    width: usize,
) -> Option<Vec<&'p Mat<f64>>> {
    dist.own()
        .iter()
        .map(|&b| {
            let m = &parts[blocks.binary_search(&b).ok()?];
            (m.nrows() == dist.block_rows(b) && m.ncols() >= width).then_some(m)
        })
        .collect()
}

/// How a problem of dimension `n` will be solved.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Plan {
    Dense,
    Lanczos { basis: usize, keep: usize },
}

/// `max(2k, k + 16b)`: twice the wanted count, and for small `k` room for at least eight
/// blocks per restart cycle besides the kept vectors. With `k + 4b`, `k = 8, b = 4` took twice
/// the applications of `k + 8b` on random graphs; with `k + 8b` the heat kernel of the demo
/// plates (eigenvalues clustered below 1, gaps down to 2e-5; issue #4) needed 298 restarts and
/// 1210 passes for `k = 32` (and failed at the default 200 restarts), 199 restarts and 817
/// passes for `k = 60`; with `k + 16b` 53 restarts / 454 passes and 46 / 401. On the medial
/// demo kernel it changed 90 → 86 passes (`k = 32`) and 101 → 97 (`k = 60`).
fn default_basis(k: usize, b: usize) -> usize {
    (2 * k).max(k + 16 * b)
}

fn plan(n: usize, p: &LanczosParams) -> Plan {
    let (k, b) = (p.count, p.block_size);
    if k >= n {
        return Plan::Dense;
    }
    let wanted = p.max_basis.unwrap_or_else(|| default_basis(k, b));
    let basis = wanted.min(n.saturating_sub(b));
    if basis < k + b {
        return Plan::Dense;
    }
    let keep = (k + (basis - k) / 2).min(basis - b);
    Plan::Lanczos { basis, keep }
}

fn numerical(reason: String) -> Error {
    Error::Numerical {
        stage: "eigen".into(),
        reason,
    }
}

fn validate(n: usize, p: &LanczosParams) -> Result<()> {
    if n == 0 {
        return Err(numerical("the operator has dimension 0".into()));
    }
    if p.count == 0 {
        return Err(Error::config("eigen.count", "must be at least 1"));
    }
    if p.block_size == 0 {
        return Err(Error::config("eigen.block_size", "must be at least 1"));
    }
    if !(p.tolerance.is_finite() && p.tolerance > 0.0) {
        return Err(Error::config(
            "eigen.tolerance",
            format!("must be a positive number, got {}", p.tolerance),
        ));
    }
    if let Some(m) = p.max_basis {
        if m < p.count + p.block_size {
            return Err(Error::config(
                "eigen.max_basis",
                format!(
                    "{m} is smaller than count + block_size = {}",
                    p.count + p.block_size
                ),
            ));
        }
    }
    Ok(())
}

/// Bytes [`block_lanczos`] allocates on one process for a problem of dimension `n` (the
/// operator's own memory not included); [`estimate_rank_bytes`] with every row here.
pub fn estimate_bytes(n: usize, params: &LanczosParams) -> u64 {
    estimate_rank_bytes(n, n, n.div_ceil(ROW_CHUNK), params)
}

/// Bytes [`block_lanczos`] allocates on one rank that holds `own_rows` of the `n` rows, split
/// in `blocks` row blocks in all (the operator's own memory not included), in 8-byte words:
///
/// * throughout: its rows of the basis, `own_rows · (m + b)`; the `k` Ritz vectors of the
///   last true-residual check (`n · k` on every rank: they are the result); the projected
///   problem and its eigenvectors, `3 m²`; the per-block partial inner products and their
///   gathered copy, `2 · blocks · m · b`;
/// * plus the largest transient of the three phases, which never overlap: a gathered block
///   (`n · b`, twice with several ranks: the collective's buffer and the result), the
///   rotation's `ROW_CHUNK × m` temporary per thread, or the residual check's `S X` (the
///   previous vectors are freed first; with one rank `own_rows = n` rows of `S X`, with
///   several the collectives' staging copies besides, see below).
///
/// `tests/heap.rs` measures the solver's peak heap against this. For the dense fallback,
/// about four `n × n` matrices.
pub fn estimate_rank_bytes(
    n: usize,
    own_rows: usize,
    blocks: usize,
    params: &LanczosParams,
) -> u64 {
    let (n64, k, b) = (n as u64, params.count as u64, params.block_size as u64);
    let words = match plan(n, params) {
        Plan::Dense => {
            let w = (params.block_size.max(DENSE_WIDTH).min(n.max(1))) as u64;
            4 * n64 * n64 + 2 * n64 * k.min(n64) + n64 * w
        }
        Plan::Lanczos { basis, .. } => {
            let (m, own) = (basis as u64, own_rows as u64);
            let threads = rayon::current_num_threads() as u64;
            let resident = own * (m + b) + n64 * k + 3 * m * m + 2 * blocks as u64 * m * b;
            let gathered_block = 2 * n64 * b;
            let rotation = threads * ROW_CHUNK as u64 * m;
            // One rank: `S X` (`own = n` rows). Several: the gathered vectors' staging copy
            // (`n · k`) and, applying the split operator, this rank's products, `S X` and the
            // products gathered from all ranks (`2 · own · k + n · k`).
            let residual_check = if own < n64 {
                n64 * k + 2 * own * k
            } else {
                own * k
            };
            resident + gathered_block.max(rotation).max(residual_check)
        }
    };
    words.saturating_mul(8)
}

/// [`estimate_rank_bytes`] of this rank for operator `op` (its [`BlockOperator::rows`]).
pub fn estimate_op_bytes(op: &dyn BlockOperator, params: &LanczosParams) -> u64 {
    let split = op.rows();
    estimate_rank_bytes(op.dim(), split.own_rows(), split.blocks.count(), params)
}

/// The top-`count` largest-algebraic eigenpairs of the symmetric operator `op`, by block
/// Lanczos with thick restarts and full reorthogonalisation (see the module docs).
///
/// Returns `converged: false` (not an error) when `max_restarts` is reached first; the pairs
/// are then the best available, with their true residuals. Errors: invalid parameters, an
/// operator error (I/O), non-finite operator output.
pub fn block_lanczos(op: &dyn BlockOperator, params: &LanczosParams) -> Result<EigenResult> {
    solve(op, params, None, None)
}

/// [`block_lanczos`] that calls `on_restart` with the iteration's state right after every
/// restart, and starts from `resume` when given one that belongs to this problem (same
/// dimension and parameters; another one is ignored with a warning). The result is the same,
/// bit for bit, as that of an uninterrupted [`block_lanczos`] (see the module docs). The
/// dense fallback has no restarts and neither calls nor reads anything.
///
/// # Errors
/// As [`block_lanczos`], and whatever `on_restart` returns.
pub fn block_lanczos_resumable(
    op: &dyn BlockOperator,
    params: &LanczosParams,
    resume: Option<Resume>,
    on_restart: &mut dyn FnMut(RestartState<'_>) -> Result<()>,
) -> Result<EigenResult> {
    solve(op, params, resume, Some(on_restart))
}

fn solve(
    op: &dyn BlockOperator,
    params: &LanczosParams,
    resume: Option<Resume>,
    on_restart: Option<OnRestart<'_>>,
) -> Result<EigenResult> {
    let n = op.dim();
    validate(n, params)?;
    match plan(n, params) {
        Plan::Dense => dense_eigen(op, params),
        Plan::Lanczos { basis, keep } => {
            Solver::new(op, params, basis, keep).run(resume, on_restart)
        }
    }
}

/// Fill `v` column by column with uniform values in `[-0.5, 0.5)`.
fn fill_random(mut v: MatMut<'_, f64>, rng: &mut ChaCha8Rng) {
    for j in 0..v.ncols() {
        for i in 0..v.nrows() {
            v[(i, j)] = rng.random::<f64>() - 0.5;
        }
    }
}

/// Fill columns `c0..c0 + w` of the split `v` as [`fill_random`] fills the whole matrix: every
/// rank draws all `n` values of a column (so the stream does not depend on the split) and
/// keeps its rows.
fn fill_random_split(d: &Dist, v: &mut Tall, c0: usize, w: usize, rng: &mut ChaCha8Rng) {
    let mut full = Mat::<f64>::zeros(d.n(), w);
    fill_random(full.as_mut(), rng);
    d.scatter(full.as_ref(), v, c0);
}

fn col_norm(d: &Dist, v: &Tall, j: usize) -> f64 {
    d.col_norms(v, j, 1)[0]
}

/// Remove from column `col` of `v` its components along columns `lo..col`; return them.
fn project_out(d: &Dist, v: &mut Tall, lo: usize, col: usize) -> Mat<f64> {
    let g = d.gram(v, lo, col - lo, col, 1);
    v.sub_mul(col, lo, g.as_ref());
    g
}

/// Replace column `col` of `v` by a random unit vector orthogonal to columns `0..col`.
fn replace_col(d: &Dist, v: &mut Tall, col: usize, rng: &mut ChaCha8Rng) -> Result<()> {
    fill_random_split(d, v, col, 1, rng);
    let start = col_norm(d, v, col);
    let mut before = start;
    let mut pass = 0;
    loop {
        project_out(d, v, 0, col);
        let after = col_norm(d, v, col);
        if after.is_nan() || after <= RANK_TOL * start {
            return Err(numerical(format!(
                "cannot extend a basis of {col} vectors in dimension {}: no room left",
                d.n()
            )));
        }
        if pass >= 1 && after >= REORTH * before {
            v.scale_col(col, 1.0 / after);
            return Ok(());
        }
        before = after;
        pass += 1;
    }
}

/// Coefficients of orthonormalising a new block against the basis.
struct BlockQr {
    /// `c × b`: components of the raw block along the basis (entries of `Vᵀ S V_j`).
    coeffs: Mat<f64>,
    /// `b × b` upper triangular: the raw block is `V coeffs + Q r` (minus dropped remnants).
    r: Mat<f64>,
}

/// Orthonormalise columns `c..c + b` of `v` against columns `0..c` (orthonormal) and each
/// other. Every inner product is a block-ordered reduction ([`Dist`]), so the result does
/// not depend on the number of ranks.
fn orthonormalize_block(
    d: &Dist,
    v: &mut Tall,
    c: usize,
    b: usize,
    rng: &mut ChaCha8Rng,
) -> Result<BlockQr> {
    let n0 = d.col_norms(v, c, b);
    if let Some(j) = n0.iter().position(|x| !x.is_finite()) {
        return Err(numerical(format!(
            "block column {j} is not finite: the operator returned NaN or infinity"
        )));
    }
    let mut coeffs = Mat::<f64>::zeros(c, b);
    if c > 0 {
        // The recurrence couples the new block mostly to the last two blocks: projecting
        // them out first (cheap: 2b columns) leaves the full passes only the slow loss of
        // orthogonality, so one full pass usually passes the DGKS test and the second — a
        // whole read and write of the basis, the solver's main memory traffic — is skipped.
        let lo = c.saturating_sub(2 * b);
        let g = d.gram(v, lo, c - lo, c, b);
        v.sub_mul(c, lo, g.as_ref());
        coeffs
            .as_mut()
            .submatrix_mut(lo, 0, c - lo, b)
            .copy_from(&g);
        let mut before = d.col_norms(v, c, b);
        for _ in 0..2 {
            let g = d.gram(v, 0, c, c, b);
            v.sub_mul(c, 0, g.as_ref());
            coeffs += &g;
            let after = d.col_norms(v, c, b);
            if after.iter().zip(&before).all(|(a, b)| *a >= REORTH * b) {
                break;
            }
            before = after;
        }
    }
    // CholQR twice ("twice is enough", as for the columns): the second pass removes what the
    // rounding of the first left, and finds a block near the identity.
    let r = match cholqr(d, v, c, b, &n0) {
        None => orthonormalize_columns(d, v, c, b, &n0, &mut coeffs, rng)?,
        Some(r1) => {
            let unit = vec![1.0; b];
            let r2 = match cholqr(d, v, c, b, &unit) {
                Some(r2) => r2,
                None => {
                    // Not seen: the first pass left a well-conditioned block. The sweep's
                    // coefficients are then of `W R₁⁻¹`, so they are carried back by `R₁`.
                    let mut extra = Mat::<f64>::zeros(c, b);
                    let r2 = orthonormalize_columns(d, v, c, b, &unit, &mut extra, rng)?;
                    coeffs += &extra * &r1;
                    r2
                }
            };
            upper_product(r2.as_ref(), r1.as_ref())
        }
    };
    Ok(BlockQr { coeffs, r })
}

/// One Cholesky QR pass over the block's columns `c..c + b` (already orthogonal to the
/// basis): `G = Wᵀ W = Rᵀ R`, `W ← W R⁻¹`; returns `R`. Two reductions and products over the
/// basis rows, where the column-by-column sweep makes about `7b` passes, each too small to pay
/// for its synchronisation. Returns `None`, with `v` untouched, when a column would lose rank
/// (`r_jj ≤ RANK_TOL · norms[j]`) or more than the DGKS share of its norm to the columns before
/// it (`r_jj < REORTH · ‖w_j‖`): the column-by-column path then replaces it or projects the
/// basis out of it once more. Lanczos blocks are nearly always well conditioned, and both
/// paths give the same result in exact arithmetic.
fn cholqr(d: &Dist, v: &mut Tall, c: usize, b: usize, norms: &[f64]) -> Option<Mat<f64>> {
    let g = d.gram(v, c, b, c, b);
    let r = cholesky_upper(g.as_ref())?;
    for j in 0..b {
        let (rjj, wj) = (r[(j, j)], g[(j, j)].sqrt());
        if !(rjj > RANK_TOL * norms[j] && rjj >= REORTH * wj) {
            return None;
        }
    }
    v.mul_cols(c, upper_inverse(r.as_ref()).as_ref());
    Some(r)
}

/// `a · b` of two upper-triangular `p × p` matrices.
fn upper_product(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let p = a.nrows();
    Mat::from_fn(p, p, |i, j| {
        if i > j {
            0.0
        } else {
            (i..=j).map(|l| a[(i, l)] * b[(l, j)]).sum()
        }
    })
}

/// The upper-triangular `R` with `Rᵀ R = g` (symmetric, `p × p`, upper triangle read), or `None`
/// when `g` is not numerically positive definite. Plain sequential Cholesky: `p ≤` the block
/// size, and the same operations in the same order on every rank.
fn cholesky_upper(g: MatRef<'_, f64>) -> Option<Mat<f64>> {
    let p = g.nrows();
    let mut r = Mat::<f64>::zeros(p, p);
    for j in 0..p {
        let s = g[(j, j)] - (0..j).map(|i| r[(i, j)] * r[(i, j)]).sum::<f64>();
        if s.is_nan() || s <= 0.0 {
            return None;
        }
        let rjj = s.sqrt();
        r[(j, j)] = rjj;
        for l in j + 1..p {
            let t = g[(j, l)] - (0..j).map(|i| r[(i, j)] * r[(i, l)]).sum::<f64>();
            r[(j, l)] = t / rjj;
        }
    }
    Some(r)
}

/// `R⁻¹` of an upper-triangular `R` with a non-zero diagonal, by back substitution.
fn upper_inverse(r: MatRef<'_, f64>) -> Mat<f64> {
    let p = r.nrows();
    let mut x = Mat::<f64>::zeros(p, p);
    for j in 0..p {
        x[(j, j)] = 1.0 / r[(j, j)];
        for i in (0..j).rev() {
            let s: f64 = (i + 1..=j).map(|l| r[(i, l)] * x[(l, j)]).sum();
            x[(i, j)] = -s / r[(i, i)];
        }
    }
    x
}

/// The block's columns `c..c + b` orthonormalised one at a time (two Gram–Schmidt passes
/// against the block's earlier columns each), with the basis projected out once more from a
/// column that cancelled heavily, and a column that lost rank replaced by a random one: the
/// path for blocks [`cholqr`] declines. Adds what it projects out along the basis to
/// `coeffs`; returns `R`.
fn orthonormalize_columns(
    d: &Dist,
    v: &mut Tall,
    c: usize,
    b: usize,
    n0: &[f64],
    coeffs: &mut Mat<f64>,
    rng: &mut ChaCha8Rng,
) -> Result<Mat<f64>> {
    let mut r = Mat::<f64>::zeros(b, b);
    for j in 0..b {
        let col = c + j;
        let after_block = col_norm(d, v, col);
        let mut norm = after_block;
        if j > 0 {
            for _ in 0..2 {
                let g = project_out(d, v, c, col);
                for i in 0..j {
                    r[(i, j)] += g[(i, 0)];
                }
            }
            norm = col_norm(d, v, col);
        }
        if norm > RANK_TOL * n0[j] && norm < REORTH * after_block {
            // Heavy cancellation inside the block can bring back components along the basis.
            let g = project_out(d, v, 0, col);
            for i in 0..c {
                coeffs[(i, j)] += g[(i, 0)];
            }
            for i in 0..j {
                r[(i, j)] += g[(c + i, 0)];
            }
            norm = col_norm(d, v, col);
        }
        if norm > RANK_TOL * n0[j] {
            v.scale_col(col, 1.0 / norm);
            r[(j, j)] = norm;
        } else {
            replace_col(d, v, col, rng)?;
        }
    }
    Ok(r)
}

/// The state of one block Lanczos run. The basis is split by rows ([`Dist`], [`Tall`]);
/// everything else (`H`, `R`, the Ritz values, the random stream) is the same on every rank.
struct Solver<'a> {
    op: &'a dyn BlockOperator,
    dist: Dist,
    k: usize,
    b: usize,
    tol: f64,
    max_restarts: usize,
    /// Rayleigh–Ritz basis size `m`.
    basis: usize,
    /// Ritz vectors kept at a thick restart.
    keep: usize,
    rng: ChaCha8Rng,
    seed: u64,
    /// This rank's rows of the `n × (m + b)` basis; columns `0..cur` applied, `cur..cur + b`
    /// the next block.
    v: Tall,
    /// `m × m`; the leading `cur × cur` part is `Vᵀ S V`.
    h: Mat<f64>,
    cur: usize,
    /// `R` of the last applied block, for the residual estimates.
    r_last: Mat<f64>,
    /// `n × k`, every row: the Ritz vectors of the last true-residual check (the result).
    out: Option<Gathered>,
    applications: usize,
    restarts: usize,
}

impl<'a> Solver<'a> {
    fn new(op: &'a dyn BlockOperator, p: &LanczosParams, basis: usize, keep: usize) -> Self {
        let dist = Dist::new(op.rows());
        assert_eq!(
            dist.n(),
            op.dim(),
            "the operator's row blocks cover its rows"
        );
        Solver {
            op,
            dist,
            k: p.count,
            b: p.block_size,
            tol: p.tolerance,
            max_restarts: p.max_restarts,
            basis,
            keep,
            rng: ChaCha8Rng::seed_from_u64(p.seed),
            seed: p.seed,
            // Allocated by `run`: fresh, or taken over from the state resumed from.
            v: Tall { parts: Vec::new() },
            h: Mat::zeros(basis, basis),
            cur: 0,
            r_last: Mat::zeros(p.block_size, p.block_size),
            out: None,
            applications: 0,
            restarts: 0,
        }
    }

    fn run(
        mut self,
        resume: Option<Resume>,
        mut on_restart: Option<OnRestart<'_>>,
    ) -> Result<EigenResult> {
        let (k, b) = (self.k, self.b);
        let mut verified: Option<Vec<f64>> = None;
        match resume {
            Some(r) if self.accepts(&r) => {
                let Resume {
                    header,
                    blocks,
                    parts,
                } = r;
                self.v = self.take_basis(&blocks, parts, header.cur + b);
                self.reset_h(&header.theta);
                self.cur = header.cur;
                self.rng.set_word_pos(header.rng_word_pos);
                self.applications = header.applications;
                self.restarts = header.restarts;
                verified = header.verified;
            }
            other => {
                if other.is_some() {
                    tracing::warn!(
                        "eigen: the saved Lanczos state is of another problem; starting over"
                    );
                }
                self.v = self.dist.zeros(self.basis + b);
                fill_random_split(&self.dist, &mut self.v, 0, b, &mut self.rng);
                orthonormalize_block(&self.dist, &mut self.v, 0, b, &mut self.rng)?;
            }
        }
        loop {
            self.expand()?;
            let cur = self.cur;
            let (theta, y) = eigh_desc(self.h.as_ref().submatrix(0, 0, cur, cur))?;
            let estimates = self.estimates(&y);
            let exhausted = self.restarts >= self.max_restarts;
            let estimated = estimates.iter().all(|&e| e <= self.tol);
            tracing::debug!(
                restarts = self.restarts,
                applications = self.applications,
                converged = estimates.iter().filter(|&&e| e <= self.tol).count(),
                leading = estimates.iter().take_while(|&&e| e <= self.tol).count(),
                worst = estimates.iter().cloned().fold(0.0, f64::max),
                "eigen: cycle"
            );
            self.v.rotate(y.as_ref().subcols(0, self.keep));
            let kept = if estimated && verified.is_none() && !exhausted {
                // The first time the estimates pass, verify before checking: the check
                // (`S` on all `k` Ritz vectors) decides only whether to stop, and stopping
                // needs a verified cycle anyway, so the check after it is the one that
                // counts. Estimates that were wrong cost a verification cycle, not a result.
                verified = Some(theta[..k].to_vec());
                self.restart_verify(&theta[..k])?;
                k
            } else if estimated || exhausted {
                let residuals = self.true_residuals(&theta[..k])?;
                let passed = residuals.iter().all(|&r| r <= self.tol);
                let unchanged = verified.as_deref().is_some_and(|old| {
                    old.iter()
                        .zip(&theta[..k])
                        .all(|(a, t)| (a - t).abs() <= 2.0 * self.tol)
                });
                if (passed && unchanged) || exhausted {
                    return Ok(self.finish(&theta[..k], residuals, passed));
                }
                if passed {
                    verified = Some(theta[..k].to_vec());
                    self.restart_verify(&theta[..k])?;
                    k
                } else {
                    self.restart_thick(&theta[..self.keep]);
                    self.keep
                }
            } else {
                self.restart_thick(&theta[..self.keep]);
                self.keep
            };
            if let Some(f) = on_restart.as_deref_mut() {
                let state = self.state(&theta[..kept], &verified);
                let outcome = f(state.clone_view());
                // Every rank takes part in the gather, whatever its callback did.
                state.columns.finish();
                outcome?;
            }
            crate::faults::checkpoint("eigen: restart");
        }
    }

    /// The state right after a restart that left `H = diag(theta)`.
    fn state(&self, theta: &[f64], verified: &Option<Vec<f64>>) -> RestartState<'_> {
        RestartState {
            header: RestartHeader {
                n: self.dist.n(),
                count: self.k,
                block_size: self.b,
                basis: self.basis,
                keep: self.keep,
                seed: self.seed,
                tolerance: self.tol,
                cur: self.cur,
                theta: theta.to_vec(),
                rng_word_pos: self.rng.get_word_pos(),
                verified: verified.clone(),
                applications: self.applications,
                restarts: self.restarts,
            },
            columns: Rc::new(Columns {
                dist: &self.dist,
                v: &self.v,
                width: self.cur + self.b,
                group: self.b,
                gathered: Cell::new(false),
            }),
        }
    }

    /// Whether `r` is a state of this very problem.
    fn accepts(&self, r: &Resume) -> bool {
        let h = &r.header;
        h.n == self.dist.n()
            && h.count == self.k
            && h.block_size == self.b
            && h.basis == self.basis
            && h.keep == self.keep
            && h.seed == self.seed
            && h.tolerance.to_bits() == self.tol.to_bits()
            && h.theta.len() == h.cur
            && h.cur >= self.k.min(self.keep)
            && h.cur + self.b <= self.basis
            && r.blocks.len() == r.parts.len()
            && r.blocks.windows(2).all(|w| w[0] < w[1])
            && own_parts(&self.dist, &r.blocks, &r.parts, h.cur + self.b).is_some()
            && h.verified.as_ref().is_none_or(|v| v.len() == self.k)
    }

    /// The basis from the accepted state's `parts` (columns `0..width` valid): taken over
    /// when the parts are exactly this rank's blocks in the solver's layout, else copied.
    fn take_basis(&self, blocks: &[usize], parts: Vec<Mat<f64>>, width: usize) -> Tall {
        let full = self.basis + self.b;
        if blocks == self.dist.own() && parts.iter().all(|m| m.ncols() == full) {
            return Tall { parts };
        }
        let mut v = self.dist.zeros(full);
        let from = own_parts(&self.dist, blocks, &parts, width)
            .expect("accepted states hold this rank's blocks");
        for (to, from) in v.parts.iter_mut().zip(from) {
            to.as_mut()
                .subcols_mut(0, width)
                .copy_from(from.as_ref().subcols(0, width));
        }
        v
    }

    /// `S` on columns `c0..c0 + w` of the basis, into columns `t..t + w` (this rank's rows);
    /// returns the gathered input (`n × w`).
    fn apply(&mut self, c0: usize, w: usize, t: usize) -> Result<Gathered> {
        let x = self.dist.gather(&self.v, c0, w);
        let mut out = self.v.cols_mut(t, w);
        self.op.apply_own(x.view(), &mut out)?;
        self.applications += 1;
        Ok(x)
    }

    /// Apply `S` block by block until the Rayleigh–Ritz basis is full.
    fn expand(&mut self) -> Result<()> {
        let b = self.b;
        while self.cur + b <= self.basis {
            let cur = self.cur;
            self.apply(cur, b, cur + b)?;
            let qr = orthonormalize_block(&self.dist, &mut self.v, cur + b, b, &mut self.rng)?;
            for j in 0..b {
                for i in 0..cur {
                    self.h[(i, cur + j)] = qr.coeffs[(i, j)];
                    self.h[(cur + j, i)] = qr.coeffs[(i, j)];
                }
                for i in 0..b {
                    self.h[(cur + i, cur + j)] =
                        0.5 * (qr.coeffs[(cur + i, j)] + qr.coeffs[(cur + j, i)]);
                }
            }
            self.r_last = qr.r;
            self.cur += b;
            crate::faults::checkpoint("eigen: block applied");
        }
        Ok(())
    }

    /// Residual estimates `‖R_last · y[last block]‖` of the top `k` Ritz vectors.
    fn estimates(&self, y: &Mat<f64>) -> Vec<f64> {
        let (b, last) = (self.b, self.cur - self.b);
        (0..self.k)
            .map(|j| {
                (0..b)
                    .map(|i| {
                        let s: f64 = (0..b).map(|l| self.r_last[(i, l)] * y[(last + l, j)]).sum();
                        s * s
                    })
                    .sum::<f64>()
                    .sqrt()
            })
            .collect()
    }

    /// Apply `S` to the first `k` (rotated) Ritz vectors and return their true residuals.
    fn true_residuals(&mut self, theta: &[f64]) -> Result<Vec<f64>> {
        let k = self.k;
        // The Ritz vectors of the previous check are superseded: free them before gathering
        // the new ones, so at most one `n × k` copy is alive (as `estimate_rank_bytes` counts).
        self.out = None;
        let x = self.dist.gather(&self.v, 0, k);
        let mut sx = self.dist.zeros(k);
        self.op.apply_own(x.view(), &mut sx.cols_mut(0, k))?;
        self.applications += 1;
        self.out = Some(x);
        Ok(self.dist.residual_norms(&sx, &self.v, theta))
    }

    /// Thick restart: keep the rotated Ritz vectors `0..keep`, move the unapplied residual
    /// block right after them.
    fn restart_thick(&mut self, theta: &[f64]) {
        let (keep, cur) = (self.keep, self.cur);
        debug_assert!(cur > keep);
        // Columns move left (keep < cur), so copying in increasing order is safe.
        for i in 0..self.b {
            self.v.copy_col(cur + i, keep + i);
        }
        self.reset_h(theta);
        self.cur = keep;
        self.restarts += 1;
    }

    /// Verification restart: keep only the `k` converged Ritz vectors and continue from a fresh
    /// random block orthogonal to them.
    fn restart_verify(&mut self, theta: &[f64]) -> Result<()> {
        let (k, b) = (self.k, self.b);
        fill_random_split(&self.dist, &mut self.v, k, b, &mut self.rng);
        orthonormalize_block(&self.dist, &mut self.v, k, b, &mut self.rng)?;
        self.reset_h(theta);
        self.cur = k;
        self.restarts += 1;
        Ok(())
    }

    /// `H[0..p, 0..p] = diag(θ)`: the kept vectors are Ritz vectors of the old `H`.
    fn reset_h(&mut self, theta: &[f64]) {
        let p = theta.len();
        self.h.as_mut().submatrix_mut(0, 0, p, p).fill(0.0);
        for (i, &t) in theta.iter().enumerate() {
            self.h[(i, i)] = t;
        }
    }

    fn finish(mut self, theta: &[f64], residuals: Vec<f64>, converged: bool) -> EigenResult {
        // The result's column-major copy: `S X` of the check is gone by now, so the two
        // `n × k` matrices fit where the check's peak was.
        let vectors = self
            .out
            .take()
            .expect("true residuals were computed")
            .to_col_major();
        EigenResult {
            values: theta.to_vec(),
            vectors,
            residuals,
            applications: self.applications,
            restarts: self.restarts,
            converged,
            dense_fallback: false,
        }
    }
}

/// Build `S` densely from identity blocks and take its dense eigendecomposition.
fn dense_eigen(op: &dyn BlockOperator, params: &LanczosParams) -> Result<EigenResult> {
    let n = op.dim();
    let width = params.block_size.max(DENSE_WIDTH).min(n);
    let mut a = Mat::<f64>::zeros(n, n);
    let mut applications = 0;
    let mut j0 = 0;
    while j0 < n {
        let w = width.min(n - j0);
        let e = Mat::<f64>::from_fn(n, w, |i, j| if i == j0 + j { 1.0 } else { 0.0 });
        op.apply(e.as_ref(), a.as_mut().subcols_mut(j0, w))?;
        applications += 1;
        j0 += w;
    }
    let sym = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (a[(i, j)] + a[(j, i)]));
    let (values, vecs) = eigh_desc(sym.as_ref())?;
    let k = params.count.min(n);
    let vectors = vecs.as_ref().subcols(0, k).to_owned();
    let mut ax = Mat::<f64>::zeros(n, k);
    matmul(
        ax.as_mut(),
        Accum::Replace,
        a.as_ref(),
        vectors.as_ref(),
        1.0,
        Par::Seq,
    );
    let residuals = residual_norms(ax.as_ref(), vectors.as_ref(), &values[..k]);
    let converged = residuals.iter().all(|&r| r <= params.tolerance);
    Ok(EigenResult {
        values: values[..k].to_vec(),
        vectors,
        residuals,
        applications,
        restarts: 0,
        converged,
        dense_fallback: true,
    })
}

#[cfg(test)]
mod resume_tests {
    use super::super::operator::CsrOperator;
    use super::*;

    /// `S` of a random graph of two components (so that the verification cycle runs too).
    fn operator(n: usize, seed: u64) -> CsrOperator {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let half = n as u32 / 2;
        let mut t = Vec::new();
        for i in 0..n as u32 {
            let (lo, len) = if i < half {
                (0, half)
            } else {
                (half, n as u32 - half)
            };
            let ring = lo + (i - lo + 1) % len;
            t.push((i, ring, 1.0));
            t.push((ring, i, 1.0));
            for _ in 0..3 {
                let j = lo + rng.random_range(0..len);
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

    fn same(a: &EigenResult, b: &EigenResult) -> bool {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let cols = |m: &Mat<f64>| {
            (0..m.ncols())
                .flat_map(|j| (0..m.nrows()).map(move |i| m[(i, j)].to_bits()))
                .collect::<Vec<_>>()
        };
        bits(&a.values) == bits(&b.values)
            && bits(&a.residuals) == bits(&b.residuals)
            && cols(&a.vectors) == cols(&b.vectors)
            && (a.applications, a.restarts, a.converged)
                == (b.applications, b.restarts, b.converged)
    }

    #[test]
    fn resuming_from_any_restart_gives_the_uninterrupted_result_bit_for_bit() {
        let op = operator(400, 3);
        let params = LanczosParams {
            count: 10,
            block_size: 2,
            tolerance: 1e-9,
            max_restarts: 100,
            max_basis: Some(24),
            seed: 11,
        };
        let mut saved = vec![];
        let full = block_lanczos_resumable(&op, &params, None, &mut |s| {
            saved.push(s.to_resume());
            Ok(())
        })
        .unwrap();
        assert!(full.converged);
        assert!(saved.len() >= 3, "only {} restarts", saved.len());
        assert!(
            saved.iter().any(|s| s.header.verified.is_some()),
            "a verification cycle was saved"
        );
        assert!(same(&full, &block_lanczos(&op, &params).unwrap()));
        for r in saved {
            let at = r.header.restarts;
            let mut later = 0;
            let resumed = block_lanczos_resumable(&op, &params, Some(r), &mut |s| {
                assert!(s.header.restarts > at);
                later += 1;
                Ok(())
            })
            .unwrap();
            assert!(same(&full, &resumed), "resumed from restart {at}");
            assert_eq!(later, full.restarts - at, "restarts after {at}");
        }
    }

    #[test]
    fn a_state_of_another_problem_is_ignored() {
        let op = operator(300, 5);
        let params = LanczosParams {
            count: 6,
            block_size: 2,
            tolerance: 1e-9,
            max_basis: Some(20),
            ..Default::default()
        };
        let mut first = None;
        block_lanczos_resumable(&op, &params, None, &mut |s| {
            first.get_or_insert_with(|| s.to_resume());
            Ok(())
        })
        .unwrap();
        let other = LanczosParams { seed: 99, ..params };
        let resumed = block_lanczos_resumable(&op, &other, first, &mut |_| Ok(())).unwrap();
        assert!(same(&resumed, &block_lanczos(&op, &other).unwrap()));
    }
}

#[cfg(test)]
mod block_qr_tests {
    use super::super::operator::CsrOperator;
    use super::*;

    fn random_mat(p: usize, q: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
        Mat::from_fn(p, q, |_, _| rng.random::<f64>() - 0.5)
    }

    fn max_abs(m: MatRef<'_, f64>) -> f64 {
        (0..m.ncols())
            .flat_map(|j| (0..m.nrows()).map(move |i| m[(i, j)].abs()))
            .fold(0.0, f64::max)
    }

    #[test]
    fn cholesky_and_triangular_inverse_against_the_definitions() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for p in 1..=16 {
            let a = random_mat(p + 3, p, &mut rng);
            let g = a.transpose() * &a;
            let r = cholesky_upper(g.as_ref()).expect("a Gram matrix of full rank");
            for j in 0..p {
                assert!(r[(j, j)] > 0.0);
                for i in j + 1..p {
                    assert_eq!(r[(i, j)], 0.0, "upper triangular");
                }
            }
            let back = r.transpose() * &r;
            assert!(max_abs((&back - &g).as_ref()) <= 1e-13 * max_abs(g.as_ref()));
            let x = upper_inverse(r.as_ref());
            let eye = Mat::<f64>::identity(p, p);
            assert!(max_abs((&r * &x - &eye).as_ref()) <= 1e-11);
            let s = random_mat(p, p, &mut rng);
            let t = random_mat(p, p, &mut rng);
            let upper =
                |m: &Mat<f64>| Mat::from_fn(p, p, |i, j| if i <= j { m[(i, j)] } else { 0.0 });
            let (s, t) = (upper(&s), upper(&t));
            let prod = upper_product(s.as_ref(), t.as_ref());
            assert!(max_abs((&prod - &s * &t).as_ref()) <= 1e-14);
        }
        // Not positive definite: refused, not a NaN factor.
        let mut g = Mat::<f64>::identity(3, 3);
        g[(2, 2)] = -1.0;
        assert!(cholesky_upper(g.as_ref()).is_none());
        let singular = Mat::from_fn(2, 2, |_, _| 1.0);
        assert!(cholesky_upper(singular.as_ref()).is_none());
    }

    /// A basis of `c` orthonormal columns and a raw block of `b` after it, on a split of `n`
    /// rows into several row blocks.
    fn setup(n: usize, c: usize, b: usize, seed: u64) -> (Dist, Tall, Mat<f64>, ChaCha8Rng) {
        let op = CsrOperator::from_triplets(n, &[]).unwrap();
        let dist = Dist::new(op.rows());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = dist.zeros(c + b);
        fill_random_split(&dist, &mut v, 0, c, &mut rng);
        for j in 0..c {
            for _ in 0..2 {
                project_out(&dist, &mut v, 0, j);
            }
            let norm = col_norm(&dist, &v, j);
            v.scale_col(j, 1.0 / norm);
        }
        fill_random_split(&dist, &mut v, c, b, &mut rng);
        let raw = whole(&dist, &v, c, b);
        (dist, v, raw, rng)
    }

    fn whole(d: &Dist, v: &Tall, c0: usize, w: usize) -> Mat<f64> {
        d.gather(v, c0, w).to_col_major()
    }

    /// `Q` orthonormal and orthogonal to the basis, `raw = V coeffs + Q r`, `r` upper
    /// triangular with a positive diagonal.
    fn check_qr(d: &Dist, v: &Tall, c: usize, b: usize, raw: &Mat<f64>, qr: &BlockQr) {
        let basis = whole(d, v, 0, c);
        let q = whole(d, v, c, b);
        let eye = Mat::<f64>::identity(b, b);
        assert!(max_abs((q.transpose() * &q - &eye).as_ref()) <= 1e-14);
        assert!(max_abs((basis.transpose() * &q).as_ref()) <= 1e-14);
        let rebuilt = &basis * &qr.coeffs + &q * &qr.r;
        assert!(max_abs((&rebuilt - raw).as_ref()) <= 1e-13 * max_abs(raw.as_ref()));
        for j in 0..b {
            assert!(qr.r[(j, j)] > 0.0);
            for i in j + 1..b {
                assert_eq!(qr.r[(i, j)], 0.0);
            }
        }
    }

    #[test]
    fn cholesky_qr_and_the_column_sweep_give_the_same_block() {
        for (n, c, b, seed) in [
            (3000, 40, 8, 1),
            (2500, 17, 5, 2),
            (1100, 0, 8, 3),
            (4096, 64, 16, 4),
        ] {
            let (d, mut v, raw, mut rng) = setup(n, c, b, seed);
            let mut v2 = Tall {
                parts: v.parts.clone(),
            };
            let qr = orthonormalize_block(&d, &mut v, c, b, &mut rng).unwrap();
            check_qr(&d, &v, c, b, &raw, &qr);
            // The plain path: the basis projected out as `orthonormalize_block` does, then the
            // columns one by one.
            let n0 = d.col_norms(&v2, c, b);
            let mut coeffs = Mat::<f64>::zeros(c, b);
            if c > 0 {
                for _ in 0..2 {
                    let g = d.gram(&v2, 0, c, c, b);
                    v2.sub_mul(c, 0, g.as_ref());
                    coeffs += &g;
                }
            }
            let r = orthonormalize_columns(&d, &mut v2, c, b, &n0, &mut coeffs, &mut rng).unwrap();
            let plain = BlockQr { coeffs, r };
            check_qr(&d, &v2, c, b, &raw, &plain);
            // QR with a positive diagonal is unique: both paths give the same factors.
            let (q1, q2) = (whole(&d, &v, c, b), whole(&d, &v2, c, b));
            assert!(max_abs((&q1 - &q2).as_ref()) <= 1e-12, "n {n} c {c} b {b}");
            assert!(max_abs((&qr.r - &plain.r).as_ref()) <= 1e-12 * max_abs(qr.r.as_ref()));
        }
    }

    #[test]
    fn blocks_cholesky_qr_declines_go_column_by_column() {
        // Column 2 nearly a copy of column 0 (heavy cancellation), column 4 exactly one of
        // column 1 (no rank): CholQR declines, the sweep projects again and replaces.
        let (n, c, b) = (2000, 24, 6);
        let (d, mut v, _, mut rng) = setup(n, c, b, 9);
        let mut w = whole(&d, &v, c, b);
        let mut rng2 = ChaCha8Rng::seed_from_u64(10);
        for i in 0..n {
            w[(i, 2)] = w[(i, 0)] + 1e-6 * (rng2.random::<f64>() - 0.5);
            w[(i, 4)] = w[(i, 1)];
        }
        d.scatter(w.as_ref(), &mut v, c);
        let n0 = d.col_norms(&v, c, b);
        let before = Tall {
            parts: v.parts.clone(),
        };
        assert!(cholqr(&d, &mut v, c, b, &n0).is_none());
        assert!(
            (0..c + b).all(|j| whole(&d, &v, j, 1) == whole(&d, &before, j, 1)),
            "a declined block is left as it was"
        );
        let qr = orthonormalize_block(&d, &mut v, c, b, &mut rng).unwrap();
        let q = whole(&d, &v, c, b);
        let basis = whole(&d, &v, 0, c);
        let eye = Mat::<f64>::identity(b, b);
        assert!(max_abs((q.transpose() * &q - &eye).as_ref()) <= 1e-13);
        assert!(max_abs((basis.transpose() * &q).as_ref()) <= 1e-13);
        assert!(
            qr.r[(2, 2)] < 1e-5 * qr.r[(0, 0)],
            "the near copy keeps only its remainder"
        );
    }
}
