//! MatrixMarket coordinate files ([`write_matrix_market`]): the kernel for scipy.io.mmread,
//! MATLAB and every sparse-matrix tool, written streaming from the chunk files.

use std::io::Write;
use std::path::Path;

use crate::data::chunk::ChunkKind;
use crate::data::matrix::ChunkedMatrix;
use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;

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
