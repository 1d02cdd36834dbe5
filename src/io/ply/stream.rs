//! Fixed-size binary vertex bodies decoded a block of records at a time, for the streaming
//! ingest: the file is mapped, each block is decoded and validated with the same decoders and
//! checks as [`parse`], and its pages are handed back once the caller is done with it. So a
//! pass over the cloud keeps one block of the file resident, whatever its size.
//!
//! Other encodings (ascii, vertex records with lists) are read whole by [`parse`]: their
//! records cannot be found without walking every one before them.

use super::*;
use crate::io::stream::VertexBlock;
use crate::io::FileBytes;

/// Vertex records per block.
#[cfg(not(test))]
const RECORDS: usize = 1 << 19;
/// Unit tests use small blocks so that their clouds span several.
#[cfg(test)]
const RECORDS: usize = 1000;

/// A binary PLY file with fixed-size vertex records, its layout checked.
pub(crate) struct VertexStream {
    path: std::path::PathBuf,
    bytes: FileBytes,
    header: Header,
    plan: Plan,
    big_endian: bool,
    /// Byte offset of the first vertex record.
    start: usize,
    stride: usize,
    count: usize,
}

impl VertexStream {
    /// The stream of `path` when it is a binary PLY with fixed-size vertex records, `None`
    /// when it is another PLY (read it with [`read`]). The whole layout is checked first, as
    /// [`parse`] does: the body must hold exactly the declared elements.
    ///
    /// # Errors
    /// As [`parse`] for the header and the layout.
    pub(crate) fn open(path: &Path) -> Result<Option<VertexStream>> {
        let bytes = crate::io::load(path)?;
        let header = parse_header(path, &bytes)?;
        let big_endian = match header.encoding {
            Encoding::Ascii => return Ok(None),
            Encoding::Le => false,
            Encoding::Be => true,
        };
        let vertex = &header.elements[header.vertex];
        let Some(stride) = vertex.fixed_size() else {
            return Ok(None);
        };
        let plan = Plan::new(path, vertex)?;
        let mut pos = header.body_start;
        let mut start = pos;
        for (i, el) in header.elements.iter().enumerate() {
            if i == header.vertex {
                start = pos;
                pos += fixed_span(path, &bytes, pos, el, stride)?;
            } else if big_endian {
                pos = skip_binary::<true>(path, &bytes, pos, el)?;
            } else {
                pos = skip_binary::<false>(path, &bytes, pos, el)?;
            }
        }
        trailing_bytes(path, &bytes, &header, pos)?;
        let count = vertex.count as usize;
        validate::non_empty(path, count, "header", "element vertex 0")?;
        Ok(Some(VertexStream {
            path: path.to_path_buf(),
            bytes,
            header,
            plan,
            big_endian,
            start,
            stride,
            count,
        }))
    }

    /// Vertices in the file.
    pub(crate) fn len(&self) -> usize {
        self.count
    }

    /// Whether the vertices have normals.
    pub(crate) fn has_normals(&self) -> bool {
        self.plan.normals.is_some()
    }

    /// `PLY binary_little_endian` or `PLY binary_big_endian`, as [`parse`] reports it.
    pub(crate) fn format(&self) -> String {
        format!("PLY {}", self.header.encoding.name())
    }

    /// Every vertex property's name, in file order.
    pub(crate) fn properties(&self) -> Vec<String> {
        let vertex = &self.header.elements[self.header.vertex];
        vertex.props.iter().map(|p| p.name.clone()).collect()
    }

    /// The header text, `ply` through `end_header`.
    pub(crate) fn header_text(&self) -> String {
        self.header.text.clone()
    }

    /// The names of the extra scalar properties, the order of [`VertexBlock::extras`].
    pub(crate) fn extra_names(&self) -> Vec<String> {
        let vertex = &self.header.elements[self.header.vertex];
        self.plan
            .extras
            .iter()
            .map(|&k| vertex.props[k].name.clone())
            .collect()
    }

    /// Call `f(first, block)` on consecutive blocks of vertices, in file order, each decoded
    /// and validated (finite coordinates within range, finite non-zero normals normalised:
    /// [`validate::check_points`], its errors naming the vertex and its byte); the block's
    /// pages of the map are handed back after `f` returns.
    ///
    /// # Errors
    /// The first invalid vertex of the first block that has one; `f`'s errors.
    pub(crate) fn for_each_block(
        &self,
        mut f: impl FnMut(usize, VertexBlock) -> Result<()>,
    ) -> Result<()> {
        let vertex = &self.header.elements[self.header.vertex];
        let loc = VertexLoc::Byte {
            start: self.start,
            stride: self.stride,
        };
        for first in (0..self.count).step_by(RECORDS) {
            let end = (first + RECORDS).min(self.count);
            let lo = self.start + first * self.stride;
            let hi = self.start + end * self.stride;
            let body = &self.bytes[lo..hi];
            let mut cols = if self.big_endian {
                decode_fixed::<true>(body, self.stride, vertex, &self.plan)
            } else {
                decode_fixed::<false>(body, self.stride, vertex, &self.plan)
            };
            validate::check_points(
                &self.path,
                &cols.positions,
                cols.normals.as_deref_mut(),
                |i| loc.name(first + i),
            )?;
            f(
                first,
                VertexBlock {
                    positions: cols.positions,
                    normals: cols.normals,
                    extras: cols.extras,
                    views: None,
                },
            )?;
            self.bytes.release(lo, hi - lo);
        }
        Ok(())
    }
}
