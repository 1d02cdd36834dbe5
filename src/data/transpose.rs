//! The out-of-core transpose merge ([`assemble_full`]): the kernel stage computes each
//! unordered pair once, as **upper** chunks (row `i` holds `M[i][j]` for `j > i`); the eigen
//! stage and every later reader want **full** rows. This turns one into the other in a
//! single streaming pass, within a memory limit, spilling to zstd files when it must.

use std::fs::{self, File, OpenOptions};
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use crate::data::chunk::{read_chunk_header, write_chunk, ChunkKind, ChunkMeta, RowBlock};
use crate::data::matrix::{load_checked, ChunkEntry, Expect};
use crate::error::{Error, IoContext, Result};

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
    /// The chunk list of the assembled full matrix, for [`ChunkedMatrix::open`](crate::data::matrix::ChunkedMatrix::open).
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
pub(crate) const SPILL_DIR: &str = ".assemble-spill.tmp";
/// Stage name used in budget errors.
pub(crate) const STAGE: &str = "assemble_full";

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
pub(crate) fn working_bytes(rows: u64, upper_nnz: u64, mirror_nnz: u64) -> u64 {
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
