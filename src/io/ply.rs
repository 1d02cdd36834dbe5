//! PLY: the reader for every encoding and the binary writer all run outputs use.
//!
//! **Reader.** Encodings `ascii`, `binary_little_endian`, `binary_big_endian`, version 1.0.
//! The element `vertex` must have scalar properties `x y z`, and optionally `nx ny nz` (all
//! three or none); any scalar type is accepted for them (`char uchar short ushort int uint
//! float double` and the aliases `int8 uint8 int16 uint16 int32 uint32 float32 float64`). The
//! other scalar vertex properties become [`Cloud::scalars`](super::Cloud::scalars) (as `f32`);
//! list properties and other elements (faces, edges, materials), before or after the
//! vertices, are skipped — by arithmetic when their records are fixed-size, by walking their
//! list counts otherwise, so a face list after the vertices is parsed, not guessed.
//!
//! Binary bodies are memory-mapped (see [`super`] for the contract of the map); when the
//! vertex element is fixed-size its records are decoded in parallel (rayon over blocks of records, each writing its own
//! slice of the output: the result does not depend on the thread count).
//!
//! The body must hold exactly what the header declares: a short body, trailing bytes, or in
//! ascii too few or too many lines are errors. ascii records are one per line (what every
//! writer produces); blank lines are tolerated only after the last element. ascii values are
//! taken at the precision they are written (parsed as `f64`), whatever type the header
//! declares: a `float` column written with nine digits keeps them.
//!
//! **Meshes.** [`read_mesh`] reads the same encodings through the same header parser and
//! record walkers, and keeps the `face` element's index lists instead of skipping them
//! (polygons fan-triangulated): the ground-truth meshes of issue 5 and any tool's output.
//!
//! **Writer.** [`write_ply`] always writes `binary_little_endian`, atomically, with the
//! property order `x y z nx ny nz <scalars> <ints> red green blue` and an optional triangle
//! `face` element: the layout MeshLab and CloudCompare read (their `scalar_*` convention for
//! per-point fields is the caller's choice of names, DESIGN §4).

use std::io::Write;
use std::ops::Range;
use std::path::Path;

use rayon::prelude::*;

use super::{validate, Loaded};
use crate::data::mesh::Mesh;
use crate::data::point_set::sub;
use crate::data::{Aabb, Vec3};
use crate::error::{Error, IoContext, Result};

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Why an ascii value `v` cannot be stored in this type, if it cannot: an integer type
    /// takes whole numbers in its range, `float` finite values up to `f32::MAX` (a larger one
    /// would become infinity). NaN and infinities written as such pass here; the cloud's
    /// validation rejects them where they matter.
    fn misfit(self, v: f64) -> Option<String> {
        let (lo, hi) = match self {
            Scalar::I8 => (i8::MIN as f64, i8::MAX as f64),
            Scalar::U8 => (0.0, u8::MAX as f64),
            Scalar::I16 => (i16::MIN as f64, i16::MAX as f64),
            Scalar::U16 => (0.0, u16::MAX as f64),
            Scalar::I32 => (i32::MIN as f64, i32::MAX as f64),
            Scalar::U32 => (0.0, u32::MAX as f64),
            Scalar::F32 if v.is_finite() && v.abs() > f32::MAX as f64 => {
                return Some(format!("is beyond the range of `float` (±{:e})", f32::MAX));
            }
            Scalar::F32 | Scalar::F64 => return None,
        };
        if v.fract() != 0.0 || !v.is_finite() {
            return Some(format!("is not a whole number, as `{}` needs", self.name()));
        }
        (v < lo || v > hi)
            .then(|| format!("is outside the range of `{}` ({lo}..={hi})", self.name()))
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }

    /// The value at the start of `b`, which holds at least `self.size()` bytes (the callers
    /// check record bounds before decoding).
    #[inline(always)]
    fn read<const BE: bool>(self, b: &[u8]) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().expect("slice of exact length");
                if BE {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => get!(i16, 2),
            Scalar::U16 => get!(u16, 2),
            Scalar::I32 => get!(i32, 4),
            Scalar::U32 => get!(u32, 4),
            Scalar::F32 => get!(f32, 4),
            Scalar::F64 => get!(f64, 8),
        }
    }
}

/// The body encoding named by the `format` line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    Le,
    Be,
}

impl Encoding {
    fn name(self) -> &'static str {
        match self {
            Encoding::Ascii => "ascii",
            Encoding::Le => "binary_little_endian",
            Encoding::Be => "binary_big_endian",
        }
    }
}

#[derive(Clone, Debug)]
enum Kind {
    Scalar(Scalar),
    /// `list <count type> <item type>`.
    List(Scalar, Scalar),
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
    /// Header line of the `element` declaration.
    line: usize,
}

impl Element {
    /// Bytes per record when no property is a list.
    fn fixed_size(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s.size()),
                Kind::List(..) => None,
            })
            .sum()
    }

    /// The smallest a record can be: lists may be empty but still hold their count.
    fn min_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) | Kind::List(s, _) => s.size(),
            })
            .sum()
    }

    fn prop(&self, name: &str) -> Option<usize> {
        self.props.iter().position(|p| p.name == name)
    }
}

#[derive(Debug)]
struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Index of the `vertex` element.
    vertex: usize,
    /// Byte offset of the body.
    body_start: usize,
    /// Number of header lines, `ply` through `end_header`.
    lines: usize,
    text: String,
}

fn line_err(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::input(path, format!("line {line}"), reason)
}

/// Parse the header: `ply`, `format`, `element`, `property`, `comment`, `obj_info`,
/// `end_header`.
fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    if !(bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n")) {
        return Err(line_err(
            path,
            1,
            "not a PLY file (the first line must be `ply`)",
        ));
    }
    let mut pos = 0;
    let mut line = 0;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        if pos >= bytes.len() {
            return Err(line_err(
                path,
                line + 1,
                "end of file inside the header (no `end_header` line)",
            ));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |k| pos + k);
        let raw = &bytes[pos..end];
        pos = (end + 1).min(bytes.len());
        line += 1;
        let text = std::str::from_utf8(raw).map_err(|_| {
            line_err(
                path,
                line,
                "header line is not text (is the `end_header` line missing?)",
            )
        })?;
        let tokens: Vec<&str> = text.split_ascii_whitespace().collect();
        match tokens.as_slice() {
            ["ply"] if line == 1 => {}
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", enc, version] => {
                if encoding.is_some() {
                    return Err(line_err(path, line, "second `format` line"));
                }
                let e = match *enc {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::Le,
                    "binary_big_endian" => Encoding::Be,
                    _ => {
                        return Err(Error::UnsupportedFormat {
                            path: path.to_path_buf(),
                            reason: format!(
                                "line {line}: PLY encoding `{enc}` (expected ascii, \
                                 binary_little_endian or binary_big_endian)"
                            ),
                        })
                    }
                };
                if *version != "1.0" {
                    return Err(Error::UnsupportedFormat {
                        path: path.to_path_buf(),
                        reason: format!("line {line}: PLY version `{version}` (expected 1.0)"),
                    });
                }
                encoding = Some(e);
            }
            ["element", name, count] => {
                let count = count.parse::<u64>().map_err(|_| {
                    line_err(
                        path,
                        line,
                        format!("element count `{count}` is not a number"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                    line,
                });
            }
            ["property", rest @ ..] => {
                let Some(el) = elements.last_mut() else {
                    return Err(line_err(path, line, "`property` before any `element`"));
                };
                let ty = |name: &str| {
                    Scalar::parse(name).ok_or_else(|| {
                        line_err(path, line, format!("unknown property type `{name}`"))
                    })
                };
                let (kind, name) = match rest {
                    ["list", count, item, name] => {
                        let count = ty(count)?;
                        if !count.is_integer() {
                            return Err(line_err(path, line, "list count type must be an integer"));
                        }
                        (Kind::List(count, ty(item)?), *name)
                    }
                    [t, name] if *t != "list" => (Kind::Scalar(ty(t)?), *name),
                    _ => {
                        return Err(line_err(
                            path,
                            line,
                            "malformed `property` line (expected `property TYPE NAME` or \
                             `property list COUNT_TYPE ITEM_TYPE NAME`)",
                        ))
                    }
                };
                if el.prop(name).is_some() {
                    return Err(line_err(
                        path,
                        line,
                        format!("element `{}` declares property `{name}` twice", el.name),
                    ));
                }
                el.props.push(Property {
                    name: name.to_string(),
                    kind,
                });
            }
            ["end_header"] => break,
            [word, ..] => {
                return Err(line_err(
                    path,
                    line,
                    format!("unexpected header line `{word} ...`"),
                ))
            }
        }
    }
    let Some(encoding) = encoding else {
        return Err(Error::input(path, "header", "no `format` line"));
    };
    let mut vertex = None;
    for (i, el) in elements.iter().enumerate() {
        if el.props.is_empty() && el.count > 0 {
            return Err(line_err(
                path,
                el.line,
                format!(
                    "element `{}` has {} records but no properties",
                    el.name, el.count
                ),
            ));
        }
        if el.name == "vertex" {
            if vertex.is_some() {
                return Err(line_err(path, el.line, "second `vertex` element"));
            }
            vertex = Some(i);
        }
    }
    let Some(vertex) = vertex else {
        return Err(Error::input(path, "header", "no `vertex` element"));
    };
    Ok(Header {
        encoding,
        elements,
        vertex,
        body_start: pos,
        lines: line,
        text: String::from_utf8_lossy(&bytes[..pos]).into_owned(),
    })
}

/// Where the fields the reader needs sit among the vertex properties.
#[derive(Debug)]
struct Plan {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    /// The other scalar properties, in file order.
    extras: Vec<usize>,
    /// Decode fixed-size binary vertices already validated and recentred (the cloud reader,
    /// see [`decode_fixed_framed`]); the mesh reader keeps absolute positions.
    framed: bool,
}

impl Plan {
    fn new(path: &Path, el: &Element) -> Result<Plan> {
        let scalar = |name: &str| -> Result<Option<usize>> {
            match el.prop(name) {
                None => Ok(None),
                Some(k) => match el.props[k].kind {
                    Kind::Scalar(_) => Ok(Some(k)),
                    Kind::List(..) => Err(line_err(
                        path,
                        el.line,
                        format!("vertex property `{name}` is a list, expected a scalar"),
                    )),
                },
            }
        };
        let mut xyz = [0; 3];
        for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
            *slot = scalar(name)?.ok_or_else(|| {
                line_err(
                    path,
                    el.line,
                    format!("element `vertex` has no property `{name}`"),
                )
            })?;
        }
        let n = [scalar("nx")?, scalar("ny")?, scalar("nz")?];
        let normals = match n {
            [Some(a), Some(b), Some(c)] => Some([a, b, c]),
            [None, None, None] => None,
            _ => {
                let has: Vec<&str> = ["nx", "ny", "nz"]
                    .iter()
                    .zip(n)
                    .filter_map(|(name, k)| k.map(|_| *name))
                    .collect();
                return Err(line_err(
                    path,
                    el.line,
                    format!(
                        "element `vertex` has normal component(s) {} but not all of nx ny nz",
                        has.join(" ")
                    ),
                ));
            }
        };
        let used: Vec<usize> = xyz
            .iter()
            .chain(normals.iter().flatten())
            .copied()
            .collect();
        let extras = (0..el.props.len())
            .filter(|k| !used.contains(k) && matches!(el.props[*k].kind, Kind::Scalar(_)))
            .collect();
        Ok(Plan {
            xyz,
            normals,
            extras,
            framed: false,
        })
    }
}

