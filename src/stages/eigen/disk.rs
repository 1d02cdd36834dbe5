//! `S = D^{-1/2} M D^{-1/2}` over the kernel's full-row chunk files, restricted to the
//! connected rows (isolated points have `d_i = 0` and no place in `S`).
//!
//! [`ChunkOperator`] streams the chunks on every application: a bounded number of chunks
//! are decoded at once (in parallel), each decoded chunk's rows are multiplied in parallel,
//! and each output row is one sequential sum in storage order — so the result is the same bit
//! for bit whatever the thread count. [`load_in_memory`] builds the same operator as an
//! in-memory [`CsrOperator`] when it fits the budget (one read instead of one per pass).
//!
//! When the normalised kernel does not fit the budget, [`SplitOperator`] writes it once,
//! uncompressed, into scratch files of the stage directory and memory-maps them
//! ([`Residence::Mapped`]): every pass then reads the page cache (or the disk, when memory
//! is short, the kernel paging it in and dropping it again) at the speed of an in-memory
//! product instead of decoding every chunk again — the chunks' zstd decoding costs several
//! times the product itself (benches/README.md). The pages are file-backed, not anonymous
//! memory: the budget does not hold them.
//!
//! Under MPI ([`crate::cluster`]) [`SplitOperator`] splits the rows: each rank multiplies the
//! connected rows of the chunks it owns ([`BlockOperator::apply_own`]; the Lanczos basis is
//! split the same way), each row summed exactly as above, whatever the number of ranks.
//! Both operators report the chunks' connected rows as their row blocks
//! ([`BlockOperator::rows`]), so the eigensolver's reductions are the same on one process and
//! on any number of ranks.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use faer::{MatMut, MatRef};
use rayon::prelude::*;

use super::operator::{add_scaled_row, csr_row, RowBlocks, RowSplit, DEFAULT_BLOCK_ROWS};
use super::{BlockOperator, CsrOperator};
use crate::cluster::{owner, Comm};
use crate::data::chunk::{read_chunk, read_chunk_header, RowBlock};
use crate::error::{IoContext, Result};

/// Degrees and the connected-row map of a kernel.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalisation {
    /// Row sums `d_i` of `M` (f64 sums of the stored f32 values, in column order).
    pub degree: Vec<f64>,
    /// Working index of each connected row, ascending.
    pub connected: Vec<u32>,
    /// For each working index its position in `connected`, or `u32::MAX` when isolated.
    pub position: Vec<u32>,
}

impl Normalisation {
    /// One pass over the chunks.
    ///
    /// # Errors
    /// Chunk read errors, naming the file.
    pub fn compute(chunks: &[PathBuf], n: usize) -> Result<Normalisation> {
        let mut degree = vec![0.0; n];
        for c in chunks {
            let (_, blk) = read_chunk(c)?;
            for r in 0..blk.rows() {
                let (_, vals) = blk.row(r);
                degree[blk.row_start as usize + r] = vals.iter().map(|&v| v as f64).sum();
            }
        }
        Ok(Normalisation::from_degree(degree))
    }

    /// The connected rows (degree > 0) and their positions, from the row sums.
    fn from_degree(degree: Vec<f64>) -> Normalisation {
        let n = degree.len();
        let connected: Vec<u32> = (0..n as u32)
            .filter(|&i| degree[i as usize] > 0.0)
            .collect();
        let mut position = vec![u32::MAX; n];
        for (c, &i) in connected.iter().enumerate() {
            position[i as usize] = c as u32;
        }
        Normalisation {
            degree,
            connected,
            position,
        }
    }

    /// [`Normalisation::compute`] with the chunks split over the ranks of `comm`: each rank
    /// sums its own chunks' rows, and the degrees are combined by a sum in which every entry
    /// has one non-zero term, so they are exact and the same on every rank.
    ///
    /// # Errors
    /// Chunk read errors, naming the file.
    pub fn compute_split(chunks: &[PathBuf], n: usize, comm: &dyn Comm) -> Result<Normalisation> {
        if comm.size() == 1 {
            return Normalisation::compute(chunks, n);
        }
        let own: Vec<PathBuf> = chunks
            .iter()
            .enumerate()
            .filter(|(c, _)| owner(*c, comm.size()) == comm.rank())
            .map(|(_, p)| p.clone())
            .collect();
        let mut degree = Normalisation::compute(&own, n)?.degree;
        comm.allreduce_sum_f64(&mut degree);
        Ok(Normalisation::from_degree(degree))
    }

