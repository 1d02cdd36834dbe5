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

use crate::pipeline::graph::Stage;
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
use crate::pipeline::manifest::StageEntry;
use crate::pipeline::{StageCtx, StageOutput};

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

/// What the kernel stage reports (in the manifest and `report.json`). Its peak memory is
/// `report.json`'s `timings[kernel].peak_rss_bytes`: it is measured, not computed, so it is
/// kept out of the stage report, which must be the same bytes in every run.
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
    /// Blocks evaluated in this run.
    pub blocks_computed: usize,
    /// Blocks whose upper chunk and DUB side file an interrupted run had left (not evaluated
    /// again).
    pub blocks_reused: usize,
    /// Full chunks of an earlier run that still verified and were kept.
    pub chunks_kept: usize,
    /// Full chunks rebuilt alone, because they were damaged or missing.
    pub chunks_rebuilt: usize,
    /// Seconds spent evaluating blocks in this run.
    pub evaluate_seconds: f64,
    /// Seconds of the transpose merge.
    pub merge_seconds: f64,
    /// Working points that received a DUB ball.
    pub dub_balls: usize,
    /// MPI ranks that evaluated the blocks (1 outside MPI).
    #[serde(default)]
    pub ranks: usize,
    /// `"all"` (exact) or `"local"` (scale mode: only the pairs within the partner radii).
    #[serde(default)]
    pub pair_mode: String,
    /// `Σφ` over every stored entry of the full symmetric kernel (the f32 values of the
    /// chunks). In scale mode this is the mass kept; the exact kernel's mass is not known at
    /// run time (benches/README.md compares the two).
    #[serde(default)]
    pub mass: f64,
}

/// Rows per block for a budget: a block's upper entries (12 bytes each while evaluated) and
/// its DUB partials (84 bytes per touched row) must fit in a quarter of what the budget
/// leaves beside the stage's resident data, assuming the densest kernels measured (6% of a
/// row in the upper triangle, docs/method.md §11.4), so that [`min_bytes`] of the result fits the
/// budget; capped at 8192 rows so that a killed run loses little work.
pub fn block_rows_for(budget_bytes: u64, n: usize) -> usize {
    let per_row = block_row_bytes(n);
    let free = budget_bytes.saturating_sub(RESIDENT_BYTES_PER_POINT * n as u64);
    let rows = (free as f64 / 4.0 / per_row) as usize;
    rows.clamp(64, 8192).min(n.max(1))
}

/// Estimated bytes of one block row while it is evaluated (see [`block_rows_for`]).
fn block_row_bytes(n: usize) -> f64 {
    0.06 * n as f64 * 12.0 + 2.0 * 84.0
}

/// Estimated bytes per working point that the stage holds throughout: positions and normals
/// (48), the kd-tree (positions twice, in tree order and by coordinate, 48; index and rank,
/// 8; nodes and their moments, about 55), the engine's tree-ordered normals and partner radii
/// (32), the DUB sums and balls.
const RESIDENT_BYTES_PER_POINT: u64 = 256;

/// The least memory budget the kernel stage runs in with `n` working points and blocks of
/// `block_rows` rows: what it holds throughout, plus four times a block's estimated size
/// ([`block_rows_for`] gives a block a quarter of the budget; the merge gets another).
pub fn min_bytes(n: usize, block_rows: usize) -> u64 {
    let block = (block_rows.min(n) as f64 * block_row_bytes(n)) as u64;
    RESIDENT_BYTES_PER_POINT * n as u64 + 4 * block
}

/// Rows per block for the job: `kernel.block_rows`, or derived from the budget's share for
/// plans ([`crate::pipeline::plan_share`]: the rest is for the process and the values the
/// runner holds) for the largest working set the job can have (`sample.size`), so that it
/// follows from the job alone; the stage uses at most the working-set size of rows.
pub fn planned_block_rows(cfg: &JobConfig) -> usize {
    if cfg.kernel.block_rows > 0 {
        cfg.kernel.block_rows
    } else {
        block_rows_for(
            crate::pipeline::plan_share(cfg.job.memory_budget.0),
            cfg.sample.size.max(1),
        )
    }
}

