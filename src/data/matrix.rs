//! The on-disk kernel matrix: an ordered list of chunk files (see [`crate::data::chunk`])
//! covering rows `[0, n)` of the symmetric `n × n` kernel `M` (paper §4.3), read block by
//! block so that no pass needs the whole matrix in memory.
//!
//! This module owns three things:
//!
//! * [`ChunkedMatrix`]: opening a chunk list, sequential reads ([`ChunkedMatrix::row_blocks`])
//!   and ordered read-ahead on background threads with a bounded number of chunks in flight
//!   ([`ChunkedMatrix::prefetch_blocks`]).
//! * [`assemble_full`]: the out-of-core transpose merge that turns the kernel stage's upper
//!   blocks (each unordered pair once, `j > i`) into full rows, within a memory limit.
//! * [`write_matrix_market`]: a streaming MatrixMarket export for outside tools.

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use crate::data::chunk::{
    read_chunk, read_chunk_header, write_chunk, ChunkKind, ChunkMeta, RowBlock,
};
use crate::error::{Error, IoContext, Result};
use crate::io::atomic::write_atomic;

/// One chunk of a [`ChunkedMatrix`], as a manifest lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkEntry {
    /// The chunk file, relative to the matrix directory (an absolute path is used as is).
    pub path: PathBuf,
    /// First global row.
    pub row_start: u32,
    /// Number of rows.
    pub row_count: u32,
    /// Stored entries.
    pub nnz: u64,
}

impl ChunkEntry {
    /// The entry for a chunk written as `path` with `meta`.
    pub fn from_meta(path: impl Into<PathBuf>, meta: &ChunkMeta) -> Self {
        ChunkEntry {
            path: path.into(),
            row_start: meta.row_start,
            row_count: meta.row_count,
            nnz: meta.nnz,
        }
    }
}

/// A square sparse matrix stored as chunk files of one kind, in row order.
#[derive(Debug, Clone)]
pub struct ChunkedMatrix {
    dir: PathBuf,
    n: u32,
    kind: ChunkKind,
    chunks: Vec<ChunkEntry>,
}

/// What every chunk read is checked against: the chunk list is the authority.
#[derive(Debug, Clone, Copy)]
struct Expect {
    kind: ChunkKind,
    n: u32,
    row_start: u32,
    row_count: u32,
    nnz: u64,
}

fn load_checked(path: &Path, want: Expect) -> Result<RowBlock> {
    let (kind, block) = read_chunk(path)?;
    if kind != want.kind {
        return Err(Error::corrupt(
            path,
            format!("chunk is {kind:?} but the matrix is {:?}", want.kind),
        ));
    }
    let got = (
        block.row_start,
        block.rows() as u32,
        block.nnz() as u64,
        block.ncols,
    );
    let expected = (want.row_start, want.row_count, want.nnz, want.n);
    if got != expected {
        return Err(Error::corrupt(
            path,
            format!(
                "chunk holds rows [{}, {}) with {} entries and {} columns, the chunk list says \
                 [{}, {}) with {} entries and {} columns",
                got.0,
                got.0 + got.1,
                got.2,
                got.3,
                expected.0,
                expected.0 + expected.1,
                expected.2,
                expected.3
            ),
        ));
    }
    Ok(block)
}

impl ChunkedMatrix {
    /// A matrix of `kind` made of `chunks` (files under `dir`), which must cover rows
    /// `[0, n)` contiguously in order; `n` is where the last chunk ends. Files are not opened
    /// here: each read checks its chunk against its entry.
    ///
    /// # Errors
    /// [`Error::Corrupt`] naming the first entry that does not continue where the previous
    /// one ended.
    pub fn open(dir: impl Into<PathBuf>, kind: ChunkKind, chunks: Vec<ChunkEntry>) -> Result<Self> {
        let dir = dir.into();
        let mut end = 0u64;
        for e in &chunks {
            if u64::from(e.row_start) != end {
                return Err(Error::corrupt(
                    dir.join(&e.path),
                    format!(
                        "chunk list: chunk starts at row {} but the previous one ends at {end}",
                        e.row_start
                    ),
                ));
            }
            end += u64::from(e.row_count);
        }
        let n = u32::try_from(end).map_err(|_| {
            Error::corrupt(&dir, format!("chunk list: {end} rows exceed u32 indices"))
        })?;
        Ok(ChunkedMatrix {
            dir,
            n,
            kind,
            chunks,
        })
    }

    /// Rows (and columns) of the matrix.
    pub fn n(&self) -> u32 {
        self.n
    }

    /// Upper or full rows.
    pub fn kind(&self) -> ChunkKind {
        self.kind
    }

    /// Stored entries, as the chunk list records them.
    pub fn nnz(&self) -> u64 {
        self.chunks.iter().map(|c| c.nnz).sum()
    }

    /// The chunk list, in row order.
    pub fn chunks(&self) -> &[ChunkEntry] {
        &self.chunks
    }

    /// The directory the chunk paths are relative to.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file of chunk `i`.
    ///
    /// # Panics
    /// If `i` is out of range.
    pub fn chunk_path(&self, i: usize) -> PathBuf {
        self.dir.join(&self.chunks[i].path)
    }

    fn expect(&self, i: usize) -> Expect {
        let e = &self.chunks[i];
        Expect {
            kind: self.kind,
            n: self.n,
            row_start: e.row_start,
            row_count: e.row_count,
            nnz: e.nnz,
        }
    }

