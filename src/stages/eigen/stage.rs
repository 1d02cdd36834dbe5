//! The `eigen` stage's driver: degrees and connected rows from the kernel chunks, then block
//! Lanczos on `S` — in memory when the normalised kernel fits a quarter of the budget, else
//! streamed from the chunks on every pass.
//!
//! The operator's rows, and the Lanczos basis with them, are split over the ranks
//! ([`super::disk::SplitOperator`], one process being the case of one rank); every rank runs
//! the same iteration on its rows, the eigenvectors are gathered at the end, and rank 0
//! writes.
//!
//! Directory `05-eigen/`: `eigenvalues.txt` (one per line, descending), `spectrum.bin` (the
//! eigenvalues, the degrees and the connected-row map) and the NumPy files, of which
//! `eigenvectors.npy` is the only copy of the eigenvectors (mapped when the stage is reused;
//! the manifest's hash vouches for it as for every output). While
//! the stage runs, `restart-kNNNNN.bin` holds the Lanczos state of a recent restart of the
//! solve for `k = NNNNN` pairs (saved when the work since the last save is four times the save,
//! `save_restart`; written uncompressed and without fsync: a torn one fails its checksum),
//! committed to the manifest, so that a killed
//! (or preempted and requeued) run continues from there and ends with the same bytes
//! (see [`super::lanczos`], "Checkpoints at restarts"). The runner removes these files once the
//! stage is committed.

use crate::pipeline::graph::Stage;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::disk::{in_memory_bytes, Normalisation, Residence, SplitOperator};
use super::lanczos::{block_lanczos_resumable, RestartHeader, RestartState, Resume};
use super::operator::{RowSplit, DEFAULT_BLOCK_ROWS};
use super::{
    estimate_bytes, estimate_op_bytes, estimate_rank_bytes, BlockOperator, EigenResult,
    LanczosParams,
};
use crate::config::{EigenCount, JobConfig};
use crate::data::blob::{self, Codec};
use crate::data::Column;
use crate::error::{Error, Result};
use crate::io::atomic::Durability;
use crate::pipeline::manifest::fingerprint;
use crate::pipeline::{StageCtx, StageOutput};
use crate::stages::kernel::stage::KernelArtifacts;

const SPECTRUM_MAGIC: [u8; 4] = *b"MSEV";
/// 2: the eigenvectors left out (they are `eigenvectors.npy`'s alone), the file renamed from
/// `vectors.bin`.
const SPECTRUM_VERSION: u16 = 2;
/// The name of the file with everything of the [`Spectrum`] but its eigenvectors.
const SPECTRUM_FILE: &str = "spectrum.bin";

/// What `spectrum.bin` holds: the [`Spectrum`] without its eigenvectors (written borrowed,
/// read owned; bincode lays a slice and a `Vec` out alike).
#[derive(Serialize)]
struct SpectrumFileRef<'a> {
    values: &'a [f64],
    degree: &'a [f64],
    connected: &'a [u32],
}

/// [`SpectrumFileRef`], read back.
#[derive(Deserialize)]
struct SpectrumFile {
    values: Vec<f64>,
    degree: Vec<f64>,
    connected: Vec<u32>,
}
const RESTART_MAGIC: [u8; 4] = *b"MSLR";
const RESTART_VERSION: u16 = 1;
/// The solver's arithmetic: a change that moves the pairs' bits (not their values beyond the
/// tolerance) bumps it, so a run directory of an older solver recomputes the stage instead of
/// resuming from a checkpoint the new solver would continue differently. 2: the block
/// orthonormalised by Cholesky QR.
const METHOD_VERSION: u32 = 2;

/// Eigenpairs over the connected working points, and what is needed to use them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Spectrum {
    /// Eigenvalues of `S` (= of `M̂`), descending.
    pub values: Vec<f64>,
    /// Eigenvectors of `S`, column-major `connected.len() × values.len()`: on the heap as the
    /// solver makes them, mapped from `eigenvectors.npy` once the stage has written it (they
    /// are the largest value the runner keeps, `n · k` doubles).
    pub vectors: Column<f64>,
    /// Kernel row sums per working point.
    pub degree: Vec<f64>,
    /// Working index of each eigen-row.
    pub connected: Vec<u32>,
}

impl Spectrum {
    /// The eigenvectors as a faer view.
    pub fn vectors(&self) -> faer::MatRef<'_, f64> {
        faer::MatRef::from_column_major_slice(
            &self.vectors,
            self.connected.len(),
            self.values.len(),
        )
    }
}

