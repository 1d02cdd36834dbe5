//! Vertex bodies decoded a block of records at a time, for the streaming ingest: the file is
//! mapped, each block is decoded and validated with the same decoders and checks as [`parse`],
//! and its pages are handed back once the caller is done with it. So a pass over the cloud
//! keeps one block of the file resident, whatever its size.
//!
//! Fixed-size binary records are found by arithmetic. Ascii records are one per line: opening
//! walks the lines once to check the layout (every element's line count, the other elements'
//! records, nothing after the last) and notes where the vertices start; each pass then walks
//! the vertex lines block by block. Binary vertex records with lists are walked the same way:
//! a record cannot be found without walking every one before it, so opening walks them all
//! once (checking every list count and the file's end), and each pass walks them again in
//! order, a block at a time, decoding as it goes.

use super::*;
use crate::io::stream::VertexBlock;
use crate::io::FileBytes;

/// Ascii vertex records per piece parsed on one thread.
#[cfg(not(test))]
const PIECE: usize = 8192;
/// Unit tests cut their blocks into several pieces.
#[cfg(test)]
const PIECE: usize = 128;

/// Vertex records per block.
#[cfg(not(test))]
const RECORDS: usize = 1 << 19;
/// Unit tests use small blocks so that their clouds span several.
#[cfg(test)]
const RECORDS: usize = 1000;

/// A PLY file whose vertices stream (ascii, or binary with fixed-size vertex records), its
/// layout checked.
pub(crate) struct VertexStream {
    path: std::path::PathBuf,
    bytes: FileBytes,
    header: Header,
    plan: Plan,
    body: Body,
    count: usize,
}

/// Where the vertex records are.
enum Body {
    /// Record `i` at byte `start + i·stride`.
    Fixed {
        big_endian: bool,
        start: usize,
        stride: usize,
    },
    /// Record `i` on line `first_line + i`, the first at byte `start`.
    Ascii { start: usize, first_line: usize },
    /// Binary records with lists, one after the other from byte `start`.
    Walked { big_endian: bool, start: usize },
}

impl VertexStream {
    /// The stream of `path`, a PLY of any encoding. The whole layout is checked first, as
    /// [`parse`] does: the body must hold exactly the declared elements.
    ///
    /// # Errors
    /// As [`parse`] for the header and the layout.
    pub(crate) fn open(path: &Path) -> Result<VertexStream> {
        let bytes = crate::io::load(path)?;
        let header = parse_header(path, &bytes)?;
        let vertex = &header.elements[header.vertex];
        let plan = Plan::new(path, vertex)?;
        let body = match header.encoding {
            Encoding::Ascii => ascii_layout(path, &bytes, &header)?,
            Encoding::Le if vertex.fixed_size().is_none() => {
                walked_layout::<false>(path, &bytes, &header)?
            }
            Encoding::Be if vertex.fixed_size().is_none() => {
                walked_layout::<true>(path, &bytes, &header)?
            }
            Encoding::Le | Encoding::Be => {
                let stride = vertex.fixed_size().expect("matched above");
                let big_endian = header.encoding == Encoding::Be;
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
                Body::Fixed {
                    big_endian,
                    start,
                    stride,
                }
            }
        };
        let count = vertex.count as usize;
        validate::non_empty(path, count, "header", "element vertex 0")?;
        Ok(VertexStream {
            path: path.to_path_buf(),
            bytes,
            header,
            plan,
            body,
            count,
        })
    }

