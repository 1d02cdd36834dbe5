//! The on-disk kernel matrix: an ordered list of chunk files (see [`crate::data::chunk`])
//! covering rows `[0, n)` of the symmetric `n × n` kernel `M` (paper §4.3), read block by
//! block so that no pass needs the whole matrix in memory.
//!
//! This module owns [`ChunkedMatrix`]: opening a chunk list, sequential reads
//! ([`ChunkedMatrix::row_blocks`]) and ordered read-ahead on background threads with a
//! bounded number of chunks in flight ([`ChunkedMatrix::prefetch_blocks`]). Two consumers
//! live beside it: the out-of-core transpose merge ([`super::transpose::assemble_full`]) and
//! the MatrixMarket export ([`crate::io::mtx::write_matrix_market`]); this module's tests
//! cover all three against plain triplet lists.

// The matrix's consumers, re-exported where callers have always found them.
pub use super::transpose::{assemble_full, AssembleReport, AssembledChunk};
pub use crate::io::mtx::write_matrix_market;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use crate::data::chunk::{read_chunk, ChunkKind, ChunkMeta, RowBlock};
use crate::error::{Error, Result};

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
pub(crate) struct Expect {
    pub(crate) kind: ChunkKind,
    pub(crate) n: u32,
    pub(crate) row_start: u32,
    pub(crate) row_count: u32,
    pub(crate) nnz: u64,
}

pub(crate) fn load_checked(path: &Path, want: Expect) -> Result<RowBlock> {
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
        let meta = crate::data::chunk::write_chunk(&dir.join(&name), ChunkKind::Full, &rb).unwrap();
        entries.push(ChunkEntry::from_meta(name, &meta));
    }
    ChunkedMatrix::open(dir, ChunkKind::Full, entries).unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::chunk::tests::random_value;
    use crate::data::chunk::{write_chunk, ChunkKind};
    use crate::data::transpose::{working_bytes, SPILL_DIR, STAGE};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;
    use std::fs;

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