    /// Read and validate chunk `i`, checked against its entry.
    ///
    /// # Errors
    /// As [`read_chunk`], plus [`Error::Corrupt`] when the chunk disagrees with its entry.
    ///
    /// # Panics
    /// If `i` is out of range.
    pub fn read_block(&self, i: usize) -> Result<RowBlock> {
        load_checked(&self.chunk_path(i), self.expect(i))
    }

    /// The blocks in row order, one chunk in memory at a time.
    pub fn row_blocks(&self) -> impl Iterator<Item = Result<RowBlock>> + '_ {
        (0..self.chunks.len()).map(|i| self.read_block(i))
    }

    /// The blocks in row order, decoded ahead on background threads with at most
    /// `max_in_flight` chunks being read or waiting (not counting the block the caller
    /// holds). The order, and so any result computed from it, does not depend on
    /// `max_in_flight`. Peak memory is about `max_in_flight + 1` decoded blocks.
    ///
    /// # Panics
    /// If `max_in_flight == 0`.
    pub fn prefetch_blocks(&self, max_in_flight: usize) -> PrefetchBlocks {
        assert!(
            max_in_flight > 0,
            "prefetch_blocks: max_in_flight must be at least 1"
        );
        let mut it = PrefetchBlocks {
            matrix: Arc::new(self.clone()),
            next_spawn: 0,
            in_flight: VecDeque::new(),
            max_in_flight,
            failed: false,
        };
        it.fill();
        it
    }

    /// The whole matrix as `sprs` CSR with f64 values, entries as stored (an upper matrix
    /// gives its upper triangle). For tests and small matrices: holds everything in memory.
    ///
    /// # Errors
    /// As [`ChunkedMatrix::read_block`].
    pub fn to_csr(&self) -> Result<sprs::CsMat<f64>> {
        let n = self.n as usize;
        let mut indptr = Vec::with_capacity(n + 1);
        indptr.push(0usize);
        let mut indices = Vec::new();
        let mut data = Vec::new();
        for block in self.row_blocks() {
            let block = block?;
            for r in 0..block.rows() {
                let (cols, vals) = block.row(r);
                indices.extend(cols.iter().map(|&c| c as usize));
                data.extend(vals.iter().map(|&v| f64::from(v)));
                indptr.push(indices.len());
            }
        }
        Ok(sprs::CsMat::new((n, n), indptr, indices, data))
    }
}

/// Ordered read-ahead over the chunks of a [`ChunkedMatrix`]; see
/// [`ChunkedMatrix::prefetch_blocks`]. Dropping it waits for the reads in flight.
pub struct PrefetchBlocks {
    matrix: Arc<ChunkedMatrix>,
    next_spawn: usize,
    in_flight: VecDeque<(usize, std::io::Result<JoinHandle<Result<RowBlock>>>)>,
    max_in_flight: usize,
    failed: bool,
}

impl PrefetchBlocks {
    fn fill(&mut self) {
        while self.in_flight.len() < self.max_in_flight
            && self.next_spawn < self.matrix.chunks.len()
        {
            let i = self.next_spawn;
            let m = Arc::clone(&self.matrix);
            // One short-lived thread per chunk: a spawn costs microseconds against the
            // milliseconds of a decode, and unlike a rayon task it cannot deadlock a caller
            // that consumes the iterator from inside the rayon pool.
            let handle = std::thread::Builder::new()
                .name(format!("chunk-read-{i}"))
                .spawn(move || m.read_block(i));
            self.in_flight.push_back((i, handle));
            self.next_spawn += 1;
        }
    }
}

impl Iterator for PrefetchBlocks {
    type Item = Result<RowBlock>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let (i, handle) = self.in_flight.pop_front()?;
        let result = match handle {
            Ok(h) => match h.join() {
                Ok(r) => r,
                Err(panic) => std::panic::resume_unwind(panic),
            },
            Err(e) => Err(Error::io(self.matrix.chunk_path(i), e)),
        };
        // After the first error the iterator ends: the caller's pass is lost anyway.
        if result.is_err() {
            self.failed = true;
        } else {
            self.fill();
        }
        Some(result)
    }
}

impl Drop for PrefetchBlocks {
    fn drop(&mut self) {
        for (_, h) in self.in_flight.drain(..) {
            if let Ok(h) = h {
                let _ = h.join();
            }
        }
    }
}

/// One full chunk written by [`assemble_full`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AssembledChunk {
    /// The file name inside `out_dir` (from `name_of`).
    pub name: String,
    /// Shape, size and checksum, for the manifest.
    pub meta: ChunkMeta,
}

/// The result of [`assemble_full`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AssembleReport {
    /// The full chunks, one per upper chunk, in row order.
    pub chunks: Vec<AssembledChunk>,
    /// Mirrored entries that went through a spill file (0 when everything fit in memory).
    pub spilled_entries: u64,
    /// Times the in-memory buckets were spilled.
    pub spill_rounds: u64,
}

impl AssembleReport {
    /// The chunk list of the assembled full matrix, for [`ChunkedMatrix::open`].
    pub fn entries(&self) -> Vec<ChunkEntry> {
        self.chunks
            .iter()
            .map(|c| ChunkEntry::from_meta(&c.name, &c.meta))
            .collect()
    }
}

