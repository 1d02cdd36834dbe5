//! The `kernel` stage's driver: row blocks → upper-triangle chunks and DUB side files,
//! committed block by block (a killed run resumes at the first missing block) → full-row
//! chunks by the out-of-core transpose merge → the DUB balls.
//!
//! Directory `04-kernel/`:
//! - `chunk-NNNNN.msch` — the kernel, full rows, one file per row block ([`crate::data::chunk`]);
//! - `dub.bin` — every working point's initial DUB ball (paper eq. 9), `dub.csv` the same as text;
//! - while running, `upper/` holds the upper-triangle chunks and per-block DUB partial sums.
//!
//! The block size follows from the memory budget ([`block_rows_for`]). The assembled kernel
//! does not depend on it (nor on the thread count); the DUB sums are exact fixed-point sums
//! and do not depend on it either.
//!
//! Under MPI, block `b` is evaluated by rank [`crate::cluster::owner`]`(b, R)`, which
//! publishes its upper chunk and side file by rename; after a barrier rank 0 commits the
//! other ranks' blocks, sums the sides and assembles the full rows. A block's bytes do not
//! depend on which rank made it, so the outputs do not depend on `R`.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{DubSums, DubTerm, DubTotals, HeatEngine, HeatParams, KernelEngine, KernelInput};
use super::{KernelParams, PairStats, UpperBlock};
use crate::config::{JobConfig, KernelKind};
use crate::data::blob;
use crate::data::chunk::{read_chunk, write_chunk, ChunkKind, RowBlock};
use crate::data::matrix::assemble_full;
use crate::data::{PointSet, Vec3};
use crate::error::{Error, IoContext, Result};
use crate::pipeline::manifest::fingerprint;
use crate::pipeline::{Runner, StageOutput};

const SIDE_MAGIC: [u8; 4] = *b"MSKS";
const DUB_MAGIC: [u8; 4] = *b"MSDB";
const SIDE_VERSION: u16 = 1;

/// What the kernel stage hands to later stages.
#[derive(Debug, Clone)]
pub struct KernelArtifacts {
    /// Matrix dimension (working points).
    pub n: usize,
    /// Full-row chunk files, in row order.
    pub chunks: Vec<PathBuf>,
    /// Every working point's initial DUB ball (centre in the local frame, radius), `None`
    /// where no kept ball was small enough.
    pub balls: Vec<Option<(Vec3, f64)>>,
    /// User-facing outputs (description, path relative to the run directory).
    pub outputs: Vec<(String, String)>,
    /// The stage's fingerprint (for downstream stages).
    pub fingerprint: String,
}

/// Per-block data kept beside an upper chunk until the merge: what the DUB sums and the
/// statistics need, so that resumed blocks need not be recomputed.
#[derive(Debug, Serialize, Deserialize)]
struct BlockSide {
    stats: PairStats,
    dub_rows: DubSums,
    dub_partners: Vec<(u32, DubTerm)>,
}

/// What the kernel stage reports.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct KernelReport {
    /// `"medial"` or `"heat"`.
    pub kind: String,
    /// Working points.
    pub n: usize,
    /// Rows per block.
    pub block_rows: usize,
    /// Chunk files.
    pub chunks: usize,
    /// Stored entries of the full (symmetric) kernel.
    pub nnz: u64,
    /// Fraction of all n² entries that are stored.
    pub density: f64,
    /// Rows with no entry: isolated points.
    pub isolated_rows: usize,
    /// Pair statistics (medial kernel; zero for heat).
    pub pairs: PairStats,
    /// Blocks reused from an interrupted run.
    pub blocks_resumed: usize,
    /// Seconds spent evaluating blocks in this run.
    pub evaluate_seconds: f64,
    /// Seconds of the transpose merge.
    pub merge_seconds: f64,
    /// Working points that received a DUB ball.
    pub dub_balls: usize,
    /// MPI ranks that evaluated the blocks (1 outside MPI).
    #[serde(default)]
    pub ranks: usize,
}

/// Rows per block for a budget: a block's upper entries (12 bytes each while evaluated) and
/// its DUB partials (84 bytes per touched row) must fit in a quarter of the budget, assuming
/// the densest kernels measured (6% of a row in the upper triangle, DESIGN §2a); capped at
/// 8192 rows so that a killed run loses little work.
pub fn block_rows_for(budget_bytes: u64, n: usize) -> usize {
    let per_row = 0.06 * n as f64 * 12.0 + 2.0 * 84.0;
    let rows = (budget_bytes as f64 / 4.0 / per_row) as usize;
    rows.clamp(64, 8192).min(n.max(1))
}

enum Engine<'a> {
    Medial(KernelEngine<'a>),
    Heat(HeatEngine<'a>),
}

impl Engine<'_> {
    fn evaluate(&self, rows: Range<u32>) -> UpperBlock {
        match self {
            Engine::Medial(e) => e.evaluate_upper_block(rows),
            Engine::Heat(e) => e.evaluate_upper_block(rows),
        }
    }
}

