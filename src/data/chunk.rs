//! Kernel row-block chunk files: one file per row block `[a, b)` of the sparse symmetric
//! kernel matrix `M` (paper §4.3: `φ_ij`, entries below `1e−7` are zero, so `M` is sparse).
//!
//! This module owns the byte format, its encoder, its decoder and its verifier. A chunk is the
//! unit of parallel work, of resumption and of distribution (docs/method.md
//! §12): it is self-describing (row range, shape, nnz), versioned, and checksummed so
//! that a resumed run can trust it without decompressing it ([`verify_chunk`]).
//!
//! Two kinds of chunk exist ([`ChunkKind`]): the kernel stage evaluates each unordered pair
//! once and writes **upper** blocks (row `i` holds only columns `j > i`); the out-of-core
//! transpose merge in [`crate::data::matrix::assemble_full`] turns them into **full** blocks
//! (row `i` holds every column), which the eigensolver and outside tools read.
//!
//! # Byte layout, format version 1
//!
//! All integers are little-endian. `c` is `compressed_len`.
//!
//! | offset   | size | field              | meaning |
//! |----------|------|--------------------|---------|
//! | 0        | 4    | magic              | `b"MSCH"` |
//! | 4        | 2    | `format_version`   | u16, [`CHUNK_FORMAT_VERSION`] |
//! | 6        | 1    | kind               | u8: 1 = upper-triangle block, 2 = full rows |
//! | 7        | 1    | codec              | u8: 1 = zstd |
//! | 8        | 4    | `row_start`        | u32, first global row `a` |
//! | 12       | 4    | `row_count`        | u32, `b − a` |
//! | 16       | 4    | `ncols`            | u32, columns of the (square) matrix, `n` |
//! | 20       | 1    | index dtype        | u8: 1 = u32 |
//! | 21       | 1    | value dtype        | u8: 1 = f32 |
//! | 22       | 2    | reserved           | zero |
//! | 24       | 8    | `nnz`              | u64, stored entries |
//! | 32       | 8    | `uncompressed_len` | u64, `4·row_count + 8·nnz` |
//! | 40       | 8    | `compressed_len`   | u64, `c` |
//! | 48       | c    | payload            | one zstd frame (level 3) of the CSR arrays below |
//! | 48 + c   | 4    | crc32              | crc32 (IEEE, `crc32fast`) of bytes `[0, 48 + c)` |
//! | 52 + c   | 4    | end magic          | `b"HCSM"` |
//!
//! The uncompressed payload is three arrays, back to back, little-endian:
//!
//! | array     | length      | type | meaning |
//! |-----------|-------------|------|---------|
//! | `row_nnz` | `row_count` | u32  | entries of each row |
//! | `col_idx` | `nnz`       | u32  | global column of each entry, strictly ascending within a row |
//! | `val`     | `nnz`       | f32  | the value, finite |
//!
//! Rows are stored as per-row **counts**, not as u64 offsets: half the bytes, small numbers
//! that compress well, and a count array cannot be non-monotone; the decoder rebuilds the u64
//! offsets of [`RowBlock::row_ptr`] and checks that the counts sum to `nnz`.
//!
//! Invariants checked on read: `row_start + row_count ≤ ncols` (rows of a square matrix), every
//! column `< ncols` and strictly ascending within its row, every value finite, and for an
//! upper block every column strictly greater than its global row (so the diagonal is empty).
//!
//! # Versioning
//!
//! The first six bytes (magic, version) and the last eight (crc32, end magic) keep their place
//! in every future version, and the crc always covers everything before it. A reader can
//! therefore tell a damaged file ([`Error::Corrupt`]) from a sound file written by a newer
//! build ([`Error::IncompatibleFormat`]) without understanding the newer header. Readers accept
//! versions [`OLDEST_SUPPORTED`]`..=`[`CHUNK_FORMAT_VERSION`]; every bump checks in a fixture
//! under `tests/data/format_vN/`.
//!
//! # Determinism
//!
//! The same block always encodes to the same bytes: the payload layout is canonical (validated
//! CSR, no padding), and zstd runs single-threaded at the fixed level [`ZSTD_LEVEL`].

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::io::atomic::write_bytes_atomic;

/// The format version this build writes.
pub const CHUNK_FORMAT_VERSION: u16 = 1;
/// The oldest format version this build still reads.
pub const OLDEST_SUPPORTED: u16 = 1;
/// First four bytes of every chunk file.
pub const CHUNK_MAGIC: [u8; 4] = *b"MSCH";
/// Last four bytes of every chunk file.
pub const CHUNK_END_MAGIC: [u8; 4] = *b"HCSM";
/// Bytes of the fixed header of format version 1.
pub const HEADER_LEN: usize = 48;
/// Bytes of the footer (crc32 + end magic), the same in every version.
pub const FOOTER_LEN: usize = 8;
/// The zstd level chunks are written with.
pub const ZSTD_LEVEL: i32 = 3;

const KIND_UPPER: u8 = 1;
const KIND_FULL: u8 = 2;
const CODEC_ZSTD: u8 = 1;
const DTYPE_U32: u8 = 1;
const DTYPE_F32: u8 = 1;

/// What the rows of a chunk hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChunkKind {
    /// Upper-triangle block: row `i` holds only columns `j > i` (each unordered pair once).
    Upper,
    /// Full rows: row `i` holds every stored column of row `i` of the matrix.
    Full,
}