/// What the eigen stage reports.
#[derive(Debug, Serialize)]
pub struct EigenReport {
    /// Connected working points (the problem size).
    pub connected: usize,
    /// Isolated working points kept out of the problem.
    pub isolated: usize,
    /// Eigenpairs computed.
    pub count: usize,
    /// The largest eigenvalues (up to 10).
    pub top: Vec<f64>,
    /// Eigenvalues within 1e-6 of 1 (≈ connected components of the kernel graph).
    pub near_one: usize,
    /// Largest true residual `‖S v − λ v‖`.
    pub max_residual: f64,
    /// All residuals.
    pub residuals: Vec<f64>,
    /// Operator applications (passes over the kernel when streamed).
    pub passes: usize,
    /// Restarts.
    pub restarts: usize,
    /// `"memory"` or `"mapped"` (scratch files, memory-mapped).
    pub operator: String,
    /// Whether all residuals reached the tolerance.
    pub converged: bool,
    /// Restart from which this run continued the solve of an interrupted one (0: none).
    pub resumed_at_restart: usize,
}

/// The eigen stage's fingerprint, from the job and the `kernel` stage's fingerprint.
pub fn stage_fingerprint(cfg: &JobConfig, kernel_fingerprint: &str) -> String {
    fingerprint(
        "eigen",
        &(&cfg.eigen, cfg.diffusion.t, cfg.job.seed),
        &[
            SPECTRUM_VERSION as u32,
            crate::pipeline::graph::NPY_OUTPUTS_VERSION,
            METHOD_VERSION,
        ],
        &[kernel_fingerprint],
    )
}

/// The finished stage's value from its run directory: `spectrum.bin`, and the eigenvectors
/// mapped from `eigenvectors.npy`.
///
/// # Errors
/// I/O errors; a corrupt `spectrum.bin`, or an `eigenvectors.npy` whose shape is not
/// connected rows × eigenvalues.
pub fn load(run: &Path) -> Result<Spectrum> {
    let file: SpectrumFile = blob::read_bincode(
        &Stage::Eigen.path(run, SPECTRUM_FILE),
        SPECTRUM_MAGIC,
        SPECTRUM_VERSION,
    )?;
    let vectors = mapped_vectors(
        &Stage::Eigen.path(run, "eigenvectors.npy"),
        file.connected.len(),
        file.values.len(),
    )?;
    Ok(Spectrum {
        values: file.values,
        vectors,
        degree: file.degree,
        connected: file.connected,
    })
}

/// `spectrum.bin` at `path`: everything of `s` but its eigenvectors.
fn write_spectrum_file(path: &Path, s: &Spectrum) -> Result<()> {
    let header = SpectrumFileRef {
        values: &s.values,
        degree: &s.degree,
        connected: &s.connected,
    };
    blob::write_bincode_as(
        path,
        SPECTRUM_MAGIC,
        SPECTRUM_VERSION,
        Codec::Stored,
        &header,
    )
}

/// The eigenvectors of `path` (the stage's `eigenvectors.npy`, Fortran `m × k`), mapped.
fn mapped_vectors(path: &Path, m: usize, k: usize) -> Result<Column<f64>> {
    Column::map_npy_array(path, &[m, k], crate::io::npy::Order::Fortran)
}

/// Compute the stage in `ctx` (every rank takes part) from `kernel`, with its `memory` plan
/// when the caller made it already (else it is made here, on `ctx`'s ranks): the spectrum and,
/// on rank 0, the files and report.
///
/// # Errors
/// Chunk errors; [`Error::Numerical`] when no point is connected; [`Error::Budget`] when the
/// Lanczos basis does not fit the memory budget.
pub fn run(
    ctx: &mut StageCtx,
    cfg: &JobConfig,
    kernel: &KernelArtifacts,
    memory: Option<MemoryPlan>,
) -> Result<Option<(Spectrum, StageOutput)>> {
    let memory = match memory {
        Some(m) => m,
        None => memory_plan(cfg, &kernel.chunks, kernel.n, ctx.comm().as_ref())?,
    };
    let (spectrum, report) = compute(ctx, cfg, &kernel.chunks, kernel.n, &memory)?;
    if !ctx.is_root() {
        return Ok(Some((spectrum, StageOutput::default())));
    }
    let values = ctx.dir.join("eigenvalues.txt");
    let text: String = spectrum
        .values
        .iter()
        .map(|v| format!("{v:.17e}\n"))
        .collect();
    crate::io::atomic::write_bytes_atomic(&values, text.as_bytes())?;
    let header = ctx.dir.join(SPECTRUM_FILE);
    write_spectrum_file(&header, &spectrum)?;
    let mut files = vec![values, header];
    files.extend(write_npy(&ctx.dir, &spectrum)?);
    // Just written from these very values: mapped without reading it back.
    let mut spectrum = spectrum;
    spectrum.vectors = mapped_vectors(
        &ctx.dir.join("eigenvectors.npy"),
        spectrum.connected.len(),
        spectrum.values.len(),
    )?;
    let report = serde_json::to_value(&report).expect("report serialises");
    Ok(Some((spectrum, StageOutput { files, report })))
}

