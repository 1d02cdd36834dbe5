//! Plain-text clouds (`.xyz`, `.txt`, `.csv`, `.pts`): one point per line.
//!
//! Rules, chosen so that no file is read in a way its writer did not mean:
//!
//! - values are separated by whitespace and/or commas; `#` starts a comment that runs to the
//!   end of the line; blank and comment-only lines are skipped;
//! - the first data line may be a single integer: the point count (the Leica PTS
//!   convention, common in other text files too). It must then match the number of points;
//! - every data line must have the same number of columns, and that number must be **3**
//!   (`x y z`) or **6** (`x y z nx ny nz`). There is no agreed meaning for other counts
//!   (`x y z r g b`, `x y z i`, `x y z r g b nx ny nz` all exist), so they are rejected
//!   rather than guessed — convert such files to PLY, which names its columns;
//! - the one exception is `.pts`, whose column meaning is fixed by convention: **4** columns
//!   are `x y z intensity` and **7** are `x y z intensity r g b`; the intensity becomes the
//!   scalar `intensity`, colours are ignored.
//!
//! Errors name the line (1-based, counting every line of the file).

use std::path::Path;

use super::stream::VertexBlock;
use super::{validate, Loaded};
use crate::error::{Error, Result};

/// What the columns of a file mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    Xyz,
    XyzNormals,
    /// `.pts`: `x y z intensity`, possibly followed by `r g b`.
    PtsIntensity,
}

/// Read a text cloud whole: every block of [`TextStream`], collected.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    TextStream::open(path)?.collect()
}

fn line_err(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::input(path, format!("line {line}"), reason)
}

/// The data part of a line: comment stripped.
fn data_part(line: &[u8]) -> &[u8] {
    match line.iter().position(|&b| b == b'#') {
        Some(k) => &line[..k],
        None => line,
    }
}

fn fields(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|&b| b.is_ascii_whitespace() || b == b',')
        .filter(|t| !t.is_empty())
}

/// Lines with their 1-based numbers, the first numbered `first`.
fn numbered_lines(bytes: &[u8], first: usize) -> impl Iterator<Item = (usize, &[u8])> {
    bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .map(move |(i, l)| (i + first, l))
}

fn newlines(bytes: &[u8]) -> usize {
    bytes.iter().filter(|&&b| b == b'\n').count()
}

fn layout_for(path: &Path, line: usize, columns: usize, pts: bool) -> Result<Layout> {
    match (columns, pts) {
        (3, _) => Ok(Layout::Xyz),
        (6, _) => Ok(Layout::XyzNormals),
        (4 | 7, true) => Ok(Layout::PtsIntensity),
        _ => Err(columns_error(path, line, columns, pts)),
    }
}

fn columns_error(path: &Path, line: usize, columns: usize, pts: bool) -> Error {
    let allowed = if pts {
        "3 (x y z), 4 (x y z intensity), 6 (x y z nx ny nz) or 7 (x y z intensity r g b)"
    } else {
        "3 (x y z) or 6 (x y z nx ny nz)"
    };
    line_err(
        path,
        line,
        format!(
            "{columns} columns; expected {allowed} (convert other layouts to PLY, which names \
             its columns)"
        ),
    )
}

/// The number of fields of line `line`'s data part, the first seven parsed into `values`.
fn parse_line(path: &Path, line: usize, data: &[u8], values: &mut [f64; 7]) -> Result<usize> {
    let mut n = 0;
    for t in fields(data) {
        if n < values.len() {
            values[n] = std::str::from_utf8(t)
                .ok()
                .and_then(|s| s.parse::<f64>().ok())
                .ok_or_else(|| {
                    line_err(
                        path,
                        line,
                        format!(
                            "column {}: `{}` is not a number",
                            n + 1,
                            String::from_utf8_lossy(&t[..t.len().min(24)])
                        ),
                    )
                })?;
        }
        n += 1;
    }
    Ok(n)
}

/// Bytes of the file per block of [`TextStream::for_each_block`]: at most about 700 000
/// points (the shortest line, `0 0 0`, is 6 bytes), 17 MB decoded.
#[cfg(not(test))]
const BLOCK_BYTES: usize = 4 << 20;
/// Unit tests use small blocks so that their clouds span several.
#[cfg(test)]
const BLOCK_BYTES: usize = 64;