impl ChunkKind {
    fn code(self) -> u8 {
        match self {
            ChunkKind::Upper => KIND_UPPER,
            ChunkKind::Full => KIND_FULL,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        match code {
            KIND_UPPER => Some(ChunkKind::Upper),
            KIND_FULL => Some(ChunkKind::Full),
            _ => None,
        }
    }
}

/// A block of consecutive rows `[row_start, row_start + rows())` of an `ncols × ncols` sparse
/// matrix in CSR form, with global column indices.
#[derive(Debug, Clone, PartialEq)]
pub struct RowBlock {
    /// Global index of the first row.
    pub row_start: u32,
    /// Columns of the matrix (`n`).
    pub ncols: u32,
    /// Offsets into `cols`/`vals`: row `r` (local) is `row_ptr[r]..row_ptr[r + 1]`;
    /// `row_ptr[0] == 0`, `row_ptr.len() == rows() + 1`.
    pub row_ptr: Vec<u64>,
    /// Global column of each entry, strictly ascending within a row.
    pub cols: Vec<u32>,
    /// Value of each entry.
    pub vals: Vec<f32>,
}

impl RowBlock {
    /// An empty block (no rows yet) starting at global row `row_start`; add rows with
    /// [`RowBlock::push_row`].
    pub fn new(row_start: u32, ncols: u32) -> Self {
        RowBlock {
            row_start,
            ncols,
            row_ptr: vec![0],
            cols: Vec::new(),
            vals: Vec::new(),
        }
    }

    /// Append the next row.
    ///
    /// # Panics
    /// If `cols` and `vals` differ in length (a caller bug; the content itself is checked by
    /// [`RowBlock::validate`]).
    pub fn push_row(&mut self, cols: &[u32], vals: &[f32]) {
        assert_eq!(
            cols.len(),
            vals.len(),
            "push_row: cols and vals differ in length"
        );
        self.cols.extend_from_slice(cols);
        self.vals.extend_from_slice(vals);
        self.row_ptr.push(self.cols.len() as u64);
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.row_ptr.len().saturating_sub(1)
    }

    /// One past the last global row.
    pub fn row_end(&self) -> u32 {
        self.row_start + self.rows() as u32
    }

    /// Columns and values of local row `r` (global row `row_start + r`).
    ///
    /// # Panics
    /// If `r >= rows()`.
    pub fn row(&self, r: usize) -> (&[u32], &[f32]) {
        let (a, b) = (self.row_ptr[r] as usize, self.row_ptr[r + 1] as usize);
        (&self.cols[a..b], &self.vals[a..b])
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.cols.len()
    }

    /// Bytes a decoded block of `row_count` rows and `nnz` entries occupies (for budgets).
    pub fn estimate_decoded_bytes(row_count: u64, nnz: u64) -> u64 {
        8 * (row_count + 1) + 8 * nnz
    }