/// Bytes one mirrored entry takes in a bucket: (row u32, col u32, value f32).
const TRIPLET_BYTES: u64 = 12;
/// zstd level of the spill files: temporary, so speed matters more than size.
const SPILL_ZSTD_LEVEL: i32 = 1;
/// Name of the temporary directory inside `out_dir`.
const SPILL_DIR: &str = ".assemble-spill.tmp";
/// Stage name used in budget errors.
const STAGE: &str = "assemble_full";

/// Mirrored entries `(row, col, val)` bound for one destination block.
struct Bucket {
    mem: Vec<(u32, u32, f32)>,
    spilled: u64,
    file: PathBuf,
}

impl Bucket {
    fn total(&self) -> u64 {
        self.spilled + self.mem.len() as u64
    }

    /// Append the in-memory entries to the spill file as one more zstd frame (with zstd's
    /// own content checksum) and free them.
    fn spill(&mut self) -> Result<()> {
        if self.mem.is_empty() {
            return Ok(());
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.file)
            .at(&self.file)?;
        let mut enc = zstd::stream::write::Encoder::new(BufWriter::new(file), SPILL_ZSTD_LEVEL)
            .at(&self.file)?;
        enc.include_checksum(true).at(&self.file)?;
        for &(r, c, v) in &self.mem {
            let mut rec = [0u8; 12];
            rec[0..4].copy_from_slice(&r.to_le_bytes());
            rec[4..8].copy_from_slice(&c.to_le_bytes());
            rec[8..12].copy_from_slice(&v.to_bits().to_le_bytes());
            enc.write_all(&rec).at(&self.file)?;
        }
        enc.finish().at(&self.file)?.flush().at(&self.file)?;
        self.spilled += self.mem.len() as u64;
        self.mem = Vec::new();
        Ok(())
    }

    /// All entries of the bucket, spilled ones first (the order they arrived in).
    fn take_all(&mut self) -> Result<Vec<(u32, u32, f32)>> {
        let mut out = Vec::with_capacity(self.total() as usize);
        if self.spilled > 0 {
            let file = File::open(&self.file).at(&self.file)?;
            let dec = zstd::stream::read::Decoder::new(file).at(&self.file)?;
            let mut r = BufReader::with_capacity(1 << 16, dec);
            let mut rec = [0u8; 12];
            for _ in 0..self.spilled {
                r.read_exact(&mut rec).map_err(|e| {
                    Error::corrupt(&self.file, format!("spill file unreadable: {e}"))
                })?;
                let word = |k: usize| u32::from_le_bytes(rec[k..k + 4].try_into().expect("4"));
                out.push((word(0), word(4), f32::from_bits(word(8))));
            }
            if r.read(&mut rec).at(&self.file)? != 0 {
                return Err(Error::corrupt(
                    &self.file,
                    "spill file longer than recorded",
                ));
            }
            drop(r);
            fs::remove_file(&self.file).at(&self.file)?;
        }
        out.append(&mut self.mem);
        self.mem = Vec::new();
        self.spilled = 0;
        Ok(out)
    }
}

/// Removes the spill directory however [`assemble_full`] ends.
struct SpillDir(PathBuf);

impl Drop for SpillDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// Bytes the assembly of one destination block needs besides the spill buffers: the decoded
/// upper block, its bucket, the full block and its encoding (raw payload + compressed).
fn working_bytes(rows: u64, upper_nnz: u64, mirror_nnz: u64) -> u64 {
    let full_nnz = upper_nnz + mirror_nnz;
    RowBlock::estimate_decoded_bytes(rows, upper_nnz)
        + TRIPLET_BYTES * mirror_nnz
        + RowBlock::estimate_decoded_bytes(rows, full_nnz)
        + 2 * (4 * rows + 8 * full_nnz)
}