/// Bytes per piece of a block parsed on its own thread.
#[cfg(not(test))]
const PIECE_BYTES: usize = 64 << 10;
#[cfg(test)]
const PIECE_BYTES: usize = 16;

/// The data lines' shape, fixed by the first of them.
#[derive(Clone, Copy, Debug)]
struct Shape {
    /// The first data line's number.
    first: usize,
    columns: usize,
    layout: Layout,
}

/// A text cloud read a block of lines at a time (stage `ingest`), or whole ([`read`]: the
/// same code, its blocks collected). Opening reads the lines up to the first data line, which
/// fix the layout (and may declare the count); after it every line is checked on its own,
/// so a block is cut into pieces parsed in parallel. A bad line is the first in file order:
/// the pieces' errors are taken in order. Points are validated ([`validate::check_points`])
/// a block at a time, so a non-finite value in one block is named before a malformed line in
/// a later one.
pub(crate) struct TextStream {
    path: std::path::PathBuf,
    bytes: super::FileBytes,
    /// `None`: the file has no data line, apart from a count line.
    shape: Option<Shape>,
    /// The count line: its number and the count it declares.
    declared: Option<(usize, u64)>,
    /// Lines of the file: an upper bound on the points.
    lines: usize,
    /// [`BLOCK_BYTES`] and [`PIECE_BYTES`] (tests vary them).
    block_bytes: usize,
    piece_bytes: usize,
}

impl TextStream {
    /// Map `path` and read its first data lines.
    ///
    /// # Errors
    /// [`Error::Io`]; a malformed line before or at the first data line (naming it).
    pub(crate) fn open(path: &Path) -> Result<TextStream> {
        let bytes = super::load(path)?;
        let pts = path
            .extension()
            .is_some_and(|e| e.to_string_lossy().eq_ignore_ascii_case("pts"));
        TextStream::new(path, bytes, pts)
    }

    fn new(path: &Path, bytes: super::FileBytes, pts: bool) -> Result<TextStream> {
        let mut declared = None;
        let mut shape = None;
        let mut values = [0.0f64; 7];
        let mut lines = 0;
        for (line, raw) in numbered_lines(&bytes, 1) {
            let data = data_part(raw);
            let count = parse_line(path, line, data, &mut values)?;
            if count == 0 {
                continue;
            }
            if count == 1 && declared.is_none() {
                let t = fields(data).next().unwrap_or_default();
                match std::str::from_utf8(t)
                    .ok()
                    .and_then(|s| s.parse::<u64>().ok())
                {
                    Some(c) => {
                        declared = Some((line, c));
                        continue;
                    }
                    None => return Err(columns_error(path, line, 1, pts)),
                }
            }
            shape = Some(Shape {
                first: line,
                columns: count,
                layout: layout_for(path, line, count, pts)?,
            });
            break;
        }
        // Counted a chunk at a time, each chunk's pages handed back: a pass over a file of
        // gigabytes keeps little of it resident.
        for lo in (0..bytes.len()).step_by(64 << 20) {
            let hi = (lo + (64 << 20)).min(bytes.len());
            lines += newlines(&bytes[lo..hi]);
            bytes.release(lo, hi - lo);
        }
        Ok(TextStream {
            path: path.to_path_buf(),
            lines: lines + usize::from(!bytes.ends_with(b"\n")),
            bytes,
            shape,
            declared,
            block_bytes: BLOCK_BYTES,
            piece_bytes: PIECE_BYTES,
        })
    }

    /// An upper bound on the points (the file's lines), for progress.
    pub(crate) fn len_hint(&self) -> usize {
        self.lines
    }

    fn layout(&self) -> Layout {
        self.shape.map_or(Layout::Xyz, |s| s.layout)
    }

    /// Whether the points have normals (columns 4–6).
    pub(crate) fn has_normals(&self) -> bool {
        self.layout() == Layout::XyzNormals
    }

    /// `text (xyz)` and the like.
    pub(crate) fn format(&self) -> String {
        let ext = self
            .path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        format!("text ({ext})")
    }