/// Run (or reuse) the kernel stage on the working set `points`.
///
/// # Errors
/// Invalid parameters, I/O errors, corrupt chunks.
pub fn run_stage(
    runner: &mut Runner,
    cfg: &JobConfig,
    points: &PointSet,
    upstream: &str,
) -> Result<KernelArtifacts> {
    let n = points.len();
    let block_rows = if cfg.kernel.block_rows > 0 {
        cfg.kernel.block_rows.min(n)
    } else {
        block_rows_for(cfg.job.memory_budget.0, n)
    };
    // The block size changes chunk boundaries, not the kernel: it is part of the
    // fingerprint because the chunk files differ.
    let fp = fingerprint(
        "kernel",
        &(&cfg.kernel, block_rows),
        &[
            crate::data::chunk::CHUNK_FORMAT_VERSION as u32,
            SIDE_VERSION as u32,
        ],
        &[upstream],
    );
    let origin = points.origin;
    let artifacts = runner.stage_collective(
        "kernel",
        "04-kernel",
        &fp,
        |run, entry| {
            let chunks: Vec<PathBuf> = entry
                .outputs
                .iter()
                .filter(|a| a.path.ends_with(".msch"))
                .map(|a| run.join(&a.path))
                .collect();
            let balls: Vec<Option<(Vec3, f64)>> =
                blob::read_bincode(&run.join("04-kernel/dub.bin"), DUB_MAGIC, SIDE_VERSION)?;
            Ok((chunks, balls))
        },
        |ctx| {
            let Some((chunks, balls, report)) = compute(ctx, cfg, points, block_rows)? else {
                return Ok(None);
            };
            let dub_bin = ctx.dir.join("dub.bin");
            blob::write_bincode(&dub_bin, DUB_MAGIC, SIDE_VERSION, &balls)?;
            let dub_csv = ctx.dir.join("dub.csv");
            write_dub_csv(&dub_csv, &balls, origin)?;
            let mut files = chunks.clone();
            files.push(dub_bin);
            files.push(dub_csv);
            let report = serde_json::to_value(&report).expect("report serialises");
            Ok(Some(((chunks, balls), StageOutput { files, report })))
        },
    )?;
    Ok(KernelArtifacts {
        n,
        chunks: artifacts.0,
        balls: artifacts.1,
        outputs: vec![
            ("kernel chunks".into(), "04-kernel/chunk-*.msch".into()),
            ("initial DUB balls (CSV)".into(), "04-kernel/dub.csv".into()),
        ],
        fingerprint: fp,
    })
}

type Computed = (Vec<PathBuf>, Vec<Option<(Vec3, f64)>>, KernelReport);