/// Version of the kernel's arithmetic: what sets the last bits of its values and DUB sums
/// (the tree's leaf size and the order its traversal adds nodes in). 2: leaves of 16–32
/// points, both children tested at their parent.
pub const METHOD_VERSION: u32 = 2;

/// The kernel stage's fingerprint, from the job and the `sample` stage's fingerprint.
///
/// The block size changes chunk boundaries, not the kernel: it is part of the fingerprint
/// because the chunk files differ.
pub fn stage_fingerprint(cfg: &JobConfig, upstream: &str) -> String {
    fingerprint(
        "kernel",
        &(&cfg.kernel, planned_block_rows(cfg)),
        &[
            crate::data::chunk::CHUNK_FORMAT_VERSION as u32,
            SIDE_VERSION as u32,
            METHOD_VERSION,
        ],
        &[upstream],
    )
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

/// The finished stage's value from its manifest entry: the full-row chunks (in row order) and
/// the initial DUB balls.
///
/// # Errors
/// I/O errors and a corrupt `dub.bin`.
pub fn load(run: &Path, entry: &StageEntry) -> Result<(Vec<PathBuf>, Vec<Option<(Vec3, f64)>>)> {
    let chunks: Vec<PathBuf> = entry
        .outputs
        .iter()
        .filter(|a| a.path.ends_with(".msch"))
        .map(|a| run.join(&a.path))
        .collect();
    let balls = blob::read_bincode(&Stage::Kernel.path(run, "dub.bin"), DUB_MAGIC, SIDE_VERSION)?;
    Ok((chunks, balls))
}

/// Compute the stage in `ctx` on the working set `points` with `block_rows`-row blocks: the
/// chunks and balls, with the files to commit and the report (`None` where the runner's
/// protocol wants none: see [`crate::pipeline::Runner::stage_collective`]).
///
/// # Errors
/// Invalid parameters, I/O errors, corrupt chunks.
#[allow(clippy::type_complexity)]
pub fn run(
    ctx: &mut StageCtx,
    cfg: &JobConfig,
    points: &PointSet,
    block_rows: usize,
) -> Result<Option<((Vec<PathBuf>, Vec<Option<(Vec3, f64)>>), StageOutput)>> {
    let Some(c) = compute(ctx, cfg, points, block_rows)? else {
        return Ok(None);
    };
    let report = serde_json::to_value(&c.report).expect("report serialises");
    Ok(Some((
        (c.chunks, c.balls),
        StageOutput {
            files: c.files,
            report,
        },
    )))
}

/// What the stage hands on for `n` working points, from its value and its fingerprint.
pub fn artifacts(
    n: usize,
    (chunks, balls): (Vec<PathBuf>, Vec<Option<(Vec3, f64)>>),
    fingerprint: String,
) -> KernelArtifacts {
    KernelArtifacts {
        n,
        chunks,
        balls,
        outputs: vec![
            ("kernel chunks".into(), Stage::Kernel.rel("chunk-*.msch")),
            (
                "initial DUB balls (CSV)".into(),
                Stage::Kernel.rel("dub.csv"),
            ),
        ],
        fingerprint,
    }
}

/// What [`compute`] hands back: the full-row chunks in row order, the DUB balls, the files
/// to commit and the report.
struct Computed {
    chunks: Vec<PathBuf>,
    balls: Vec<Option<(Vec3, f64)>>,
    files: Vec<PathBuf>,
    report: KernelReport,
}

/// The stage's files for `block_rows`-row blocks: where block `b`'s pieces live.
struct Layout {
    dir: PathBuf,
    upper_dir: PathBuf,
}

impl Layout {
    fn chunk(&self, b: usize) -> PathBuf {
        self.dir.join(format!("chunk-{b:05}.msch"))
    }
    fn upper(&self, b: usize) -> PathBuf {
        self.upper_dir.join(format!("upper-{b:05}.msch"))
    }
    fn side(&self, b: usize) -> PathBuf {
        self.upper_dir.join(format!("side-{b:05}.bin"))
    }
    fn dub_bin(&self) -> PathBuf {
        self.dir.join("dub.bin")
    }
    fn dub_csv(&self) -> PathBuf {
        self.dir.join("dub.csv")
    }
}

/// Evaluate blocks `todo` (in order) and write each as an upper chunk and a DUB side file,
/// committed one by one; returns how many were written.
///
/// The evaluation runs in the rayon pool and hands each finished block over a crossbeam
/// rendezvous channel to one writer thread, which compresses, writes, commits it and reports
/// progress while the pool evaluates the next block: zstd and the disk no longer leave the
/// cores idle between blocks. At most two blocks are alive (the one evaluated, the one being
/// written), within the four blocks [`min_bytes`] allows. A single writer keeps the commits
/// (and the fault-injection checkpoints) in block order.
fn evaluate_and_write(
    ctx: &crate::pipeline::StageCtx,
    engine: &Engine,
    layout: &Layout,
    blocks: &[Range<u32>],
    todo: &[usize],
    n: usize,
    start: Instant,
) -> Result<usize> {
    let prog = crate::pipeline::progress::current();
    let pairs = |r: &Range<u32>| (r.start..r.end).map(|i| (n - 1 - i as usize) as u64).sum();
    std::thread::scope(|scope| {
        let (tx, rx) = crossbeam::channel::bounded::<(usize, UpperBlock)>(0);
        let writer = scope.spawn(|| -> Result<usize> {
            let mut written = 0;
            for (b, blk) in rx {
                let rows = &blocks[b];
                let (up, side) = (layout.upper(b), layout.side(b));
                write_chunk(&up, ChunkKind::Upper, &to_row_block(&blk, n))?;
                let s = BlockSide {
                    stats: blk.stats,
                    dub_rows: blk.dub_rows,
                    dub_partners: blk.dub_partners,
                };
                blob::write_bincode(&side, SIDE_MAGIC, SIDE_VERSION, &s)?;
                ctx.commit_partial(&up)?;
                ctx.commit_partial(&side)?;
                written += 1;
                crate::faults::checkpoint("kernel: block committed");
                tracing::info!(
                    "kernel: block {}/{} (rows {}..{}) done, {:.1} s",
                    b + 1,
                    blocks.len(),
                    rows.start,
                    rows.end,
                    start.elapsed().as_secs_f64()
                );
                prog.inc(pairs(rows));
            }
            Ok(written)
        });
        for &b in todo {
            let blk = engine.evaluate(blocks[b].clone());
            // A closed channel means the writer failed: its error is the result.
            if tx.send((b, blk)).is_err() {
                break;
            }
        }
        drop(tx);
        writer
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}

/// Compute the stage, reusing every verified output of an earlier attempt
/// (`ctx.resumable`): upper chunks and DUB side files of an interrupted run, and full chunks
/// and the DUB balls of a finished run of which some file is damaged or missing.
///
/// A block is evaluated only when something still needs it: its upper rows, to build a full
/// chunk that is missing, or its DUB partial sums, when the balls are missing. With no full
/// chunk kept, the full chunks come from the out-of-core transpose merge of all upper chunks
/// ([`assemble_full`]); with some kept (a repair), each missing chunk `b` is rebuilt alone
/// from its own recomputed upper block and the columns `R_b` of the blocks above it — read
/// from their kept full chunks, whose entries right of the diagonal are exactly their upper
/// rows — so a flipped byte in one chunk costs one block, not the kernel.
fn compute(
    ctx: &mut StageCtx,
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
    let layout = Layout {
        dir: ctx.dir.clone(),
        upper_dir: ctx.dir.join("upper"),
    };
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
        pair_mode: format!("{:?}", cfg.kernel.pairs).to_lowercase(),
        ..Default::default()
    };

    let kept: Vec<bool> = (0..blocks.len())
        .map(|b| ctx.resumable.contains(&layout.chunk(b)))
        .collect();
    report.chunks_kept = kept.iter().filter(|&&k| k).count();
    let kept_balls: Option<Vec<Option<(Vec3, f64)>>> = ctx
        .resumable
        .contains(&layout.dub_bin())
        .then(|| blob::read_bincode(&layout.dub_bin(), DUB_MAGIC, SIDE_VERSION).ok())
        .flatten()
        .filter(|b: &Vec<_>| b.len() == n);

    // 1. Evaluate what is needed.
    let start = Instant::now();
    let need_side = kept_balls.is_none();
    let comm = ctx.comm();
    // Blocks evaluated by the other ranks (block b belongs to rank b % R), which rank 0
    // commits once they are all on disk.
    let mut others = vec![];
    let prog = crate::pipeline::progress::current();
    // Counted in pairs: the first rows of the upper triangle hold the most.
    let pairs = |r: &Range<u32>| (r.start..r.end).map(|i| (n - 1 - i as usize) as u64).sum();
    prog.set_total((n as u64 * n.saturating_sub(1) as u64) / 2, "pairs");
    let mut todo = vec![];
    for (b, rows) in blocks.iter().enumerate() {
        let need_upper = !kept[b];
        let have = |p: PathBuf| ctx.resumable.contains(&p);
        if !need_upper && !need_side {
            prog.inc(pairs(rows));
        } else if (!need_upper || have(layout.upper(b))) && (!need_side || have(layout.side(b))) {
            report.blocks_reused += 1;
            prog.inc(pairs(rows));
        } else if crate::cluster::owner(b, comm.size()) != comm.rank() {
            others.push(b);
            prog.inc(pairs(rows));
        } else {
            todo.push(b);
        }
    }
    if !todo.is_empty() {
        std::fs::create_dir_all(&layout.upper_dir).at(&layout.upper_dir)?;
    }
    report.blocks_computed += evaluate_and_write(ctx, &engine, &layout, &blocks, &todo, n, start)?;
    if comm.size() > 1 {
        // Every rank's blocks are on disk after this; rank 0 alone goes on.
        comm.barrier();
        if !ctx.is_root() {
            return Ok(None);
        }
        for &b in &others {
            ctx.commit_partial(&layout.upper(b))?;
            ctx.commit_partial(&layout.side(b))?;
            report.blocks_computed += 1;
        }
    }
    report.evaluate_seconds = start.elapsed().as_secs_f64();

    // 2. The DUB balls: kept, or summed from every block's side file.
    let mut files = vec![];
    let balls = match kept_balls {
        Some(balls) => {
            // The statistics come with the side files; a repair keeps the earlier ones.
            report.pairs = ctx
                .previous_report
                .get("pairs")
                .and_then(|p| serde_json::from_value(p.clone()).ok())
                .unwrap_or_default();
            balls
        }
        None => {
            let dub_scale = match &engine {
                Engine::Medial(e) => Some(e.dub_scale()),
                Engine::Heat(e) => Some(e.dub_scale()),
            };
            let mut totals = dub_scale.map(|s| DubTotals::new(n, s));
            for b in 0..blocks.len() {
                let s: BlockSide = blob::read_bincode(&layout.side(b), SIDE_MAGIC, SIDE_VERSION)?;
                report.pairs += s.stats;
                if let Some(t) = totals.as_mut() {
                    t.add_block(&s.dub_rows, &s.dub_partners);
                }
            }
            let balls = totals.map(|t| t.balls()).unwrap_or_else(|| vec![None; n]);
            blob::write_bincode(&layout.dub_bin(), DUB_MAGIC, SIDE_VERSION, &balls)?;
            balls
        }
    };
    files.push(layout.dub_bin());
    if !ctx.resumable.contains(&layout.dub_csv()) || need_side {
        write_dub_csv(&layout.dub_csv(), &balls, points.origin)?;
    }
    files.push(layout.dub_csv());
    report.dub_balls = balls.iter().filter(|b| b.is_some()).count();

    // 3. The full chunks.
    let merge_start = Instant::now();
    let chunks: Vec<PathBuf> = (0..blocks.len()).map(|b| layout.chunk(b)).collect();
    if report.chunks_kept == 0 {
        let uppers: Vec<PathBuf> = (0..blocks.len()).map(|b| layout.upper(b)).collect();
        let merge_limit = cfg.job.memory_budget.0 / 4;
        assemble_full(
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
    } else {
        for b in (0..blocks.len()).filter(|&b| !kept[b]) {
            rebuild_full_chunk(&layout, &blocks, &kept, b, n as u32)?;
            ctx.commit_partial(&layout.chunk(b))?;
            report.chunks_rebuilt += 1;
            crate::faults::checkpoint("kernel: chunk rebuilt");
        }
    }
    report.merge_seconds = merge_start.elapsed().as_secs_f64();
    report.nnz = chunks
        .iter()
        .map(|c| crate::data::chunk::read_chunk_header(c).map(|h| h.nnz))
        .sum::<Result<u64>>()?;
    report.density = report.nnz as f64 / (n as f64 * n as f64);
    (report.isolated_rows, report.mass) = isolated_and_mass(&chunks)?;
    // The upper chunks and side files are removed by the runner once the stage is committed.
    files.splice(0..0, chunks.iter().cloned());
    Ok(Some(Computed {
        chunks,
        balls,
        files,
        report,
    }))
}

/// Rebuild full chunk `b` alone: row `i` of block `b` holds the mirrors `M[j][i]` of the
/// rows `j < i` — from the blocks above (their upper rows: the recomputed upper chunk, or
/// the kept full chunk's entries right of its diagonal, which are the same values) and from
/// block `b`'s own upper rows — then its own upper entries. The same entries, in the same
/// canonical order, as [`assemble_full`] writes, hence the same bytes.
fn rebuild_full_chunk(
    layout: &Layout,
    blocks: &[Range<u32>],
    kept: &[bool],
    b: usize,
    n: u32,
) -> Result<()> {
    let rows = blocks[b].clone();
    let in_rows = |c: &[u32]| {
        let lo = c.partition_point(|&x| x < rows.start);
        let hi = c.partition_point(|&x| x < rows.end);
        lo..hi
    };
    let mut mirrors: Vec<Vec<(u32, f32)>> = vec![vec![]; rows.len()];
    let mut take_mirrors = |blk: &RowBlock| {
        for r in 0..blk.rows() {
            let j = blk.row_start + r as u32;
            let (cols, vals) = blk.row(r);
            let range = in_rows(cols);
            for (&c, &v) in cols[range.clone()].iter().zip(&vals[range]) {
                if c > j {
                    mirrors[(c - rows.start) as usize].push((j, v));
                }
            }
        }
    };
    for above in 0..b {
        let (path, want) = if kept[above] {
            (layout.chunk(above), ChunkKind::Full)
        } else {
            (layout.upper(above), ChunkKind::Upper)
        };
        let blk = read_source(&path, want, &blocks[above], n)?;
        take_mirrors(&blk);
    }
    let own = read_source(&layout.upper(b), ChunkKind::Upper, &rows, n)?;
    take_mirrors(&own);
    let mut full = RowBlock::new(rows.start, n);
    for (r, seg) in mirrors.iter_mut().enumerate() {
        seg.sort_unstable_by_key(|&(c, _)| c);
        let (cols, vals) = own.row(r);
        let mut c: Vec<u32> = seg.iter().map(|&(c, _)| c).collect();
        let mut v: Vec<f32> = seg.iter().map(|&(_, v)| v).collect();
        c.extend_from_slice(cols);
        v.extend_from_slice(vals);
        full.push_row(&c, &v);
    }
    write_chunk(&layout.chunk(b), ChunkKind::Full, &full)?;
    Ok(())
}

/// Read a chunk that a repair builds on, checking that it is the block it should be.
fn read_source(path: &Path, want: ChunkKind, rows: &Range<u32>, n: u32) -> Result<RowBlock> {
    let (kind, blk) = read_chunk(path)?;
    if kind != want || blk.row_start != rows.start || blk.row_end() != rows.end || blk.ncols != n {
        return Err(Error::corrupt(
            path,
            format!(
                "expected the {want:?} chunk of rows {}..{} of an {n}-column kernel",
                rows.start, rows.end
            ),
        ));
    }
    Ok(blk)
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
    Ok(isolated_and_mass(chunks)?.0)
}

/// Rows without any entry and `Σφ` over all entries (summed in chunk order), over full-row
/// chunks.
fn isolated_and_mass(chunks: &[PathBuf]) -> Result<(usize, f64)> {
    let mut isolated = 0;
    let mut mass = 0.0;
    for c in chunks {
        let (_, blk) = read_chunk(c)?;
        isolated += (0..blk.rows())
            .filter(|&r| blk.row_ptr[r] == blk.row_ptr[r + 1])
            .count();
        mass += blk.vals.iter().map(|&v| v as f64).sum::<f64>();
    }
    Ok((isolated, mass))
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