/// The out-of-core transpose merge: from the upper chunks of the symmetric `n × n` kernel
/// (`upper_chunks` in row order covering `[0, n)`; row `i` holds `M[i][j]` for `j > i`), write
/// one full chunk per upper chunk, with the same row range, to `out_dir/name_of(index)`. Row
/// `i` of a full chunk holds the mirrored entries `M[k][i]` (`k < i`) followed by its own
/// upper entries, so its columns ascend; the diagonal stays empty.
///
/// # How memory stays bounded
/// The upper chunks are streamed once, in order, one in memory at a time. Each entry
/// `(i, j)` is mirrored to `(j, i)` and appended to the bucket of the block holding row `j`.
/// Because `j > i`, that block is never earlier than the current one, so once chunk `b` is
/// distributed, bucket `b` is complete: full chunk `b` is built right away from the upper
/// block in memory and its bucket, written, and freed. Buckets of later blocks stay in memory
/// until their total would exceed what `memory_limit_bytes` leaves beside the working set;
/// then all of them are appended to per-block zstd spill files in a temporary directory
/// inside `out_dir` (removed at the end, also on error). zstd's fixed contexts (a few MB) are
/// not counted.
///
/// # Determinism
/// The bytes of every output chunk depend only on the input chunks: the entries of a full row
/// are the same set whatever was spilled, each row is sorted by column (columns are unique,
/// so the order is total), and chunks are encoded deterministically. The merge runs on the
/// calling thread, so the rayon pool size cannot change anything either.
///
/// # Errors
/// [`Error::Corrupt`] naming the chunk when an input is damaged, not an upper chunk of an
/// `n`-column matrix, or out of row order; [`Error::Budget`] (stage `assemble_full`) when
/// the working set of one block exceeds `memory_limit_bytes`; [`Error::Io`]. Full chunks
/// already written stay behind on error (they are not committed anywhere).
pub fn assemble_full(
    upper_chunks: &[PathBuf],
    n: u32,
    out_dir: &Path,
    name_of: impl Fn(usize) -> String,
    memory_limit_bytes: u64,
) -> Result<AssembleReport> {
    let headers = plan_blocks(upper_chunks, n)?;
    fs::create_dir_all(out_dir).at(out_dir)?;
    let spill_dir = SpillDir(out_dir.join(SPILL_DIR));
    if spill_dir.0.exists() {
        // Left over from a crashed run: garbage.
        fs::remove_dir_all(&spill_dir.0).at(&spill_dir.0)?;
    }
    fs::create_dir(&spill_dir.0).at(&spill_dir.0)?;

    let starts: Vec<u32> = headers.iter().map(|h| h.row_start).collect();
    let block_of = |row: u32| starts.partition_point(|&s| s <= row) - 1;
    let mut buckets: Vec<Bucket> = (0..headers.len())
        .map(|b| Bucket {
            mem: Vec::new(),
            spilled: 0,
            file: spill_dir.0.join(format!("bucket-{b:08}.bin")),
        })
        .collect();
    let mut report = AssembleReport {
        chunks: Vec::with_capacity(headers.len()),
        spilled_entries: 0,
        spill_rounds: 0,
    };
    let mut buffered: u64 = 0; // bytes of all `Bucket::mem`

    for (b, h) in headers.iter().enumerate() {
        let path = &upper_chunks[b];
        let rows = u64::from(h.row_count);
        let upper_bytes = RowBlock::estimate_decoded_bytes(rows, h.nnz);
        if upper_bytes > memory_limit_bytes {
            return Err(budget(upper_bytes, memory_limit_bytes));
        }
        let upper = load_checked(
            path,
            Expect {
                kind: ChunkKind::Upper,
                n,
                row_start: h.row_start,
                row_count: h.row_count,
                nnz: h.nnz,
            },
        )?;

        // Distribute the mirrors of this block's entries.
        let buffer_limit = memory_limit_bytes - upper_bytes;
        for r in 0..upper.rows() {
            let i = upper.row_start + r as u32;
            let (cols, vals) = upper.row(r);
            for (&j, &v) in cols.iter().zip(vals) {
                if buffered + TRIPLET_BYTES > buffer_limit {
                    buffered -= spill_all(&mut buckets[b..], &mut report)?;
                }
                buckets[block_of(j)].mem.push((j, i, v));
                buffered += TRIPLET_BYTES;
            }
        }

        // Bucket b is complete: build full block b.
        let mirror_nnz = buckets[b].total();
        let need = working_bytes(rows, h.nnz, mirror_nnz);
        if need > memory_limit_bytes {
            return Err(budget(need, memory_limit_bytes));
        }
        let own = TRIPLET_BYTES * buckets[b].mem.len() as u64;
        if need + (buffered - own) > memory_limit_bytes {
            buffered -= spill_all(&mut buckets[b + 1..], &mut report)?;
        }
        buffered -= TRIPLET_BYTES * buckets[b].mem.len() as u64;
        let mirrors = buckets[b].take_all()?;
        let full = merge_block(&upper, mirrors);
        drop(upper);
        let name = name_of(b);
        let meta = write_chunk(&out_dir.join(&name), ChunkKind::Full, &full)?;
        report.chunks.push(AssembledChunk { name, meta });
    }
    drop(spill_dir);
    Ok(report)
}

/// Spill every bucket's in-memory entries; returns the bytes freed.
fn spill_all(buckets: &mut [Bucket], report: &mut AssembleReport) -> Result<u64> {
    let mut freed = 0;
    for b in buckets.iter_mut() {
        let k = b.mem.len() as u64;
        b.spill()?;
        report.spilled_entries += k;
        freed += TRIPLET_BYTES * k;
    }
    report.spill_rounds += 1;
    Ok(freed)
}

fn budget(requested: u64, available: u64) -> Error {
    Error::Budget {
        stage: STAGE.to_string(),
        requested,
        available,
    }
}

/// Check the upper chunks' headers: kind, shape, and contiguous coverage of `[0, n)`.
fn plan_blocks(upper_chunks: &[PathBuf], n: u32) -> Result<Vec<ChunkMeta>> {
    let mut end = 0u64;
    let mut headers = Vec::with_capacity(upper_chunks.len());
    for path in upper_chunks {
        let h = read_chunk_header(path)?;
        if h.kind != ChunkKind::Upper {
            return Err(Error::corrupt(
                path,
                "expected an upper chunk, found a full one",
            ));
        }
        if h.ncols != n {
            return Err(Error::corrupt(
                path,
                format!("chunk has {} columns, the matrix {n}", h.ncols),
            ));
        }
        if u64::from(h.row_start) != end {
            return Err(Error::corrupt(
                path,
                format!(
                    "chunk starts at row {} but the previous one ends at {end}",
                    h.row_start
                ),
            ));
        }
        end += u64::from(h.row_count);
        headers.push(h);
    }
    if end != u64::from(n) {
        let path = upper_chunks
            .last()
            .map_or_else(PathBuf::new, PathBuf::clone);
        return Err(Error::corrupt(
            path,
            format!("upper chunks cover rows [0, {end}), the matrix has {n}"),
        ));
    }
    Ok(headers)
}

