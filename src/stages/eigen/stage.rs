//! The `eigen` stage's driver: degrees and connected rows from the kernel chunks, then block
//! Lanczos on `S` — in memory when the normalised kernel fits a quarter of the budget, else
//! streamed from the chunks on every pass.
//!
//! Under MPI the operator's rows are split over the ranks ([`super::disk::SplitOperator`]) and
//! every rank runs the same Lanczos iteration on the gathered products; rank 0 writes.
//!
//! Directory `05-eigen/`: `eigenvalues.txt` (one per line, descending), `vectors.bin` (the
//! eigenvectors over the connected rows, with the degrees and the connected-row map).

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::disk::{in_memory_bytes, load_in_memory, ChunkOperator, Normalisation, SplitOperator};
use super::{block_lanczos, estimate_bytes, BlockOperator, EigenResult, LanczosParams};
use crate::cluster::Comm;
use crate::config::{EigenCount, JobConfig};
use crate::data::blob;
use crate::error::{Error, Result};
use crate::pipeline::manifest::fingerprint;
use crate::pipeline::{Runner, StageOutput};
use crate::stages::kernel::stage::KernelArtifacts;

const VECTORS_MAGIC: [u8; 4] = *b"MSEV";
const VECTORS_VERSION: u16 = 1;

/// Eigenpairs over the connected working points, and what is needed to use them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Spectrum {
    /// Eigenvalues of `S` (= of `M̂`), descending.
    pub values: Vec<f64>,
    /// Eigenvectors of `S`, column-major `connected.len() × values.len()`.
    pub vectors: Vec<f64>,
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
    /// `"memory"` or `"disk"`.
    pub operator: String,
    /// Whether all residuals reached the tolerance.
    pub converged: bool,
}

/// Run (or reuse) the eigen stage.
///
/// # Errors
/// Chunk errors; [`Error::Numerical`] when no point is connected; [`Error::Budget`] when the
/// Lanczos basis does not fit the memory budget.
pub fn run_stage(
    runner: &mut Runner,
    cfg: &JobConfig,
    kernel: &KernelArtifacts,
) -> Result<(Spectrum, String)> {
    let fp = fingerprint(
        "eigen",
        &(&cfg.eigen, cfg.diffusion.t, cfg.job.seed),
        &[VECTORS_VERSION as u32],
        &[&kernel.fingerprint],
    );
    let spectrum = runner.stage_collective(
        "eigen",
        "05-eigen",
        &fp,
        |run, _| {
            blob::read_bincode(
                &run.join("05-eigen/vectors.bin"),
                VECTORS_MAGIC,
                VECTORS_VERSION,
            )
        },
        |ctx| {
            let (spectrum, report) = compute(cfg, &kernel.chunks, kernel.n, ctx.comm())?;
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
            let vectors = ctx.dir.join("vectors.bin");
            blob::write_bincode(&vectors, VECTORS_MAGIC, VECTORS_VERSION, &spectrum)?;
            let report = serde_json::to_value(&report).expect("report serialises");
            Ok(Some((
                spectrum,
                StageOutput {
                    files: vec![values, vectors],
                    report,
                },
            )))
        },
    )?;
    Ok((spectrum, fp))
}

fn compute(
    cfg: &JobConfig,
    chunks: &[PathBuf],
    n: usize,
    comm: Arc<dyn Comm>,
) -> Result<(Spectrum, EigenReport)> {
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
    let nnz: u64 = chunks
        .iter()
        .map(|c| crate::data::chunk::read_chunk_header(c).map(|h| h.nnz))
        .sum::<Result<u64>>()?;
    let budget = cfg.job.memory_budget.0;
    let in_memory = in_memory_bytes(nnz, n) <= budget / 4;
    let op: Box<dyn BlockOperator> = if comm.size() > 1 {
        Box::new(SplitOperator::new(
            chunks,
            &norm,
            in_memory,
            2 * rayon::current_num_threads(),
            comm,
        )?)
    } else if in_memory {
        Box::new(load_in_memory(chunks, &norm)?)
    } else {
        Box::new(ChunkOperator::new(
            chunks.to_vec(),
            norm.clone(),
            2 * rayon::current_num_threads(),
        ))
    };
    let result = match cfg.eigen.count {
        EigenCount::Fixed(k) => solve(op.as_ref(), cfg, k.min(m), budget)?,
        EigenCount::Auto => solve_auto(op.as_ref(), cfg, m, budget)?,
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
        operator: if in_memory { "memory" } else { "disk" }.into(),
        converged: result.converged,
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
        vectors,
        degree: norm.degree,
        connected: norm.connected,
    };
    Ok((spectrum, report))
}

fn solve(op: &dyn BlockOperator, cfg: &JobConfig, k: usize, budget: u64) -> Result<EigenResult> {
    let params = LanczosParams::from_config(&cfg.eigen, k, cfg.job.seed);
    let need = estimate_bytes(op.dim(), &params);
    if need > budget / 2 {
        return Err(Error::Budget {
            stage: "eigen".into(),
            requested: need,
            available: budget / 2,
        });
    }
    block_lanczos(op, &params)
}

/// `eigen.count = "auto"`: grow k (32, 64, …) until `(λ_k/λ_2)^t < eigen.auto_cut`, i.e. the
/// last eigenvector no longer moves the diffusion distances at the job's `t`.
fn solve_auto(
    op: &dyn BlockOperator,
    cfg: &JobConfig,
    m: usize,
    budget: u64,
) -> Result<EigenResult> {
    let t = cfg.diffusion.t;
    let mut k = 32.min(m);
    loop {
        let r = solve(op, cfg, k, budget)?;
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