fn compute(
    ctx: &mut crate::pipeline::StageCtx,
    cfg: &JobConfig,
    points: &PointSet,
    block_rows: usize,
) -> Result<Option<Computed>> {
    let n = points.len();
    let normals = points.normals.as_deref().ok_or_else(|| Error::Numerical {
        stage: "kernel".into(),
        reason: "no normals".into(),
    })?;
    let diagonal = points.bbox().map(|b| b.diagonal()).unwrap_or(0.0);
    let input = KernelInput {
        points: &points.positions,
        normals,
    };
    let params = KernelParams::from_config(&cfg.kernel, diagonal)?;
    let engine = match cfg.kernel.kind {
        KernelKind::Medial => Engine::Medial(KernelEngine::new(input, params)?),
        KernelKind::Heat => Engine::Heat(HeatEngine::new(
            input,
            HeatParams::from_config(&cfg.kernel, diagonal)?,
        )?),
    };
    let upper_dir = ctx.dir.join("upper");
    std::fs::create_dir_all(&upper_dir).at(&upper_dir)?;
    let blocks: Vec<Range<u32>> = (0..n)
        .step_by(block_rows.max(1))
        .map(|a| a as u32..(a + block_rows).min(n) as u32)
        .collect();
    let mut report = KernelReport {
        kind: format!("{:?}", cfg.kernel.kind).to_lowercase(),
        n,
        block_rows,
        chunks: blocks.len(),
        ranks: ctx.comm().size(),
        ..Default::default()
    };
    let start = Instant::now();
    let comm = ctx.comm();
    let mut uppers = Vec::with_capacity(blocks.len());
    let mut sides = Vec::with_capacity(blocks.len());
    let mut others = vec![];
    for (b, rows) in blocks.iter().enumerate() {
        let up = upper_dir.join(format!("upper-{b:05}.msch"));
        let side = upper_dir.join(format!("side-{b:05}.bin"));
        if ctx.resumable.contains(&up) && ctx.resumable.contains(&side) {
            report.blocks_resumed += 1;
        } else if crate::cluster::owner(b, comm.size()) != comm.rank() {
            others.push((up.clone(), side.clone()));
        } else {
            let blk = engine.evaluate(rows.clone());
            write_chunk(&up, ChunkKind::Upper, &to_row_block(&blk, n))?;
            let s = BlockSide {
                stats: blk.stats,
                dub_rows: blk.dub_rows,
                dub_partners: blk.dub_partners,
            };
            blob::write_bincode(&side, SIDE_MAGIC, SIDE_VERSION, &s)?;
            ctx.commit_partial(&up)?;
            ctx.commit_partial(&side)?;
            tracing::info!(
                "kernel: block {}/{} (rows {}..{}) done, {:.1} s",
                b + 1,
                blocks.len(),
                rows.start,
                rows.end,
                start.elapsed().as_secs_f64()
            );
        }
        uppers.push(up);
        sides.push(side);
    }
    if comm.size() > 1 {
        // Every rank's blocks are on disk after this; rank 0 alone goes on.
        comm.barrier();
        if !ctx.is_root() {
            return Ok(None);
        }
        for (up, side) in &others {
            ctx.commit_partial(up)?;
            ctx.commit_partial(side)?;
        }
    }
    report.evaluate_seconds = start.elapsed().as_secs_f64();

    let dub_scale = match &engine {
        Engine::Medial(e) => Some(e.dub_scale()),
        Engine::Heat(_) => None,
    };
    let mut totals = dub_scale.map(|s| DubTotals::new(n, s));
    for side in &sides {
        let s: BlockSide = blob::read_bincode(side, SIDE_MAGIC, SIDE_VERSION)?;
        report.pairs = report.pairs + s.stats;
        if let Some(t) = totals.as_mut() {
            t.add_block(&s.dub_rows, &s.dub_partners);
        }
    }
    let balls = totals.map(|t| t.balls()).unwrap_or_else(|| vec![None; n]);
    report.dub_balls = balls.iter().filter(|b| b.is_some()).count();

    let merge_start = Instant::now();
    let merge_limit = cfg.job.memory_budget.0 / 4;
    let assembled = assemble_full(
        &uppers,
        n as u32,
        &ctx.dir,
        |b| format!("chunk-{b:05}.msch"),
        merge_limit,
    )
    .map_err(|e| match e {
        Error::Budget {
            requested,
            available,
            ..
        } => Error::Budget {
            stage: "kernel".into(),
            requested,
            available,
        },
        e => e,
    })?;
    report.merge_seconds = merge_start.elapsed().as_secs_f64();
    let chunks: Vec<PathBuf> = assembled
        .chunks
        .iter()
        .map(|c| ctx.dir.join(&c.name))
        .collect();
    report.nnz = assembled.chunks.iter().map(|c| c.meta.nnz).sum();
    report.density = report.nnz as f64 / (n as f64 * n as f64);
    report.isolated_rows = count_isolated(&chunks)?;
    // The upper chunks are garbage now; a crash right here only costs their recomputation.
    std::fs::remove_dir_all(&upper_dir).at(&upper_dir)?;
    Ok(Some((chunks, balls, report)))
}

fn to_row_block(blk: &UpperBlock, n: usize) -> RowBlock {
    RowBlock {
        row_start: blk.row_start,
        ncols: n as u32,
        row_ptr: blk.row_ptr.clone(),
        cols: blk.cols.clone(),
        vals: blk.vals.iter().map(|&v| v as f32).collect(),
    }
}

/// Rows without any entry, over full-row chunks.
pub fn count_isolated(chunks: &[PathBuf]) -> Result<usize> {
    let mut isolated = 0;
    for c in chunks {
        let (_, blk) = read_chunk(c)?;
        isolated += (0..blk.rows())
            .filter(|&r| blk.row_ptr[r] == blk.row_ptr[r + 1])
            .count();
    }
    Ok(isolated)
}

fn write_dub_csv(path: &Path, balls: &[Option<(Vec3, f64)>], origin: Vec3) -> Result<()> {
    use std::io::Write;
    crate::io::atomic::write_atomic(path, |w| {
        writeln!(w, "index,cx,cy,cz,radius").at(path)?;
        for (i, b) in balls.iter().enumerate() {
            match b {
                Some((c, r)) => writeln!(
                    w,
                    "{i},{},{},{},{}",
                    c[0] + origin[0],
                    c[1] + origin[1],
                    c[2] + origin[2],
                    r
                ),
                None => writeln!(w, "{i},,,,"),
            }
            .at(path)?;
        }
        Ok(())
    })
}

/// The full-row chunks (absolute or run-relative paths, in row order) as a matrix.
///
/// # Errors
/// Chunk header errors naming the file.
pub fn open_matrix(chunks: &[PathBuf]) -> Result<crate::data::matrix::ChunkedMatrix> {
    let entries = chunks
        .iter()
        .map(|p| {
            crate::data::chunk::read_chunk_header(p)
                .map(|m| crate::data::matrix::ChunkEntry::from_meta(p.clone(), &m))
        })
        .collect::<Result<Vec<_>>>()?;
    crate::data::matrix::ChunkedMatrix::open(".", ChunkKind::Full, entries)
}