    /// `1/√d` per working index (0 for isolated rows).
    fn inv_sqrt(&self) -> Vec<f64> {
        self.degree
            .iter()
            .map(|&d| if d > 0.0 { 1.0 / d.sqrt() } else { 0.0 })
            .collect()
    }
}

/// `S` streamed from the chunk files on every application.
pub struct ChunkOperator {
    chunks: Vec<PathBuf>,
    norm: Normalisation,
    inv_sqrt: Vec<f64>,
    max_in_flight: usize,
}

impl ChunkOperator {
    /// An operator over `chunks` (full rows, in row order) with at most `max_in_flight`
    /// chunks decoded at once.
    pub fn new(chunks: Vec<PathBuf>, norm: Normalisation, max_in_flight: usize) -> ChunkOperator {
        let inv_sqrt = norm.inv_sqrt();
        ChunkOperator {
            chunks,
            norm,
            inv_sqrt,
            max_in_flight: max_in_flight.max(1),
        }
    }

    fn apply_block(&self, blk: &RowBlock, x: MatRef<'_, f64>, out: &mut [(usize, Vec<f64>)]) {
        let b = x.ncols();
        out.par_iter_mut().for_each(|(r, acc)| {
            let i = blk.row_start as usize + *r;
            let (cols, vals) = blk.row(*r);
            acc.iter_mut().for_each(|a| *a = 0.0);
            for (&j, &v) in cols.iter().zip(vals) {
                let pj = self.norm.position[j as usize];
                if pj == u32::MAX {
                    continue;
                }
                let s = v as f64 * self.inv_sqrt[i] * self.inv_sqrt[j as usize];
                add_scaled_row(&mut acc[..b], s, x, pj as usize);
            }
        });
    }
}

impl BlockOperator for ChunkOperator {
    fn dim(&self) -> usize {
        self.norm.connected.len()
    }

    fn apply(&self, x: MatRef<'_, f64>, mut y: MatMut<'_, f64>) -> Result<()> {
        self.for_each_row(x, |pi, acc| {
            for (k, &v) in acc.iter().enumerate() {
                y[(pi, k)] = v;
            }
        })
    }
}

impl ChunkOperator {
    /// `(S x)` row by row: `put(eigen_row, values)` for every connected row of the chunks.
    fn for_each_row(&self, x: MatRef<'_, f64>, mut put: impl FnMut(usize, &[f64])) -> Result<()> {
        let b = x.ncols();
        for group in self.chunks.chunks(self.max_in_flight) {
            let decoded: Vec<Result<RowBlock>> = group
                .par_iter()
                .map(|p| read_chunk(p).map(|(_, blk)| blk))
                .collect();
            for blk in decoded {
                let blk = blk?;
                let mut rows: Vec<(usize, Vec<f64>)> = (0..blk.rows())
                    .filter(|&r| self.norm.position[blk.row_start as usize + r] != u32::MAX)
                    .map(|r| (r, vec![0.0; b]))
                    .collect();
                self.apply_block(&blk, x, &mut rows);
                for (r, acc) in rows {
                    put(
                        self.norm.position[blk.row_start as usize + r] as usize,
                        &acc,
                    );
                }
            }
        }
        Ok(())
    }
}

/// The rows of `S` one rank holds in memory: CSR over its own connected rows.
struct LocalRows {
    /// Eigen-row (position in `connected`) of each local row.
    rows: Vec<u32>,
    row_ptr: Vec<usize>,
    cols: Vec<u32>,
    vals: Vec<f64>,
}

impl LocalRows {
    /// `(S x)[rows]`, row-major (`rows.len() × b`), each entry summed in storage order as
    /// [`CsrOperator::apply`] does.
    fn apply(&self, x: MatRef<'_, f64>) -> Vec<f64> {
        csr_rows_apply(&self.row_ptr, &self.cols, &self.vals, x)
    }
}