/// The spectrum for NumPy: `eigenvalues.npy` (`k`, descending), `eigenvectors.npy` (`m × k`,
/// Fortran order as held, column `j` the eigenvector of value `j`, row `r` for working point
/// `connected[r]`), `connected.npy` (`m` working indices, `u32`) and `degree.npy` (every
/// working point's kernel row sum): the right eigenvectors of `M̂` are `v / sqrt(degree)`.
fn write_npy(dir: &std::path::Path, s: &Spectrum) -> Result<Vec<std::path::PathBuf>> {
    use crate::io::npy::{write, Order};
    let (m, k) = (s.connected.len(), s.values.len());
    let files = [
        "eigenvalues.npy",
        "eigenvectors.npy",
        "connected.npy",
        "degree.npy",
    ]
    .map(|f| dir.join(f));
    write(&files[0], &[k], Order::C, &s.values)?;
    write(&files[1], &[m, k], Order::Fortran, &s.vectors[..])?;
    write(&files[2], &[m], Order::C, &s.connected)?;
    write(&files[3], &[s.degree.len()], Order::C, &s.degree)?;
    Ok(files.to_vec())
}

/// How the eigen stage shares the budget: the Lanczos basis at most half, the kernel operator
/// (in memory, or one decoded chunk at a time while the mapped scratch files are written) at
/// most a quarter; the rest is for the degrees and the process itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MemoryPlan {
    /// Hold the normalised kernel in memory (else in memory-mapped scratch files).
    pub in_memory: bool,
    /// Estimated bytes of the Lanczos basis and workspace for the first solve.
    pub lanczos_bytes: u64,
}

/// Bytes one decoded chunk takes while the operator is built from it (or, streamed, applied
/// to `b` vectors): the file, the decompressed payload, the decoded rows and the per-row
/// accumulators.
fn decoded_chunk_bytes(meta: &crate::data::chunk::ChunkMeta, b: usize) -> u64 {
    let rows = meta.row_count as u64;
    let csr = meta.nnz * 8 + (rows + 1) * 8;
    meta.file_len_bytes + 2 * csr + rows * (32 + 8 * b as u64)
}

/// The Lanczos basis's part of [`memory_plan`]: the solver's parameters and the bytes the
/// rank holding the most rows allocates for `n` working points on `ranks` ranks. It needs
/// no kernel, so the job checks it before the kernel runs: a basis that cannot fit fails
/// at the start, not after the kernel's minutes.
///
/// # Errors
/// [`Error::Budget`] when the basis needs more than half the budget.
pub fn basis_plan(cfg: &JobConfig, n: usize, ranks: usize) -> Result<(LanczosParams, u64)> {
    let budget = cfg.job.memory_budget.0;
    let blocks = n.div_ceil(DEFAULT_BLOCK_ROWS);
    let own_rows = (blocks.div_ceil(ranks) * DEFAULT_BLOCK_ROWS).min(n);
    let k = match cfg.eigen.count {
        EigenCount::Fixed(k) => k,
        EigenCount::Auto => 32,
    }
    .min(n);
    let params = LanczosParams::from_config(&cfg.eigen, k, cfg.job.seed);
    let lanczos_bytes = if ranks == 1 {
        estimate_bytes(n, &params)
    } else {
        estimate_rank_bytes(n, own_rows, blocks, &params)
    };
    if lanczos_bytes > budget / 2 {
        return Err(Error::Budget {
            stage: "eigen".into(),
            requested: lanczos_bytes,
            available: budget / 2,
        });
    }
    Ok((params, lanczos_bytes))
}