/// The decoded vertex columns.
#[derive(Debug, Default)]
struct Columns {
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    extras: Vec<Vec<f32>>,
    /// `Some(b)` when the positions are already recentred on the centre of `b`, the bounding
    /// box of the absolute positions, and have been validated (finite coordinates; finite,
    /// non-zero normals, normalised): [`decode_fixed_framed`].
    frame: Option<Aabb>,
}

impl Columns {
    fn with_capacity(plan: &Plan, cap: usize) -> Columns {
        Columns {
            positions: Vec::with_capacity(cap),
            normals: plan.normals.map(|_| Vec::with_capacity(cap)),
            extras: plan
                .extras
                .iter()
                .map(|_| Vec::with_capacity(cap))
                .collect(),
            frame: None,
        }
    }

    /// Append one vertex given the values of all its scalar properties (by property index).
    fn push_row(&mut self, plan: &Plan, row: &[f64]) {
        let [x, y, z] = plan.xyz;
        self.positions.push([row[x], row[y], row[z]]);
        if let (Some(n), Some([a, b, c])) = (&mut self.normals, plan.normals) {
            n.push([row[a], row[b], row[c]]);
        }
        for (col, &k) in self.extras.iter_mut().zip(&plan.extras) {
            col.push(row[k] as f32);
        }
    }
}

/// How to name vertex `i` in validation errors.
#[derive(Clone, Copy)]
enum VertexLoc {
    /// ascii: vertex `i` is on line `first + i`.
    Line { first: usize },
    /// fixed-size binary: vertex `i` starts at byte `start + i·stride`.
    Byte { start: usize, stride: usize },
    /// variable-size binary records.
    Index,
}

impl VertexLoc {
    fn name(self, i: usize) -> String {
        match self {
            VertexLoc::Line { first } => format!("vertex {i} (line {})", first + i),
            VertexLoc::Byte { start, stride } => {
                format!("vertex {i} (byte {})", start + i * stride)
            }
            VertexLoc::Index => format!("vertex {i}"),
        }
    }
}

/// Read a PLY file.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let bytes = super::load(path)?;
    parse(path, &bytes)
}

/// The vertex count a PLY file's header declares, whether the vertices have normals, and the
/// fewest bytes one vertex record can take (its scalars' sizes in binary, `0 0 0\n` in
/// ascii); from the first 1 MiB of the file, `None` when the header does not parse there.
pub(crate) fn declared_vertices(path: &Path) -> Option<(u64, bool, usize)> {
    use std::io::Read;
    let mut head = Vec::new();
    std::fs::File::open(path)
        .ok()?
        .take(1 << 20)
        .read_to_end(&mut head)
        .ok()?;
    let header = parse_header(path, &head).ok()?;
    let vertex = &header.elements[header.vertex];
    let has = |n: &str| vertex.props.iter().any(|p| p.name == n);
    let normals = has("nx") && has("ny") && has("nz");
    let min_record = match header.encoding {
        Encoding::Ascii => 2 * vertex.props.len().max(3),
        Encoding::Le | Encoding::Be => vertex
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List(c, _) => c.size(),
            })
            .sum(),
    };
    Some((vertex.count, normals, min_record))
}

/// Decode a PLY file held in `bytes`; `path` names it in errors.
pub(crate) fn parse(path: &Path, bytes: &[u8]) -> Result<Loaded> {
    let header = parse_header(path, bytes)?;
    let vertex = &header.elements[header.vertex];
    let mut plan = Plan::new(path, vertex)?;
    plan.framed = true;
    let (mut cols, loc) = match header.encoding {
        Encoding::Ascii => decode_ascii(path, bytes, &header, &plan, None)?,
        Encoding::Le => decode_binary::<false>(path, bytes, &header, &plan, None)?,
        Encoding::Be => decode_binary::<true>(path, bytes, &header, &plan, None)?,
    };
    validate::non_empty(path, cols.positions.len(), "header", "element vertex 0")?;
    if cols.frame.is_none() {
        validate::check_points(path, &cols.positions, cols.normals.as_deref_mut(), |i| {
            loc.name(i)
        })?;
    }
    let scalars = plan
        .extras
        .iter()
        .map(|&k| vertex.props[k].name.clone())
        .zip(cols.extras)
        .collect();
    Ok(Loaded {
        positions: cols.positions,
        normals: cols.normals,
        scalars,
        format: format!("PLY {}", header.encoding.name()),
        properties: vertex.props.iter().map(|p| p.name.clone()).collect(),
        header: Some(header.text),
        frame: cols.frame,
        ..Default::default()
    })
}

// ---------------------------------------------------------------------------------------
// binary bodies

/// Records per parallel work item.
const BLOCK: usize = 1 << 14;

/// Decode the vertex element of a binary body and walk the others; the `face` element goes
/// to `faces` when given, every other element is skipped.
fn decode_binary<const BE: bool>(
    path: &Path,
    bytes: &[u8],
    h: &Header,
    plan: &Plan,
    mut faces: Option<&mut FaceSink>,
) -> Result<(Columns, VertexLoc)> {
    let mut pos = h.body_start;
    let mut out = None;
    for (i, el) in h.elements.iter().enumerate() {
        if let Some(sink) = faces.as_deref_mut().filter(|s| s.element == i) {
            pos = sink.read_binary::<BE>(path, bytes, pos, el)?;
            continue;
        }
        if i != h.vertex {
            pos = skip_binary::<BE>(path, bytes, pos, el)?;
            continue;
        }
        out = Some(match el.fixed_size() {
            Some(stride) => {
                let len = fixed_span(path, bytes, pos, el, stride)?;
                let body = &bytes[pos..pos + len];
                let framed = plan
                    .framed
                    .then(|| decode_fixed_framed::<BE>(body, stride, el, plan));
                let cols = match framed.flatten() {
                    Some(cols) => cols,
                    None => decode_fixed::<BE>(body, stride, el, plan),
                };
                let loc = VertexLoc::Byte { start: pos, stride };
                pos += len;
                (cols, loc)
            }
            None => {
                let (cols, next) = decode_variable::<BE>(path, bytes, pos, el, plan)?;
                pos = next;
                (cols, VertexLoc::Index)
            }
        });
    }
    if pos != bytes.len() {
        let last = &h
            .elements
            .last()
            .expect("the header has a vertex element")
            .name;
        return Err(Error::input(
            path,
            format!("byte {pos}"),
            format!(
                "{} unexpected bytes after the last element `{last}` (the header declares less \
                 data than the file holds)",
                bytes.len() - pos
            ),
        ));
    }
    Ok(out.expect("the header has a vertex element"))
}

/// Bytes taken by fixed-size element `el` at `pos`, or the truncation error.
fn fixed_span(path: &Path, bytes: &[u8], pos: usize, el: &Element, stride: usize) -> Result<usize> {
    let avail = bytes.len() - pos;
    let need = el.count as u128 * stride as u128;
    if need <= avail as u128 {
        return Ok(need as usize);
    }
    let what = if el.name == "vertex" {
        format!("{} vertices ({need} bytes of body)", el.count)
    } else {
        format!("{} `{}` elements ({need} bytes)", el.count, el.name)
    };
    Err(Error::input(
        path,
        format!("{} {}", el.name, avail / stride),
        format!("truncated: header declares {what} but the file holds {avail}"),
    ))
}

/// Why a variable-size record could not be walked.
enum Walk {
    /// The file ends inside the record.
    Truncated,
    /// A list count that is negative.
    BadCount(String, f64),
}

/// Walk one record of `el` starting at `pos`, storing its scalar values in `row` (by property
/// index) when given, and the items of list property `list.0` in `list.1` when given. Returns
/// the offset after the record.
fn walk_record<const BE: bool>(
    bytes: &[u8],
    mut pos: usize,
    el: &Element,
    mut row: Option<&mut [f64]>,
    mut list: Option<(usize, &mut Vec<f64>)>,
) -> Result<usize, Walk> {
    for (k, p) in el.props.iter().enumerate() {
        match p.kind {
            Kind::Scalar(s) => {
                if bytes.len() - pos < s.size() {
                    return Err(Walk::Truncated);
                }
                if let Some(row) = row.as_deref_mut() {
                    row[k] = s.read::<BE>(&bytes[pos..]);
                }
                pos += s.size();
            }
            Kind::List(c, item) => {
                if bytes.len() - pos < c.size() {
                    return Err(Walk::Truncated);
                }
                let n = c.read::<BE>(&bytes[pos..]);
                if n < 0.0 {
                    return Err(Walk::BadCount(p.name.clone(), n));
                }
                pos += c.size();
                let len = n as u128 * item.size() as u128;
                if len > (bytes.len() - pos) as u128 {
                    return Err(Walk::Truncated);
                }
                if let Some((_, items)) = list.as_mut().filter(|(want, _)| *want == k) {
                    items.clear();
                    let body = &bytes[pos..pos + len as usize];
                    items.extend(body.chunks_exact(item.size()).map(|b| item.read::<BE>(b)));
                }
                pos += len as usize;
            }
        }
    }
    Ok(pos)
}

fn walk_error(path: &Path, el: &Element, r: u64, start: usize, bytes: &[u8], e: Walk) -> Error {
    let location = format!("{} {r} (byte {start})", el.name);
    let reason = match e {
        Walk::Truncated => format!(
            "truncated: header declares {} `{}` elements but the file ends inside record {r} \
             at byte {}",
            el.count,
            el.name,
            bytes.len()
        ),
        Walk::BadCount(name, n) => format!("list `{name}` has negative length {n}"),
    };
    Error::input(path, location, reason)
}

/// Skip element `el` at `pos`; returns the offset after it.
fn skip_binary<const BE: bool>(
    path: &Path,
    bytes: &[u8],
    mut pos: usize,
    el: &Element,
) -> Result<usize> {
    if let Some(stride) = el.fixed_size() {
        return Ok(pos + fixed_span(path, bytes, pos, el, stride)?);
    }
    // Every record holds at least one byte (a list count), so this loop ends with the file.
    for r in 0..el.count {
        pos = walk_record::<BE>(bytes, pos, el, None, None)
            .map_err(|e| walk_error(path, el, r, pos, bytes, e))?;
    }
    Ok(pos)
}

/// Vertex records with list properties: walked one after the other.
fn decode_variable<const BE: bool>(
    path: &Path,
    bytes: &[u8],
    mut pos: usize,
    el: &Element,
    plan: &Plan,
) -> Result<(Columns, usize)> {
    let cap = (el.count as usize).min((bytes.len() - pos) / el.min_size().max(1));
    let mut cols = Columns::with_capacity(plan, cap);
    let mut row = vec![0.0; el.props.len()];
    for r in 0..el.count {
        pos = walk_record::<BE>(bytes, pos, el, Some(&mut row), None)
            .map_err(|e| walk_error(path, el, r, pos, bytes, e))?;
        cols.push_row(plan, &row);
    }
    Ok((cols, pos))
}

/// Byte offset within the record and type of property `k`.
fn field(el: &Element, k: usize) -> (usize, Scalar) {
    let offset = el.props[..k]
        .iter()
        .map(|p| match p.kind {
            Kind::Scalar(s) => s.size(),
            Kind::List(..) => unreachable!("fixed-size records have no lists"),
        })
        .sum();
    match el.props[k].kind {
        Kind::Scalar(s) => (offset, s),
        Kind::List(..) => unreachable!("the plan only holds scalar properties"),
    }
}