    /// The column names.
    pub(crate) fn properties(&self) -> Vec<String> {
        let mut out: Vec<String> = ["x", "y", "z"].map(String::from).to_vec();
        match self.layout() {
            Layout::Xyz => {}
            Layout::XyzNormals => out.extend(["nx", "ny", "nz"].map(String::from)),
            Layout::PtsIntensity => {
                out.push("intensity".into());
                if self.shape.is_some_and(|s| s.columns == 7) {
                    out.extend(["red", "green", "blue"].map(String::from));
                }
            }
        }
        out
    }

    /// The extra scalars ([`VertexBlock::extras`]): `.pts` intensity.
    pub(crate) fn extra_names(&self) -> Vec<String> {
        match self.layout() {
            Layout::PtsIntensity => vec!["intensity".into()],
            _ => vec![],
        }
    }

    /// Call `f(first, block)` on consecutive blocks of points in file order, each parsed and
    /// validated; a block's pages of the map are handed back after `f` returns. After the
    /// last block: the count line checked against the points, and at least one point.
    ///
    /// # Errors
    /// The first malformed line of the first block that has one, else its first invalid
    /// point; `f`'s errors; a count line that does not match; a file without points.
    pub(crate) fn for_each_block(
        &self,
        mut f: impl FnMut(usize, VertexBlock) -> Result<()>,
    ) -> Result<()> {
        let bytes = &self.bytes[..];
        let mut points = 0;
        let mut lo = 0;
        let mut line = 1;
        while lo < bytes.len() {
            let hi = line_end(bytes, lo.saturating_add(self.block_bytes));
            let (mut block, next) = self.parse_block(lo, hi, line)?;
            validate::check_points(
                &self.path,
                &block.positions,
                block.normals.as_deref_mut(),
                |i| format!("line {}", self.line_of_point(lo, hi, line, i)),
            )?;
            let len = block.positions.len();
            if len > 0 {
                f(points, block)?;
            }
            points += len;
            line = next;
            self.bytes.release(lo, hi - lo);
            lo = hi;
        }
        if let Some((line, c)) = self.declared {
            if c != points as u64 {
                return Err(line_err(
                    &self.path,
                    line,
                    format!("the first line declares {c} points but the file holds {points}"),
                ));
            }
        }
        validate::non_empty(
            &self.path,
            points,
            &format!("line {}", self.lines.max(1)),
            "no data lines, only blank lines or comments",
        )
    }

    /// The points of lines `lo..hi` (bytes; `hi` just after a newline or the end), the first
    /// numbered `line`, parsed in pieces in parallel; and the number of the line after them.
    fn parse_block(&self, lo: usize, hi: usize, line: usize) -> Result<(VertexBlock, usize)> {
        use rayon::prelude::*;
        let bytes = &self.bytes[..];
        let mut pieces = Vec::new();
        let (mut a, mut l) = (lo, line);
        while a < hi {
            let b = line_end(bytes, a.saturating_add(self.piece_bytes)).min(hi);
            pieces.push((a, b, l));
            l += newlines(&bytes[a..b]);
            a = b;
        }
        let parsed: Vec<Result<VertexBlock>> = pieces
            .par_iter()
            .map(|&(a, b, l)| self.parse_piece(&bytes[a..b], l))
            .collect();
        let mut out = self.empty_block();
        for p in parsed {
            let p = p?;
            out.positions.extend(p.positions);
            if let (Some(all), Some(n)) = (out.normals.as_mut(), p.normals) {
                all.extend(n);
            }
            for (all, e) in out.extras.iter_mut().zip(p.extras) {
                all.extend(e);
            }
        }
        Ok((out, l))
    }

    fn empty_block(&self) -> VertexBlock {
        VertexBlock {
            positions: Vec::new(),
            normals: self.has_normals().then(Vec::new),
            extras: self.extra_names().iter().map(|_| Vec::new()).collect(),
            views: None,
        }
    }