    /// Check the CSR invariants: `row_ptr` starts at 0, is monotone and ends at `nnz`; `cols`
    /// and `vals` have the same length; columns are `< ncols` and strictly ascending within a
    /// row; values are finite; the rows fit in the square matrix (`row_end ≤ ncols`).
    ///
    /// # Errors
    /// A one-line description of the first violation, naming the row and entry.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.row_ptr.first() != Some(&0) {
            return Err("row_ptr must start with 0".into());
        }
        if self.cols.len() != self.vals.len() {
            return Err(format!(
                "{} column indices but {} values",
                self.cols.len(),
                self.vals.len()
            ));
        }
        let rows = self.rows() as u64;
        if u64::from(self.row_start) + rows > u64::from(self.ncols) {
            return Err(format!(
                "rows [{}, {}) exceed the {} rows of the square matrix",
                self.row_start,
                u64::from(self.row_start) + rows,
                self.ncols
            ));
        }
        let nnz = self.cols.len() as u64;
        if *self.row_ptr.last().unwrap_or(&0) != nnz {
            return Err(format!(
                "row_ptr ends at {} but there are {nnz} entries",
                self.row_ptr.last().unwrap_or(&0)
            ));
        }
        for r in 0..self.rows() {
            let (a, b) = (self.row_ptr[r], self.row_ptr[r + 1]);
            if b < a {
                return Err(format!("row_ptr decreases at local row {r} ({a} > {b})"));
            }
            let global = u64::from(self.row_start) + r as u64;
            let mut prev: Option<u32> = None;
            for k in a as usize..b as usize {
                let (c, v) = (self.cols[k], self.vals[k]);
                if c >= self.ncols {
                    return Err(format!(
                        "row {global}, entry {k}: column {c} out of range (ncols {})",
                        self.ncols
                    ));
                }
                if prev.is_some_and(|p| c <= p) {
                    return Err(format!(
                        "row {global}, entry {k}: column {c} not strictly ascending"
                    ));
                }
                if !v.is_finite() {
                    return Err(format!("row {global}, entry {k}: value {v} is not finite"));
                }
                prev = Some(c);
            }
        }
        Ok(())
    }

    /// [`RowBlock::validate`] plus the invariant of `kind`: an upper block has only columns
    /// strictly greater than the row.
    ///
    /// # Errors
    /// A one-line description of the first violation.
    pub fn validate_kind(&self, kind: ChunkKind) -> std::result::Result<(), String> {
        self.validate()?;
        if kind == ChunkKind::Upper {
            for r in 0..self.rows() {
                let global = self.row_start + r as u32;
                let (cols, _) = self.row(r);
                if let Some(&c) = cols.first() {
                    if c <= global {
                        return Err(format!(
                            "upper block: row {global} holds column {c} (must be > {global})"
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// What a manifest records about one chunk file: its shape and its file-level checksum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkMeta {
    /// Upper or full rows.
    pub kind: ChunkKind,
    /// Format version the file was written with.
    pub format_version: u16,
    /// First global row.
    pub row_start: u32,
    /// Number of rows.
    pub row_count: u32,
    /// Columns of the matrix.
    pub ncols: u32,
    /// Stored entries.
    pub nnz: u64,
    /// Size of the file in bytes.
    pub file_len_bytes: u64,
    /// The crc32 stored in the footer (covers header and payload).
    pub crc32: u32,
}

/// The parsed fixed header of a version-1 chunk.
#[derive(Debug, Clone, Copy)]
struct Header {
    version: u16,
    kind: ChunkKind,
    row_start: u32,
    row_count: u32,
    ncols: u32,
    nnz: u64,
    uncompressed_len: u64,
    compressed_len: u64,
}

fn u16_at(b: &[u8], off: usize) -> u16 {
    u16::from_le_bytes(b[off..off + 2].try_into().expect("2 bytes"))
}
fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(b[off..off + 4].try_into().expect("4 bytes"))
}
fn u64_at(b: &[u8], off: usize) -> u64 {
    u64::from_le_bytes(b[off..off + 8].try_into().expect("8 bytes"))
}

/// `4·row_count + 8·nnz`, or `None` on overflow.
fn payload_len(row_count: u64, nnz: u64) -> Option<u64> {
    row_count.checked_mul(4)?.checked_add(nnz.checked_mul(8)?)
}

/// Check the frame of a chunk (magic, length, end marker, checksum, version, header fields)
/// from its first bytes (`head`, up to [`HEADER_LEN`]), its last [`FOOTER_LEN`] bytes and its
/// length. `crc` computes the crc32 of bytes `[0, file_len − FOOTER_LEN)`; `None` skips it.
fn check_frame(
    path: &Path,
    file_len: u64,
    head: &[u8],
    tail: &[u8],
    crc: Option<&mut dyn FnMut() -> Result<u32>>,
) -> Result<(Header, u32)> {
    let min_len = (HEADER_LEN + FOOTER_LEN) as u64;
    if file_len < 4 {
        return Err(Error::corrupt(
            path,
            format!("truncated: file has {file_len} bytes, a chunk has at least {min_len}"),
        ));
    }
    if head[..4] != CHUNK_MAGIC {
        return Err(Error::corrupt(
            path,
            format!(
                "bad magic {:?} (expected \"MSCH\"): not a medial-stream chunk",
                String::from_utf8_lossy(&head[..4])
            ),
        ));
    }
    if file_len < min_len {
        return Err(Error::corrupt(
            path,
            format!("truncated: file has {file_len} bytes, a chunk has at least {min_len}"),
        ));
    }
    let version = u16_at(head, 4);
    let supported = (OLDEST_SUPPORTED..=CHUNK_FORMAT_VERSION).contains(&version);
    let compressed_len = u64_at(head, 40);
    let expected_len = compressed_len.checked_add(min_len);
    if tail[4..8] != CHUNK_END_MAGIC {
        if supported && expected_len.is_none_or(|e| file_len < e) {
            return Err(Error::corrupt(
                path,
                format!(
                    "truncated: file has {file_len} bytes, its header says {}",
                    expected_len.map_or("more than 2^64".to_string(), |e| e.to_string())
                ),
            ));
        }
        return Err(Error::corrupt(
            path,
            "bad end marker: file damaged or truncated",
        ));
    }
    let stored_crc = u32_at(tail, 0);
    if let Some(crc) = crc {
        let computed = crc()?;
        if computed != stored_crc {
            return Err(Error::corrupt(
                path,
                format!("checksum mismatch: stored {stored_crc:08x}, computed {computed:08x}"),
            ));
        }
    }
    if !supported {
        return Err(Error::IncompatibleFormat {
            path: path.to_path_buf(),
            found: u32::from(version),
            supported: format!("{OLDEST_SUPPORTED}..={CHUNK_FORMAT_VERSION}"),
        });
    }
    let header = parse_header_v1(path, head, version)?;
    if expected_len != Some(file_len) {
        return Err(Error::corrupt(
            path,
            format!(
                "length mismatch: file has {file_len} bytes, its header says {}",
                min_len + compressed_len
            ),
        ));
    }
    Ok((header, stored_crc))
}

/// Parse and check the fields of a version-1 header whose frame is already verified.
fn parse_header_v1(path: &Path, head: &[u8], version: u16) -> Result<Header> {
    let bad = |reason: String| Error::corrupt(path, reason);
    let kind = ChunkKind::from_code(head[6])
        .ok_or_else(|| bad(format!("unknown chunk kind code {} at byte 6", head[6])))?;
    if head[7] != CODEC_ZSTD {
        return Err(bad(format!("unknown codec code {} at byte 7", head[7])));
    }
    if head[20] != DTYPE_U32 {
        return Err(bad(format!(
            "unknown index dtype code {} at byte 20",
            head[20]
        )));
    }
    if head[21] != DTYPE_F32 {
        return Err(bad(format!(
            "unknown value dtype code {} at byte 21",
            head[21]
        )));
    }
    if head[22..24] != [0, 0] {
        return Err(bad("reserved bytes 22..24 are not zero".into()));
    }
    let h = Header {
        version,
        kind,
        row_start: u32_at(head, 8),
        row_count: u32_at(head, 12),
        ncols: u32_at(head, 16),
        nnz: u64_at(head, 24),
        uncompressed_len: u64_at(head, 32),
        compressed_len: u64_at(head, 40),
    };
    if u64::from(h.row_start) + u64::from(h.row_count) > u64::from(h.ncols) {
        return Err(bad(format!(
            "header: rows [{}, {}) exceed the {} rows of the square matrix",
            h.row_start,
            u64::from(h.row_start) + u64::from(h.row_count),
            h.ncols
        )));
    }
    if payload_len(u64::from(h.row_count), h.nnz) != Some(h.uncompressed_len) {
        return Err(bad(format!(
            "header: uncompressed_len {} does not match {} rows and {} entries",
            h.uncompressed_len, h.row_count, h.nnz
        )));
    }
    Ok(h)
}

fn meta_of(h: &Header, file_len: u64, crc32: u32) -> ChunkMeta {
    ChunkMeta {
        kind: h.kind,
        format_version: h.version,
        row_start: h.row_start,
        row_count: h.row_count,
        ncols: h.ncols,
        nnz: h.nnz,
        file_len_bytes: file_len,
        crc32,
    }
}

/// Encode `block` as the bytes of a chunk file of `kind` (see the module docs for the layout).
///
/// # Panics
/// If `block` violates [`RowBlock::validate_kind`]: blocks are built by our own stages, so an
/// invalid one is a bug. [`write_chunk`] checks first and returns an error instead.
pub fn encode_chunk(kind: ChunkKind, block: &RowBlock) -> Vec<u8> {
    if let Err(e) = block.validate_kind(kind) {
        panic!("encode_chunk: invalid {kind:?} block: {e}");
    }
    let rows = block.rows();
    let nnz = block.nnz();
    let raw_len = 4 * rows + 8 * nnz;
    let mut raw = Vec::with_capacity(raw_len);
    for w in block.row_ptr.windows(2) {
        // A row holds at most ncols ≤ u32::MAX entries (columns are distinct and < ncols).
        raw.extend_from_slice(&((w[1] - w[0]) as u32).to_le_bytes());
    }
    for c in &block.cols {
        raw.extend_from_slice(&c.to_le_bytes());
    }
    for v in &block.vals {
        raw.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    debug_assert_eq!(raw.len(), raw_len);
    let packed = zstd::bulk::compress(&raw, ZSTD_LEVEL)
        .expect("zstd compression of an in-memory buffer does not fail");
    drop(raw);

    let mut out = Vec::with_capacity(HEADER_LEN + packed.len() + FOOTER_LEN);
    out.extend_from_slice(&CHUNK_MAGIC);
    out.extend_from_slice(&CHUNK_FORMAT_VERSION.to_le_bytes());
    out.push(kind.code());
    out.push(CODEC_ZSTD);
    out.extend_from_slice(&block.row_start.to_le_bytes());
    out.extend_from_slice(&(rows as u32).to_le_bytes());
    out.extend_from_slice(&block.ncols.to_le_bytes());
    out.push(DTYPE_U32);
    out.push(DTYPE_F32);
    out.extend_from_slice(&[0, 0]);
    out.extend_from_slice(&(nnz as u64).to_le_bytes());
    out.extend_from_slice(&(raw_len as u64).to_le_bytes());
    out.extend_from_slice(&(packed.len() as u64).to_le_bytes());
    debug_assert_eq!(out.len(), HEADER_LEN);
    out.extend_from_slice(&packed);
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out.extend_from_slice(&CHUNK_END_MAGIC);
    out
}

/// Decode and fully validate the bytes of a chunk file; `path` only names the file in errors.
///
/// # Errors
/// [`Error::Corrupt`] naming `path` ("bad magic", "truncated: …", "bad end marker",
/// "checksum mismatch: …", "invalid CSR: …", …), or [`Error::IncompatibleFormat`] for a sound
/// file of a version this build does not read.
pub fn decode_chunk(bytes: &[u8], path: &Path) -> Result<(ChunkKind, RowBlock)> {
    let h = decode_frame(bytes, path)?;
    let packed = &bytes[HEADER_LEN..HEADER_LEN + h.compressed_len as usize];
    let raw = decompress_exact(packed, h.uncompressed_len, path)?;
    let block = block_from_payload(&h, &raw, path)?;
    block
        .validate_kind(h.kind)
        .map_err(|e| Error::corrupt(path, format!("invalid CSR: {e}")))?;
    Ok((h.kind, block))
}

fn decode_frame(bytes: &[u8], path: &Path) -> Result<Header> {
    let len = bytes.len();
    let head = &bytes[..len.min(HEADER_LEN)];
    let tail = &bytes[len.saturating_sub(FOOTER_LEN)..];
    let mut crc = || Ok(crc32fast::hash(&bytes[..len - FOOTER_LEN]));
    let (h, _) = check_frame(path, len as u64, head, tail, Some(&mut crc))?;
    Ok(h)
}

fn decompress_exact(packed: &[u8], expected: u64, path: &Path) -> Result<Vec<u8>> {
    let cap = usize::try_from(expected).map_err(|_| {
        Error::corrupt(
            path,
            format!("payload of {expected} bytes does not fit in memory"),
        )
    })?;
    let raw = zstd::bulk::decompress(packed, cap)
        .map_err(|e| Error::corrupt(path, format!("payload does not decompress: {e}")))?;
    if raw.len() != cap {
        return Err(Error::corrupt(
            path,
            format!(
                "payload decompresses to {} bytes, header says {cap}",
                raw.len()
            ),
        ));
    }
    Ok(raw)
}

fn block_from_payload(h: &Header, raw: &[u8], path: &Path) -> Result<RowBlock> {
    let rows = h.row_count as usize;
    let nnz = h.nnz as usize;
    let (counts, rest) = raw.split_at(4 * rows);
    let (cols, vals) = rest.split_at(4 * nnz);
    let mut row_ptr = Vec::with_capacity(rows + 1);
    row_ptr.push(0u64);
    let mut acc = 0u64;
    for c in counts.chunks_exact(4) {
        acc += u64::from(u32::from_le_bytes(c.try_into().expect("4 bytes")));
        row_ptr.push(acc);
    }
    if acc != h.nnz {
        return Err(Error::corrupt(
            path,
            format!(
                "invalid CSR: row counts sum to {acc}, header says {} entries",
                h.nnz
            ),
        ));
    }
    let cols = cols
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let vals = vals
        .chunks_exact(4)
        .map(|c| f32::from_bits(u32::from_le_bytes(c.try_into().expect("4 bytes"))))
        .collect();
    Ok(RowBlock {
        row_start: h.row_start,
        ncols: h.ncols,
        row_ptr,
        cols,
        vals,
    })
}

/// Write `block` as a chunk file of `kind` at `path`, atomically (temp file, fsync, rename).
///
/// # Errors
/// [`Error::Corrupt`] naming `path` if `block` is not a valid block of `kind` (nothing is
/// written), [`Error::Io`] naming the file.
pub fn write_chunk(path: &Path, kind: ChunkKind, block: &RowBlock) -> Result<ChunkMeta> {
    block.validate_kind(kind).map_err(|e| {
        Error::corrupt(
            path,
            format!("refusing to write an invalid {kind:?} block: {e}"),
        )
    })?;
    let bytes = encode_chunk(kind, block);
    write_bytes_atomic(path, &bytes)?;
    let len = bytes.len();
    Ok(ChunkMeta {
        kind,
        format_version: CHUNK_FORMAT_VERSION,
        row_start: block.row_start,
        row_count: block.rows() as u32,
        ncols: block.ncols,
        nnz: block.nnz() as u64,
        file_len_bytes: len as u64,
        crc32: u32::from_le_bytes(bytes[len - 8..len - 4].try_into().expect("4 bytes")),
    })
}

/// Read, decompress and fully validate the chunk file at `path`.
///
/// # Errors
/// As [`decode_chunk`], plus [`Error::Io`] naming the file.
pub fn read_chunk(path: &Path) -> Result<(ChunkKind, RowBlock)> {
    let bytes = std::fs::read(path).at(path)?;
    decode_chunk(&bytes, path)
}

/// Check a chunk file's frame, header and checksum without decompressing its payload
/// (streams the file once; memory stays constant).
///
/// # Errors
/// As [`decode_chunk`] except that CSR invariants are not checked.
pub fn verify_chunk(path: &Path) -> Result<ChunkMeta> {
    open_frame(path, true)
}

/// Read a chunk file's header and footer only (two small reads, no checksum): for planning
/// (row ranges, nnz for budgets). The content is checked when the chunk is read.
///
/// # Errors
/// As [`verify_chunk`], except that a checksum mismatch goes unnoticed.
pub fn read_chunk_header(path: &Path) -> Result<ChunkMeta> {
    open_frame(path, false)
}

fn open_frame(path: &Path, with_crc: bool) -> Result<ChunkMeta> {
    let mut f = File::open(path).at(path)?;
    let len = f.metadata().at(path)?.len();
    let mut head = vec![0u8; (len as usize).min(HEADER_LEN)];
    f.read_exact(&mut head).at(path)?;
    let mut tail = [0u8; FOOTER_LEN];
    let tail_len = (len as usize).min(FOOTER_LEN);
    f.seek(SeekFrom::Start(len - tail_len as u64)).at(path)?;
    f.read_exact(&mut tail[..tail_len]).at(path)?;
    let mut crc = || -> Result<u32> {
        f.seek(SeekFrom::Start(0)).at(path)?;
        let mut hasher = crc32fast::Hasher::new();
        let mut left = len - FOOTER_LEN as u64;
        let mut buf = vec![0u8; 1 << 18];
        while left > 0 {
            let k = (left as usize).min(buf.len());
            f.read_exact(&mut buf[..k]).at(path)?;
            hasher.update(&buf[..k]);
            left -= k as u64;
        }
        Ok(hasher.finalize())
    };
    let crc: Option<&mut dyn FnMut() -> Result<u32>> = if with_crc { Some(&mut crc) } else { None };
    let (h, stored) = check_frame(path, len, &head, &tail[..tail_len], crc)?;
    Ok(meta_of(&h, len, stored))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random valid block of `kind`: rows `[row_start, row_start + rows)` of an `ncols`
    /// matrix, each candidate entry kept with probability `density`; values span signs,
    /// magnitudes and subnormals.
    pub(crate) fn random_block(
        rng: &mut ChaCha8Rng,
        kind: ChunkKind,
        row_start: u32,
        rows: u32,
        ncols: u32,
        density: f64,
    ) -> RowBlock {
        let mut b = RowBlock::new(row_start, ncols);
        for r in 0..rows {
            let i = row_start + r;
            let first = if kind == ChunkKind::Upper { i + 1 } else { 0 };
            let (mut cols, mut vals) = (Vec::new(), Vec::new());
            for j in first..ncols {
                if rng.random_bool(density) {
                    cols.push(j);
                    vals.push(random_value(rng));
                }
            }
            b.push_row(&cols, &vals);
        }
        b
    }

    pub(crate) fn random_value(rng: &mut ChaCha8Rng) -> f32 {
        match rng.random_range(0..4) {
            0 => rng.random::<f32>(),
            1 => -rng.random::<f32>() * 1e30,
            2 => f32::from_bits(rng.random_range(1..0x0080_0000)), // subnormal
            _ => rng.random_range(1e-7f32..1.0),
        }
    }

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    fn sample_block() -> RowBlock {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        random_block(&mut rng, ChunkKind::Upper, 10, 20, 60, 0.3)
    }

    fn assert_corrupt(err: Error, path: &Path, needle: &str) {
        let msg = err.to_string();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        assert!(msg.contains(&name), "message does not name the file: {msg}");
        assert!(
            matches!(err, Error::Corrupt { .. }),
            "expected Corrupt, got {msg}"
        );
        assert!(msg.contains(needle), "expected {needle:?} in: {msg}");
    }

    /// Bytes of a version-1 chunk with arbitrary header fields and raw (uncompressed)
    /// payload, with a correct checksum: for files that are sound as frames but wrong inside.
    fn forge(
        fields: [u8; 4],
        row_start: u32,
        row_count: u32,
        ncols: u32,
        nnz: u64,
        raw: &[u8],
    ) -> Vec<u8> {
        let packed = zstd::bulk::compress(raw, ZSTD_LEVEL).unwrap();
        let mut out = Vec::new();
        out.extend_from_slice(&CHUNK_MAGIC);
        out.extend_from_slice(&1u16.to_le_bytes());
        out.push(fields[0]);
        out.push(fields[1]);
        out.extend_from_slice(&row_start.to_le_bytes());
        out.extend_from_slice(&row_count.to_le_bytes());
        out.extend_from_slice(&ncols.to_le_bytes());
        out.push(fields[2]);
        out.push(fields[3]);
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&nnz.to_le_bytes());
        out.extend_from_slice(&(raw.len() as u64).to_le_bytes());
        out.extend_from_slice(&(packed.len() as u64).to_le_bytes());
        out.extend_from_slice(&packed);
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out.extend_from_slice(&CHUNK_END_MAGIC);
        out
    }

    fn raw_payload(counts: &[u32], cols: &[u32], vals: &[f32]) -> Vec<u8> {
        let mut raw = Vec::new();
        counts
            .iter()
            .for_each(|c| raw.extend_from_slice(&c.to_le_bytes()));
        cols.iter()
            .for_each(|c| raw.extend_from_slice(&c.to_le_bytes()));
        vals.iter()
            .for_each(|v| raw.extend_from_slice(&v.to_bits().to_le_bytes()));
        raw
    }

    fn fix_crc(bytes: &mut [u8]) {
        let n = bytes.len();
        let crc = crc32fast::hash(&bytes[..n - 8]);
        bytes[n - 8..n - 4].copy_from_slice(&crc.to_le_bytes());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn round_trip_random_blocks(
            seed in any::<u64>(),
            upper in any::<bool>(),
            ncols in 1u32..80,
            start_frac in 0.0f64..1.0,
            rows_frac in 0.0f64..1.0,
            density in prop_oneof![Just(0.0), 0.0f64..0.5, Just(1.0)],
        ) {
            let kind = if upper { ChunkKind::Upper } else { ChunkKind::Full };
            let row_start = ((ncols as f64) * start_frac) as u32;
            let rows = (((ncols - row_start) as f64) * rows_frac).round() as u32;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let block = random_block(&mut rng, kind, row_start, rows, ncols, density);
            let dir = tmp();
            let path = dir.path().join("c.msch");
            let meta = write_chunk(&path, kind, &block).unwrap();
            let (k2, b2) = read_chunk(&path).unwrap();
            prop_assert_eq!(k2, kind);
            // Compare value bits: PartialEq on f32 would hide a -0.0/0.0 swap.
            prop_assert_eq!(&b2.row_ptr, &block.row_ptr);
            prop_assert_eq!(&b2.cols, &block.cols);
            let bits = |b: &RowBlock| b.vals.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&b2), bits(&block));
            prop_assert_eq!((b2.row_start, b2.ncols), (block.row_start, block.ncols));
            prop_assert_eq!(verify_chunk(&path).unwrap(), meta);
            prop_assert_eq!(read_chunk_header(&path).unwrap(), meta);
            prop_assert_eq!(meta.file_len_bytes, std::fs::metadata(&path).unwrap().len());
            prop_assert_eq!(meta.nnz, block.nnz() as u64);
            prop_assert_eq!(meta.row_count, rows);
        }
    }

    #[test]
    fn encoding_is_deterministic() {
        let b = sample_block();
        let once = encode_chunk(ChunkKind::Upper, &b);
        let again = encode_chunk(ChunkKind::Upper, &b.clone());
        assert_eq!(once, again);
        // A different value must change the bytes (the test could otherwise pass vacuously).
        let mut c = b.clone();
        c.vals[0] = c.vals[0] * 0.5 + 1.0;
        assert_ne!(encode_chunk(ChunkKind::Upper, &c), once);
        // The same rows as a full block differ only in the kind byte and the checksum.
        let full = encode_chunk(ChunkKind::Full, &b);
        let diff: Vec<usize> = (0..once.len()).filter(|&k| once[k] != full[k]).collect();
        assert!(diff.contains(&6) && diff.iter().all(|&k| k == 6 || k >= once.len() - 8));
    }

    #[test]
    fn bad_magic() {
        let dir = tmp();
        let path = dir.path().join("magic.msch");
        let mut bytes = encode_chunk(ChunkKind::Upper, &sample_block());
        bytes[0..4].copy_from_slice(b"PLY\n");
        std::fs::write(&path, &bytes).unwrap();
        assert_corrupt(read_chunk(&path).unwrap_err(), &path, "bad magic");
        assert_corrupt(verify_chunk(&path).unwrap_err(), &path, "bad magic");
    }

    #[test]
    fn truncated_at_several_offsets() {
        let dir = tmp();
        let path = dir.path().join("short.msch");
        let bytes = encode_chunk(ChunkKind::Upper, &sample_block());
        let n = bytes.len();
        for cut in [
            0,
            2,
            4,
            6,
            20,
            47,
            48,
            55,
            56,
            60,
            n / 2,
            n - 9,
            n - 8,
            n - 5,
            n - 4,
            n - 1,
        ] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            assert_corrupt(read_chunk(&path).unwrap_err(), &path, "truncated");
            assert_corrupt(verify_chunk(&path).unwrap_err(), &path, "truncated");
            assert_corrupt(read_chunk_header(&path).unwrap_err(), &path, "truncated");
        }
    }

    #[test]
    fn trailing_garbage_is_rejected() {
        let dir = tmp();
        let path = dir.path().join("long.msch");
        let mut bytes = encode_chunk(ChunkKind::Upper, &sample_block());
        bytes.extend_from_slice(b"xxxx");
        std::fs::write(&path, &bytes).unwrap();
        assert!(matches!(
            read_chunk(&path).unwrap_err(),
            Error::Corrupt { .. }
        ));
        // Even with the footer copied to the new end, the length no longer matches.
        let n = bytes.len();
        let footer: Vec<u8> = bytes[n - 12..n - 4].to_vec();
        bytes[n - 8..].copy_from_slice(&footer);
        fix_crc(&mut bytes);
        std::fs::write(&path, &bytes).unwrap();
        assert_corrupt(read_chunk(&path).unwrap_err(), &path, "length mismatch");
    }

    #[test]
    fn flipped_byte_anywhere_is_detected() {
        let dir = tmp();
        let path = dir.path().join("flip.msch");
        let bytes = encode_chunk(ChunkKind::Upper, &sample_block());
        let n = bytes.len();
        for k in 0..n {
            let mut bad = bytes.clone();
            bad[k] ^= 0x10;
            let needle = match k {
                0..4 => "bad magic",
                _ if k >= n - 4 => "bad end marker",
                _ => "checksum mismatch",
            };
            assert_corrupt(decode_chunk(&bad, &path).unwrap_err(), &path, needle);
            // The file-based verifier streams the checksum: check it on a sample of offsets
            // (every offset through the file system would be slow).
            if k % 29 == 0 || k < HEADER_LEN || k >= n - FOOTER_LEN {
                std::fs::write(&path, &bad).unwrap();
                assert_corrupt(verify_chunk(&path).unwrap_err(), &path, needle);
            }
        }
    }

    #[test]
    fn future_and_ancient_versions_are_incompatible() {
        let dir = tmp();
        let path = dir.path().join("v2.msch");
        for version in [CHUNK_FORMAT_VERSION + 1, 0, u16::MAX] {
            let mut bytes = encode_chunk(ChunkKind::Full, &sample_block());
            bytes[4..6].copy_from_slice(&version.to_le_bytes());
            fix_crc(&mut bytes);
            std::fs::write(&path, &bytes).unwrap();
            for err in [
                read_chunk(&path).unwrap_err(),
                verify_chunk(&path).unwrap_err(),
            ] {
                let msg = err.to_string();
                assert!(msg.contains("v2.msch"), "{msg}");
                match err {
                    Error::IncompatibleFormat { found, .. } => {
                        assert_eq!(found, u32::from(version))
                    }
                    other => panic!("expected IncompatibleFormat, got {other}"),
                }
            }
        }
    }

    #[test]
    fn invalid_csr_in_a_checksummed_file() {
        let ok = [KIND_FULL, CODEC_ZSTD, DTYPE_U32, DTYPE_F32];
        let upper = [KIND_UPPER, CODEC_ZSTD, DTYPE_U32, DTYPE_F32];
        // (fields, row_start, rows, ncols, nnz, counts, cols, vals, expected message)
        #[allow(clippy::type_complexity)]
        let cases: Vec<(
            [u8; 4],
            u32,
            u32,
            u32,
            u64,
            Vec<u32>,
            Vec<u32>,
            Vec<f32>,
            &str,
        )> = vec![
            (
                ok,
                0,
                2,
                4,
                2,
                vec![2, 0],
                vec![3, 1],
                vec![1.0, 2.0],
                "not strictly ascending",
            ),
            (
                ok,
                0,
                2,
                4,
                2,
                vec![2, 0],
                vec![1, 1],
                vec![1.0, 2.0],
                "not strictly ascending",
            ),
            (
                ok,
                0,
                2,
                4,
                1,
                vec![0, 1],
                vec![4],
                vec![1.0],
                "out of range",
            ),
            (
                ok,
                0,
                2,
                4,
                1,
                vec![1, 0],
                vec![0],
                vec![f32::NAN],
                "not finite",
            ),
            (
                ok,
                0,
                2,
                4,
                1,
                vec![1, 0],
                vec![0],
                vec![f32::INFINITY],
                "not finite",
            ),
            (
                ok,
                0,
                2,
                4,
                1,
                vec![1, 1],
                vec![0, 1],
                vec![1.0, 1.0],
                "row counts sum",
            ),
            (
                upper,
                1,
                2,
                4,
                1,
                vec![1, 0],
                vec![1],
                vec![1.0],
                "upper block",
            ),
            (
                upper,
                1,
                2,
                4,
                1,
                vec![0, 1],
                vec![0],
                vec![1.0],
                "upper block",
            ),
            (ok, 3, 2, 4, 0, vec![0, 0], vec![], vec![], "exceed"),
            ([9, 1, 1, 1], 0, 1, 4, 0, vec![0], vec![], vec![], "kind"),
            ([2, 2, 1, 1], 0, 1, 4, 0, vec![0], vec![], vec![], "codec"),
            (
                [2, 1, 2, 1],
                0,
                1,
                4,
                0,
                vec![0],
                vec![],
                vec![],
                "index dtype",
            ),
            (
                [2, 1, 1, 2],
                0,
                1,
                4,
                0,
                vec![0],
                vec![],
                vec![],
                "value dtype",
            ),
        ];
        let dir = tmp();
        let path = dir.path().join("csr.msch");
        for (fields, start, rows, ncols, nnz, counts, cols, vals, needle) in cases {
            // Pad so that uncompressed_len matches nnz where the case is about the content.
            let mut raw = raw_payload(&counts, &cols, &vals);
            raw.resize(4 * rows as usize + 8 * nnz as usize, 0);
            std::fs::write(&path, forge(fields, start, rows, ncols, nnz, &raw)).unwrap();
            assert_corrupt(read_chunk(&path).unwrap_err(), &path, needle);
        }
        // A header whose uncompressed_len disagrees with its shape.
        let raw = raw_payload(&[0, 0, 0], &[], &[]);
        std::fs::write(&path, forge(ok, 0, 2, 4, 0, &raw)).unwrap();
        assert_corrupt(read_chunk(&path).unwrap_err(), &path, "uncompressed_len");
        // A sound forged file decodes (the forger itself is right).
        let raw = raw_payload(&[1, 0], &[2], &[0.5]);
        std::fs::write(&path, forge(upper, 0, 2, 4, 1, &raw)).unwrap();
        let (_, b) = read_chunk(&path).unwrap();
        assert_eq!(
            (b.row(0), b.row(1)),
            ((&[2u32][..], &[0.5f32][..]), (&[][..], &[][..]))
        );
    }

    #[test]
    fn payload_that_does_not_decompress() {
        let dir = tmp();
        let path = dir.path().join("zstd.msch");
        let mut bytes = encode_chunk(ChunkKind::Upper, &sample_block());
        bytes[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(b"junk");
        fix_crc(&mut bytes);
        std::fs::write(&path, &bytes).unwrap();
        assert_corrupt(read_chunk(&path).unwrap_err(), &path, "decompress");
        // verify_chunk does not decompress: the frame itself is sound.
        assert!(verify_chunk(&path).is_ok());
    }

    #[test]
    fn write_refuses_invalid_blocks() {
        let dir = tmp();
        let path = dir.path().join("refused.msch");
        let mut b = RowBlock::new(0, 3);
        b.push_row(&[0, 2], &[1.0, 1.0]);
        let err = write_chunk(&path, ChunkKind::Upper, &b).unwrap_err();
        assert_corrupt(err, &path, "upper block");
        assert!(!path.exists());
        assert!(write_chunk(&path, ChunkKind::Full, &b).is_ok());
    }

    fn fixture_path() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/format_v1/full_3x3.msch")
    }

    /// The 3×3 matrix of the v1 fixture, written out by hand.
    fn fixture_block() -> RowBlock {
        let mut b = RowBlock::new(0, 3);
        b.push_row(&[1, 2], &[0.5, 0.25]);
        b.push_row(&[0], &[0.5]);
        b.push_row(&[0], &[0.25]);
        b
    }

    #[test]
    fn reads_checked_in_v1_fixture() {
        let path = fixture_path();
        let meta = verify_chunk(&path).unwrap();
        assert_eq!(meta.format_version, 1);
        let (kind, block) = read_chunk(&path).unwrap();
        assert_eq!(kind, ChunkKind::Full);
        assert_eq!(block, fixture_block());
    }

    /// Regenerates the v1 fixture; run once by hand with `MEDIAL_WRITE_FIXTURES=1` and never
    /// after the format moves on (the point of the fixture is that old files keep reading).
    #[test]
    #[ignore]
    fn write_v1_fixture() {
        if std::env::var_os("MEDIAL_WRITE_FIXTURES").is_none() {
            return;
        }
        assert_eq!(
            CHUNK_FORMAT_VERSION, 1,
            "the v1 fixture must be written by a v1 writer"
        );
        let path = fixture_path();
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        write_chunk(&path, ChunkKind::Full, &fixture_block()).unwrap();
    }
}