#[inline(always)]
fn read3<const BE: bool>(r: &[u8], f: &[(usize, Scalar); 3]) -> Vec3 {
    [
        f[0].1.read::<BE>(&r[f[0].0..]),
        f[1].1.read::<BE>(&r[f[1].0..]),
        f[2].1.read::<BE>(&r[f[2].0..]),
    ]
}

/// Fixed-size vertex records, `body.len() / stride` of them, decoded in parallel blocks.
fn decode_fixed<const BE: bool>(body: &[u8], stride: usize, el: &Element, plan: &Plan) -> Columns {
    let n = body.len() / stride;
    let pf = plan.xyz.map(|k| field(el, k));
    let mut positions = vec![[0.0; 3]; n];
    let records = body.par_chunks(BLOCK * stride);
    let normals = match plan.normals {
        None => {
            positions
                .par_chunks_mut(BLOCK)
                .zip(records)
                .for_each(|(out, b)| {
                    for (p, r) in out.iter_mut().zip(b.chunks_exact(stride)) {
                        *p = read3::<BE>(r, &pf);
                    }
                });
            None
        }
        Some(nk) => {
            let nf = nk.map(|k| field(el, k));
            let mut normals = vec![[0.0; 3]; n];
            positions
                .par_chunks_mut(BLOCK)
                .zip(normals.par_chunks_mut(BLOCK))
                .zip(records)
                .for_each(|((out, nout), b)| {
                    for ((p, q), r) in out
                        .iter_mut()
                        .zip(nout.iter_mut())
                        .zip(b.chunks_exact(stride))
                    {
                        *p = read3::<BE>(r, &pf);
                        *q = read3::<BE>(r, &nf);
                    }
                });
            Some(normals)
        }
    };
    let extras = decode_extras::<BE>(body, stride, el, plan);
    Columns {
        positions,
        normals,
        extras,
        frame: None,
    }
}

/// The extra columns of fixed-size records, one parallel pass each.
fn decode_extras<const BE: bool>(
    body: &[u8],
    stride: usize,
    el: &Element,
    plan: &Plan,
) -> Vec<Vec<f32>> {
    let n = body.len() / stride;
    plan.extras
        .iter()
        .map(|&k| {
            let (off, ty) = field(el, k);
            let mut col = vec![0.0f32; n];
            col.par_chunks_mut(BLOCK)
                .zip(body.par_chunks(BLOCK * stride))
                .for_each(|(out, b)| {
                    for (v, r) in out.iter_mut().zip(b.chunks_exact(stride)) {
                        *v = ty.read::<BE>(&r[off..]) as f32;
                    }
                });
            col
        })
        .collect()
}

/// Three fields of a fixed-size record, read as f64. The framed fast path is generic over it
/// so that the common all-`float` and all-`double` layouts decode without a match on the
/// type of every value.
trait Triple: Copy + Send + Sync {
    fn get<const BE: bool>(&self, r: &[u8]) -> Vec3;
}

/// Any three scalar fields: `(offset, type)`.
#[derive(Clone, Copy)]
struct AnyTriple([(usize, Scalar); 3]);

/// Three `float` fields at these offsets.
#[derive(Clone, Copy)]
struct F32Triple([usize; 3]);

/// Three `double` fields at these offsets.
#[derive(Clone, Copy)]
struct F64Triple([usize; 3]);

impl Triple for AnyTriple {
    #[inline(always)]
    fn get<const BE: bool>(&self, r: &[u8]) -> Vec3 {
        read3::<BE>(r, &self.0)
    }
}

macro_rules! typed_triple {
    ($name:ident, $t:ty, $n:expr) => {
        impl Triple for $name {
            #[inline(always)]
            fn get<const BE: bool>(&self, r: &[u8]) -> Vec3 {
                self.0.map(|o| {
                    let a: [u8; $n] = r[o..o + $n].try_into().expect("slice of exact length");
                    if BE {
                        <$t>::from_be_bytes(a) as f64
                    } else {
                        <$t>::from_le_bytes(a) as f64
                    }
                })
            }
        }
    };
}
typed_triple!(F32Triple, f32, 4);
typed_triple!(F64Triple, f64, 8);

/// The reader for three fields: typed when they share `float` or `double`.
enum Fields {
    F32(F32Triple),
    F64(F64Triple),
    Any(AnyTriple),
}

impl Fields {
    fn of(f: [(usize, Scalar); 3]) -> Fields {
        let offsets = f.map(|(o, _)| o);
        match f.map(|(_, s)| s) {
            [Scalar::F32, Scalar::F32, Scalar::F32] => Fields::F32(F32Triple(offsets)),
            [Scalar::F64, Scalar::F64, Scalar::F64] => Fields::F64(F64Triple(offsets)),
            _ => Fields::Any(AnyTriple(f)),
        }
    }
}

/// Bounding box of one block of records and whether every coordinate in it is finite.
#[inline(always)]
fn block_box<const BE: bool, P: Triple>(b: &[u8], stride: usize, pf: P) -> (Aabb, bool) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut finite = true;
    for r in b.chunks_exact(stride) {
        let p = pf.get::<BE>(r);
        // Branch-free: `&` not `&&`, so the loop has no data-dependent exits.
        finite &= p[0].is_finite() & p[1].is_finite() & p[2].is_finite();
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (Aabb { min: lo, max: hi }, finite)
}

/// The cloud reader's fast path for fixed-size records: two parallel passes over the mapped
/// body instead of decode, check, normalise, bounding box and recentre one after the other.
///
/// 1. The bounding box of the positions and whether all are finite (reads only the body).
/// 2. Positions decoded straight into the recentred frame (`p − centre`, the same f64
///    subtraction [`PointSet::from_absolute`](crate::data::PointSet::from_absolute) does) and
///    normals checked and normalised as they are decoded, into output arrays advised to use
///    huge pages ([`super::advise_huge_pages`]: the page faults of the fresh output were
///    40% of the read).
///
/// Returns `None` when some coordinate or normal is bad: the caller then decodes the plain
/// way and [`validate::check_points`] names the first bad vertex, exactly as before.
fn decode_fixed_framed<const BE: bool>(
    body: &[u8],
    stride: usize,
    el: &Element,
    plan: &Plan,
) -> Option<Columns> {
    let pf = Fields::of(plan.xyz.map(|k| field(el, k)));
    let nf = plan.normals.map(|nk| Fields::of(nk.map(|k| field(el, k))));
    macro_rules! with_normals {
        ($p:expr) => {
            match nf {
                None => framed::<BE, _, AnyTriple>(body, stride, $p, None),
                Some(Fields::F32(n)) => framed::<BE, _, _>(body, stride, $p, Some(n)),
                Some(Fields::F64(n)) => framed::<BE, _, _>(body, stride, $p, Some(n)),
                Some(Fields::Any(n)) => framed::<BE, _, _>(body, stride, $p, Some(n)),
            }
        };
    }
    let (positions, normals, bbox) = match pf {
        Fields::F32(p) => with_normals!(p),
        Fields::F64(p) => with_normals!(p),
        Fields::Any(p) => with_normals!(p),
    }?;
    Some(Columns {
        positions,
        normals,
        extras: decode_extras::<BE>(body, stride, el, plan),
        frame: Some(bbox),
    })
}

/// Decoded positions (recentred), normals (unit) and the absolute bounding box, or `None`
/// when a value is bad: [`decode_fixed_framed`] for one pair of field readers.
#[allow(clippy::type_complexity)]
fn framed<const BE: bool, P: Triple, N: Triple>(
    body: &[u8],
    stride: usize,
    pf: P,
    nf: Option<N>,
) -> Option<(Vec<Vec3>, Option<Vec<Vec3>>, Aabb)> {
    let n = body.len() / stride;
    let (bbox, finite) = body
        .par_chunks(BLOCK * stride)
        .map(|b| block_box::<BE, P>(b, stride, pf))
        .reduce_with(|(a, fa), (b, fb)| {
            let min = std::array::from_fn(|k| a.min[k].min(b.min[k]));
            let max = std::array::from_fn(|k| a.max[k].max(b.max[k]));
            (Aabb { min, max }, fa & fb)
        })?;
    // A bad value (or one beyond the largest coordinate) falls back to the plain decoding,
    // whose check names the vertex.
    let inside = |v: &Vec3| v.iter().all(|c| c.abs() <= validate::MAX_COORDINATE);
    if !finite || !inside(&bbox.min) || !inside(&bbox.max) {
        return None;
    }
    let origin = bbox.centre();
    let mut positions = vec![[0.0; 3]; n];
    super::advise_huge_pages(&mut positions);
    let records = body.par_chunks(BLOCK * stride);
    let Some(nf) = nf else {
        positions
            .par_chunks_mut(BLOCK)
            .zip(records)
            .for_each(|(out, b)| {
                for (p, r) in out.iter_mut().zip(b.chunks_exact(stride)) {
                    *p = sub(pf.get::<BE>(r), origin);
                }
            });
        return Some((positions, None, bbox));
    };
    let mut normals = vec![[0.0; 3]; n];
    super::advise_huge_pages(&mut normals);
    let good = positions
        .par_chunks_mut(BLOCK)
        .zip(normals.par_chunks_mut(BLOCK))
        .zip(records)
        .map(|((out, nout), b)| {
            let mut good = true;
            for ((p, q), r) in out
                .iter_mut()
                .zip(nout.iter_mut())
                .zip(b.chunks_exact(stride))
            {
                *p = sub(pf.get::<BE>(r), origin);
                let (unit, ok) = validate::unit_checked(nf.get::<BE>(r));
                *q = unit;
                good &= ok;
            }
            good
        })
        .reduce(|| true, |a, b| a & b);
    good.then_some((positions, Some(normals), bbox))
}

// ---------------------------------------------------------------------------------------
// ascii bodies

/// Lines of `body` (split at `\n`; a final line without `\n` counts, an empty piece after the
/// last `\n` does not).
fn body_lines(body: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut pos = 0;
    std::iter::from_fn(move || {
        if pos >= body.len() {
            return None;
        }
        let end = body[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(body.len(), |k| pos + k);
        let line = &body[pos..end];
        pos = end + 1;
        Some(line)
    })
}

fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
}

/// A token for an error message: lossy UTF-8, at most 24 characters.
fn show(t: &[u8]) -> String {
    let s = String::from_utf8_lossy(t);
    if s.chars().count() > 24 {
        format!("{}...", s.chars().take(24).collect::<String>())
    } else {
        s.into_owned()
    }
}

/// Decode the vertex element of an ascii body and check the others; the `face` element goes to
/// `faces` when given.
fn decode_ascii(
    path: &Path,
    bytes: &[u8],
    h: &Header,
    plan: &Plan,
    mut faces: Option<&mut FaceSink>,
) -> Result<(Columns, VertexLoc)> {
    let body = &bytes[h.body_start..];
    let mut lines = body_lines(body);
    let mut line = h.lines;
    let mut out = None;
    for (i, el) in h.elements.iter().enumerate() {
        let is_vertex = i == h.vertex;
        let first = line + 1;
        // Each value takes at least two bytes ("0 "): bounds the allocation by the file size
        // when the declared count is a lie.
        let cap = (el.count as usize).min(body.len() / (2 * el.props.len().max(1)) + 1);
        let mut cols = Columns::with_capacity(plan, if is_vertex { cap } else { 0 });
        let mut row = vec![0.0; el.props.len()];
        for r in 0..el.count {
            let Some(text) = lines.next() else {
                return Err(line_err(
                    path,
                    line + 1,
                    format!(
                        "unexpected end of file: header declares {} `{}` elements but the file \
                         ends after {r}",
                        el.count, el.name
                    ),
                ));
            };
            line += 1;
            match faces.as_deref_mut().filter(|s| s.element == i) {
                Some(sink) => {
                    let list = Some((sink.list, &mut sink.items));
                    parse_ascii_record(path, line, text, el, r, &mut row, list)?;
                    sink.push_polygon()
                        .map_err(|reason| line_err(path, line, format!("`face` {r}: {reason}")))?;
                }
                None => parse_ascii_record(path, line, text, el, r, &mut row, None)?,
            }
            if is_vertex {
                cols.push_row(plan, &row);
            }
        }
        if is_vertex {
            out = Some((cols, VertexLoc::Line { first }));
        }
    }
    for text in lines {
        line += 1;
        if !text.iter().all(|b| b.is_ascii_whitespace()) {
            return Err(line_err(
                path,
                line,
                "extra data after the last element (the header declares fewer elements than \
                 the file holds)",
            ));
        }
    }
    Ok(out.expect("the header has a vertex element"))
}

