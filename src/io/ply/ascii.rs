//! ascii bodies: one record per line, values at the precision they are written.

use super::*;

/// Lines of `body` (split at `\n`; a final line without `\n` counts, an empty piece after the
/// last `\n` does not).
pub(super) fn body_lines(body: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut pos = 0;
    std::iter::from_fn(move || {
        let (line, next) = line_at(body, pos)?;
        pos = next;
        Some(line)
    })
}

pub(super) fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
}

/// A token for an error message: lossy UTF-8, at most 24 characters.
pub(super) fn show(t: &[u8]) -> String {
    let s = String::from_utf8_lossy(t);
    if s.chars().count() > 24 {
        format!("{}...", s.chars().take(24).collect::<String>())
    } else {
        s.into_owned()
    }
}

/// Decode the vertex element of an ascii body and check the others; the `face` element goes to
/// `faces` when given.
pub(super) fn decode_ascii(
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
                return Err(ended_early(path, line, el, r));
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
            return Err(extra_data(path, line));
        }
    }
    Ok(out.expect("the header has a vertex element"))
}

/// The file ended after `line` (the last line read), record `r` of `el` missing.
pub(super) fn ended_early(path: &Path, line: usize, el: &Element, r: u64) -> Error {
    line_err(
        path,
        line + 1,
        format!(
            "unexpected end of file: header declares {} `{}` elements but the file ends after {r}",
            el.count, el.name
        ),
    )
}

/// Line `line` holds data after the last element.
pub(super) fn extra_data(path: &Path, line: usize) -> Error {
    line_err(
        path,
        line,
        "extra data after the last element (the header declares fewer elements than the file \
         holds)",
    )
}

/// The line of `bytes` starting at byte `pos` (without its `\n`) and where the next starts,
/// `None` at the end: one step of [`body_lines`], by position.
pub(super) fn line_at(bytes: &[u8], pos: usize) -> Option<(&[u8], usize)> {
    if pos >= bytes.len() {
        return None;
    }
    let end = bytes[pos..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len(), |k| pos + k);
    Some((&bytes[pos..end], end + 1))
}

/// Parse record `r` of `el` from one ascii line into `row` (scalar values by property index),
/// and the items of list property `list.0` into `list.1` when given.
pub(super) fn parse_ascii_record(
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