/// Full rows of `upper`'s block: per row, the mirrored entries (columns `< i`) then the upper
/// ones (columns `> i`).
fn merge_block(upper: &RowBlock, mut mirrors: Vec<(u32, u32, f32)>) -> RowBlock {
    let rows = upper.rows();
    let start = upper.row_start;
    // Counting sort by row, then by column within a row: unique columns make it canonical.
    let mut counts = vec![0u64; rows + 1];
    for &(r, _, _) in &mirrors {
        counts[(r - start) as usize + 1] += 1;
    }
    for k in 0..rows {
        counts[k + 1] += counts[k];
    }
    let mut by_row = vec![(0u32, 0f32); mirrors.len()];
    let mut fill = counts.clone();
    for &(r, c, v) in &mirrors {
        let slot = &mut fill[(r - start) as usize];
        by_row[*slot as usize] = (c, v);
        *slot += 1;
    }
    mirrors.clear();
    mirrors.shrink_to_fit();

    let mut full = RowBlock::new(start, upper.ncols);
    full.cols.reserve(by_row.len() + upper.nnz());
    full.vals.reserve(by_row.len() + upper.nnz());
    for r in 0..rows {
        let seg = &mut by_row[counts[r] as usize..counts[r + 1] as usize];
        seg.sort_unstable_by_key(|&(c, _)| c);
        full.cols.extend(seg.iter().map(|&(c, _)| c));
        full.vals.extend(seg.iter().map(|&(_, v)| v));
        let (cols, vals) = upper.row(r);
        full.cols.extend_from_slice(cols);
        full.vals.extend_from_slice(vals);
        full.row_ptr.push(full.cols.len() as u64);
    }
    full
}

/// Write `matrix` as a MatrixMarket `coordinate real` file at `path`, atomically and
/// streaming (one chunk in memory at a time). Indices are 1-based; values are printed as the
/// shortest decimal that reads back to the same f32.
///
/// With `symmetric == false` the header says `general` and every stored entry is written (for
/// an upper matrix that is the upper triangle only). With `symmetric == true` the header says
/// `symmetric` and only the lower triangle (`row ≥ col`) is written, as the format requires:
/// from a full matrix its entries with `col ≤ row` (this takes an extra counting pass; the
/// matrix is assumed symmetric, not checked), from an upper matrix its entries transposed.
///
/// # Errors
/// As [`ChunkedMatrix::read_block`], and [`Error::Io`] naming `path`.
pub fn write_matrix_market(matrix: &ChunkedMatrix, path: &Path, symmetric: bool) -> Result<()> {
    let transpose = symmetric && matrix.kind() == ChunkKind::Upper;
    let lower_only = symmetric && matrix.kind() == ChunkKind::Full;
    let nnz = if lower_only {
        let mut count = 0u64;
        for block in matrix.row_blocks() {
            let block = block?;
            for r in 0..block.rows() {
                let i = block.row_start + r as u32;
                count += block.row(r).0.iter().take_while(|&&c| c <= i).count() as u64;
            }
        }
        count
    } else {
        matrix.nnz()
    };
    write_atomic(path, |w| {
        let io = |e| Error::io(path, e);
        writeln!(
            w,
            "%%MatrixMarket matrix coordinate real {}",
            if symmetric { "symmetric" } else { "general" }
        )
        .map_err(io)?;
        writeln!(
            w,
            "% medial-stream {} kernel matrix ({:?} chunks{})",
            env!("CARGO_PKG_VERSION"),
            matrix.kind(),
            if symmetric { ", lower triangle" } else { "" }
        )
        .map_err(io)?;
        writeln!(w, "{} {} {}", matrix.n(), matrix.n(), nnz).map_err(io)?;
        let mut written = 0u64;
        for block in matrix.row_blocks() {
            let block = block?;
            for r in 0..block.rows() {
                let i = block.row_start + r as u32;
                for (&j, &v) in block.row(r).0.iter().zip(block.row(r).1) {
                    if lower_only && j > i {
                        break;
                    }
                    let (a, b) = if transpose { (j, i) } else { (i, j) };
                    writeln!(w, "{} {} {:e}", a + 1, b + 1, v).map_err(io)?;
                    written += 1;
                }
            }
        }
        if written != nnz {
            // Only possible if a chunk file changed between the counting and the writing pass.
            return Err(Error::corrupt(
                matrix.dir(),
                format!("chunks changed while exporting: counted {nnz} entries, wrote {written}"),
            ));
        }
        Ok(())
    })
}

/// The matrix row by row for [`crate::io::npz::write_csr`] (SciPy's `.npz`), one chunk in
/// memory at a time.
impl crate::io::npz::CsrRows for ChunkedMatrix {
    fn n(&self) -> usize {
        ChunkedMatrix::n(self) as usize
    }

    fn nnz(&self) -> u64 {
        ChunkedMatrix::nnz(self)
    }

    fn for_each_row(&self, visit: &mut dyn FnMut(&[u32], &[f32])) -> Result<()> {
        for block in self.row_blocks() {
            let block = block?;
            for r in 0..block.rows() {
                let (c, v) = block.row(r);
                visit(c, v);
            }
        }
        Ok(())
    }
}