/// `(S x)` of CSR rows, row-major (`rows × b`), each entry summed in storage order.
fn csr_rows_apply(row_ptr: &[usize], cols: &[u32], vals: &[f64], x: MatRef<'_, f64>) -> Vec<f64> {
    let b = x.ncols();
    let rows = row_ptr.len().saturating_sub(1);
    let mut out = vec![0.0; rows * b];
    if b == 0 {
        return out;
    }
    out.par_chunks_mut(b).enumerate().for_each(|(r, acc)| {
        let e = row_ptr[r]..row_ptr[r + 1];
        csr_row(acc, &cols[e.clone()], &vals[e], x);
    });
    out
}

/// [`LocalRows`] in memory-mapped scratch files (`NAME.rowptr`, `.cols`, `.vals`: the CSR
/// arrays in native byte order — a cache of this process, never read by another machine),
/// removed when dropped.
struct MappedRows {
    row_ptr: memmap2::Mmap,
    cols: memmap2::Mmap,
    vals: memmap2::Mmap,
    paths: Vec<PathBuf>,
}

impl MappedRows {
    /// Write the connected rows of `chunks` normalised (as [`normalised_csr`]) into scratch
    /// files `dir/NAME.*`, streaming, and map them.
    fn build(
        chunks: &[PathBuf],
        norm: &Normalisation,
        dir: &Path,
        name: &str,
    ) -> Result<MappedRows> {
        let paths: Vec<PathBuf> = ["rowptr", "cols", "vals"]
            .iter()
            .map(|e| dir.join(format!("{name}.{e}")))
            .collect();
        let create = |p: &Path| -> Result<BufWriter<std::fs::File>> {
            // Read access too: the file is mapped once written.
            let f = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .open(p)
                .at(p)?;
            Ok(BufWriter::new(f))
        };
        let (mut rp, mut cs, mut vs) = (create(&paths[0])?, create(&paths[1])?, create(&paths[2])?);
        let mut nnz = 0usize;
        rp.write_all(bytemuck::bytes_of(&nnz)).at(&paths[0])?;
        each_normalised_row(chunks, norm, |_, cols, vals| {
            cs.write_all(bytemuck::cast_slice(cols)).at(&paths[1])?;
            vs.write_all(bytemuck::cast_slice(vals)).at(&paths[2])?;
            nnz += cols.len();
            rp.write_all(bytemuck::bytes_of(&nnz)).at(&paths[0])
        })?;
        let map = |mut w: BufWriter<std::fs::File>, p: &Path| -> Result<memmap2::Mmap> {
            w.flush().at(p)?;
            let f = w.into_inner().map_err(|e| e.into_error()).at(p)?;
            // SAFETY: the scratch file is this operator's own, written above and never
            // modified while mapped; it is removed only when the operator is dropped.
            unsafe { memmap2::Mmap::map(&f) }.at(p)
        };
        Ok(MappedRows {
            row_ptr: map(rp, &paths[0])?,
            cols: map(cs, &paths[1])?,
            vals: map(vs, &paths[2])?,
            paths,
        })
    }

    fn apply(&self, x: MatRef<'_, f64>) -> Vec<f64> {
        // Maps are page-aligned, so the casts cannot fail; an empty map has no rows to read.
        let cols: &[u32] = if self.cols.is_empty() {
            &[]
        } else {
            bytemuck::cast_slice(&self.cols[..])
        };
        let vals: &[f64] = if self.vals.is_empty() {
            &[]
        } else {
            bytemuck::cast_slice(&self.vals[..])
        };
        csr_rows_apply(bytemuck::cast_slice(&self.row_ptr[..]), cols, vals, x)
    }
}

