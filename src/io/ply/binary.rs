//! Binary bodies (either byte order): fixed-size records decoded in parallel blocks, variable ones walked.

use super::*;

/// Records per parallel work item.
pub(super) const BLOCK: usize = 1 << 14;

/// Decode the vertex element of a binary body and walk the others; the `face` element goes
/// to `faces` when given, every other element is skipped.
pub(super) fn decode_binary<const BE: bool>(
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
    trailing_bytes(path, bytes, h, pos)?;
    Ok(out.expect("the header has a vertex element"))
}

/// The error for bytes after the last element, which ends at `pos`.
pub(super) fn trailing_bytes(path: &Path, bytes: &[u8], h: &Header, pos: usize) -> Result<()> {
    if pos == bytes.len() {
        return Ok(());
    }
    let last = &h
        .elements
        .last()
        .expect("the header has a vertex element")
        .name;
    Err(Error::input(
        path,
        format!("byte {pos}"),
        format!(
            "{} unexpected bytes after the last element `{last}` (the header declares less \
             data than the file holds)",
            bytes.len() - pos
        ),
    ))
}

/// Bytes taken by fixed-size element `el` at `pos`, or the truncation error.
pub(super) fn fixed_span(
    path: &Path,
    bytes: &[u8],
    pos: usize,
    el: &Element,
    stride: usize,
) -> Result<usize> {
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
pub(super) enum Walk {
    /// The file ends inside the record.
    Truncated,
    /// A list count that is negative.
    BadCount(String, f64),
}

/// Walk one record of `el` starting at `pos`, storing its scalar values in `row` (by property
/// index) when given, and the items of list property `list.0` in `list.1` when given. Returns
/// the offset after the record.
pub(super) fn walk_record<const BE: bool>(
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

pub(super) fn walk_error(
    path: &Path,
    el: &Element,
    r: u64,
    start: usize,
    bytes: &[u8],
    e: Walk,
) -> Error {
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
pub(super) fn skip_binary<const BE: bool>(
    path: &Path,
    bytes: &[u8],
    pos: usize,
    el: &Element,
) -> Result<usize> {
    skip_binary_with::<BE>(path, bytes, pos, el, |_| {})
}

/// [`skip_binary`], calling `walked(offset)` after each record it has to walk (records with
/// lists; fixed-size records are skipped by arithmetic, without touching them).
pub(super) fn skip_binary_with<const BE: bool>(
    path: &Path,
    bytes: &[u8],
    mut pos: usize,
    el: &Element,
    mut walked: impl FnMut(usize),
) -> Result<usize> {
    if let Some(stride) = el.fixed_size() {
        return Ok(pos + fixed_span(path, bytes, pos, el, stride)?);
    }
    // Every record holds at least one byte (a list count), so this loop ends with the file.
    for r in 0..el.count {
        pos = walk_record::<BE>(bytes, pos, el, None, None)
            .map_err(|e| walk_error(path, el, r, pos, bytes, e))?;
        walked(pos);
    }
    Ok(pos)
}

/// Vertex records with list properties: walked one after the other.
pub(super) fn decode_variable<const BE: bool>(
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
pub(super) fn field(el: &Element, k: usize) -> (usize, Scalar) {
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
pub(super) fn read3<const BE: bool>(r: &[u8], f: &[(usize, Scalar); 3]) -> Vec3 {
    [
        f[0].1.read::<BE>(&r[f[0].0..]),
        f[1].1.read::<BE>(&r[f[1].0..]),
        f[2].1.read::<BE>(&r[f[2].0..]),
    ]
}

/// Fixed-size vertex records, `body.len() / stride` of them, decoded in parallel blocks.
pub(super) fn decode_fixed<const BE: bool>(
    body: &[u8],
    stride: usize,
    el: &Element,
    plan: &Plan,
) -> Columns {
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
pub(super) fn decode_extras<const BE: bool>(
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
pub(super) trait Triple: Copy + Send + Sync {
    fn get<const BE: bool>(&self, r: &[u8]) -> Vec3;
}

/// Any three scalar fields: `(offset, type)`.
#[derive(Clone, Copy)]
pub(super) struct AnyTriple([(usize, Scalar); 3]);

/// Three `float` fields at these offsets.
#[derive(Clone, Copy)]
pub(super) struct F32Triple(pub(super) [usize; 3]);

/// Three `double` fields at these offsets.
#[derive(Clone, Copy)]
pub(super) struct F64Triple(pub(super) [usize; 3]);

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
pub(super) enum Fields {
    F32(F32Triple),
    F64(F64Triple),
    Any(AnyTriple),
}

impl Fields {
    pub(super) fn of(f: [(usize, Scalar); 3]) -> Fields {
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
pub(super) fn block_box<const BE: bool, P: Triple>(b: &[u8], stride: usize, pf: P) -> (Aabb, bool) {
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
///    huge pages ([`crate::io::advise_huge_pages`]: the page faults of the fresh output were
///    40% of the read).
///
/// Returns `None` when some coordinate or normal is bad: the caller then decodes the plain
/// way and [`validate::check_points`] names the first bad vertex, exactly as before.
pub(super) fn decode_fixed_framed<const BE: bool>(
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
pub(super) fn framed<const BE: bool, P: Triple, N: Triple>(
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
    crate::io::advise_huge_pages(&mut positions);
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
    crate::io::advise_huge_pages(&mut normals);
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