    /// The points of `piece` (whole lines, the first numbered `first`).
    fn parse_piece(&self, piece: &[u8], first: usize) -> Result<VertexBlock> {
        let mut out = self.empty_block();
        let Some(shape) = self.shape else {
            return Ok(out);
        };
        let mut values = [0.0f64; 7];
        for (line, raw) in numbered_lines(piece, first) {
            // The lines before the first data line were read by `new`.
            if line < shape.first {
                continue;
            }
            let count = parse_line(&self.path, line, data_part(raw), &mut values)?;
            if count == 0 {
                continue;
            }
            if count != shape.columns {
                return Err(line_err(
                    &self.path,
                    line,
                    format!(
                        "{count} columns, but line {} (the first data line) has {}; every line \
                         must have the same columns",
                        shape.first, shape.columns
                    ),
                ));
            }
            out.positions.push([values[0], values[1], values[2]]);
            match shape.layout {
                Layout::Xyz => {}
                Layout::XyzNormals => {
                    if let Some(n) = out.normals.as_mut() {
                        n.push([values[3], values[4], values[5]]);
                    }
                }
                Layout::PtsIntensity => out.extras[0].push(values[3] as f32),
            }
        }
        Ok(out)
    }

    /// The number of the line of point `i` of the block `lo..hi` whose first line is `line`:
    /// only used to name a bad point, so a rescan is fine.
    fn line_of_point(&self, lo: usize, hi: usize, line: usize, i: usize) -> usize {
        let first = self.shape.map_or(usize::MAX, |s| s.first);
        numbered_lines(&self.bytes[lo..hi], line)
            .filter(|&(n, l)| n >= first && fields(data_part(l)).next().is_some())
            .nth(i)
            .map_or(0, |(n, _)| n)
    }

    /// Every block, collected: the whole-file read.
    ///
    /// # Errors
    /// As [`TextStream::for_each_block`].
    pub(crate) fn collect(&self) -> Result<Loaded> {
        let mut all = self.empty_block();
        self.for_each_block(|_, b| {
            all.positions.extend(b.positions);
            if let (Some(n), Some(bn)) = (all.normals.as_mut(), b.normals) {
                n.extend(bn);
            }
            for (a, e) in all.extras.iter_mut().zip(b.extras) {
                a.extend(e);
            }
            Ok(())
        })?;
        Ok(Loaded {
            positions: all.positions,
            normals: all.normals,
            scalars: self.extra_names().into_iter().zip(all.extras).collect(),
            format: self.format(),
            properties: self.properties(),
            ..Default::default()
        })
    }
}

/// The end of the line holding byte `at` (just after its newline), or the end of `bytes`.
fn line_end(bytes: &[u8], at: usize) -> usize {
    if at >= bytes.len() {
        return bytes.len();
    }
    bytes[at..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len(), |k| at + k + 1)
}