/// The eigen stage's memory plan for kernel `chunks` over `n` working points on the ranks of
/// `comm`, from the chunk headers alone. Under MPI a rank holds only the basis rows and the
/// operator rows of its own chunks ([`crate::cluster::owner`]); the plan is for the rank that
/// holds the most, so that every rank makes the same decisions.
///
/// # Errors
/// [`Error::Budget`] naming the part that cannot fit its share (the Lanczos basis, for the
/// problem size bounded by `n`; one decoded chunk); chunk header errors.
pub fn memory_plan(
    cfg: &JobConfig,
    chunks: &[PathBuf],
    n: usize,
    comm: &dyn crate::cluster::Comm,
) -> Result<MemoryPlan> {
    let budget = cfg.job.memory_budget.0;
    let metas = chunks
        .iter()
        .map(|c| crate::data::chunk::read_chunk_header(c))
        .collect::<Result<Vec<_>>>()?;
    // The operator's rows follow the chunks (rank `owner(c, R)` holds chunk c); the basis
    // rows follow fixed blocks of DEFAULT_BLOCK_ROWS (see `disk::SplitOperator`).
    let ranks = comm.size();
    let mut own_nnz = vec![0u64; ranks];
    for (c, m) in metas.iter().enumerate() {
        own_nnz[crate::cluster::owner(c, ranks)] += m.nnz;
    }
    let nnz = own_nnz.iter().copied().max().unwrap_or(0);
    let (params, lanczos_bytes) = basis_plan(cfg, n, ranks)?;
    let in_memory = in_memory_bytes(nnz, n.div_ceil(ranks)) <= budget / 4;
    let largest = metas
        .iter()
        .map(|m| decoded_chunk_bytes(m, params.block_size))
        .max()
        .unwrap_or(0);
    if !in_memory && largest > budget / 4 {
        return Err(Error::Budget {
            stage: "eigen".into(),
            requested: largest,
            available: budget / 4,
        });
    }
    Ok(MemoryPlan {
        in_memory,
        lanczos_bytes,
    })
}

fn compute(
    ctx: &mut StageCtx,
    cfg: &JobConfig,
    chunks: &[PathBuf],
    n: usize,
    memory: &MemoryPlan,
) -> Result<(Spectrum, EigenReport)> {
    let comm = ctx.comm();
    let norm = Normalisation::compute_split(chunks, n, comm.as_ref())?;
    let m = norm.connected.len();
    if m < 2 {
        return Err(Error::Numerical {
            stage: "eigen".into(),
            reason: format!(
                "only {m} of {n} working points have any kernel entry: the cloud shows no medial \
                 structure (a single-view scan? wrong normal orientation?)"
            ),
        });
    }
    let in_memory = memory.in_memory;
    // One process runs the very code of R ranks (with `Local`): the same row blocks, the
    // same reductions, the same bits.
    // A kernel that does not fit is written once, uncompressed, into scratch files of the
    // stage directory and memory-mapped (removed with the operator): each pass then costs a
    // read of the page cache, not a decoding of every chunk (see `disk`). Building it holds
    // one decoded chunk at a time.
    let residence = if in_memory {
        Residence::Memory
    } else {
        Residence::Mapped(ctx.dir.clone())
    };
    let op: Box<dyn BlockOperator> = Box::new(SplitOperator::new(chunks, &norm, residence, comm)?);
    let counted = Counted {
        op: op.as_ref(),
        progress: crate::pipeline::progress::current(),
    };
    counted.progress.set_unit("passes");
    let mut resumed_at_restart = 0;
    let result = match cfg.eigen.count {
        EigenCount::Fixed(k) => solve(ctx, &counted, cfg, k.min(m), &mut resumed_at_restart)?,
        EigenCount::Auto => solve_auto(ctx, &counted, cfg, m, &mut resumed_at_restart)?,
    };
    if !result.converged {
        tracing::warn!(
            "eigen: not every pair reached eigen.tolerance = {:e} within {} restarts (largest residual {:e})",
            cfg.eigen.tolerance,
            cfg.eigen.max_restarts,
            result.residuals.iter().cloned().fold(0.0, f64::max)
        );
    }
    let report = EigenReport {
        connected: m,
        isolated: n - m,
        count: result.values.len(),
        top: result.values.iter().take(10).cloned().collect(),
        near_one: result
            .values
            .iter()
            .filter(|&&v| (1.0 - v).abs() < 1e-6)
            .count(),
        max_residual: result.residuals.iter().cloned().fold(0.0, f64::max),
        residuals: result.residuals.clone(),
        passes: result.applications,
        restarts: result.restarts,
        operator: if in_memory { "memory" } else { "mapped" }.into(),
        converged: result.converged,
        resumed_at_restart,
    };
    let k = result.values.len();
    let mut vectors = Vec::with_capacity(m * k);
    for c in 0..k {
        for r in 0..m {
            vectors.push(result.vectors[(r, c)]);
        }
    }
    let spectrum = Spectrum {
        values: result.values,
        vectors: vectors.into(),
        degree: norm.degree,
        connected: norm.connected,
    };
    Ok((spectrum, report))
}

