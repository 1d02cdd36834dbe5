//! Placeholder in-memory assembly, replaced by the out-of-core merge.
use std::path::{Path, PathBuf};

use crate::data::chunk::{read_chunk, write_chunk, ChunkKind, ChunkMeta, RowBlock};
use crate::error::Result;

/// Full-row chunks from upper-triangle chunks.
pub fn assemble_full(
    upper_chunks: &[PathBuf],
    n: u32,
    out_dir: &Path,
    name_of: impl Fn(usize) -> String,
    _memory_limit_bytes: u64,
) -> Result<Vec<ChunkMeta>> {
    let mut rows: Vec<Vec<(u32, f32)>> = vec![vec![]; n as usize];
    let mut ranges = vec![];
    for p in upper_chunks {
        let (_, b) = read_chunk(p)?;
        ranges.push((b.row_start, b.row_end()));
        for r in 0..b.rows() {
            let i = b.row_start + r as u32;
            let (c, v) = b.row(r);
            for (&j, &x) in c.iter().zip(v) {
                rows[i as usize].push((j, x));
                rows[j as usize].push((i, x));
            }
        }
    }
    let mut metas = vec![];
    for (k, (a, e)) in ranges.into_iter().enumerate() {
        let mut rb = RowBlock::new(a, n);
        for i in a..e {
            let mut r = rows[i as usize].clone();
            r.sort_by_key(|x| x.0);
            let c: Vec<u32> = r.iter().map(|x| x.0).collect();
            let v: Vec<f32> = r.iter().map(|x| x.1).collect();
            rb.push_row(&c, &v);
        }
        metas.push(write_chunk(&out_dir.join(name_of(k)), ChunkKind::Full, &rb)?);
    }
    Ok(metas)
}