/// A full [`ChunkedMatrix`] in `dir` from a dense matrix, `rows_per_chunk` rows per chunk
/// (tests of the stages that stream the kernel).
#[cfg(test)]
pub(crate) fn from_dense_for_tests(
    dir: &std::path::Path,
    dense: &[Vec<f32>],
    rows_per_chunk: usize,
) -> ChunkedMatrix {
    let n = dense.len();
    let mut entries = vec![];
    for (b, a) in (0..n).step_by(rows_per_chunk.max(1)).enumerate() {
        let mut rb = RowBlock::new(a as u32, n as u32);
        for row in dense.iter().take((a + rows_per_chunk).min(n)).skip(a) {
            let cols: Vec<u32> = (0..n as u32).filter(|&j| row[j as usize] != 0.0).collect();
            let vals: Vec<f32> = cols.iter().map(|&j| row[j as usize]).collect();
            rb.push_row(&cols, &vals);
        }
        let name = format!("c{b}.msch");
        let meta = write_chunk(&dir.join(&name), ChunkKind::Full, &rb).unwrap();
        entries.push(ChunkEntry::from_meta(name, &meta));
    }
    ChunkedMatrix::open(dir, ChunkKind::Full, entries).unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::chunk::tests::random_value;
    use crate::data::chunk::{write_chunk, ChunkKind};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;

    type Triplets = BTreeMap<(u32, u32), u32>; // (row, col) -> value bits

    /// A random symmetric matrix with empty diagonal, as its strict upper triangle.
    fn random_upper(rng: &mut ChaCha8Rng, n: u32, density: f64) -> Triplets {
        let mut t = Triplets::new();
        for i in 0..n {
            for j in i + 1..n {
                if rng.random_bool(density) {
                    t.insert((i, j), random_value(rng).to_bits());
                }
            }
        }
        t
    }

    fn mirrored(upper: &Triplets) -> Triplets {
        let mut t = upper.clone();
        t.extend(upper.iter().map(|(&(i, j), &v)| ((j, i), v)));
        t
    }

    /// Random cut points of `[0, n)` into `k` blocks (empty blocks allowed).
    fn random_cuts(rng: &mut ChaCha8Rng, n: u32, k: usize) -> Vec<(u32, u32)> {
        let mut cuts: Vec<u32> = (0..k - 1).map(|_| rng.random_range(0..=n)).collect();
        cuts.push(0);
        cuts.push(n);
        cuts.sort_unstable();
        cuts.windows(2).map(|w| (w[0], w[1] - w[0])).collect()
    }

    /// Write `t` restricted to each block's rows as chunks of `kind`; returns the paths.
    fn write_blocks(
        dir: &Path,
        prefix: &str,
        kind: ChunkKind,
        t: &Triplets,
        n: u32,
        blocks: &[(u32, u32)],
    ) -> Vec<PathBuf> {
        blocks
            .iter()
            .enumerate()
            .map(|(b, &(start, count))| {
                let mut block = RowBlock::new(start, n);
                for i in start..start + count {
                    let (cols, vals): (Vec<u32>, Vec<f32>) = t
                        .range((i, 0)..(i + 1, 0))
                        .map(|(&(_, j), &v)| (j, f32::from_bits(v)))
                        .unzip();
                    block.push_row(&cols, &vals);
                }
                let path = dir.join(format!("{prefix}-{b:03}.msch"));
                write_chunk(&path, kind, &block).unwrap();
                path
            })
            .collect()
    }

    fn triplets_of(m: &ChunkedMatrix) -> Triplets {
        let mut t = Triplets::new();
        for block in m.row_blocks() {
            let block = block.unwrap();
            for r in 0..block.rows() {
                let (cols, vals) = block.row(r);
                for (&j, &v) in cols.iter().zip(vals) {
                    let fresh = t
                        .insert((block.row_start + r as u32, j), v.to_bits())
                        .is_none();
                    assert!(fresh);
                }
            }
        }
        t
    }

    /// The largest working set of any block: the smallest limit that can succeed.
    fn min_limit(upper: &Triplets, blocks: &[(u32, u32)]) -> u64 {
        blocks
            .iter()
            .map(|&(s, c)| {
                let rows = s..s + c;
                let up = upper.keys().filter(|(i, _)| rows.contains(i)).count() as u64;
                let mir = upper.keys().filter(|(_, j)| rows.contains(j)).count() as u64;
                working_bytes(u64::from(c), up, mir)
            })
            .max()
            .unwrap_or(0)
    }

    fn assemble_into(
        upper_paths: &[PathBuf],
        n: u32,
        out: &Path,
        limit: u64,
    ) -> Result<(AssembleReport, Vec<Vec<u8>>)> {
        let report = assemble_full(upper_paths, n, out, |b| format!("full-{b:03}.msch"), limit)?;
        assert!(!out.join(SPILL_DIR).exists(), "spill directory left behind");
        let bytes = report
            .chunks
            .iter()
            .map(|c| fs::read(out.join(&c.name)).unwrap())
            .collect();
        Ok((report, bytes))
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        #[test]
        fn assemble_full_matches_reference_under_any_limit(
            seed in any::<u64>(),
            n in 0u32..48,
            k in 1usize..7,
            density in prop_oneof![Just(1.0), 0.0f64..0.6],
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let upper = random_upper(&mut rng, n, density);
            let blocks = random_cuts(&mut rng, n, k);
            let dir = tempfile::tempdir().unwrap();
            let paths = write_blocks(dir.path(), "upper", ChunkKind::Upper, &upper, n, &blocks);

            let (report, reference_bytes) =
                assemble_into(&paths, n, &dir.path().join("big"), u64::MAX).unwrap();
            prop_assert_eq!(report.spilled_entries, 0);
            let full = ChunkedMatrix::open(dir.path().join("big"), ChunkKind::Full, report.entries())
                .unwrap();
            prop_assert_eq!(full.n(), n);
            prop_assert_eq!(triplets_of(&full), mirrored(&upper));
            for (c, &(s, len)) in report.chunks.iter().zip(&blocks) {
                prop_assert_eq!((c.meta.row_start, c.meta.row_count), (s, len));
            }

            let lo = min_limit(&upper, &blocks);
            let spread = 12 * upper.len() as u64 + 64;
            for round in 0..3 {
                let limit = lo + if round == 0 { 0 } else { rng.random_range(0..spread) };
                let out = dir.path().join(format!("lim{round}"));
                let (r, bytes) = assemble_into(&paths, n, &out, limit).unwrap();
                prop_assert_eq!(&bytes, &reference_bytes);
                prop_assert_eq!(r.entries(), report.entries());
            }
            if lo > 0 {
                let err = assemble_into(&paths, n, &dir.path().join("tight"), lo - 1).unwrap_err();
                let is_budget = matches!(&err, Error::Budget { stage, .. } if stage == STAGE);
                prop_assert!(is_budget, "{}", err);
                prop_assert!(!dir.path().join("tight").join(SPILL_DIR).exists());
            }
        }
    }

    #[test]
    fn tight_limit_spills_and_changes_no_byte() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 60;
        let upper = random_upper(&mut rng, n, 0.5);
        let blocks = [(0, 15), (15, 15), (30, 15), (45, 15)];
        let dir = tempfile::tempdir().unwrap();
        let paths = write_blocks(dir.path(), "upper", ChunkKind::Upper, &upper, n, &blocks);
        let (_, reference) = assemble_into(&paths, n, &dir.path().join("a"), u64::MAX).unwrap();
        let lo = min_limit(&upper, &blocks);
        let (tight, bytes) = assemble_into(&paths, n, &dir.path().join("b"), lo).unwrap();
        assert!(
            tight.spilled_entries > 0 && tight.spill_rounds > 0,
            "{tight:?}"
        );
        assert_eq!(bytes, reference);
        // Thread count cannot matter either: the same in a 1- and a 2-thread pool.
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let out = dir.path().join(format!("t{threads}"));
            let (_, b) = pool
                .install(|| assemble_into(&paths, n, &out, lo + 100))
                .unwrap();
            assert_eq!(b, reference);
        }
    }

    #[test]
    fn assemble_rejects_bad_inputs_naming_the_chunk() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 20;
        let upper = random_upper(&mut rng, n, 0.3);
        let dir = tempfile::tempdir().unwrap();
        let blocks = [(0, 10), (10, 10)];
        let paths = write_blocks(dir.path(), "u", ChunkKind::Upper, &upper, n, &blocks);
        let out = dir.path().join("out");
        let name = |b: usize| format!("f{b}.msch");

        let swapped = [paths[1].clone(), paths[0].clone()];
        let err = assemble_full(&swapped, n, &out, name, u64::MAX).unwrap_err();
        assert!(err.to_string().contains("u-001.msch") && err.to_string().contains("row 10"));

        let err = assemble_full(&paths[..1], n, &out, name, u64::MAX).unwrap_err();
        assert!(err.to_string().contains("u-000.msch"), "{err}");

        let err = assemble_full(&paths, n + 1, &out, name, u64::MAX).unwrap_err();
        assert!(err.to_string().contains("columns"), "{err}");

        let full = write_blocks(dir.path(), "f", ChunkKind::Full, &upper, n, &blocks);
        let err = assemble_full(&full, n, &out, name, u64::MAX).unwrap_err();
        assert!(err.to_string().contains("f-000.msch"), "{err}");

        // A damaged second chunk: found when it is read, spill directory still removed.
        let mut bytes = fs::read(&paths[1]).unwrap();
        let k = bytes.len() / 2;
        bytes[k] ^= 1;
        fs::write(&paths[1], &bytes).unwrap();
        let err = assemble_full(&paths, n, &out, name, u64::MAX).unwrap_err();
        assert!(
            err.to_string().contains("u-001.msch: corrupt: checksum"),
            "{err}"
        );
        assert!(!out.join(SPILL_DIR).exists());
    }

    fn sample_matrix(dir: &Path, kind: ChunkKind) -> (ChunkedMatrix, Triplets) {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 37;
        let upper = random_upper(&mut rng, n, 0.2);
        let t = if kind == ChunkKind::Full {
            mirrored(&upper)
        } else {
            upper
        };
        let blocks = random_cuts(&mut rng, n, 6);
        let paths = write_blocks(dir, "m", kind, &t, n, &blocks);
        let entries = paths
            .iter()
            .map(|p| {
                let meta = crate::data::chunk::verify_chunk(p).unwrap();
                ChunkEntry::from_meta(p.file_name().unwrap(), &meta)
            })
            .collect();
        (ChunkedMatrix::open(dir, kind, entries).unwrap(), t)
    }

    #[test]
    fn prefetch_yields_the_sequential_blocks_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = sample_matrix(dir.path(), ChunkKind::Full);
        let seq: Vec<RowBlock> = m.row_blocks().map(|b| b.unwrap()).collect();
        for in_flight in [1, 2, 3, 16] {
            let par: Vec<RowBlock> = m.prefetch_blocks(in_flight).map(|b| b.unwrap()).collect();
            assert_eq!(par, seq);
        }
        // Dropping a half-consumed prefetch is fine.
        let mut it = m.prefetch_blocks(4);
        assert_eq!(it.next().unwrap().unwrap(), seq[0]);
        drop(it);

        // A damaged chunk is reported at its place, then the iterator ends.
        let p = m.chunk_path(2);
        let mut bytes = fs::read(&p).unwrap();
        bytes[0] = b'X';
        fs::write(&p, &bytes).unwrap();
        let got: Vec<Result<RowBlock>> = m.prefetch_blocks(3).collect();
        assert_eq!(got.len(), 3);
        assert!(got[0].is_ok() && got[1].is_ok());
        let msg = got[2].as_ref().unwrap_err().to_string();
        assert!(
            msg.contains("m-002.msch") && msg.contains("bad magic"),
            "{msg}"
        );
    }

    #[test]
    fn chunk_list_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = sample_matrix(dir.path(), ChunkKind::Full);
        let mut entries = m.chunks().to_vec();
        // Non-contiguous list.
        let gap = entries.iter().position(|e| e.row_count > 0).unwrap();
        entries[gap].row_start += 1;
        let err = ChunkedMatrix::open(dir.path(), ChunkKind::Full, entries.clone()).unwrap_err();
        assert!(err.to_string().contains("previous one ends"), "{err}");
        // An entry that disagrees with its file.
        let mut entries = m.chunks().to_vec();
        entries[gap].nnz += 1;
        let bad = ChunkedMatrix::open(dir.path(), ChunkKind::Full, entries).unwrap();
        let err = bad.read_block(gap).unwrap_err();
        assert!(err.to_string().contains("the chunk list says"), "{err}");
        // The wrong kind.
        let bad = ChunkedMatrix::open(dir.path(), ChunkKind::Upper, m.chunks().to_vec()).unwrap();
        assert!(bad.read_block(0).is_err());
    }

    #[test]
    fn to_csr_matches_triplets() {
        let dir = tempfile::tempdir().unwrap();
        let (m, t) = sample_matrix(dir.path(), ChunkKind::Full);
        let csr = m.to_csr().unwrap();
        assert_eq!(csr.shape(), (37, 37));
        let got: Triplets = csr
            .iter()
            .map(|(&v, (i, j))| ((i as u32, j as u32), (v as f32).to_bits()))
            .collect();
        assert_eq!(got, t);
    }

    /// A tiny MatrixMarket coordinate reader: header kind, size line, and the entries, with
    /// the lower triangle mirrored for `symmetric` files.
    fn parse_mm(text: &str) -> (String, (u32, u32, u64), Triplets) {
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        let words: Vec<&str> = header.split_whitespace().collect();
        assert_eq!(
            &words[..4],
            ["%%MatrixMarket", "matrix", "coordinate", "real"]
        );
        let sym = words[4].to_string();
        let mut lines = lines.filter(|l| !l.starts_with('%'));
        let size: Vec<u64> = lines
            .next()
            .unwrap()
            .split_whitespace()
            .map(|w| w.parse().unwrap())
            .collect();
        let mut t = Triplets::new();
        let mut count = 0;
        for l in lines {
            let w: Vec<&str> = l.split_whitespace().collect();
            let (i, j): (u32, u32) = (w[0].parse().unwrap(), w[1].parse().unwrap());
            assert!(i >= 1 && j >= 1 && u64::from(i) <= size[0] && u64::from(j) <= size[1]);
            let v: f32 = w[2].parse().unwrap();
            assert!(t.insert((i - 1, j - 1), v.to_bits()).is_none());
            if sym == "symmetric" {
                assert!(i >= j, "symmetric files hold the lower triangle");
                if i != j {
                    assert!(t.insert((j - 1, i - 1), v.to_bits()).is_none());
                }
            }
            count += 1;
        }
        assert_eq!(count, size[2]);
        (sym, (size[0] as u32, size[1] as u32, size[2]), t)
    }

    #[test]
    fn matrix_market_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let (full, t) = sample_matrix(&dir.path().join("full").tap_mkdir(), ChunkKind::Full);
        let (upper, u) = sample_matrix(&dir.path().join("upper").tap_mkdir(), ChunkKind::Upper);
        assert_eq!(mirrored(&u), t, "both samples come from the same seed");
        let p = dir.path().join("m.mtx");

        write_matrix_market(&full, &p, false).unwrap();
        let (kind, size, got) = parse_mm(&fs::read_to_string(&p).unwrap());
        assert_eq!((kind.as_str(), size), ("general", (37, 37, t.len() as u64)));
        assert_eq!(got, t);

        for (m, label) in [(&full, "full"), (&upper, "upper")] {
            write_matrix_market(m, &p, true).unwrap();
            let (kind, size, got) = parse_mm(&fs::read_to_string(&p).unwrap());
            assert_eq!(
                (kind.as_str(), size),
                ("symmetric", (37, 37, u.len() as u64)),
                "{label}"
            );
            assert_eq!(got, t, "{label}");
        }
    }

    trait TapMkdir {
        fn tap_mkdir(self) -> Self;
    }
    impl TapMkdir for PathBuf {
        fn tap_mkdir(self) -> Self {
            fs::create_dir_all(&self).unwrap();
            self
        }
    }
}