/// An operator that counts its applications (passes over the kernel) as progress.
struct Counted<'a> {
    op: &'a dyn BlockOperator,
    progress: crate::pipeline::progress::StageProgress,
}

impl BlockOperator for Counted<'_> {
    fn dim(&self) -> usize {
        self.op.dim()
    }

    fn apply(&self, x: faer::MatRef<'_, f64>, y: faer::MatMut<'_, f64>) -> Result<()> {
        self.op.apply(x, y)?;
        self.progress.inc(1);
        Ok(())
    }

    fn rows(&self) -> super::RowSplit {
        self.op.rows()
    }

    fn apply_own(&self, x: faer::MatRef<'_, f64>, y: &mut [faer::MatMut<'_, f64>]) -> Result<()> {
        self.op.apply_own(x, y)?;
        self.progress.inc(1);
        Ok(())
    }
}

/// Solve for `k` pairs, continuing from the saved state of an interrupted run if there is one
/// and saving the state at restarts (`save_restart`; `resumed_at` gets the restart resumed
/// from).
fn solve(
    ctx: &mut StageCtx,
    op: &dyn BlockOperator,
    cfg: &JobConfig,
    k: usize,
    resumed_at: &mut usize,
) -> Result<EigenResult> {
    let budget = cfg.job.memory_budget.0;
    let params = LanczosParams::from_config(&cfg.eigen, k, cfg.job.seed);
    // This rank's share: its rows of the basis (see `lanczos::estimate_rank_bytes`).
    let need = estimate_op_bytes(op, &params);
    if need > budget / 2 {
        return Err(Error::Budget {
            stage: "eigen".into(),
            requested: need,
            available: budget / 2,
        });
    }
    let path = ctx.dir.join(format!("restart-k{k:05}.bin"));
    let mut resume = None;
    if ctx.resumable.contains(&path) {
        // The same on every rank (the manifest is), so every rank enters the vote below.
        match read_restart(&path, &op.rows()) {
            Ok(r) => resume = Some(r),
            Err(e) => tracing::warn!("eigen: saved Lanczos state unusable ({e}); starting over"),
        }
        // Resume only if every rank could read its part: ranks that started from different
        // states would diverge (and skip different checkpoints' collectives).
        let mut unread = [if resume.is_some() { 0.0 } else { 1.0 }];
        op.rows().comm.allreduce_sum_f64(&mut unread);
        if unread[0] > 0.0 && resume.take().is_some() {
            tracing::warn!(
                "eigen: another rank could not read the saved Lanczos state; starting over"
            );
        }
    }
    if let Some(r) = &resume {
        *resumed_at = r.header.restarts;
        tracing::info!(
            "eigen: continuing the solve for {k} pairs from restart {}",
            r.header.restarts
        );
    }
    let resumed_from = resume
        .as_ref()
        .map(|r| (r.header.restarts, r.header.applications));
    let mut saved_at = None;
    block_lanczos_resumable(op, &params, resume, &mut |state| {
        // The basis rows are split over the ranks: they are gathered a block of columns at a
        // time (the solver completes the gather on the ranks that do not write) and rank 0
        // alone streams them into the file. The rule is the same on every rank (it reads only
        // the replicated header), and it depends on counts, never on the clock, so a run's
        // checkpoints — and the places a kill can land — are the same in every run.
        let last = *saved_at.get_or_insert(match resumed_from {
            // The solver continued from the saved state: it was the last save.
            Some((restarts, applications)) if state.header.restarts > restarts => applications,
            // None, or one the solver refused (it started over): nothing saved yet.
            _ => 0,
        });
        if !save_restart(&state.header, state.shape().1, last) {
            state.skip_columns();
            return Ok(());
        }
        saved_at = Some(state.header.applications);
        if !ctx.is_root() {
            return Ok(());
        }
        write_restart(&path, &state)?;
        ctx.commit_partial(&path)
    })
}

/// Whether the state at a restart is worth saving: when the vectors applied since the last
/// save (block passes times the block size: a proxy, the true-residual checks count as one
/// pass) are at least [`SAVE_WORK_RATIO`] times the columns the save writes. Writing a column
/// costs a fraction of applying and orthogonalising a vector of the same length, so saves take
/// a small share of the solve, and a crash loses at most a few cycles. The first restart is
/// always saved: the first cycle applies the whole basis.
fn save_restart(header: &RestartHeader, columns: usize, saved_at: usize) -> bool {
    let since = header.applications.saturating_sub(saved_at) * header.block_size;
    saved_at == 0 || since >= SAVE_WORK_RATIO * columns
}