impl Drop for MappedRows {
    fn drop(&mut self) {
        for p in &self.paths {
            // A scratch file left behind (an I/O error here) is recreated by the next run.
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Where a [`SplitOperator`] keeps its rows of `S`.
#[derive(Debug, Clone, PartialEq)]
pub enum Residence {
    /// Decoded once into memory.
    Memory,
    /// Written once, uncompressed, into scratch files in this directory and memory-mapped.
    Mapped(PathBuf),
    /// Decoded from the chunks on every pass, at most this many at once.
    Streamed(usize),
}

enum LocalPart {
    Memory(LocalRows),
    Mapped(MappedRows),
    Disk(ChunkOperator),
}

/// `S` with its rows split over the ranks of a communicator: chunk `c` belongs to rank
/// [`owner`]`(c, R)`, which multiplies its connected rows; [`Comm::allgatherv_f64`] hands
/// every rank all the row slices. A row's value is one rank's sequential sum, the same as
/// [`ChunkOperator`]'s and [`CsrOperator`]'s, so the product is bit-identical to theirs.
///
/// An I/O error on one rank returns before the gather while the others wait in it: the
/// caller must end the job ([`Comm::abort`]).
pub struct SplitOperator {
    comm: Arc<dyn Comm>,
    dim: usize,
    local: LocalPart,
    /// This rank's eigen-rows, in the order of its slice.
    own: Vec<u32>,
    /// Rows per rank.
    counts: Vec<usize>,
    /// Every rank's eigen-rows, concatenated in rank order (the gathered layout).
    all_rows: Vec<u32>,
    /// The connected rows of each chunk, as eigen-row blocks.
    blocks: RowBlocks,
}

impl SplitOperator {
    /// This rank's share of `S` over `chunks` (full rows, in row order), kept as `residence`
    /// says.
    ///
    /// # Errors
    /// Chunk read errors, naming the file; scratch file errors.
    pub fn new(
        chunks: &[PathBuf],
        norm: &Normalisation,
        residence: Residence,
        comm: Arc<dyn Comm>,
    ) -> Result<SplitOperator> {
        let (rank, size) = (comm.rank(), comm.size());
        let mut per_rank: Vec<Vec<u32>> = vec![vec![]; size];
        for (c, path) in chunks.iter().enumerate() {
            let meta = read_chunk_header(path)?;
            let rows = meta.row_start..meta.row_start + meta.row_count;
            per_rank[owner(c, size)].extend(
                rows.map(|i| norm.position[i as usize])
                    .filter(|&p| p != u32::MAX),
            );
        }
        let covered: usize = per_rank.iter().map(Vec::len).sum();
        assert_eq!(covered, norm.connected.len(), "chunks cover the rows");
        let blocks = RowBlocks::uniform(norm.connected.len(), DEFAULT_BLOCK_ROWS);
        let own_chunks: Vec<PathBuf> = chunks
            .iter()
            .enumerate()
            .filter(|(c, _)| owner(*c, size) == rank)
            .map(|(_, p)| p.clone())
            .collect();
        let local = match residence {
            Residence::Memory => LocalPart::Memory(load_rows(&own_chunks, norm, &per_rank[rank])?),
            Residence::Mapped(dir) => {
                let name = format!("operator-r{rank:03}");
                LocalPart::Mapped(MappedRows::build(&own_chunks, norm, &dir, &name)?)
            }
            Residence::Streamed(in_flight) => {
                LocalPart::Disk(ChunkOperator::new(own_chunks, norm.clone(), in_flight))
            }
        };
        Ok(SplitOperator {
            comm,
            dim: norm.connected.len(),
            local,
            own: per_rank[rank].clone(),
            counts: per_rank.iter().map(Vec::len).collect(),
            all_rows: per_rank.concat(),
            blocks,
        })
    }
}

/// CSR arrays (`row_ptr`, `cols`, `vals`) and the connected rows of each chunk.
type NormalisedCsr = (Vec<usize>, Vec<u32>, Vec<f64>, Vec<usize>);

/// The connected rows of `chunks` normalised (`D^{-1/2} M D^{-1/2}` on the connected
/// points, columns renumbered to eigen-rows) as CSR arrays; `rows_hint` sizes `row_ptr`.
/// [`load_in_memory`] and each rank's [`load_rows`] build their operators from it.
fn normalised_csr(
    chunks: &[PathBuf],
    norm: &Normalisation,
    rows_hint: usize,
) -> Result<NormalisedCsr> {
    let mut row_ptr = Vec::with_capacity(rows_hint + 1);
    row_ptr.push(0usize);
    // Reserved from the chunk headers (an upper bound: isolated columns are dropped), so
    // that the arrays never grow by doubling — up to twice the operator, transiently.
    let mut nnz = 0usize;
    for c in chunks {
        nnz += read_chunk_header(c)?.nnz as usize;
    }
    let (mut cols, mut vals) = (Vec::with_capacity(nnz), Vec::with_capacity(nnz));
    let mut sizes = vec![0; chunks.len()];
    each_normalised_row(chunks, norm, |c, cs, vs| {
        cols.extend_from_slice(cs);
        vals.extend_from_slice(vs);
        row_ptr.push(cols.len());
        sizes[c] += 1;
        Ok(())
    })?;
    Ok((row_ptr, cols, vals, sizes))
}

/// Call `row(chunk, cols, vals)` for every connected row of `chunks` in order, with its
/// entries normalised (`d_i^{-1/2} m_ij d_j^{-1/2}`, isolated columns dropped, columns
/// renumbered to eigen-rows).
fn each_normalised_row(
    chunks: &[PathBuf],
    norm: &Normalisation,
    mut row: impl FnMut(usize, &[u32], &[f64]) -> Result<()>,
) -> Result<()> {
    let inv_sqrt = norm.inv_sqrt();
    let (mut cols, mut vals) = (Vec::new(), Vec::new());
    for (c, path) in chunks.iter().enumerate() {
        let (_, blk) = read_chunk(path)?;
        for r in 0..blk.rows() {
            let i = blk.row_start as usize + r;
            if norm.position[i] == u32::MAX {
                continue;
            }
            cols.clear();
            vals.clear();
            let (cs, vs) = blk.row(r);
            for (&j, &v) in cs.iter().zip(vs) {
                let pj = norm.position[j as usize];
                if pj != u32::MAX {
                    cols.push(pj);
                    vals.push(v as f64 * inv_sqrt[i] * inv_sqrt[j as usize]);
                }
            }
            row(c, &cols, &vals)?;
        }
    }
    Ok(())
}

/// The connected rows of `chunks` as [`LocalRows`] (`rows` are their eigen-rows, in order).
fn load_rows(chunks: &[PathBuf], norm: &Normalisation, rows: &[u32]) -> Result<LocalRows> {
    let (row_ptr, cols, vals, _) = normalised_csr(chunks, norm, rows.len())?;
    assert_eq!(
        row_ptr.len(),
        rows.len() + 1,
        "own rows and own chunks agree"
    );
    Ok(LocalRows {
        rows: rows.to_vec(),
        row_ptr,
        cols,
        vals,
    })
}

impl BlockOperator for SplitOperator {
    fn dim(&self) -> usize {
        self.dim
    }

    fn rows(&self) -> RowSplit {
        RowSplit {
            blocks: self.blocks.clone(),
            comm: self.comm.clone(),
        }
    }

    /// All of `S x` (gathered), then the own blocks. The blocks of the basis are fixed-size
    /// row ranges, not the chunks, so that the solver's sums over rows — and so every output
    /// bit — do not depend on how the kernel was cut into chunks (the block size follows from
    /// the memory budget). The price is one more gather of the `n × b` product per pass. The
    /// gathered rows go straight into the own blocks: no `n × b` staging matrix, and on one
    /// rank no gathered copy either (the solver's true-residual check applies `S` to all `k`
    /// Ritz vectors at once, where each `n × k` copy counts).
    fn apply_own(&self, x: MatRef<'_, f64>, y: &mut [MatMut<'_, f64>]) -> Result<()> {
        let b = x.ncols();
        let size = self.comm.size();
        let split = self.rows();
        let mut slot = vec![usize::MAX; self.blocks.count()];
        for (i, blk) in split.own_blocks().into_iter().enumerate() {
            slot[blk] = i;
        }
        debug_assert_eq!(
            y.len(),
            split.own_blocks().len(),
            "one output per own block"
        );
        let mine = self.own_products(x)?;
        let all = if size == 1 {
            mine
        } else {
            let counts: Vec<usize> = self.counts.iter().map(|c| c * b).collect();
            self.comm.allgatherv_f64(&mine, &counts)
        };
        for (r, &p) in self.all_rows.iter().enumerate() {
            let p = p as usize;
            let blk = p / DEFAULT_BLOCK_ROWS;
            let i = slot[blk];
            if i == usize::MAX {
                continue;
            }
            let row = p - self.blocks.range(blk).start;
            for k in 0..b {
                y[i][(row, k)] = all[r * b + k];
            }
        }
        Ok(())
    }

    fn apply(&self, x: MatRef<'_, f64>, mut y: MatMut<'_, f64>) -> Result<()> {
        let b = x.ncols();
        let mine = self.own_products(x)?;
        let counts: Vec<usize> = self.counts.iter().map(|c| c * b).collect();
        let all = self.comm.allgatherv_f64(&mine, &counts);
        for (r, &p) in self.all_rows.iter().enumerate() {
            for k in 0..b {
                y[(p as usize, k)] = all[r * b + k];
            }
        }
        Ok(())
    }
}

impl SplitOperator {
    /// This rank's rows of `S x` (its chunks' connected rows, in order), row-major `rows × b`.
    fn own_products(&self, x: MatRef<'_, f64>) -> Result<Vec<f64>> {
        match &self.local {
            LocalPart::Memory(rows) => {
                debug_assert_eq!(rows.rows, self.own);
                Ok(rows.apply(x))
            }
            LocalPart::Mapped(rows) => Ok(rows.apply(x)),
            LocalPart::Disk(op) => {
                let mut mine = Vec::with_capacity(self.own.len() * x.ncols());
                op.for_each_row(x, |_, acc| mine.extend_from_slice(acc))?;
                debug_assert_eq!(mine.len(), self.own.len() * x.ncols());
                Ok(mine)
            }
        }
    }
}

/// Bytes [`load_in_memory`] needs for a kernel with `nnz` entries over `n` rows.
pub fn in_memory_bytes(nnz: u64, n: usize) -> u64 {
    nnz * 12 + 8 * (n as u64 + 1)
}

/// `S` as an in-memory CSR operator over the connected rows, with the chunks' connected rows
/// as its row blocks (so it solves exactly as a [`SplitOperator`] over the same chunks).
///
/// # Errors
/// Chunk read errors.
pub fn load_in_memory(chunks: &[PathBuf], norm: &Normalisation) -> Result<CsrOperator> {
    let m = norm.connected.len();
    let (row_ptr, cols, vals, _) = normalised_csr(chunks, norm, m)?;
    // The default fixed-size row blocks, as the split operator's: the same bits.
    CsrOperator::new(m, row_ptr, cols, vals)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::chunk::{write_chunk, ChunkKind};

    /// A random symmetric sparse matrix with some empty rows, split into full-row chunks.
    fn setup(dir: &std::path::Path, n: usize, block: usize, seed: u64) -> Vec<PathBuf> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut dense = vec![0f32; n * n];
        for i in 0..n {
            for j in i + 1..n {
                if i % 7 != 3 && j % 7 != 3 && rng.random::<f64>() < 0.2 {
                    let v = rng.random::<f32>() + 0.01;
                    dense[i * n + j] = v;
                    dense[j * n + i] = v;
                }
            }
        }
        let mut paths = vec![];
        for (b, a) in (0..n).step_by(block).enumerate() {
            let mut rb = RowBlock::new(a as u32, n as u32);
            for i in a..(a + block).min(n) {
                let cols: Vec<u32> = (0..n as u32)
                    .filter(|&j| dense[i * n + j as usize] != 0.0)
                    .collect();
                let vals: Vec<f32> = cols.iter().map(|&j| dense[i * n + j as usize]).collect();
                rb.push_row(&cols, &vals);
            }
            let p = dir.join(format!("chunk-{b:05}.msch"));
            write_chunk(&p, ChunkKind::Full, &rb).unwrap();
            paths.push(p);
        }
        paths
    }

    fn bits(m: faer::MatRef<'_, f64>) -> Vec<u64> {
        (0..m.ncols())
            .flat_map(|j| (0..m.nrows()).map(move |i| m[(i, j)].to_bits()))
            .collect()
    }

    /// R = 1, 2, 3 ranks (threads), in memory, mapped and streamed: the same degrees, the same
    /// products and the same Lanczos eigenpairs as one process, bit for bit.
    #[test]
    fn split_operator_is_bit_identical_to_one_process_for_any_rank_count() {
        use crate::cluster::threads::run_ranks;
        use crate::stages::eigen::{block_lanczos, LanczosParams};
        let dir = tempfile::tempdir().unwrap();
        let n = 90;
        let chunks = setup(dir.path(), n, 11, 9);
        let norm = Normalisation::compute(&chunks, n).unwrap();
        let single = load_in_memory(&chunks, &norm).unwrap();
        let m = single.dim();
        let x = faer::Mat::from_fn(m, 3, |i, k| ((i * 5 + k * 7) % 13) as f64 / 3.0 - 2.0);
        let mut want = faer::Mat::zeros(m, 3);
        single.apply(x.as_ref(), want.as_mut()).unwrap();
        let params = LanczosParams {
            count: 5,
            block_size: 2,
            tolerance: 1e-10,
            ..Default::default()
        };
        let eig = block_lanczos(&single, &params).unwrap();
        assert!(eig.converged && !eig.dense_fallback);
        let scratch = dir.path().join("scratch");
        std::fs::create_dir(&scratch).unwrap();
        let residences = [
            Residence::Memory,
            Residence::Mapped(scratch.clone()),
            Residence::Streamed(2),
        ];
        for ranks in 1..=3 {
            for residence in &residences {
                let out = run_ranks(ranks, |c| {
                    let nm = Normalisation::compute_split(&chunks, n, c.as_ref()).unwrap();
                    let op = SplitOperator::new(&chunks, &nm, residence.clone(), c).unwrap();
                    let mut y = faer::Mat::zeros(m, 3);
                    op.apply(x.as_ref(), y.as_mut()).unwrap();
                    let e = block_lanczos(&op, &params).unwrap();
                    (nm, y, e)
                });
                for (rank, (nm, y, e)) in out.iter().enumerate() {
                    let what = format!("{ranks} ranks, rank {rank}, {residence:?}");
                    assert_eq!(nm, &norm, "{what}: degrees");
                    assert_eq!(bits(y.as_ref()), bits(want.as_ref()), "{what}: S x");
                    assert_eq!(e.values, eig.values, "{what}: eigenvalues");
                    assert_eq!(
                        bits(e.vectors.as_ref()),
                        bits(eig.vectors.as_ref()),
                        "{what}: eigenvectors"
                    );
                    assert_eq!(e.applications, eig.applications, "{what}");
                }
                let left = std::fs::read_dir(&scratch).unwrap().count();
                assert_eq!(
                    left, 0,
                    "{ranks} ranks: scratch files removed with the operator"
                );
            }
        }
    }

    #[test]
    fn streamed_product_equals_in_memory_product_and_dense_reference() {
        let dir = tempfile::tempdir().unwrap();
        let n = 60;
        let chunks = setup(dir.path(), n, 13, 4);
        let norm = Normalisation::compute(&chunks, n).unwrap();
        assert!(
            norm.connected.len() < n,
            "the test matrix has isolated rows"
        );
        let disk = ChunkOperator::new(chunks.clone(), norm.clone(), 2);
        let mem = load_in_memory(&chunks, &norm).unwrap();
        let m = disk.dim();
        let x = faer::Mat::from_fn(m, 3, |i, k| ((i * 7 + k * 3) % 11) as f64 - 5.0);
        let mut y1 = faer::Mat::zeros(m, 3);
        let mut y2 = faer::Mat::zeros(m, 3);
        disk.apply(x.as_ref(), y1.as_mut()).unwrap();
        mem.apply(x.as_ref(), y2.as_mut()).unwrap();
        // Dense reference from the chunk contents.
        let inv = norm.inv_sqrt();
        for (ci, &i) in norm.connected.iter().enumerate() {
            for k in 0..3 {
                let mut want = 0.0;
                for (cj, &j) in norm.connected.iter().enumerate() {
                    let (_, blk) = read_chunk(&chunks[i as usize / 13]).unwrap();
                    let (cols, vals) = blk.row(i as usize - blk.row_start as usize);
                    if let Ok(p) = cols.binary_search(&j) {
                        want += vals[p] as f64 * inv[i as usize] * inv[j as usize] * x[(cj, k)];
                    }
                }
                assert!((y1[(ci, k)] - want).abs() < 1e-12, "row {i}");
                assert!((y2[(ci, k)] - want).abs() < 1e-12, "row {i}");
            }
        }
    }
}