/// Parse record `r` of `el` from one ascii line into `row` (scalar values by property index),
/// and the items of list property `list.0` into `list.1` when given.
fn parse_ascii_record(
    path: &Path,
    line: usize,
    text: &[u8],
    el: &Element,
    r: u64,
    row: &mut [f64],
    mut list: Option<(usize, &mut Vec<f64>)>,
) -> Result<()> {
    let err = |reason: String| line_err(path, line, format!("`{}` {r}: {reason}", el.name));
    let mut toks = tokens(text);
    let mut next = |prop: &str| {
        toks.next()
            .ok_or_else(|| err(format!("too few values (property `{prop}` is missing)")))
    };
    let number = |t: &[u8], prop: &str, ty: Scalar| -> Result<f64> {
        let v = std::str::from_utf8(t)
            .ok()
            .and_then(|s| s.parse::<f64>().ok())
            .ok_or_else(|| err(format!("`{}` is not a number (property `{prop}`)", show(t))))?;
        match ty.misfit(v) {
            None => Ok(v),
            Some(why) => Err(err(format!("`{}` {why} (property `{prop}`)", show(t)))),
        }
    };
    for (k, p) in el.props.iter().enumerate() {
        match p.kind {
            Kind::Scalar(ty) => row[k] = number(next(&p.name)?, &p.name, ty)?,
            Kind::List(count_ty, item_ty) => {
                let t = next(&p.name)?;
                let n = std::str::from_utf8(t)
                    .ok()
                    .and_then(|s| s.parse::<u64>().ok())
                    .filter(|&n| count_ty.misfit(n as f64).is_none())
                    .ok_or_else(|| {
                        err(format!(
                            "list length `{}` is not a count of type `{}` (property `{}`)",
                            show(t),
                            count_ty.name(),
                            p.name
                        ))
                    })?;
                let mut items = list.as_mut().filter(|(want, _)| *want == k);
                if let Some((_, items)) = items.as_mut() {
                    items.clear();
                }
                for _ in 0..n {
                    let v = number(next(&p.name)?, &p.name, item_ty)?;
                    if let Some((_, items)) = items.as_mut() {
                        items.push(v);
                    }
                }
            }
        }
    }
    let extra = toks.count();
    if extra > 0 {
        return Err(err(format!(
            "too many values ({extra} more than the {} properties declare)",
            el.props.len()
        )));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// meshes

/// Read a triangle mesh from a PLY file in any encoding the cloud reader supports.
///
/// Vertices are the `x y z` of element `vertex` in the file's (absolute) coordinates; faces are
/// the list property `vertex_indices` (or `vertex_index`) of element `face`, with any integer
/// count and index types; polygons are fan-triangulated (`v0 v1 v2`, `v0 v2 v3`, ...), keeping
/// their orientation. Every other element and property is walked over and dropped. Vertices
/// no face uses are kept, so indices stay those of the file.
///
/// # Errors
/// [`Error::Input`] naming the file and where: no `face` element or no index list (header),
/// a non-finite coordinate (vertex), a face with fewer than 3 vertices or an index outside
/// the vertex element (face index, and byte offset or line), a truncated body; plus every
/// error of [`read_cloud`](super::read_cloud)'s PLY reader.
pub fn read_mesh(path: &Path) -> Result<Mesh> {
    let bytes = super::load(path)?;
    parse_mesh(path, &bytes)
}

/// [`read_mesh`] of a file held in `bytes`; `path` names it in errors.
pub(crate) fn parse_mesh(path: &Path, bytes: &[u8]) -> Result<Mesh> {
    let header = parse_header(path, bytes)?;
    let mut plan = Plan::new(path, &header.elements[header.vertex])?;
    // A mesh keeps only positions: no normals to validate, no extra columns to decode.
    plan.normals = None;
    plan.extras.clear();
    let mut sink = FaceSink::new(path, &header, bytes.len())?;
    let (cols, loc) = match header.encoding {
        Encoding::Ascii => decode_ascii(path, bytes, &header, &plan, Some(&mut sink))?,
        Encoding::Le => decode_binary::<false>(path, bytes, &header, &plan, Some(&mut sink))?,
        Encoding::Be => decode_binary::<true>(path, bytes, &header, &plan, Some(&mut sink))?,
    };
    validate::check_points(path, &cols.positions, None, |i| loc.name(i))?;
    Ok(Mesh {
        vertices: cols.positions,
        faces: sink.triangles,
    })
}

/// Collects the triangles of the `face` element while [`decode_binary`] or [`decode_ascii`]
/// walks the body: the walkers hand it each record's index list, it checks and triangulates.
#[derive(Debug)]
struct FaceSink {
    /// Index of the `face` element in the header.
    element: usize,
    /// Index of the index-list property within it.
    list: usize,
    /// Vertices the header declares (the body must hold exactly these).
    vertices: u64,
    /// The current record's indices.
    items: Vec<f64>,
    triangles: Vec<[u32; 3]>,
}

impl FaceSink {
    fn new(path: &Path, h: &Header, file_len: usize) -> Result<FaceSink> {
        let mut faces = h
            .elements
            .iter()
            .enumerate()
            .filter(|(_, e)| e.name == "face");
        let Some((element, el)) = faces.next() else {
            return Err(Error::input(
                path,
                "header",
                "no `face` element (a point cloud, not a mesh)",
            ));
        };
        if let Some((_, second)) = faces.next() {
            return Err(line_err(path, second.line, "second `face` element"));
        }
        let Some(list) = el
            .prop("vertex_indices")
            .or_else(|| el.prop("vertex_index"))
        else {
            return Err(line_err(
                path,
                el.line,
                "element `face` has no property `vertex_indices` or `vertex_index`",
            ));
        };
        let name = &el.props[list].name;
        match el.props[list].kind {
            Kind::List(_, item) if item.is_integer() => {}
            Kind::List(..) => {
                return Err(line_err(
                    path,
                    el.line,
                    format!("face property `{name}` holds non-integer items"),
                ))
            }
            Kind::Scalar(_) => {
                return Err(line_err(
                    path,
                    el.line,
                    format!("face property `{name}` is a scalar, expected a list"),
                ))
            }
        }
        let vertices = h.elements[h.vertex].count;
        if vertices > 1 << 32 {
            return Err(line_err(
                path,
                h.elements[h.vertex].line,
                format!("{vertices} vertices: meshes index at most 2^32"),
            ));
        }
        // A record takes at least `min_size` bytes: bounds the allocation when the declared
        // count is a lie.
        let cap = (el.count as usize).min(file_len / el.min_size().max(1));
        Ok(FaceSink {
            element,
            list,
            vertices,
            items: Vec::new(),
            triangles: Vec::with_capacity(cap),
        })
    }

    /// Check the face whose indices are in `items` and append its fan of triangles; the error
    /// is the reason, for the caller to locate.
    fn push_polygon(&mut self) -> std::result::Result<(), String> {
        let n = self.items.len();
        if n < 3 {
            return Err(format!("{n} vertex indices (a face needs at least 3)"));
        }
        for &v in &self.items {
            if v.fract() != 0.0 {
                return Err(format!("vertex index `{v}` is not an integer"));
            }
            if v < 0.0 || v >= self.vertices as f64 {
                return Err(format!(
                    "vertex index {v} out of range (the file has {} vertices)",
                    self.vertices
                ));
            }
        }
        let first = self.items[0] as u32;
        for w in self.items[1..].windows(2) {
            self.triangles.push([first, w[0] as u32, w[1] as u32]);
        }
        Ok(())
    }

    /// Walk the binary `face` element at `pos`; returns the offset after it.
    fn read_binary<const BE: bool>(
        &mut self,
        path: &Path,
        bytes: &[u8],
        mut pos: usize,
        el: &Element,
    ) -> Result<usize> {
        // Every record holds at least one byte (a list count), so this loop ends with the file.
        for r in 0..el.count {
            let start = pos;
            pos = walk_record::<BE>(bytes, pos, el, None, Some((self.list, &mut self.items)))
                .map_err(|e| walk_error(path, el, r, start, bytes, e))?;
            self.push_polygon()
                .map_err(|reason| Error::input(path, format!("face {r} (byte {start})"), reason))?;
        }
        Ok(pos)
    }
}

// ---------------------------------------------------------------------------------------
// writer

/// What [`write_ply`] writes: per-vertex arrays, all of the same length as `positions`, and
/// optional triangles.
#[derive(Debug, Clone, Default)]
pub struct PlyData<'a> {
    /// Vertex positions in absolute coordinates.
    pub positions: &'a [Vec3],
    /// Write `x y z` as `double` instead of `float`. Georeferenced coordinates need it: an
    /// `f32` at 10⁶ m resolves only ~6 cm.
    pub double: bool,
    /// Normals, written as `float nx ny nz`.
    pub normals: Option<&'a [Vec3]>,
    /// Per-vertex fields written as `property float NAME`, names verbatim (callers pass
    /// `scalar_distance` etc., the prefix CloudCompare shows as a scalar field).
    pub scalars: Vec<(&'a str, &'a [f32])>,
    /// Per-vertex fields written as `property int NAME` (e.g. `label`).
    pub ints: Vec<(&'a str, &'a [i32])>,
    /// Per-vertex colours, `uchar red green blue`.
    pub colors: Option<&'a [[u8; 3]]>,
    /// Triangles as vertex indices: `element face` with `property list uchar int
    /// vertex_indices`.
    pub faces: Option<&'a [[u32; 3]]>,
    /// `comment` lines (newlines in them are replaced by spaces).
    pub comments: Vec<String>,
}

impl<'a> PlyData<'a> {
    /// Just positions, as `float`.
    pub fn new(positions: &'a [Vec3]) -> PlyData<'a> {
        PlyData {
            positions,
            ..Default::default()
        }
    }

    /// Assert the invariants of the arrays (a caller bug otherwise).
    fn check(&self) {
        let n = self.positions.len();
        assert!(
            n <= i32::MAX as usize,
            "PLY face indices are `int`: at most 2^31-1 vertices"
        );
        if let Some(v) = self.normals {
            assert_eq!(v.len(), n, "one normal per vertex");
        }
        if let Some(v) = self.colors {
            assert_eq!(v.len(), n, "one colour per vertex");
        }
        let names = self.scalars.iter().map(|(s, v)| (*s, v.len()));
        for (name, len) in names.chain(self.ints.iter().map(|(s, v)| (*s, v.len()))) {
            assert_eq!(len, n, "property `{name}`: one value per vertex");
            assert!(
                !name.is_empty() && !name.chars().any(char::is_whitespace),
                "property name `{name}` must be one non-empty word"
            );
        }
        if let Some(faces) = self.faces {
            assert!(faces.len() <= u32::MAX as usize);
            for f in faces {
                assert!(
                    f.iter().all(|&i| (i as usize) < n),
                    "face {f:?} indexes past {n} vertices"
                );
            }
        }
    }

    fn header(&self) -> String {
        let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
        for c in &self.comments {
            h += &format!("comment {}\n", c.replace(['\n', '\r'], " "));
        }
        h += &format!("element vertex {}\n", self.positions.len());
        let xyz = if self.double { "double" } else { "float" };
        for c in ["x", "y", "z"] {
            h += &format!("property {xyz} {c}\n");
        }
        if self.normals.is_some() {
            h += "property float nx\nproperty float ny\nproperty float nz\n";
        }
        for (name, _) in &self.scalars {
            h += &format!("property float {name}\n");
        }
        for (name, _) in &self.ints {
            h += &format!("property int {name}\n");
        }
        if self.colors.is_some() {
            h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        }
        if let Some(f) = self.faces {
            h += &format!(
                "element face {}\nproperty list uchar int vertex_indices\n",
                f.len()
            );
        }
        h += "end_header\n";
        h
    }

    /// Append the records of vertices `range` to `out`.
    fn encode_vertices(&self, range: Range<usize>, out: &mut Vec<u8>) {
        for i in range {
            for c in self.positions[i] {
                if self.double {
                    out.extend_from_slice(&c.to_le_bytes());
                } else {
                    out.extend_from_slice(&(c as f32).to_le_bytes());
                }
            }
            if let Some(n) = self.normals {
                for c in n[i] {
                    out.extend_from_slice(&(c as f32).to_le_bytes());
                }
            }
            for (_, v) in &self.scalars {
                out.extend_from_slice(&v[i].to_le_bytes());
            }
            for (_, v) in &self.ints {
                out.extend_from_slice(&v[i].to_le_bytes());
            }
            if let Some(c) = self.colors {
                out.extend_from_slice(&c[i]);
            }
        }
    }
}

/// Write `data` as a binary little-endian PLY file, atomically (temporary file, fsync,
/// rename: see [`super::atomic`]).
///
/// # Panics
/// When an array's length differs from `positions`', a face indexes past the vertices, or a
/// property name is not one word: caller bugs, not input errors.
///
/// # Errors
/// [`Error::Io`] naming the file.
pub fn write_ply(path: &Path, data: &PlyData<'_>) -> Result<()> {
    data.check();
    let header = data.header();
    let n = data.positions.len();
    super::atomic::write_atomic(path, |w| {
        w.write_all(header.as_bytes()).at(path)?;
        // Blocks are encoded in parallel and written in order, a wave at a time, so memory
        // stays bounded and the bytes do not depend on the thread count.
        let blocks: Vec<usize> = (0..n).step_by(BLOCK).collect();
        let wave = 4 * rayon::current_num_threads();
        for starts in blocks.chunks(wave) {
            let encoded: Vec<Vec<u8>> = starts
                .par_iter()
                .map(|&s| {
                    let mut buf = Vec::new();
                    data.encode_vertices(s..(s + BLOCK).min(n), &mut buf);
                    buf
                })
                .collect();
            for b in &encoded {
                w.write_all(b).at(path)?;
            }
        }
        if let Some(faces) = data.faces {
            let mut rec = [0u8; 13];
            rec[0] = 3;
            for f in faces {
                for (k, &v) in f.iter().enumerate() {
                    rec[1 + 4 * k..5 + 4 * k].copy_from_slice(&(v as i32).to_le_bytes());
                }
                w.write_all(&rec).at(path)?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::sub;
    use crate::data::Aabb;
    use crate::io::{read_cloud, Cloud};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::path::PathBuf;

    // -- a small independent encoder for test files in every encoding -------------------

    #[derive(Clone, Debug)]
    enum TProp {
        S(Scalar, &'static str),
        L(Scalar, Scalar, &'static str),
    }

    /// An element with rows of values: one `Vec<f64>` per property (a scalar has one value).
    #[derive(Clone, Debug)]
    struct TElem {
        name: &'static str,
        props: Vec<TProp>,
        rows: Vec<Vec<Vec<f64>>>,
    }

    fn type_name(s: Scalar, alias: bool) -> &'static str {
        match (s, alias) {
            (Scalar::I8, false) => "char",
            (Scalar::U8, false) => "uchar",
            (Scalar::I16, false) => "short",
            (Scalar::U16, false) => "ushort",
            (Scalar::I32, false) => "int",
            (Scalar::U32, false) => "uint",
            (Scalar::F32, false) => "float",
            (Scalar::F64, false) => "double",
            (Scalar::I8, true) => "int8",
            (Scalar::U8, true) => "uint8",
            (Scalar::I16, true) => "int16",
            (Scalar::U16, true) => "uint16",
            (Scalar::I32, true) => "int32",
            (Scalar::U32, true) => "uint32",
            (Scalar::F32, true) => "float32",
            (Scalar::F64, true) => "float64",
        }
    }

    fn put(out: &mut Vec<u8>, enc: Encoding, s: Scalar, v: f64) {
        macro_rules! bin {
            ($x:expr) => {
                out.extend_from_slice(&if enc == Encoding::Be {
                    $x.to_be_bytes()
                } else {
                    $x.to_le_bytes()
                })
            };
        }
        match enc {
            Encoding::Ascii => {
                let t = match s {
                    // The f64 text of the (f32-exact) value: ascii values are read as written.
                    Scalar::F32 | Scalar::F64 => format!("{v}"),
                    _ => format!("{}", v as i64),
                };
                out.extend_from_slice(t.as_bytes());
                out.push(b' ');
            }
            _ => match s {
                Scalar::I8 => bin!(v as i8),
                Scalar::U8 => bin!(v as u8),
                Scalar::I16 => bin!(v as i16),
                Scalar::U16 => bin!(v as u16),
                Scalar::I32 => bin!(v as i32),
                Scalar::U32 => bin!(v as u32),
                Scalar::F32 => bin!(v as f32),
                Scalar::F64 => bin!(v),
            },
        }
    }

    fn encode(enc: Encoding, elems: &[TElem], alias: bool) -> Vec<u8> {
        let mut out = format!("ply\nformat {} 1.0\ncomment test file\n", enc.name()).into_bytes();
        for e in elems {
            out.extend_from_slice(format!("element {} {}\n", e.name, e.rows.len()).as_bytes());
            for p in &e.props {
                let line = match p {
                    TProp::S(s, n) => format!("property {} {n}\n", type_name(*s, alias)),
                    TProp::L(c, i, n) => format!(
                        "property list {} {} {n}\n",
                        type_name(*c, alias),
                        type_name(*i, !alias)
                    ),
                };
                out.extend_from_slice(line.as_bytes());
            }
        }
        out.extend_from_slice(b"end_header\n");
        for e in elems {
            for row in &e.rows {
                for (p, vals) in e.props.iter().zip(row) {
                    match p {
                        TProp::S(s, _) => put(&mut out, enc, *s, vals[0]),
                        TProp::L(c, i, _) => {
                            put(&mut out, enc, *c, vals.len() as f64);
                            for &v in vals {
                                put(&mut out, enc, *i, v);
                            }
                        }
                    }
                }
                if enc == Encoding::Ascii {
                    out.pop();
                    out.push(b'\n');
                }
            }
        }
        out
    }

    /// A random value of type `s`, exactly representable in it.
    fn value(rng: &mut ChaCha8Rng, s: Scalar) -> f64 {
        match s {
            Scalar::I8 => rng.random_range(-128..=127) as f64,
            Scalar::U8 => rng.random_range(0..=255) as f64,
            Scalar::I16 => rng.random_range(-32768..=32767) as f64,
            Scalar::U16 => rng.random_range(0..=65535) as f64,
            Scalar::I32 => rng.random_range(i32::MIN..=i32::MAX) as f64,
            Scalar::U32 => rng.random_range(0..=u32::MAX) as f64,
            Scalar::F32 => rng.random_range(-1e3f32..1e3) as f64,
            Scalar::F64 => rng.random_range(-1e6..1e6),
        }
    }

    fn faces(rng: &mut ChaCha8Rng, n: usize, count: Scalar) -> TElem {
        TElem {
            name: "face",
            props: vec![
                TProp::L(count, Scalar::I32, "vertex_indices"),
                TProp::S(Scalar::U8, "flags"),
            ],
            rows: (0..n)
                .map(|_| {
                    let len = rng.random_range(0..6);
                    vec![
                        (0..len).map(|_| rng.random_range(0..100) as f64).collect(),
                        vec![1.0],
                    ]
                })
                .collect(),
        }
    }

    /// What a test vertex element should read back as.
    struct Expect {
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        scalars: Vec<(String, Vec<f32>)>,
        properties: Vec<String>,
    }

    /// A random vertex element: x y z of type `xyz`, optional normals, extra scalar properties
    /// of every type and (when `list`) a list property, in a random order.
    fn vertices(
        rng: &mut ChaCha8Rng,
        n: usize,
        xyz: Scalar,
        normals: bool,
        list: bool,
    ) -> (TElem, Expect) {
        let mut props = vec![TProp::S(xyz, "x"), TProp::S(xyz, "y"), TProp::S(xyz, "z")];
        if normals {
            props.extend([
                TProp::S(Scalar::F32, "nx"),
                TProp::S(Scalar::F32, "ny"),
                TProp::S(Scalar::F32, "nz"),
            ]);
        }
        let extras = [
            (Scalar::I8, "e_char"),
            (Scalar::U8, "red"),
            (Scalar::I16, "e_short"),
            (Scalar::U16, "e_ushort"),
            (Scalar::I32, "e_int"),
            (Scalar::U32, "e_uint"),
            (Scalar::F32, "e_float"),
            (Scalar::F64, "e_double"),
        ];
        props.extend(extras.iter().map(|&(s, n)| TProp::S(s, n)));
        if list {
            props.push(TProp::L(Scalar::U16, Scalar::F64, "e_list"));
        }
        // Fisher-Yates with our seeded RNG.
        for i in (1..props.len()).rev() {
            props.swap(i, rng.random_range(0..=i));
        }
        let rows: Vec<Vec<Vec<f64>>> = (0..n)
            .map(|_| {
                props
                    .iter()
                    .map(|p| match p {
                        TProp::S(_, name) if name.starts_with('n') => {
                            // Normal components, never all zero: at least 0.1 in magnitude.
                            let v: f32 = rng.random_range(0.1..1.0);
                            vec![if rng.random_bool(0.5) {
                                v as f64
                            } else {
                                -v as f64
                            }]
                        }
                        TProp::S(s, _) => vec![value(rng, *s)],
                        TProp::L(_, i, _) => (0..rng.random_range(0..4))
                            .map(|_| value(rng, *i))
                            .collect(),
                    })
                    .collect()
            })
            .collect();
        let idx = |name: &str| {
            props
                .iter()
                .position(|p| matches!(p, TProp::S(_, n) if *n == name))
                .unwrap()
        };
        let (x, y, z) = (idx("x"), idx("y"), idx("z"));
        let positions = rows.iter().map(|r| [r[x][0], r[y][0], r[z][0]]).collect();
        let normals = normals.then(|| {
            let (a, b, c) = (idx("nx"), idx("ny"), idx("nz"));
            rows.iter()
                .map(|r| {
                    let v = [r[a][0], r[b][0], r[c][0]];
                    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    [v[0] / l, v[1] / l, v[2] / l]
                })
                .collect()
        });
        let scalars = props
            .iter()
            .enumerate()
            .filter_map(|(k, p)| match p {
                TProp::S(_, name) if !["x", "y", "z", "nx", "ny", "nz"].contains(name) => Some((
                    name.to_string(),
                    rows.iter().map(|r| r[k][0] as f32).collect(),
                )),
                _ => None,
            })
            .collect();
        let properties = props
            .iter()
            .map(|p| match p {
                TProp::S(_, n) | TProp::L(_, _, n) => n.to_string(),
            })
            .collect();
        let el = TElem {
            name: "vertex",
            props,
            rows,
        };
        (
            el,
            Expect {
                positions,
                normals,
                scalars,
                properties,
            },
        )
    }

    fn check(c: &Cloud, e: &Expect, what: &str) {
        assert_eq!(c.info.count, e.positions.len(), "{what}");
        let origin = Aabb::of(&e.positions).unwrap().centre();
        assert_eq!(c.points.origin, origin, "{what}");
        for (i, p) in e.positions.iter().enumerate() {
            assert_eq!(c.points.positions[i], sub(*p, origin), "{what}: vertex {i}");
        }
        match (&c.points.normals, &e.normals) {
            (None, None) => {}
            (Some(got), Some(want)) => {
                for (i, (g, w)) in got.iter().zip(want).enumerate() {
                    for k in 0..3 {
                        assert!(
                            (g[k] - w[k]).abs() < 1e-15,
                            "{what}: normal {i}: {g:?} vs {w:?}"
                        );
                    }
                }
            }
            _ => panic!("{what}: normals presence differs"),
        }
        assert_eq!(c.info.has_normals, e.normals.is_some());
        assert_eq!(c.scalars, e.scalars, "{what}");
        assert_eq!(c.info.properties, e.properties, "{what}");
        assert!(c.info.header.as_deref().unwrap().ends_with("end_header\n"));
    }

    fn write_tmp(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> PathBuf {
        let f = dir.path().join(name);
        std::fs::write(&f, bytes).unwrap();
        f
    }

    #[test]
    fn every_encoding_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut case = 0;
        for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
            for xyz in [Scalar::F32, Scalar::F64] {
                for normals in [false, true] {
                    // 0: vertices only; 1: faces after; 2: faces and a fixed element before;
                    // 3: a list property inside the vertex element, faces after.
                    for layout in 0..4 {
                        case += 1;
                        let n = rng.random_range(1..60);
                        let (v, e) = vertices(&mut rng, n, xyz, normals, layout == 3);
                        let material = TElem {
                            name: "material",
                            props: vec![TProp::S(Scalar::U8, "r"), TProp::S(Scalar::F32, "shine")],
                            rows: vec![vec![vec![3.0], vec![0.5]]; 2],
                        };
                        let elems = match layout {
                            0 => vec![v],
                            1 | 3 => vec![v, faces(&mut rng, 7, Scalar::U8)],
                            _ => vec![material, faces(&mut rng, 5, Scalar::I32), v],
                        };
                        let bytes = encode(enc, &elems, case % 2 == 0);
                        let what =
                            format!("{} {xyz:?} normals={normals} layout={layout}", enc.name());
                        let f = write_tmp(&dir, &format!("c{case}.ply"), &bytes);
                        let c = read_cloud(&f).unwrap_or_else(|err| panic!("{what}: {err}"));
                        check(&c, &e, &what);
                        assert_eq!(c.info.format, format!("PLY {}", enc.name()));
                    }
                }
            }
        }
    }

    #[test]
    fn many_blocks_decode_in_parallel_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let n = 3 * BLOCK + 17;
        for enc in [Encoding::Le, Encoding::Be] {
            let (v, e) = vertices(&mut rng, n, Scalar::F32, true, false);
            let f = write_tmp(&dir, "big.ply", &encode(enc, &[v], false));
            check(&read_cloud(&f).unwrap(), &e, enc.name());
        }
    }

    /// The framed fast path falls back to the plain check when a value is bad, so the error
    /// names the lowest bad vertex (positions before normals) wherever it lies among blocks.
    #[test]
    fn bad_values_in_many_blocks_name_the_first_bad_vertex() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = 3 * BLOCK + 5;
        let col = |v: &TElem, name: &str| {
            v.props
                .iter()
                .position(|p| matches!(p, TProp::S(_, m) if *m == name))
                .unwrap()
        };
        // (vertex, property, value) to plant; the expected vertex and reason.
        let cases: [(&[(usize, &str, f64)], usize, &str); 5] = [
            (
                &[
                    (5, "nx", 0.0),
                    (5, "ny", 0.0),
                    (5, "nz", 0.0),
                    (2 * BLOCK + 3, "y", f64::NAN),
                ],
                2 * BLOCK + 3,
                "coordinate y is NaN",
            ),
            (
                &[
                    (2 * BLOCK, "nz", f64::INFINITY),
                    (BLOCK + 1, "nx", 0.0),
                    (BLOCK + 1, "ny", 0.0),
                    (BLOCK + 1, "nz", 0.0),
                ],
                BLOCK + 1,
                "zero-length normal",
            ),
            (
                &[(3 * BLOCK + 4, "nx", f64::NAN)],
                3 * BLOCK + 4,
                "normal nx is NaN",
            ),
            (
                &[(10, "x", f64::NEG_INFINITY), (0, "x", f64::NEG_INFINITY)],
                0,
                "coordinate x is -inf",
            ),
            (
                &[(n - 1, "z", f64::INFINITY)],
                n - 1,
                "coordinate z is +inf",
            ),
        ];
        for enc in [Encoding::Le, Encoding::Be] {
            for xyz in [Scalar::F32, Scalar::F64] {
                for (plant, at, reason) in cases {
                    let (mut v, _) = vertices(&mut rng, n, xyz, true, false);
                    for &(i, name, value) in plant {
                        let k = col(&v, name);
                        v.rows[i][k] = vec![value];
                    }
                    let bytes = encode(enc, &[v], false);
                    let body = bytes
                        .windows(11)
                        .position(|w| w == b"end_header\n")
                        .unwrap()
                        + 11;
                    let stride = (bytes.len() - body) / n;
                    let msg = err_of(&bytes);
                    let want = format!(": vertex {at} (byte {}): {reason}", body + at * stride);
                    assert!(
                        msg.ends_with(&want),
                        "{} {xyz:?}: {msg} (want {want})",
                        enc.name()
                    );
                }
            }
        }
    }

    #[test]
    fn crlf_ascii_fixture_with_faces_before_vertices() {
        let c = read_cloud(&fixture("good_ascii_crlf.ply")).unwrap();
        let abs: Vec<Vec3> = (0..c.info.count).map(|i| c.points.absolute(i)).collect();
        assert_eq!(abs, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]);
        assert_eq!(
            c.scalars,
            vec![("quality".to_string(), vec![7.0, 8.0, 9.0])]
        );
        assert_eq!(c.info.properties, ["x", "y", "z", "quality"]);
    }

    // -- malformed input --------------------------------------------------------------

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(name)
    }

    /// The error for fixture `name`, checked to name the file and `location`.
    fn fixture_error(name: &str, location: &str, reason: &str) {
        let err = read_cloud(&fixture(name)).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(name), "{msg}");
        assert!(
            msg.contains(&format!(": {location}: ")),
            "{name}: want location `{location}` in: {msg}"
        );
        assert!(msg.contains(reason), "{name}: want `{reason}` in: {msg}");
    }

    #[test]
    fn malformed_fixtures_are_reported_where_they_are() {
        fixture_error("bad_magic.ply", "line 1", "not a PLY file");
        fixture_error(
            "bad_no_end_header.ply",
            "line 7",
            "end of file inside the header",
        );
        fixture_error("bad_type.ply", "line 4", "unknown property type `flaot`");
        fixture_error(
            "bad_missing_y.ply",
            "line 4",
            "element `vertex` has no property `y`",
        );
        fixture_error(
            "bad_partial_normals.ply",
            "line 3",
            "normal component(s) nx ny but not all",
        );
        fixture_error("bad_nan.ply", "vertex 2 (line 10)", "coordinate y is NaN");
        fixture_error(
            "bad_zero_normal.ply",
            "vertex 1 (line 14)",
            "zero-length normal",
        );
        fixture_error("bad_empty.ply", "header", "the cloud has no points");
        fixture_error(
            "bad_ascii_short.ply",
            "line 11",
            "unexpected end of file: header declares 4 `vertex` elements but the file ends after 3",
        );
        fixture_error(
            "bad_ascii_long.ply",
            "line 10",
            "extra data after the last element",
        );
        fixture_error(
            "bad_ascii_token.ply",
            "line 9",
            "`vertex` 1: `abc` is not a number (property `y`)",
        );
        fixture_error(
            "bad_ascii_few_values.ply",
            "line 9",
            "too few values (property `z` is missing)",
        );
        let err = read_cloud(&fixture("bad_format.ply")).unwrap_err();
        assert!(matches!(err, Error::UnsupportedFormat { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("bad_format.ply") && msg.contains("line 2: PLY encoding"),
            "{msg}"
        );
    }

    fn xyz_elem(n: usize) -> TElem {
        TElem {
            name: "vertex",
            props: vec![
                TProp::S(Scalar::F32, "x"),
                TProp::S(Scalar::F32, "y"),
                TProp::S(Scalar::F32, "z"),
            ],
            rows: (0..n)
                .map(|i| vec![vec![i as f64], vec![1.0], vec![2.0]])
                .collect(),
        }
    }

    fn err_of(bytes: &[u8]) -> String {
        let dir = tempfile::tempdir().unwrap();
        let f = write_tmp(&dir, "gen.ply", bytes);
        let msg = read_cloud(&f).unwrap_err().to_string();
        assert!(msg.contains("gen.ply"), "{msg}");
        msg
    }

    #[test]
    fn truncated_binary_vertex_body() {
        for enc in [Encoding::Le, Encoding::Be] {
            let bytes = encode(enc, &[xyz_elem(1000)], false);
            let msg = err_of(&bytes[..bytes.len() - 10]);
            assert!(
                msg.contains(": vertex 999: truncated: header declares 1000 vertices (12000 bytes of body) but the file holds 11990"),
                "{msg}"
            );
        }
    }

    #[test]
    fn truncated_face_list_after_vertices() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let bytes = encode(
            Encoding::Le,
            &[xyz_elem(10), faces(&mut rng, 20, Scalar::U8)],
            false,
        );
        let msg = err_of(&bytes[..bytes.len() - 2]);
        assert!(
            msg.contains(": face 19 (byte ")
                && msg.contains("truncated: header declares 20 `face` elements"),
            "{msg}"
        );
    }

    #[test]
    fn trailing_bytes_are_rejected() {
        let mut bytes = encode(Encoding::Le, &[xyz_elem(10)], false);
        let end = bytes.len();
        bytes.extend_from_slice(&[0; 5]);
        let msg = err_of(&bytes);
        assert!(
            msg.contains(&format!(
                ": byte {end}: 5 unexpected bytes after the last element `vertex`"
            )),
            "{msg}"
        );
    }

    #[test]
    fn negative_list_count_is_rejected() {
        let f = TElem {
            name: "face",
            props: vec![TProp::L(Scalar::I8, Scalar::I32, "vertex_indices")],
            rows: vec![vec![vec![]]],
        };
        let mut bytes = encode(Encoding::Le, &[xyz_elem(2), f], false);
        *bytes.last_mut().unwrap() = 0xff; // count -1
        let msg = err_of(&bytes);
        assert!(
            msg.contains(": face 0 (byte ") && msg.contains("negative length -1"),
            "{msg}"
        );
    }

    #[test]
    fn nan_in_binary_names_vertex_and_byte() {
        let mut v = xyz_elem(5);
        v.rows[3][2] = vec![f64::NAN];
        let bytes = encode(Encoding::Be, &[v], false);
        let start = bytes.len() - 60;
        let msg = err_of(&bytes);
        assert!(
            msg.contains(&format!(
                ": vertex 3 (byte {}): coordinate z is NaN",
                start + 36
            )),
            "{msg}"
        );
    }

    #[test]
    fn huge_declared_counts_fail_cleanly() {
        for enc in [Encoding::Ascii, Encoding::Le] {
            let bytes = encode(enc, &[xyz_elem(3)], false);
            let text =
                String::from_utf8_lossy(&bytes).replace("vertex 3", "vertex 18446744073709551615");
            let msg = err_of(text.as_bytes());
            assert!(
                msg.contains("truncated") || msg.contains("unexpected end of file"),
                "{msg}"
            );
        }
    }

    #[test]
    fn header_errors() {
        let base = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
        let cases = [
            (
                base.replace("format ascii 1.0\n", ""),
                "header: no `format` line",
            ),
            (base.replace("1.0", "2.0"), "line 2: PLY version `2.0`"),
            (
                base.replace("vertex 1", "vertex -1"),
                "line 3: element count `-1` is not a number",
            ),
            (
                base.replace("property float z", "property float z\nproperty float z"),
                "line 7: element `vertex` declares property `z` twice",
            ),
            (
                base.replace("element vertex 1\n", "property float w\nelement vertex 1\n"),
                "line 3: `property` before any `element`",
            ),
            (
                base.replace("property float z", "property list uchar float z"),
                "line 3: vertex property `z` is a list",
            ),
            (
                base.replace("property float z", "property list float int z"),
                "line 6: list count type must be an integer",
            ),
            (
                base.replace("property float z", "property list uchar z"),
                "line 6: malformed `property` line",
            ),
            (
                base.replace("comment", "")
                    .replace("end_header", "elem x 1\nend_header"),
                "line 7: unexpected header line `elem ...`",
            ),
            (
                base.replace("element vertex 1", "element point 1"),
                "header: no `vertex` element",
            ),
            (
                base.replace(
                    "end_header",
                    "element vertex 1\nproperty float x\nend_header",
                ),
                "line 7: second `vertex` element",
            ),
            (
                base.replace("end_header", "element nothing 4\nend_header"),
                "line 7: element `nothing` has 4 records but no properties",
            ),
        ];
        for (text, want) in cases {
            let msg = err_of(text.as_bytes());
            assert!(msg.contains(want), "want `{want}` in: {msg}");
        }
    }

    // -- writer -------------------------------------------------------------------------

    #[test]
    fn writer_header_is_standard() {
        let p = [[0.0; 3]; 2];
        let n = [[0.0, 0.0, 1.0]; 2];
        let d = [1.5f32, 2.0];
        let l = [1, 2];
        let c = [[1, 2, 3], [4, 5, 6]];
        let f = [[0, 1, 1]];
        let data = PlyData {
            positions: &p,
            double: true,
            normals: Some(&n),
            scalars: vec![("scalar_distance", &d)],
            ints: vec![("label", &l)],
            colors: Some(&c),
            faces: Some(&f),
            comments: vec!["made by\nmedial-stream".into()],
        };
        assert_eq!(
            data.header(),
            "ply\nformat binary_little_endian 1.0\ncomment made by medial-stream\n\
             element vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
             property float nx\nproperty float ny\nproperty float nz\n\
             property float scalar_distance\nproperty int label\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\n\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        );
    }

    #[test]
    fn writer_output_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for (n, double) in [(5, false), (2 * BLOCK + 3, true), (300, true)] {
            let pos: Vec<Vec3> = (0..n)
                .map(|_| {
                    [
                        rng.random_range(-1e6..1e6),
                        rng.random_range(0.0..1.0),
                        rng.random_range(4e6..4.1e6),
                    ]
                })
                .collect();
            let nor: Vec<Vec3> = (0..n)
                .map(|_| {
                    let v = [
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        0.5f64,
                    ];
                    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    [v[0] / l, v[1] / l, v[2] / l]
                })
                .collect();
            let dist: Vec<f32> = (0..n).map(|_| rng.random()).collect();
            let label: Vec<i32> = (0..n).map(|_| rng.random_range(-5..1000)).collect();
            let col: Vec<[u8; 3]> = (0..n).map(|_| rng.random()).collect();
            let tri: Vec<[u32; 3]> = (0..n / 2).map(|_| [0, 1, (n - 1) as u32]).collect();
            let data = PlyData {
                positions: &pos,
                double,
                normals: Some(&nor),
                scalars: vec![("scalar_distance", &dist)],
                ints: vec![("label", &label)],
                colors: Some(&col),
                faces: Some(&tri),
                comments: vec!["test".into()],
            };
            let f = dir.path().join("out.ply");
            write_ply(&f, &data).unwrap();
            assert!(!crate::io::atomic::temp_path(&f).exists());
            let c = read_cloud(&f).unwrap();
            assert_eq!(c.info.count, n);
            for i in 0..n {
                let want = if double {
                    pos[i]
                } else {
                    pos[i].map(|v| v as f32 as f64)
                };
                let got = c.points.absolute(i);
                for k in 0..3 {
                    // absolute() re-adds the origin: one rounding of the sum at most.
                    assert!(
                        (got[k] - want[k]).abs() <= 1e-9 * want[k].abs().max(1.0),
                        "vertex {i}"
                    );
                }
                let g = c.points.normals.as_ref().unwrap()[i];
                for k in 0..3 {
                    assert!((g[k] - nor[i][k]).abs() < 1e-6, "normal {i}");
                }
            }
            let names: Vec<&str> = c.scalars.iter().map(|(s, _)| s.as_str()).collect();
            assert_eq!(names, ["scalar_distance", "label", "red", "green", "blue"]);
            assert_eq!(c.scalars[0].1, dist);
            assert_eq!(
                c.scalars[1].1,
                label.iter().map(|&v| v as f32).collect::<Vec<_>>()
            );
            for k in 0..3 {
                assert_eq!(
                    c.scalars[2 + k].1,
                    col.iter().map(|c| c[k] as f32).collect::<Vec<_>>()
                );
            }
        }
    }

    #[test]
    fn writer_positions_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]];
        let f = dir.path().join("p.ply");
        write_ply(&f, &PlyData::new(&p)).unwrap();
        let c = read_cloud(&f).unwrap();
        assert_eq!(c.info.properties, ["x", "y", "z"]);
        assert_eq!((0..2).map(|i| c.points.absolute(i)).collect::<Vec<_>>(), p);
        assert_eq!(
            std::fs::metadata(&f).unwrap().len(),
            c.info.header.unwrap().len() as u64 + 24
        );
    }

    #[test]
    #[should_panic(expected = "one value per vertex")]
    fn writer_asserts_lengths() {
        let p = [[0.0; 3]; 2];
        let d = [1.0f32];
        let data = PlyData {
            scalars: vec![("s", &d)],
            ..PlyData::new(&p)
        };
        let _ = write_ply(Path::new("/nonexistent/never.ply"), &data);
    }

    // -- meshes -------------------------------------------------------------------------

    /// Polygons and the triangles `read_mesh` must make of them (fans from the first index).
    fn polygons(rng: &mut ChaCha8Rng, n: usize, vertices: usize) -> (Vec<Vec<f64>>, Vec<[u32; 3]>) {
        let mut polys = Vec::new();
        let mut tris = Vec::new();
        for _ in 0..n {
            let len = rng.random_range(3..7);
            let p: Vec<u32> = (0..len)
                .map(|_| rng.random_range(0..vertices as u32))
                .collect();
            for k in 1..len - 1 {
                tris.push([p[0], p[k], p[k + 1]]);
            }
            polys.push(p.iter().map(|&i| i as f64).collect());
        }
        (polys, tris)
    }

    fn mesh_file(
        enc: Encoding,
        before: bool,
        count: Scalar,
        item: Scalar,
        name: &'static str,
    ) -> (Vec<u8>, Mesh) {
        let mut rng = ChaCha8Rng::seed_from_u64(count as u64 * 31 + item as u64);
        let (v, e) = vertices(&mut rng, 40, Scalar::F64, true, false);
        let (polys, tris) = polygons(&mut rng, 25, 40);
        let f = TElem {
            name: "face",
            props: vec![
                TProp::S(Scalar::U8, "flags"),
                TProp::L(count, item, name),
                TProp::L(Scalar::U8, Scalar::F32, "texcoord"),
            ],
            rows: polys
                .into_iter()
                .map(|p| vec![vec![2.0], p, vec![0.25, 0.5]])
                .collect(),
        };
        let edges = TElem {
            name: "edge",
            props: vec![
                TProp::S(Scalar::I32, "vertex1"),
                TProp::S(Scalar::I32, "vertex2"),
            ],
            rows: vec![vec![vec![0.0], vec![1.0]]; 3],
        };
        let elems = if before {
            vec![f, edges, v]
        } else {
            vec![v, edges, f]
        };
        let want = Mesh {
            vertices: e.positions,
            faces: tris,
        };
        (encode(enc, &elems, false), want)
    }

    fn mesh_err(bytes: &[u8]) -> String {
        let dir = tempfile::tempdir().unwrap();
        let f = write_tmp(&dir, "mesh.ply", bytes);
        let msg = read_mesh(&f).unwrap_err().to_string();
        assert!(msg.contains("mesh.ply") && !msg.contains('\n'), "{msg}");
        msg
    }

    #[test]
    fn mesh_round_trips_with_write_ply() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pos: Vec<Vec3> = (0..500)
            .map(|_| {
                [
                    rng.random_range(-5.0..5.0),
                    rng.random(),
                    rng.random_range(1e3..1e4),
                ]
            })
            .collect();
        let faces: Vec<[u32; 3]> = (0..900)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(0..500)))
            .collect();
        let nor = vec![[0.0, 0.0, 1.0]; pos.len()];
        let f = dir.path().join("m.ply");
        write_ply(
            &f,
            &PlyData {
                double: true,
                normals: Some(&nor),
                faces: Some(&faces),
                ..PlyData::new(&pos)
            },
        )
        .unwrap();
        let m = read_mesh(&f).unwrap();
        assert_eq!(
            m,
            Mesh {
                vertices: pos,
                faces
            }
        );
    }

    #[test]
    fn mesh_every_encoding_and_index_type_with_polygons() {
        let dir = tempfile::tempdir().unwrap();
        let types = [
            (Scalar::U8, Scalar::I32, "vertex_indices"),
            (Scalar::I8, Scalar::U16, "vertex_index"),
            (Scalar::U16, Scalar::U32, "vertex_indices"),
            (Scalar::I32, Scalar::U8, "vertex_index"),
            (Scalar::U32, Scalar::I16, "vertex_indices"),
        ];
        for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
            for (case, &(count, item, name)) in types.iter().enumerate() {
                let (bytes, want) = mesh_file(enc, case % 2 == 1, count, item, name);
                let f = write_tmp(&dir, "m.ply", &bytes);
                let what = format!("{} {count:?} {item:?} {name}", enc.name());
                let m = read_mesh(&f).unwrap_or_else(|e| panic!("{what}: {e}"));
                assert_eq!(m, want, "{what}");
                // The same file still reads as a cloud.
                assert_eq!(read_cloud(&f).unwrap().info.count, 40, "{what}");
            }
        }
    }

    #[test]
    fn mesh_quads_become_two_triangles_each() {
        let text = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n\
                    property float z\nelement face 2\nproperty list uchar uint vertex_indices\n\
                    end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 4 1\n";
        let dir = tempfile::tempdir().unwrap();
        let m = read_mesh(&write_tmp(&dir, "q.ply", text.as_bytes())).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 4, 1]]);
        assert_eq!(m.vertices[2], [1.0, 1.0, 0.0]);
        assert!((m.area() - 1.5).abs() < 1e-12);
    }

    #[test]
    fn mesh_errors_name_the_face() {
        let bad = |enc: Encoding, face: usize, indices: Vec<f64>, item: Scalar| {
            let f = TElem {
                name: "face",
                props: vec![TProp::L(Scalar::U8, item, "vertex_indices")],
                rows: (0..6)
                    .map(|r| {
                        vec![if r == face {
                            indices.clone()
                        } else {
                            vec![0.0, 1.0, 2.0]
                        }]
                    })
                    .collect(),
            };
            mesh_err(&encode(enc, &[xyz_elem(10), f], false))
        };
        for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
            let at = |face: usize| match enc {
                // Header: 10 lines, then 10 vertex lines.
                Encoding::Ascii => format!(": line {}: `face` {face}: ", 21 + face),
                _ => format!(": face {face} (byte "),
            };
            let msg = bad(enc, 3, vec![0.0, 10.0, 2.0], Scalar::I32);
            assert!(
                msg.contains(&at(3))
                    && msg.contains("vertex index 10 out of range (the file has 10 vertices)"),
                "{msg}"
            );
            let msg = bad(enc, 4, vec![0.0, -1.0, 2.0, 3.0], Scalar::I16);
            assert!(
                msg.contains(&at(4)) && msg.contains("vertex index -1 out of range"),
                "{msg}"
            );
            let msg = bad(enc, 2, vec![5.0, 6.0], Scalar::U32);
            assert!(
                msg.contains(&at(2)) && msg.contains("2 vertex indices (a face needs at least 3)"),
                "{msg}"
            );
            let msg = bad(enc, 0, vec![], Scalar::U8);
            assert!(
                msg.contains(&at(0)) && msg.contains("0 vertex indices"),
                "{msg}"
            );
        }
        // Truncated binary face body.
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let (polys, _) = polygons(&mut rng, 8, 10);
        let f = TElem {
            name: "face",
            props: vec![TProp::L(Scalar::U8, Scalar::I32, "vertex_indices")],
            rows: polys.into_iter().map(|p| vec![p]).collect(),
        };
        let bytes = encode(Encoding::Be, &[xyz_elem(10), f.clone()], false);
        let msg = mesh_err(&bytes[..bytes.len() - 3]);
        assert!(
            msg.contains(": face 7 (byte ")
                && msg.contains("truncated: header declares 8 `face` elements"),
            "{msg}"
        );
        let bytes = encode(Encoding::Ascii, &[xyz_elem(10), f], false);
        let last_line = bytes[..bytes.len() - 1]
            .iter()
            .rposition(|&b| b == b'\n')
            .unwrap();
        let msg = mesh_err(&bytes[..last_line + 1]);
        assert!(
            msg.contains("unexpected end of file: header declares 8 `face` elements"),
            "{msg}"
        );
        // Header problems.
        let msg = mesh_err(&encode(Encoding::Le, &[xyz_elem(3)], false));
        assert!(msg.contains(": header: no `face` element"), "{msg}");
        let f = |props| TElem {
            name: "face",
            props,
            rows: vec![],
        };
        let msg = mesh_err(&encode(
            Encoding::Le,
            &[
                xyz_elem(3),
                f(vec![TProp::L(Scalar::U8, Scalar::I32, "corners")]),
            ],
            false,
        ));
        assert!(
            msg.contains(": line 8: element `face` has no property `vertex_indices`"),
            "{msg}"
        );
        let msg = mesh_err(&encode(
            Encoding::Le,
            &[
                xyz_elem(3),
                f(vec![TProp::L(Scalar::U8, Scalar::F32, "vertex_indices")]),
            ],
            false,
        ));
        assert!(msg.contains("holds non-integer items"), "{msg}");
        let msg = mesh_err(&encode(
            Encoding::Le,
            &[xyz_elem(3), f(vec![TProp::S(Scalar::I32, "vertex_index")])],
            false,
        ));
        assert!(msg.contains("is a scalar, expected a list"), "{msg}");
        // An ascii index written as a fraction.
        let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                    property float z\nelement face 1\nproperty list uchar int vertex_indices\n\
                    end_header\n0 0 0\n1 0 0\n1 1 0\n3 0 1.5 2\n";
        let msg = mesh_err(text.as_bytes());
        assert!(
            msg.contains(": line 13: `face` 0: `1.5` is not a whole number, as `int` needs"),
            "{msg}"
        );
    }

    #[test]
    fn mesh_reader_on_the_cloud_fixtures() {
        // The CRLF fixture's second face is empty: a cloud (faces skipped) but not a mesh.
        let msg = read_mesh(&fixture("good_ascii_crlf.ply"))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("good_ascii_crlf.ply: line 13: `face` 1: 0 vertex indices"),
            "{msg}"
        );
        assert_eq!(
            read_cloud(&fixture("good_ascii_crlf.ply"))
                .unwrap()
                .info
                .count,
            3
        );
    }

    /// The developer set's ground-truth meshes (`../shared/data` or `/work/shared/data`; the
    /// test passes with a notice when neither exists).
    #[test]
    fn shared_ground_truth_meshes_read() {
        let roots = [
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
            PathBuf::from("/work/shared/data"),
        ];
        let Some(root) = roots.iter().find(|r| r.join("hand_mesh.ply").exists()) else {
            eprintln!("shared data set not found: skipped");
            return;
        };
        for (name, v, f) in [
            ("hand_mesh.ply", 7_993, 15_982),
            ("camel_mesh.ply", 9_770, 19_536),
            ("bunny_zipper_mesh.ply", 34_834, 69_451),
        ] {
            let m = read_mesh(&root.join(name)).unwrap();
            assert_eq!((m.vertices.len(), m.faces.len()), (v, f), "{name}");
            m.validate().unwrap();
        }
        let m = read_mesh(&root.join("hand_mesh.ply")).unwrap();
        assert!(m.edge_manifold_report().is_closed_oriented_manifold());
        assert_eq!(m.genus(), vec![Some(0)]);
        assert!(m.volume() > 0.0);
    }

    // -- robustness ---------------------------------------------------------------------

    #[test]
    fn never_panics_on_mutated_or_truncated_files() {
        use proptest::prelude::*;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let bases: Vec<Vec<u8>> = [Encoding::Ascii, Encoding::Le, Encoding::Be]
            .into_iter()
            .map(|enc| {
                let (v, _) = vertices(&mut rng, 6, Scalar::F32, true, enc == Encoding::Be);
                let before = faces(&mut rng, 2, Scalar::U16);
                let after = faces(&mut rng, 3, Scalar::U8);
                encode(enc, &[before, v, after], false)
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("fuzz.ply");
        let edit = (
            any::<prop::sample::Index>(),
            prop_oneof![
                any::<u8>(),
                Just(b'\n'),
                Just(b' '),
                Just(b'0'),
                Just(b'9'),
                Just(0xff),
                Just(0),
            ],
        );
        proptest!(ProptestConfig::with_cases(300), |(
            which in 0..3usize,
            edits in proptest::collection::vec(edit, 0..6),
            cut in any::<prop::sample::Index>(),
            truncate in any::<bool>(),
        )| {
            let mut bytes = bases[which].clone();
            for (at, b) in &edits {
                let i = at.index(bytes.len());
                bytes[i] = *b;
            }
            if truncate {
                bytes.truncate(cut.index(bytes.len() + 1));
            }
            std::fs::write(&f, &bytes).unwrap();
            let _ = read_cloud(&f);
        });
    }
}

#[cfg(test)]
mod throughput {
    use super::*;
    use std::time::Instant;

    /// Not a pass/fail test: prints decode throughput for a 2M-point float xyz+normals file
    /// from the page cache. Run it optimised:
    /// `cargo test --release --lib io::ply::throughput -- --ignored --nocapture`.
    #[test]
    #[ignore = "throughput report, run in an optimised build"]
    fn report_decode_throughput() {
        let n = 2_000_000;
        let pos: Vec<Vec3> = (0..n)
            .map(|i| {
                let t = i as f64 * 1e-3;
                [t.sin(), t.cos(), t * 1e-3]
            })
            .collect();
        let nor: Vec<Vec3> = pos.iter().map(|p| [p[0], p[1], 0.0]).collect();
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("big.ply");
        write_ply(
            &f,
            &PlyData {
                normals: Some(&nor),
                ..PlyData::new(&pos)
            },
        )
        .unwrap();
        let size = std::fs::metadata(&f).unwrap().len() as f64;
        let mb = |secs: f64| size / secs / 1e6;
        let best = |mut run: Box<dyn FnMut()>| {
            run(); // warm the page cache
            (0..5)
                .map(|_| {
                    let t = Instant::now();
                    run();
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let bytes = super::super::load(&f).unwrap();
        let decode = best(Box::new(|| {
            let h = parse_header(&f, &bytes).unwrap();
            let plan = Plan::new(&f, &h.elements[h.vertex]).unwrap();
            let (c, _) = decode_binary::<false>(&f, &bytes, &h, &plan, None).unwrap();
            assert_eq!(c.positions.len(), n);
        }));
        let h = parse_header(&f, &bytes).unwrap();
        let plan = Plan::new(&f, &h.elements[h.vertex]).unwrap();
        let (mut c, _) = decode_binary::<false>(&f, &bytes, &h, &plan, None).unwrap();
        let touch = best(Box::new(|| {
            let mut v = vec![[0.0f64; 3]; 2 * n];
            v.par_chunks_mut(BLOCK)
                .for_each(|c| c.iter_mut().for_each(|p| p[0] = 1.0));
            assert_eq!(v[5][0], 1.0);
        }));
        let m = super::super::load(&f).unwrap();
        let scan = best(Box::new(|| {
            let s: u64 = m
                .par_chunks(1 << 16)
                .map(|c| c.iter().step_by(64).map(|&b| b as u64).sum::<u64>())
                .sum();
            assert!(s > 0);
        }));
        eprintln!("allocate+touch 96 MB: {touch:.3} s; touch mmap: {scan:.3} s");
        let check = best(Box::new(|| {
            validate::check_points(&f, &c.positions, c.normals.as_deref_mut(), |i| {
                i.to_string()
            })
            .unwrap();
        }));
        eprintln!("check_points alone: {check:.3} s");
        let parsed = best(Box::new(|| {
            parse(&f, &bytes).unwrap();
        }));
        let full = best(Box::new(|| {
            crate::io::read_cloud(&f).unwrap();
        }));
        eprintln!(
            "{size:.0} bytes, {} threads: decode {:.0} MB/s ({decode:.3} s), + validation {:.0} \
             MB/s, read_cloud (map, decode, validate, recentre) {:.0} MB/s ({full:.3} s)",
            rayon::current_num_threads(),
            mb(decode),
            mb(parsed),
            mb(full)
        );
    }
}