    /// Whether the records are fixed-size binary (a pass is a copy; ascii parses every value,
    /// and records with lists are walked one by one).
    pub(crate) fn is_binary(&self) -> bool {
        matches!(self.body, Body::Fixed { .. })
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
        // Ascii and walked records: the byte the next block's first record starts at.
        let mut line_pos = match self.body {
            Body::Ascii { start, .. } | Body::Walked { start, .. } => start,
            Body::Fixed { .. } => 0,
        };
        for first in (0..self.count).step_by(RECORDS) {
            let end = (first + RECORDS).min(self.count);
            let (mut cols, loc, lo, hi) = match self.body {
                Body::Fixed {
                    big_endian,
                    start,
                    stride,
                } => {
                    let (lo, hi) = (start + first * stride, start + end * stride);
                    let body = &self.bytes[lo..hi];
                    let cols = if big_endian {
                        decode_fixed::<true>(body, stride, vertex, &self.plan)
                    } else {
                        decode_fixed::<false>(body, stride, vertex, &self.plan)
                    };
                    (cols, VertexLoc::Byte { start, stride }, lo, hi)
                }
                Body::Ascii { first_line, .. } => {
                    let lo = line_pos;
                    // Pieces of the block's lines, found by their newlines, parsed in
                    // parallel; the first error in file order is the first piece's that has one.
                    let mut pieces = Vec::new();
                    for r in (first..end).step_by(PIECE) {
                        let k = PIECE.min(end - r);
                        pieces.push((line_pos, r, k));
                        for _ in 0..k {
                            line_pos = line_at(&self.bytes, line_pos)
                                .expect("opening counted every vertex line")
                                .1;
                        }
                    }
                    let parsed: Vec<Result<Columns>> = pieces
                        .par_iter()
                        .map(|&(pos, r, k)| self.parse_lines(pos, r, k, first_line))
                        .collect();
                    let mut cols = Columns::with_capacity(&self.plan, end - first);
                    for piece in parsed {
                        cols.append(piece?);
                    }
                    let hi = line_pos.min(self.bytes.len());
                    (cols, VertexLoc::Line { first: first_line }, lo, hi)
                }
                Body::Walked { big_endian, .. } => {
                    let lo = line_pos;
                    let cols = if big_endian {
                        self.walk_records::<true>(&mut line_pos, end - first)
                    } else {
                        self.walk_records::<false>(&mut line_pos, end - first)
                    };
                    (cols, VertexLoc::Index, lo, line_pos)
                }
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

impl VertexStream {
    /// The `k` binary vertex records with lists from byte `pos`, which moves past them.
    /// Opening walked them all, so every record is whole.
    fn walk_records<const BE: bool>(&self, pos: &mut usize, k: usize) -> Columns {
        let vertex = &self.header.elements[self.header.vertex];
        let mut row = vec![0.0; vertex.props.len()];
        let mut cols = Columns::with_capacity(&self.plan, k);
        for _ in 0..k {
            *pos = walk_record::<BE>(&self.bytes, *pos, vertex, Some(&mut row), None)
                .unwrap_or_else(|_| unreachable!("opening walked every vertex record"));
            cols.push_row(&self.plan, &row);
        }
        cols
    }

    /// The `k` ascii vertex records from record `r`, whose line starts at byte `pos`.
    fn parse_lines(
        &self,
        mut pos: usize,
        r: usize,
        k: usize,
        first_line: usize,
    ) -> Result<Columns> {
        let vertex = &self.header.elements[self.header.vertex];
        let mut row = vec![0.0; vertex.props.len()];
        let mut cols = Columns::with_capacity(&self.plan, k);
        for r in r..r + k {
            let (text, next) =
                line_at(&self.bytes, pos).expect("opening counted every vertex line");
            parse_ascii_record(
                &self.path,
                first_line + r,
                text,
                vertex,
                r as u64,
                &mut row,
                None,
            )?;
            cols.push_row(&self.plan, &row);
            pos = next;
        }
        Ok(cols)
    }
}

/// Walk a binary body with list properties in its vertex records once, as [`parse`] does but
/// keeping nothing: every record of every element must be whole, no list count negative, and
/// nothing may follow the last. Returns where the vertex records start. The pages walked are
/// handed back as it goes.
fn walked_layout<const BE: bool>(path: &Path, bytes: &FileBytes, h: &Header) -> Result<Body> {
    let mut pos = h.body_start;
    let mut start = pos;
    let mut release = Release::new(bytes);
    for (i, el) in h.elements.iter().enumerate() {
        if i == h.vertex {
            start = pos;
        }
        pos = skip_binary_with::<BE>(path, bytes, pos, el, |at| release.to(at))?;
    }
    trailing_bytes(path, bytes, h, pos)?;
    release.rest();
    Ok(Body::Walked {
        big_endian: BE,
        start,
    })
}

/// Hands the pages of a mapped file back as a walk over it moves on, 16 MiB at a time.
struct Release<'a> {
    bytes: &'a FileBytes,
    released: usize,
}

impl<'a> Release<'a> {
    const STEP: usize = 16 << 20;

    fn new(bytes: &'a FileBytes) -> Release<'a> {
        Release { bytes, released: 0 }
    }

    /// The walk has passed byte `pos`.
    fn to(&mut self, pos: usize) {
        let pos = pos.min(self.bytes.len());
        if pos >= self.released + Self::STEP {
            self.bytes.release(self.released, pos - self.released);
            self.released = pos;
        }
    }

    /// The walk is over: the rest of the file goes too.
    fn rest(self) {
        self.bytes
            .release(self.released, self.bytes.len() - self.released);
    }
}

/// Walk an ascii body's lines once, as [`decode_ascii`] does but keeping nothing: each
/// element must have its declared lines, the records of the elements other than the vertices
/// must parse, and only blank lines may follow the last. Returns where the vertex lines start.
/// The pages walked are handed back as it goes.
fn ascii_layout(path: &Path, bytes: &FileBytes, h: &Header) -> Result<Body> {
    let (mut pos, mut line) = (h.body_start, h.lines);
    let mut release = Release::new(bytes);
    let mut body = None;
    for (i, el) in h.elements.iter().enumerate() {
        if i == h.vertex {
            body = Some(Body::Ascii {
                start: pos,
                first_line: line + 1,
            });
        }
        let mut row = vec![0.0; el.props.len()];
        for r in 0..el.count {
            let Some((text, next)) = line_at(bytes, pos) else {
                return Err(ended_early(path, line, el, r));
            };
            line += 1;
            if i != h.vertex {
                parse_ascii_record(path, line, text, el, r, &mut row, None)?;
            }
            pos = next;
            release.to(pos);
        }
    }
    while let Some((text, next)) = line_at(bytes, pos) {
        line += 1;
        if !text.iter().all(|b| b.is_ascii_whitespace()) {
            return Err(extra_data(path, line));
        }
        pos = next;
        release.to(pos);
    }
    release.rest();
    Ok(body.expect("the header has a vertex element"))
}