/// Parse a text cloud from `bytes`; `pts` enables the `.pts` column conventions.
#[cfg(test)]
pub(crate) fn parse(path: &Path, bytes: &[u8], pts: bool) -> Result<Loaded> {
    TextStream::new(path, super::FileBytes::Owned(bytes.to_vec()), pts)?.collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn p(name: &str) -> PathBuf {
        PathBuf::from(name)
    }

    fn ok(text: &str) -> Loaded {
        parse(&p("t.xyz"), text.as_bytes(), false).unwrap()
    }

    fn err(name: &str, text: &str) -> String {
        let pts = name.ends_with(".pts");
        parse(&p(name), text.as_bytes(), pts)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn reads_xyz_with_comments_blank_lines_and_commas() {
        let l = ok("# header comment\n\n1 2 3\n4,5,6 # trailing\r\n  7 ,\t8, 9\n\n");
        assert_eq!(
            l.positions,
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
        );
        assert!(l.normals.is_none());
        assert_eq!(l.properties, ["x", "y", "z"]);
    }

    #[test]
    fn reads_normals_and_normalises_them() {
        let l = ok("0 0 0 0 0 2\n1 1 1 3 0 4\n");
        assert_eq!(l.normals.unwrap(), vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]);
        assert_eq!(l.properties.len(), 6);
    }

    #[test]
    fn count_line_is_checked() {
        let l = ok("2\n1 2 3\n4 5 6\n");
        assert_eq!(l.positions.len(), 2);
        assert_eq!(
            err("c.xyz", "3\n1 2 3\n4 5 6\n"),
            "c.xyz: line 1: the first line declares 3 points but the file holds 2"
        );
    }

    #[test]
    fn pts_intensity_columns() {
        let l = parse(&p("a.pts"), b"2\n1 2 3 -5 10 20 30\n4 5 6 7 1 2 3\n", true).unwrap();
        assert_eq!(l.positions, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(l.scalars, vec![("intensity".to_string(), vec![-5.0, 7.0])]);
        assert!(l.normals.is_none());
        let l = parse(&p("a.pts"), b"1 2 3 9\n", true).unwrap();
        assert_eq!(l.scalars[0].1, vec![9.0]);
    }

    #[test]
    fn rejects_ambiguous_column_counts() {
        let e = err("a.xyz", "1 2 3 4\n");
        assert!(e.starts_with("a.xyz: line 1: 4 columns; expected 3"), "{e}");
        let e = err("a.xyz", "# c\n1 2 3 4 5 6 7\n");
        assert!(e.starts_with("a.xyz: line 2: 7 columns"), "{e}");
        let e = err("a.pts", "1 2 3 4 5\n");
        assert!(e.starts_with("a.pts: line 1: 5 columns"), "{e}");
        let e = err("a.xyz", "1 2\n");
        assert!(e.starts_with("a.xyz: line 1: 2 columns"), "{e}");
        let e = err("a.xyz", "1.5\n1 2 3\n");
        assert!(e.starts_with("a.xyz: line 1: 1 columns"), "{e}");
    }

    #[test]
    fn rejects_inconsistent_columns_naming_the_line() {
        let e = err("a.xyz", "1 2 3\n\n4 5 6 0 0 1\n");
        assert_eq!(
            e,
            "a.xyz: line 3: 6 columns, but line 1 (the first data line) has 3; every line must \
             have the same columns"
        );
        let e = err("a.xyz", "1 2 3\n4 5\n");
        assert!(e.starts_with("a.xyz: line 2: 2 columns"), "{e}");
        let e = err("a.xyz", "1 2 3\n2\n");
        assert!(e.starts_with("a.xyz: line 2: 1 columns, but line 1"), "{e}");
    }

    #[test]
    fn rejects_non_numbers_naming_line_and_column() {
        assert_eq!(
            err("a.xyz", "1 2 3\n1 x 3\n"),
            "a.xyz: line 2: column 2: `x` is not a number"
        );
        assert_eq!(
            err("a.xyz", "1 2 3 4 5 6 7 8 9 z\n"),
            "a.xyz: line 1: 10 columns; expected 3 (x y z) or 6 (x y z nx ny nz) (convert \
             other layouts to PLY, which names its columns)"
        );
    }

    #[test]
    fn rejects_nan_and_zero_normals_naming_the_line() {
        assert_eq!(
            err("a.xyz", "# c\n1 2 3\n\n4 nan 6\n"),
            "a.xyz: line 4: coordinate y is NaN"
        );
        assert_eq!(
            err("a.xyz", "2\n1 2 3\n4 5 inf\n"),
            "a.xyz: line 3: coordinate z is +inf"
        );
        assert_eq!(
            err("a.xyz", "1 2 3 0 0 1\n1 2 3 0 0 0\n"),
            "a.xyz: line 2: zero-length normal"
        );
    }

    #[test]
    fn rejects_empty_files() {
        assert_eq!(
            err("a.xyz", "# only\n\n"),
            "a.xyz: line 2: the cloud has no points (no data lines, only blank lines or comments)"
        );
        assert!(err("a.xyz", "").contains("no points"));
        assert!(err("a.xyz", "0\n").contains("no points"));
    }

    #[test]
    fn never_panics_on_arbitrary_bytes() {
        use proptest::prelude::*;
        proptest!(|(bytes in proptest::collection::vec(
            prop_oneof![Just(b' '), Just(b'\n'), Just(b','), Just(b'#'), Just(b'1'), Just(b'.'),
                        Just(b'-'), Just(b'e'), any::<u8>()], 0..200), pts in any::<bool>())| {
            let _ = parse(&p("f.pts"), &bytes, pts);
        });
    }

    /// Blocks and pieces of any size give what one piece (a plain sequential parse) gives,
    /// and valid files give the numbers a plain split of their lines gives: random files of
    /// data lines, comments, blank lines, CRLF endings and an optional count line, with at
    /// most one defect (a bad token, a NaN, a wrong column count, a wrong count line).
    #[test]
    fn blocks_and_pieces_of_any_size_parse_as_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for round in 0..400 {
            let columns = [3, 6, 4, 7][round % 4];
            let pts = columns == 4 || columns == 7;
            let n = rng.random_range(0..40);
            let mut text = String::new();
            let mut want: Vec<Vec<f64>> = Vec::new();
            let defect = rng.random_range(0..6); // 0..4: one defect; else none
            let at = rng.random_range(0..n.max(1));
            let mut broken = false;
            if rng.random_bool(0.4) {
                let c = if defect == 3 { n + 1 } else { n };
                broken |= defect == 3;
                text += &format!("{c}\n");
            }
            for i in 0..n {
                if rng.random_bool(0.2) {
                    text += ["\n", "# note 1 2 3\n", "  \t\n"][rng.random_range(0..3)];
                }
                let mut row: Vec<f64> = (0..columns).map(|_| rng.random_range(-1e3..1e3)).collect();
                if columns == 6 {
                    row[5] = 1.0; // never a zero normal
                }
                let mut tokens: Vec<String> = row.iter().map(|v| format!("{v:?}")).collect();
                if i == at {
                    broken |= defect < 3;
                    match defect {
                        0 => tokens[1] = "x1".into(),
                        1 => tokens[0] = "nan".into(),
                        2 => tokens.push("5".into()),
                        _ => {}
                    }
                }
                let sep = [" ", ",", " , ", "\t"][rng.random_range(0..4)];
                text += &tokens.join(sep);
                text += ["\n", "\r\n", " # c\n"][rng.random_range(0..3)];
                want.push(row);
            }
            let bytes = text.as_bytes();
            let with = |block: usize, piece: usize| {
                let mut s = TextStream::new(
                    &p("r.pts"),
                    crate::io::FileBytes::Owned(bytes.to_vec()),
                    pts,
                )?;
                s.block_bytes = block;
                s.piece_bytes = piece;
                s.collect()
            };
            let plain = with(usize::MAX, usize::MAX);
            for _ in 0..4 {
                let (b, q) = (rng.random_range(1..200), rng.random_range(1..60));
                match (&plain, with(b, q)) {
                    (Ok(a), Ok(c)) => {
                        assert_eq!(a.positions, c.positions, "round {round} {b} {q}");
                        assert_eq!(a.normals, c.normals, "round {round} {b} {q}");
                        assert_eq!(a.scalars, c.scalars, "round {round} {b} {q}");
                    }
                    (Err(a), Err(c)) => assert_eq!(a.to_string(), c.to_string(), "round {round}"),
                    (a, c) => panic!(
                        "round {round} {b} {q}: {:?} vs {:?}",
                        a.as_ref().err(),
                        c.err()
                    ),
                }
            }
            if !broken && n > 0 {
                let l = plain.unwrap_or_else(|e| panic!("round {round}: {e}\n{text}"));
                let xyz: Vec<crate::data::Vec3> = want.iter().map(|r| [r[0], r[1], r[2]]).collect();
                assert_eq!(l.positions, xyz, "round {round}");
                if columns == 6 {
                    let unit = |r: &Vec<f64>| {
                        let len = (r[3] * r[3] + r[4] * r[4] + r[5] * r[5]).sqrt();
                        [r[3] / len, r[4] / len, r[5] / len]
                    };
                    let got = l.normals.unwrap();
                    for (g, r) in got.iter().zip(&want) {
                        let u = unit(r);
                        assert!((0..3).all(|k| (g[k] - u[k]).abs() < 1e-12), "round {round}");
                    }
                }
                if pts {
                    let i: Vec<f32> = want.iter().map(|r| r[3] as f32).collect();
                    assert_eq!(
                        l.scalars,
                        vec![("intensity".to_string(), i)],
                        "round {round}"
                    );
                }
            } else if broken {
                assert!(
                    plain.is_err(),
                    "round {round}: defect {defect} accepted\n{text}"
                );
            }
        }
    }

    #[test]
    fn reads_through_read_cloud() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("a.XYZ");
        std::fs::write(&f, "1e6 0 0\n1000002 4 0\n").unwrap();
        let c = crate::io::read_cloud(&f).unwrap();
        assert_eq!(c.points.origin, [1e6 + 1.0, 2.0, 0.0]);
        assert_eq!(c.info.count, 2);
        assert_eq!(c.info.format, "text (xyz)");
    }
}