/// Vectors applied per column saved. With every restart saved, the saves were half of the
/// stage's time at 10k points and 100 pairs; at one vector per column they were still five
/// saves of 14 MB, a tenth of it. At four, about two saves are made there, and a crash loses
/// at most about four columns' worth of products per saved column.
const SAVE_WORK_RATIO: usize = 4;

/// Write a [`RestartState`]: its header, then the basis columns one after the other, as
/// bincode would serialise the struct `{ header, columns: Vec<f64> }` (so [`read_restart`]
/// decodes it as one), but with the columns copied as bytes while they are gathered, never
/// held whole and never passed through serde element by element (at 10k rows that took
/// most of the write).
fn write_restart(path: &std::path::Path, state: &RestartState) -> Result<()> {
    // A Lanczos basis is dense doubles: zstd saves ~3 % of it and costs most of the write.
    // Not synced: a checkpoint torn by a power cut fails its checksum, and the solve starts
    // over (the manifest's hash of it no longer matches either).
    let (codec, durability) = (Codec::Stored, Durability::Cache);
    blob::write_stream(
        path,
        RESTART_MAGIC,
        RESTART_VERSION,
        codec,
        durability,
        |w| {
            blob::encode_into(w, &state.header, path)?;
            let (n, width) = state.shape();
            blob::encode_into(w, &((n * width) as u64), path)?;
            let mut bytes = Vec::new();
            let mut failed = None;
            // The gather runs to its end whatever happens, so the ranks stay in step.
            state.gather_columns(&mut |m| {
                for j in 0..m.ncols() {
                    bytes.clear();
                    bytes.extend(m.col(j).iter().flat_map(|x| x.to_le_bytes()));
                    if failed.is_none() {
                        failed = w.write_all(&bytes).err();
                    }
                }
                Ok(())
            })?;
            failed.map_or(Ok(()), |e| Err(Error::io(path, e)))
        },
    )
}

/// Read a restart file keeping only this rank's row blocks of the basis (`rows`), streamed
/// value by value into the solver's own layout (`basis + b` columns, which it then takes
/// over): resuming costs no more memory than running.
fn read_restart(path: &std::path::Path, rows: &RowSplit) -> Result<Resume> {
    blob::read_bincode_seed(path, RESTART_MAGIC, RESTART_VERSION, RestartSeed { rows })
}

/// Decodes the `{ header, columns }` layout [`write_restart`] writes: the header, then its columns into this rank's blocks.
struct RestartSeed<'r> {
    rows: &'r RowSplit,
}

impl<'de> serde::de::DeserializeSeed<'de> for RestartSeed<'_> {
    type Value = Resume;
    fn deserialize<D: serde::Deserializer<'de>>(
        self,
        d: D,
    ) -> std::result::Result<Resume, D::Error> {
        d.deserialize_struct("RestartOut", &["header", "columns"], self)
    }
}

impl<'de> serde::de::Visitor<'de> for RestartSeed<'_> {
    type Value = Resume;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a Lanczos restart state")
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(
        self,
        mut seq: A,
    ) -> std::result::Result<Resume, A::Error> {
        use serde::de::Error as _;
        let header: RestartHeader = seq
            .next_element()?
            .ok_or_else(|| A::Error::custom("the header is missing"))?;
        let n = self.rows.blocks.rows();
        if header.n != n || header.cur > header.basis || header.basis > n {
            return Err(A::Error::custom(format!(
                "a state of dimension {} with {} of {} basis vectors, not of this problem \
                 (dimension {n})",
                header.n, header.cur, header.basis
            )));
        }
        let own = self.rows.own_blocks();
        let columns = ColumnsSeed {
            rows: self.rows,
            own: &own,
            width: header.cur + header.block_size,
            full: header.basis + header.block_size,
        };
        let parts = seq
            .next_element_seed(columns)?
            .ok_or_else(|| A::Error::custom("the basis columns are missing"))?;
        Ok(Resume {
            header,
            blocks: own,
            parts,
        })
    }
}

/// Decodes the column-major `n × width` basis values into the blocks `own`, `full` columns
/// wide, skipping the other ranks' rows.
struct ColumnsSeed<'r> {
    rows: &'r RowSplit,
    own: &'r [usize],
    width: usize,
    full: usize,
}

