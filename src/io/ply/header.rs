//! The header: scalar types, elements and properties, and the parser every reader shares.

use super::*;

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Scalar {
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
    pub(super) fn parse(name: &str) -> Option<Scalar> {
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

    pub(super) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    pub(super) fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Why an ascii value `v` cannot be stored in this type, if it cannot: an integer type
    /// takes whole numbers in its range, `float` finite values up to `f32::MAX` (a larger one
    /// would become infinity). NaN and infinities written as such pass here; the cloud's
    /// validation rejects them where they matter.
    pub(super) fn misfit(self, v: f64) -> Option<String> {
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

    pub(super) fn name(self) -> &'static str {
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
    pub(super) fn read<const BE: bool>(self, b: &[u8]) -> f64 {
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
pub(super) enum Encoding {
    Ascii,
    Le,
    Be,
}

impl Encoding {
    pub(super) fn name(self) -> &'static str {
        match self {
            Encoding::Ascii => "ascii",
            Encoding::Le => "binary_little_endian",
            Encoding::Be => "binary_big_endian",
        }
    }
}

#[derive(Clone, Debug)]
pub(super) enum Kind {
    Scalar(Scalar),
    /// `list <count type> <item type>`.
    List(Scalar, Scalar),
}

#[derive(Clone, Debug)]
pub(super) struct Property {
    pub(super) name: String,
    pub(super) kind: Kind,
}

#[derive(Clone, Debug)]
pub(super) struct Element {
    pub(super) name: String,
    pub(super) count: u64,
    pub(super) props: Vec<Property>,
    /// Header line of the `element` declaration.
    pub(super) line: usize,
}

impl Element {
    /// Bytes per record when no property is a list.
    pub(super) fn fixed_size(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s.size()),
                Kind::List(..) => None,
            })
            .sum()
    }

    /// The smallest a record can be: lists may be empty but still hold their count.
    pub(super) fn min_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) | Kind::List(s, _) => s.size(),
            })
            .sum()
    }

    pub(super) fn prop(&self, name: &str) -> Option<usize> {
        self.props.iter().position(|p| p.name == name)
    }
}

#[derive(Debug)]
pub(super) struct Header {
    pub(super) encoding: Encoding,
    pub(super) elements: Vec<Element>,
    /// Index of the `vertex` element.
    pub(super) vertex: usize,
    /// Byte offset of the body.
    pub(super) body_start: usize,
    /// Number of header lines, `ply` through `end_header`.
    pub(super) lines: usize,
    pub(super) text: String,
}

pub(super) fn line_err(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::input(path, format!("line {line}"), reason)
}

/// Parse the header: `ply`, `format`, `element`, `property`, `comment`, `obj_info`,
/// `end_header`.
pub(super) fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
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