impl<'de> serde::de::DeserializeSeed<'de> for ColumnsSeed<'_> {
    type Value = Vec<faer::Mat<f64>>;
    fn deserialize<D: serde::Deserializer<'de>>(
        self,
        d: D,
    ) -> std::result::Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> serde::de::Visitor<'de> for ColumnsSeed<'_> {
    type Value = Vec<faer::Mat<f64>>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{} basis values", self.rows.blocks.rows() * self.width)
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(
        self,
        mut seq: A,
    ) -> std::result::Result<Self::Value, A::Error> {
        use serde::de::Error as _;
        let blocks = &self.rows.blocks;
        let (n, width) = (blocks.rows(), self.width);
        let short = |at: usize| {
            A::Error::custom(format!("{at} basis values, the header says {n} × {width}"))
        };
        let mut parts: Vec<faer::Mat<f64>> = self
            .own
            .iter()
            .map(|&b| faer::Mat::zeros(blocks.range(b).len(), self.full))
            .collect();
        let mut at = 0;
        for j in 0..width {
            let mut mine = self.own.iter().zip(parts.iter_mut()).peekable();
            for b in 0..blocks.count() {
                let mut part = match mine.peek() {
                    Some(&(&o, _)) if o == b => mine.next().map(|(_, p)| p),
                    _ => None,
                };
                for i in 0..blocks.range(b).len() {
                    let x: f64 = seq.next_element()?.ok_or_else(|| short(at))?;
                    at += 1;
                    if let Some(p) = part.as_deref_mut() {
                        p[(i, j)] = x;
                    }
                }
            }
        }
        if seq.next_element::<f64>()?.is_some() {
            return Err(A::Error::custom(format!(
                "more basis values than the header's {n} × {width}"
            )));
        }
        Ok(parts)
    }
}

/// `eigen.count = "auto"`: grow k (32, 64, …) until `(λ_k/λ_2)^t < eigen.auto_cut`, i.e. the
/// last eigenvector no longer moves the diffusion distances at the job's `t`.
fn solve_auto(
    ctx: &mut StageCtx,
    op: &dyn BlockOperator,
    cfg: &JobConfig,
    m: usize,
    resumed_at: &mut usize,
) -> Result<EigenResult> {
    let t = cfg.diffusion.t;
    let mut k = 32.min(m);
    loop {
        let r = solve(ctx, op, cfg, k, resumed_at)?;
        let l2 = r
            .values
            .get(1)
            .cloned()
            .unwrap_or(1.0)
            .abs()
            .max(f64::MIN_POSITIVE);
        let lk = r.values.last().cloned().unwrap_or(0.0).abs();
        if (lk / l2).powf(t) < cfg.eigen.auto_cut || k >= m || k >= 1024 {
            // Keep only the pairs that matter.
            let keep = r
                .values
                .iter()
                .take_while(|&&v| (v.abs() / l2).powf(t) >= cfg.eigen.auto_cut)
                .count()
                .max(2)
                .min(r.values.len());
            let mut r = r;
            r.values.truncate(keep);
            r.residuals.truncate(keep);
            r.vectors = r.vectors.subcols(0, keep).to_owned();
            return Ok(r);
        }
        k = (2 * k).min(m);
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::cluster::threads::ThreadComm;
    use crate::cluster::Comm;

    /// Saves follow the work: the first restart is saved, the columns written never exceed
    /// the vectors applied, and no more restarts go unsaved than the work rule allows.
    #[test]
    fn the_kept_eigenvectors_are_the_written_file_mapped() {
        let dir = tempfile::tempdir().unwrap();
        let (m, k) = (40, 3);
        let s = Spectrum {
            values: vec![1.0, 0.5, 0.25],
            vectors: (0..m * k)
                .map(|i| (i as f64 * 0.37).sin())
                .collect::<Vec<f64>>()
                .into(),
            degree: vec![2.0; m + 2],
            connected: (0..m as u32).collect(),
        };
        // The stage's files as `run` writes them, in a run directory's `05-eigen/`.
        let stage_dir = Stage::Eigen.path(dir.path(), "");
        std::fs::create_dir_all(&stage_dir).unwrap();
        write_npy(&stage_dir, &s).unwrap();
        let spectrum_bin = stage_dir.join(SPECTRUM_FILE);
        write_spectrum_file(&spectrum_bin, &s).unwrap();
        let mapped = load(dir.path()).unwrap();
        assert!(mapped.vectors.is_mapped() && !s.vectors.is_mapped());
        assert_eq!(mapped, s);
        assert_eq!(mapped.vectors().col(2)[7], s.vectors[2 * m + 7]);
        // The file holds no second copy of the vectors.
        assert!(std::fs::metadata(&spectrum_bin).unwrap().len() < (8 * m * k) as u64);
        // An eigenvectors.npy of another shape is refused, naming the file.
        let other = Spectrum {
            values: vec![1.0, 0.5],
            ..s.clone()
        };
        write_spectrum_file(&spectrum_bin, &other).unwrap();
        let e = load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("eigenvectors.npy"), "{e}");
    }

    #[test]
    fn restarts_are_saved_when_the_work_since_the_last_save_outweighs_the_save() {
        let op = crate::stages::eigen::tests::normalized_graph(&[2500], 1, 5);
        let params = LanczosParams {
            count: 12,
            block_size: 2,
            tolerance: 1e-10,
            max_basis: Some(24),
            seed: 3,
            ..Default::default()
        };
        let (mut saved_at, mut saves) = (0, Vec::new());
        let mut columns_written = 0;
        let mut applied = 0;
        block_lanczos_resumable(&op, &params, None, &mut |s| {
            let columns = s.shape().1;
            let save = save_restart(&s.header, columns, saved_at);
            applied = s.header.applications * s.header.block_size;
            if save {
                saved_at = s.header.applications;
                columns_written += columns;
            }
            saves.push(save);
            Ok(())
        })
        .unwrap();
        assert!(saves.len() >= 6, "{} restarts", saves.len());
        assert!(saves[0], "the first restart is saved");
        assert!(saves.iter().any(|s| !s), "every restart saved: {saves:?}");
        assert!(
            columns_written <= applied,
            "{columns_written} columns for {applied} vectors"
        );
        assert!(
            columns_written * SAVE_WORK_RATIO <= applied + 20 * SAVE_WORK_RATIO,
            "{columns_written} columns for {applied} vectors"
        );
        // A cycle applies (24 − 18) / 2 = 3 blocks (6 vectors); a save writes 20 columns.
        let longest_gap = saves.split(|s| *s).map(<[bool]>::len).max().unwrap();
        assert!(
            longest_gap <= (SAVE_WORK_RATIO * 20).div_ceil(6),
            "{saves:?}"
        );
    }

    /// A restart file read for one rank keeps exactly that rank's row blocks, in the solver's
    /// full-width layout, with the values one process reads; resuming from it gives the
    /// uninterrupted result bit for bit; a damaged file is an error naming it.
    #[test]
    fn restart_files_are_read_into_the_blocks_of_one_rank() {
        // Three row blocks: 1024, 1024, 452.
        let op = crate::stages::eigen::tests::normalized_graph(&[2500], 1, 5);
        let params = LanczosParams {
            count: 6,
            block_size: 2,
            tolerance: 1e-9,
            max_basis: Some(20),
            seed: 3,
            ..Default::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("restart.bin");
        let mut written = 0;
        let full = block_lanczos_resumable(&op, &params, None, &mut |s| {
            written += 1;
            if written == 2 {
                write_restart(&path, &s)?;
            }
            Ok(())
        })
        .unwrap();
        assert!(written > 2, "{written} restarts");

        let whole = read_restart(&path, &op.rows()).unwrap();
        assert_eq!(whole.blocks, vec![0, 1, 2]);
        let width = whole.header.basis + whole.header.block_size;
        assert!(whole.parts.iter().all(|m| m.ncols() == width));
        let blocks = op.rows().blocks;
        for comm in ThreadComm::group(2) {
            let rank = comm.rank();
            let split = RowSplit {
                blocks: blocks.clone(),
                comm: Arc::new(comm),
            };
            let mine = read_restart(&path, &split).unwrap();
            assert_eq!(mine.blocks, split.own_blocks(), "rank {rank}");
            for (&b, part) in mine.blocks.iter().zip(&mine.parts) {
                assert!(
                    part.as_ref() == whole.parts[b].as_ref(),
                    "rank {rank}, block {b}"
                );
            }
        }

        let resumed = block_lanczos_resumable(&op, &params, Some(whole), &mut |_| Ok(())).unwrap();
        let bits = |r: &EigenResult| {
            let v = &r.vectors;
            (0..v.ncols())
                .flat_map(|j| (0..v.nrows()).map(move |i| v[(i, j)].to_bits()))
                .chain(r.values.iter().map(|x| x.to_bits()))
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&resumed), bits(&full));
        assert_eq!(resumed.applications, full.applications);

        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = read_restart(&path, &op.rows()).unwrap_err().to_string();
        assert!(
            err.contains("restart.bin") && err.contains("truncated"),
            "{err}"
        );
    }
}
