//! LAS and LAZ (airborne and terrestrial LiDAR) through the `las` crate, LAZ decompression
//! included.
//!
//! **Reading.** Positions are read as `f64` (the crate applies each file's scale and offset);
//! LAS has no normals, so stage `normals` estimates them. Other attributes (intensity,
//! classification, colour) are listed in [`CloudInfo::properties`](super::CloudInfo) but not
//! read.
//!
//! **Writing back** ([`write_back`]): the input's point records are copied byte for byte —
//! every attribute, the scale, offset, CRS and other VLRs, the LAS version and point format —
//! and each record gains *extra bytes* (LAS 1.4's documented per-point fields, which PDAL,
//! laspy, CloudCompare and QGIS read by name): the run's part (`segment`), the classification
//! the input had (`input_classification`), and the fields the caller adds (distances,
//! normals). The part also becomes the record's classification when every part fits the
//! format's classification field (0–31 for point formats 0–5, 0–255 for 6–10); it is kept in
//! `segment` either way. [`write_new`] writes a LAS 1.4 file (point format 6) for a cloud that
//! did not come from LAS.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use ::las::{point::Format, Builder, PointDataBuilder, Transform, Vector, Vlr, Writer};

use super::stream::VertexBlock;
use super::{validate, Loaded};
use crate::data::{Column, PerPoint, PointSet, Vec3};
use crate::error::{Error, IoContext, Result};

/// Points per batch when writing: two buffers of this many records (in and out) of at most
/// [`MAX_RECORD`] bytes are what a writer holds besides its inputs.
#[cfg(not(test))]
pub const WRITE_BATCH: u64 = 1 << 16;
/// Unit tests write small batches, so that their files span several.
#[cfg(test)]
pub const WRITE_BATCH: u64 = 64;

/// Bytes of the longest record of a standard point format with our extra bytes and a few of
/// the input's: an estimate for memory plans, not a limit.
pub const MAX_RECORD: u64 = 256;

/// The point count a LAS/LAZ header declares (capped at what an uncompressed file's size can
/// hold, [`LasStream::len`]), and `false`: LAS carries no normals. `None` when the header
/// does not parse.
pub(crate) fn declared_points(path: &Path) -> Option<(u64, bool)> {
    LasStream::open(path).ok().map(|s| (s.declared, false))
}

/// Read a LAS or LAZ file whole: every block of [`LasStream`], collected.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let s = LasStream::open(path)?;
    let mut positions: Vec<Vec3> = Vec::with_capacity(s.capacity);
    s.for_each_block(|_, b| {
        positions.extend(b.positions);
        Ok(())
    })?;
    Ok(Loaded {
        positions,
        format: s.format(),
        properties: s.properties(),
        ..Default::default()
    })
}

/// Points decoded per block when streaming: a block holds its records (at most
/// [`MAX_RECORD`] bytes each) and their positions, under 20 MB.
#[cfg(not(test))]
const STREAM_BATCH: u64 = 1 << 16;
/// Unit tests use small blocks so that their clouds span several.
#[cfg(test)]
const STREAM_BATCH: u64 = 1000;

/// A LAS or LAZ file read a block of records at a time (stage `ingest`), or whole ([`read`],
/// the same code). The header is read when the stream is opened; each pass opens the file
/// again and decodes it in order (LAZ decompresses sequentially).
pub(crate) struct LasStream {
    path: std::path::PathBuf,
    /// The header's point count, capped at what an uncompressed file's size can hold.
    declared: u64,
    /// The points a whole read reserves room for: the count capped at what the file's size
    /// could hold uncompressed (a lying LAZ header reserves no more).
    capacity: usize,
    format: String,
    properties: Vec<String>,
}

impl LasStream {
    /// Read the header of `path`.
    ///
    /// # Errors
    /// [`Error::Io`]; a header the `las` crate refuses.
    pub(crate) fn open(path: &Path) -> Result<LasStream> {
        let file = File::open(path).at(path)?;
        let file_len = file.metadata().at(path)?.len();
        let reader = ::las::Reader::new(BufReader::new(file))
            .map_err(|e| Error::input(path, "header", e.to_string()))?;
        let header = reader.header();
        let format = header.point_format();
        let declared = header.number_of_points();
        let mut properties: Vec<String> = [
            "x",
            "y",
            "z",
            "intensity",
            "return_number",
            "number_of_returns",
            "classification",
            "scan_angle",
            "user_data",
            "point_source_id",
        ]
        .map(String::from)
        .to_vec();
        if format.has_gps_time {
            properties.push("gps_time".into());
        }
        if format.has_color {
            properties.extend(["red", "green", "blue"].map(String::from));
        }
        if format.has_nir {
            properties.push("nir".into());
        }
        let kind = if format.is_compressed { "LAZ" } else { "LAS" };
        let id = format
            .to_u8()
            .map_or_else(|_| "?".to_string(), |n| n.to_string());
        // A LAS record is at least 20 bytes: no honest header declares more points than that
        // allows (LAZ compresses, so it is only bounded by the decoder running out of data).
        let cap = if format.is_compressed {
            declared
        } else {
            declared.min(file_len / 20 + 1)
        };
        Ok(LasStream {
            path: path.to_path_buf(),
            declared: cap,
            capacity: usize::try_from(declared.min(file_len / 20 + 1)).unwrap_or(usize::MAX),
            format: format!("{kind} {} point format {id}", header.version()),
            properties,
        })
    }

    /// The points the header declares (a truncated file ends the pass with an error).
    pub(crate) fn len(&self) -> usize {
        usize::try_from(self.declared).unwrap_or(usize::MAX)
    }

    /// `LAS 1.2 point format 3`, `LAZ 1.4 point format 6` and the like.
    pub(crate) fn format(&self) -> String {
        self.format.clone()
    }

    /// The record's fields, as [`CloudInfo::properties`](super::CloudInfo) lists them.
    pub(crate) fn properties(&self) -> Vec<String> {
        self.properties.clone()
    }

    /// Call `f(first, block)` on consecutive blocks of points, in file order, each decoded
    /// and validated ([`validate::check_points`], naming the point).
    ///
    /// # Errors
    /// A header that declares no points; a record that does not decode; the first invalid
    /// point of the first block that has one; fewer records than the header declares; `f`'s
    /// errors.
    pub(crate) fn for_each_block(
        &self,
        mut f: impl FnMut(usize, VertexBlock) -> Result<()>,
    ) -> Result<()> {
        let path = &self.path;
        let file = File::open(path).at(path)?;
        let mut reader = ::las::Reader::new(BufReader::new(file))
            .map_err(|e| Error::input(path, "header", e.to_string()))?;
        let declared = reader.header().number_of_points();
        validate::non_empty(
            path,
            usize::from(declared > 0),
            "header",
            "number of point records is 0",
        )?;
        let mut records = PointDataBuilder::new().for_header(reader.header()).build();
        let mut done = 0u64;
        while done < declared {
            let got = reader
                .fill_points(STREAM_BATCH.min(declared - done), &mut records)
                .map_err(|e| {
                    Error::input(path, format!("point {done}"), format!("cannot decode: {e}"))
                })?;
            if got == 0 {
                break;
            }
            let positions: Vec<Vec3> = records
                .x()
                .zip(records.y())
                .zip(records.z())
                .map(|((x, y), z)| [x, y, z])
                .collect();
            let first = done as usize;
            validate::check_points(path, &positions, None, |i| format!("point {}", first + i))?;
            f(
                first,
                VertexBlock {
                    positions,
                    normals: None,
                    extras: vec![],
                    views: None,
                },
            )?;
            done += got;
        }
        if done < declared {
            return Err(Error::input(
                path,
                format!("point {done}"),
                format!("truncated: header declares {declared} points but the file holds {done}"),
            ));
        }
        Ok(())
    }
}

/// What the writers put in the header's "generating software" field.
const GENERATOR: &str = concat!("medial-stream ", env!("CARGO_PKG_VERSION"));

/// One "extra bytes" descriptor: LAS 1.4 R15 §2.6.2, in the VLR of user `LASF_Spec`,
/// record 4, one after another in the order of the bytes in each record.
const DESCRIPTOR_LEN: usize = 192;
const SPEC_USER: &str = "LASF_Spec";
const EXTRA_BYTES_RECORD: u16 = 4;

/// Per-point values of one extra-bytes field, LAS `float` (data type 9).
#[derive(Debug, Clone, Copy)]
pub enum Values<'a> {
    /// An `f32` per point or per working point.
    F32(PerPoint<'a, f32>),
    /// Component `axis` of a triple per point (a normal), written as `f32`.
    Axis {
        /// One triple per point.
        column: &'a Column<Vec3>,
        /// 0, 1 or 2.
        axis: usize,
    },
}

impl Values<'_> {
    fn data_type(&self) -> u8 {
        9
    }

    fn len(&self) -> usize {
        match self {
            Values::F32(v) => v.len(),
            Values::Axis { column, .. } => column.len(),
        }
    }

    /// Bytes per point: every kind is 4.
    const SIZE: usize = 4;

    fn put(&self, k: usize, out: &mut Vec<u8>) {
        let v = match self {
            Values::F32(v) => v.at(k),
            Values::Axis { column, axis } => column[k][*axis] as f32,
        };
        out.extend_from_slice(&v.to_le_bytes());
    }

    fn release(&self, start: usize, len: usize) {
        match self {
            Values::F32(v) => v.release(start, len),
            Values::Axis { column, .. } => column.release(start, len),
        }
    }
}

/// A named per-point field written as extra bytes.
#[derive(Debug, Clone)]
pub struct Field<'a> {
    /// Its name (at most 32 bytes; readers show it as the dimension's name).
    pub name: String,
    /// What it is (at most 32 bytes).
    pub description: String,
    /// One value per ingested point.
    pub values: Values<'a>,
}

/// What a written LAS file holds besides the points.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Written {
    /// Point records written.
    pub points: u64,
    /// Whether the classification holds the part (else it is the input's, unchanged).
    pub classification_is_segment: bool,
    /// The extra-bytes fields added, in record order.
    pub extra_bytes: Vec<String>,
}

fn las_error(path: &Path, location: impl Into<String>, e: ::las::Error) -> Error {
    Error::input(path, location, e.to_string())
}

/// Size in bytes of a field of an extra-bytes descriptor's data type; `None` when the type
/// is unknown. Types 11–30 are the deprecated 2- and 3-element arrays of types 1–10.
fn data_type_size(data_type: u8, options: u8) -> Option<usize> {
    let base = |t: u8| match t {
        1 | 2 => Some(1),
        3 | 4 => Some(2),
        5 | 6 | 9 => Some(4),
        7 | 8 | 10 => Some(8),
        _ => None,
    };
    match data_type {
        0 => Some(options as usize),
        1..=10 => base(data_type),
        11..=20 => base(data_type - 10).map(|s| 2 * s),
        21..=30 => base(data_type - 20).map(|s| 3 * s),
        _ => None,
    }
}

fn descriptor(data_type: u8, options: u8, name: &str, description: &str) -> [u8; DESCRIPTOR_LEN] {
    let mut d = [0u8; DESCRIPTOR_LEN];
    d[2] = data_type;
    d[3] = options;
    let put = |d: &mut [u8], text: &str| {
        let n = text.len().min(d.len());
        d[..n].copy_from_slice(&text.as_bytes()[..n]);
    };
    put(&mut d[4..36], name);
    put(&mut d[160..192], description);
    d
}

fn descriptor_name(d: &[u8]) -> String {
    let name = &d[4..36];
    let end = name.iter().position(|&b| b == 0).unwrap_or(name.len());
    String::from_utf8_lossy(&name[..end]).into_owned()
}

/// The extra-bytes VLR of a header with `existing` extra bytes per record, extended by
/// `ours` (data type, name, description): the input's descriptors kept; bytes they leave
/// undescribed described as "undocumented" (type 0) so that ours land at the right offset;
/// a name the input already uses gets a `_ms` suffix. Returns the names written.
fn extend_extra_bytes_vlr(
    vlrs: &mut Vec<Vlr>,
    evlrs: &mut Vec<Vlr>,
    existing: u16,
    ours: &[(u8, String, String)],
) -> Vec<String> {
    let is_ours = |v: &Vlr| v.user_id == SPEC_USER && v.record_id == EXTRA_BYTES_RECORD;
    let found = vlrs
        .iter()
        .position(is_ours)
        .map(|i| vlrs.remove(i))
        .or_else(|| evlrs.iter().position(is_ours).map(|i| evlrs.remove(i)));
    let mut data = found.map(|v| v.data).unwrap_or_default();
    let mut documented = Some(0usize);
    if data.len() % DESCRIPTOR_LEN == 0 {
        for d in data.chunks_exact(DESCRIPTOR_LEN) {
            documented = documented
                .zip(data_type_size(d[2], d[3]))
                .map(|(a, b)| a + b);
        }
    } else {
        documented = None;
    }
    let existing = existing as usize;
    match documented {
        Some(n) if n <= existing => {}
        _ => {
            tracing::warn!(
                "the input's extra-bytes descriptors do not match its records; they are \
                 replaced by one undocumented field of {existing} bytes"
            );
            data.clear();
        }
    }
    let mut left = existing - documented.filter(|&n| n <= existing).unwrap_or(0);
    while left > 0 {
        let n = left.min(u8::MAX as usize);
        data.extend_from_slice(&descriptor(
            0,
            n as u8,
            "undocumented",
            "kept from the input",
        ));
        left -= n;
    }
    let mut names: Vec<String> = data
        .chunks_exact(DESCRIPTOR_LEN)
        .map(descriptor_name)
        .collect();
    let mut written = vec![];
    for (data_type, name, description) in ours {
        let mut name = name.clone();
        while names.contains(&name) {
            name.push_str("_ms");
        }
        data.extend_from_slice(&descriptor(*data_type, 0, &name, description));
        names.push(name.clone());
        written.push(name);
    }
    vlrs.push(Vlr {
        user_id: SPEC_USER.into(),
        record_id: EXTRA_BYTES_RECORD,
        description: "Extra Bytes Record".into(),
        data,
    });
    written
}

/// The documented extra-bytes fields of a LAS header: name, data type (LAS 1.4 table 24) and
/// byte offset within the record's extra bytes, in record order. Undocumented bytes (type
/// 0) are skipped but counted.
pub fn extra_byte_fields(header: &::las::Header) -> Vec<(String, u8, usize)> {
    let Some(vlr) = header
        .all_vlrs()
        .find(|v| v.user_id == SPEC_USER && v.record_id == EXTRA_BYTES_RECORD)
    else {
        return vec![];
    };
    let mut at = 0;
    let mut out = vec![];
    for d in vlr.data.chunks_exact(DESCRIPTOR_LEN) {
        let Some(size) = data_type_size(d[2], d[3]) else {
            break;
        };
        if d[2] != 0 {
            out.push((descriptor_name(d), d[2], at));
        }
        at += size;
    }
    out
}

/// The extra-bytes fields every written file gains, in record order: the part (`segment`,
/// `u32`), the input's classification when the part replaces it (`u8`), then `fields`.
fn our_descriptors(input_classification: bool, fields: &[Field<'_>]) -> Vec<(u8, String, String)> {
    let mut ours = vec![(5u8, "segment".to_string(), "medial-stream part".to_string())];
    if input_classification {
        ours.push((
            1,
            "input_classification".into(),
            "classification of the input".into(),
        ));
    }
    ours.extend(
        fields
            .iter()
            .map(|f| (f.values.data_type(), f.name.clone(), f.description.clone())),
    );
    ours
}

/// Records encoded for the writer's format (`bytes`, the first of them point `first`),
/// written as one slab.
fn write_slab(
    w: &mut Writer<BufWriter<File>>,
    bytes: Vec<u8>,
    output: &Path,
    first: usize,
) -> Result<()> {
    let slab = PointDataBuilder::new()
        .for_header(w.header())
        .build_from_bytes(bytes)
        .map_err(|e| las_error(output, format!("point {first}"), e))?;
    w.write_points(&slab)
        .map_err(|e| las_error(output, format!("point {first}"), e))
}

/// Close the writer (header counts and bounds patched in) and hand back its file, flushed.
fn finish(w: Writer<BufWriter<File>>, output: &Path) -> Result<File> {
    let inner = w
        .into_inner()
        .map_err(|e| las_error(output, "end of file", e))?;
    inner
        .into_inner()
        .map_err(|e| Error::io(output, e.into_error()))
}

/// Write `input`'s point records to `output` (atomically), each with the part and the fields
/// of the ingested point that stands for it: the record itself, or for a record dropped at
/// ingest as a duplicate (`duplicates`, [`validate::StandIns`]), the first at its position.
/// Batch by batch: besides its inputs (looked up per point, their mapped pages handed back
/// after each batch) the writer holds one batch of records in and one out. The output is
/// LAZ when the input is.
///
/// # Errors
/// [`Error::Input`] when the input cannot be read or no longer matches the run (another
/// point count), [`Error::Io`] naming the output.
pub fn write_back(
    input: &Path,
    output: &Path,
    labels: &PerPoint<'_, u32>,
    fields: &[Field<'_>],
    duplicates: &[[u32; 2]],
) -> Result<Written> {
    let file = File::open(input).at(input)?;
    let mut reader =
        ::las::Reader::new(BufReader::new(file)).map_err(|e| las_error(input, "header", e))?;
    let header = reader.header().clone();
    let n = header.number_of_points();
    let expect = labels.len() + duplicates.len();
    if n != expect as u64 {
        return Err(Error::input(
            input,
            "header",
            format!("declares {n} points, but the run read {expect}: the file has changed"),
        ));
    }
    debug_assert!(fields.iter().all(|f| f.values.len() == labels.len()));
    let format = *header.point_format();
    // The classification byte: bits 0–4 of byte 15 in point formats 0–5 (bits 5–7 are the
    // synthetic, key-point and withheld flags), all of byte 16 in formats 6–10.
    let (class_at, class_max) = if format.is_extended {
        (16, 255)
    } else {
        (15, 31)
    };
    let classify = labels.all().iter().all(|&l| l <= class_max);
    if !classify {
        tracing::warn!(
            "LAS point format {} holds classifications up to {class_max}: the parts are in \
             the `segment` field only",
            format.to_u8().unwrap_or(0)
        );
    }
    let ours = our_descriptors(classify, fields);
    let added = 4 + usize::from(classify) + Values::SIZE * fields.len();
    let mut builder = Builder::from(header);
    let extra = format.extra_bytes as usize + added;
    if format.len() as usize + added > u16::MAX as usize {
        return Err(Error::input(
            input,
            "header",
            format!("records of {extra} extra bytes exceed LAS's record length"),
        ));
    }
    let names = extend_extra_bytes_vlr(
        &mut builder.vlrs,
        &mut builder.evlrs,
        format.extra_bytes,
        &ours,
    );
    builder.point_format.extra_bytes = extra as u16;
    builder.generating_software = GENERATOR.into();
    let out_header = builder
        .into_header()
        .map_err(|e| las_error(input, "header", e))?;
    let in_len = format.len() as usize;
    super::atomic::write_atomic_file(output, |file| {
        let mut w = Writer::new(BufWriter::with_capacity(1 << 20, file), out_header)
            .map_err(|e| las_error(output, "header", e))?;
        let mut g = 0usize;
        let mut stand_in = validate::StandIns::new(duplicates);
        // The lowest point the previous batch read: releasing from there also takes the page
        // the two batches share, which neither holds wholly.
        let mut before = 0usize;
        while (g as u64) < n {
            let batch = reader
                .read_points(WRITE_BATCH.min(n - g as u64))
                .map_err(|e| las_error(input, format!("point {g}"), e))?;
            if batch.is_empty() {
                break;
            }
            let mut bytes = Vec::with_capacity(batch.len() * (in_len + added));
            // The lowest ingested point the batch reads: its first kept point, or a
            // duplicate's first, which can be anywhere before.
            let mut lowest = g - stand_in.dropped();
            for rec in batch.raw_bytes().chunks_exact(in_len) {
                let k = stand_in.of(g);
                lowest = lowest.min(k);
                let start = bytes.len();
                bytes.extend_from_slice(rec);
                let label = labels.at(k);
                bytes.extend_from_slice(&label.to_le_bytes());
                if classify {
                    let c = rec[class_at];
                    if format.is_extended {
                        bytes.push(c);
                        bytes[start + class_at] = label as u8;
                    } else {
                        bytes.push(c & 0x1f);
                        bytes[start + class_at] = (c & 0xe0) | label as u8;
                    }
                }
                for f in fields {
                    f.values.put(k, &mut bytes);
                }
                g += 1;
            }
            write_slab(&mut w, bytes, output, g)?;
            // Everything the batch touched: a duplicate's first maps its page (and the
            // pages the kernel maps around a fault) again, far behind the batch.
            let from = before.min(lowest);
            let touched = g - stand_in.dropped() - from;
            labels.release(from, touched);
            for f in fields {
                f.values.release(from, touched);
            }
            before = lowest;
        }
        if (g as u64) < n {
            return Err(Error::input(
                input,
                format!("point {g}"),
                format!("truncated: header declares {n} points but the file holds {g}"),
            ));
        }
        finish(w, output)
    })?;
    Ok(Written {
        points: n,
        classification_is_segment: classify,
        extra_bytes: names,
    })
}

/// Write `points` as a new LAS 1.4 file (point format 6; LAZ when `compressed`) with the
/// part as classification (when all parts are below 256) and extra bytes as in
/// [`write_back`]. Coordinates are quantised to a millionth of the bounding-box diagonal
/// (rounded to a power of ten), about the resolution of the best scanners on the object.
///
/// # Errors
/// [`Error::Io`] naming the output.
pub fn write_new(
    output: &Path,
    points: &PointSet,
    labels: &PerPoint<'_, u32>,
    fields: &[Field<'_>],
    compressed: bool,
) -> Result<Written> {
    let n = points.len();
    debug_assert_eq!(labels.len(), n);
    debug_assert!(fields.iter().all(|f| f.values.len() == n));
    let diagonal = points
        .bbox()
        .map_or(1.0, |b| b.diagonal())
        .max(f64::MIN_POSITIVE);
    let scale = 10f64.powf((diagonal * 1e-6).log10().floor());
    let mut builder = Builder::from((1, 4));
    let mut format = Format::new(6).expect("point format 6 exists");
    format.is_compressed = compressed;
    let classify = labels.all().iter().all(|&l| l <= 255);
    let ours = our_descriptors(false, fields);
    let added = 4 + Values::SIZE * fields.len();
    let names = extend_extra_bytes_vlr(&mut builder.vlrs, &mut builder.evlrs, 0, &ours);
    format.extra_bytes = added as u16;
    builder.point_format = format;
    // The offset: the cloud's own origin on the scale's grid, so that every stored integer
    // is at most about a million.
    let offset: Vec3 = points.origin.map(|o| (o / scale).round() * scale);
    let t = |k: usize| Transform {
        scale,
        offset: offset[k],
    };
    builder.transforms = Vector {
        x: t(0),
        y: t(1),
        z: t(2),
    };
    // No date: the same job gives the same bytes.
    builder.date = None;
    builder.generating_software = GENERATOR.into();
    builder.system_identifier = "medial-stream".into();
    let header = builder
        .into_header()
        .map_err(|e| las_error(output, "header", e))?;
    super::atomic::write_atomic_file(output, |file| {
        let mut w = Writer::new(BufWriter::with_capacity(1 << 20, file), header)
            .map_err(|e| las_error(output, "header", e))?;
        let record = format.len() as usize;
        for start in (0..n).step_by(WRITE_BATCH as usize) {
            let end = (start + WRITE_BATCH as usize).min(n);
            let mut bytes = Vec::with_capacity((end - start) * record);
            for i in start..end {
                let label = labels.at(i);
                let p = points.absolute(i);
                for k in 0..3 {
                    // |p - offset| is within the diagonal of the origin: about 10^6 steps.
                    let q = ((p[k] - offset[k]) / scale).round() as i32;
                    bytes.extend_from_slice(&q.to_le_bytes());
                }
                bytes.extend_from_slice(&0u16.to_le_bytes()); // intensity
                bytes.push(0x11); // return 1 of 1
                bytes.push(0); // classification flags, scanner channel, scan direction, edge
                bytes.push(if classify { label as u8 } else { 0 });
                bytes.push(0); // user data
                bytes.extend_from_slice(&0i16.to_le_bytes()); // scan angle
                bytes.extend_from_slice(&0u16.to_le_bytes()); // point source id
                bytes.extend_from_slice(&0f64.to_le_bytes()); // GPS time
                bytes.extend_from_slice(&label.to_le_bytes());
                for f in fields {
                    f.values.put(i, &mut bytes);
                }
            }
            write_slab(&mut w, bytes, output, start)?;
            // From the previous batch's start: the page the two share goes too.
            let from = start.saturating_sub(WRITE_BATCH as usize);
            points.positions.release(from, end - from);
            labels.release(from, end - from);
            for f in fields {
                f.values.release(from, end - from);
            }
        }
        finish(w, output)
    })?;
    Ok(Written {
        points: n as u64,
        classification_is_segment: classify,
        extra_bytes: names,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use ::las::{point::Format, Builder, Point, Transform, Vector, Writer};

    use super::{Field, Values, EXTRA_BYTES_RECORD, SPEC_USER};
    use crate::data::{Column, PerPoint, Vec3};

    /// Write `pts` as LAS (or LAZ, by the extension), point format 1.
    pub(crate) fn write(path: &std::path::Path, pts: &[[f64; 3]], scale: f64, offset: [f64; 3]) {
        let mut b = Builder::from((1, 4));
        b.point_format = Format::new(1).unwrap();
        let t = |offset| Transform { scale, offset };
        b.transforms = Vector {
            x: t(offset[0]),
            y: t(offset[1]),
            z: t(offset[2]),
        };
        let mut w = Writer::from_path(path, b.into_header().unwrap()).unwrap();
        for p in pts {
            w.write_point(Point {
                x: p[0],
                y: p[1],
                z: p[2],
                gps_time: Some(0.0),
                ..Default::default()
            })
            .unwrap();
        }
        w.close().unwrap();
    }

    #[test]
    fn las_and_laz_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        // Georeferenced coordinates on a millimetre grid: exactly representable by LAS's
        // scaled integers, so the read must return them to within rounding of scale·i+offset.
        let pts: Vec<[f64; 3]> = (0..500)
            .map(|i| {
                let i = i as f64;
                [
                    500_000.0 + 0.001 * i,
                    4_000_000.0 - 0.002 * i,
                    100.0 + 0.5 * (i * 0.1).sin(),
                ]
            })
            .collect();
        for name in ["a.las", "b.LAZ"] {
            let f = dir.path().join(name);
            write(&f, &pts, 0.001, [500_000.0, 4_000_000.0, 0.0]);
            let c = crate::io::read_cloud(&f).unwrap();
            assert_eq!(c.info.count, pts.len(), "{name}");
            assert!(c.points.normals.is_none());
            assert!(c.info.format.starts_with(if name.ends_with("LAZ") {
                "LAZ 1.4"
            } else {
                "LAS 1.4"
            }));
            assert!(
                c.info.format.ends_with("point format 1"),
                "{}",
                c.info.format
            );
            assert!(c.info.properties.contains(&"gps_time".to_string()));
            for (i, p) in pts.iter().enumerate() {
                let q = c.points.absolute(i);
                for k in 0..3 {
                    // LAS stores round(p/scale): at most half a millimetre off.
                    assert!(
                        (q[k] - p[k]).abs() <= 0.0005 + 1e-9,
                        "{name} point {i}: {q:?} vs {p:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn truncated_las_is_an_input_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("t.las");
        let pts: Vec<[f64; 3]> = (0..100).map(|i| [i as f64, 0.0, 0.0]).collect();
        write(&f, &pts, 0.01, [0.0; 3]);
        let bytes = std::fs::read(&f).unwrap();
        std::fs::write(&f, &bytes[..bytes.len() - 50]).unwrap();
        let e = crate::io::read_cloud(&f).unwrap_err().to_string();
        assert!(e.contains("t.las") && e.contains("point "), "{e}");
    }

    #[test]
    fn garbage_las_is_an_input_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("g.las");
        std::fs::write(&f, b"not a las file at all").unwrap();
        let e = crate::io::read_cloud(&f).unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}: header:", f.display())), "{e}");
    }

    /// A LAS file with every kind of attribute a scan carries: format `id` (3: GPS time and
    /// colour; 7: their 1.4 form), intensity, returns, classification and its flags, scan
    /// angle, user data, source id, a CRS VLR, and two bytes of the input's own extra bytes
    /// (one documented `u8`, one undocumented).
    fn rich_las(path: &std::path::Path, id: u8, n: usize) -> Vec<Point> {
        let mut b = Builder::from((1, 4));
        b.point_format = Format::new(id).unwrap();
        let has_color = b.point_format.has_color;
        b.point_format.extra_bytes = 2;
        b.point_format.is_compressed = path.extension().is_some_and(|e| e == "laz");
        let t = |offset| Transform {
            scale: 0.001,
            offset,
        };
        b.transforms = Vector {
            x: t(500_000.0),
            y: t(4_000_000.0),
            z: t(0.0),
        };
        b.vlrs.push(::las::Vlr {
            user_id: "LASF_Projection".into(),
            record_id: 2112,
            description: "OGC WKT".into(),
            data: b"PROJCS[\"WGS 84 / UTM zone 31N\"]\0".to_vec(),
        });
        b.vlrs.push(::las::Vlr {
            user_id: SPEC_USER.into(),
            record_id: EXTRA_BYTES_RECORD,
            description: "Extra Bytes Record".into(),
            data: super::descriptor(1, 0, "segment", "theirs, same name as ours").to_vec(),
        });
        let mut w = Writer::from_path(path, b.into_header().unwrap()).unwrap();
        let pts: Vec<Point> = (0..n)
            .map(|i| {
                let f = i as f64;
                Point {
                    x: 500_000.0 + 0.001 * (i % 97) as f64,
                    y: 4_000_000.0 - 0.002 * (i / 97) as f64,
                    z: 100.0 + (f * 0.1).sin(),
                    intensity: (i * 37 % 65536) as u16,
                    return_number: 1 + (i % 3) as u8,
                    number_of_returns: 3,
                    classification: ::las::point::Classification::new([2, 5, 6, 9][i % 4]).unwrap(),
                    is_synthetic: i % 5 == 0,
                    is_withheld: i % 7 == 0,
                    scan_angle: (i % 30) as f32 - 15.0,
                    user_data: (i % 251) as u8,
                    point_source_id: (i % 11) as u16,
                    gps_time: Some(1e5 + f),
                    color: has_color
                        .then(|| ::las::Color::new(i as u16, 2 * i as u16, 3 * i as u16)),
                    extra_bytes: vec![(i % 256) as u8, 0xab],
                    ..Default::default()
                }
            })
            .collect();
        for p in pts {
            w.write_point(p).unwrap();
        }
        w.close().unwrap();
        // As stored: positions on the file's grid.
        all_points(path)
    }

    fn all_points(path: &std::path::Path) -> Vec<Point> {
        let mut r = ::las::Reader::from_path(path).unwrap();
        let data = r.read_all().unwrap();
        data.points().map(|p| p.unwrap()).collect()
    }

    /// Reads one extra-bytes field of type `u32` or `f32` by name from every record.
    fn field<T: Copy>(path: &std::path::Path, name: &str, decode: fn([u8; 4]) -> T) -> Vec<T> {
        let r = ::las::Reader::from_path(path).unwrap();
        let fields = super::extra_byte_fields(r.header());
        let &(_, _, at) = fields
            .iter()
            .find(|f| f.0 == name)
            .unwrap_or_else(|| panic!("no field {name} in {fields:?}"));
        all_points(path)
            .into_iter()
            .map(|p| decode(p.extra_bytes[at..at + 4].try_into().unwrap()))
            .collect()
    }

    #[test]
    fn written_back_records_keep_every_attribute_and_gain_the_parts() {
        let dir = tempfile::tempdir().unwrap();
        for (id, name) in [(3u8, "in.las"), (7, "in14.las"), (3, "in.laz")] {
            let input = dir.path().join(name);
            let n = 300;
            let pts = rich_las(&input, id, n);
            let labels: Vec<u32> = (0..n as u32).map(|i| (i * 7) % 12).collect();
            let dist: Vec<f32> = (0..n).map(|i| i as f32 * 0.5).collect();
            let out = dir.path().join(format!("out-{name}"));
            let fields = [Field {
                name: "distance_4".into(),
                description: "d".into(),
                values: Values::F32(PerPoint::Each(&dist)),
            }];
            let written =
                super::write_back(&input, &out, &PerPoint::Each(&labels), &fields, &[]).unwrap();
            assert_eq!(written.points, n as u64);
            assert!(written.classification_is_segment);
            // Theirs is called `segment` already: ours is renamed, theirs kept.
            assert_eq!(
                written.extra_bytes,
                ["segment_ms", "input_classification", "distance_4"]
            );
            let h = ::las::Reader::from_path(&out).unwrap().header().clone();
            let hin = ::las::Reader::from_path(&input).unwrap().header().clone();
            assert_eq!(h.transforms(), hin.transforms(), "{name}");
            assert_eq!(h.version(), hin.version());
            assert_eq!(
                h.point_format().to_u8().unwrap(),
                hin.point_format().to_u8().unwrap()
            );
            assert_eq!(h.point_format().is_compressed, name.ends_with(".laz"));
            assert!(h
                .vlrs()
                .iter()
                .any(|v| v.record_id == 2112 && v.data.starts_with(b"PROJCS")));
            let back = all_points(&out);
            assert_eq!(back.len(), n);
            for (i, (a, b)) in pts.iter().zip(&back).enumerate() {
                assert_eq!(u8::from(b.classification) as u32, labels[i], "{name} {i}");
                let mut same = b.clone();
                same.classification = a.classification;
                same.extra_bytes.truncate(2);
                // Everything else, to the bit: position, intensity, returns, flags, angle,
                // user data, source, time, colour, their extra bytes.
                assert_eq!(&same, a, "{name} point {i}");
                let c = u8::from(a.classification);
                assert_eq!(b.extra_bytes[2 + 4], c, "input_classification of {i}");
            }
            let seg = field(&out, "segment_ms", u32::from_le_bytes);
            assert_eq!(seg, labels);
            let d = field(&out, "distance_4", f32::from_le_bytes);
            assert_eq!(d, dist);
            // Theirs are still described, and first.
            let fields = super::extra_byte_fields(&h);
            assert_eq!(fields[0], ("segment".to_string(), 1, 0));
        }
    }

    #[test]
    fn parts_beyond_the_classification_range_stay_in_the_segment_field() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.las");
        let pts = rich_las(&input, 3, 50);
        // 40 parts do not fit the 5 bits of point format 3.
        let labels: Vec<u32> = (0..50).map(|i| i % 40).collect();
        let out = dir.path().join("out.las");
        let w = super::write_back(&input, &out, &PerPoint::Each(&labels), &[], &[]).unwrap();
        assert!(!w.classification_is_segment);
        assert_eq!(w.extra_bytes, ["segment_ms"]);
        let back = all_points(&out);
        for (a, b) in pts.iter().zip(&back) {
            assert_eq!(a.classification, b.classification);
        }
        assert_eq!(field(&out, "segment_ms", u32::from_le_bytes), labels);
    }

    #[test]
    fn dropped_duplicates_take_the_part_of_the_point_they_repeat() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.las");
        let n = 300;
        let pts = rich_las(&input, 1, n);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Records dropped as duplicates, each of an earlier kept record (runs, repeats of
        // one first, the last record).
        let mut dups: Vec<[u32; 2]> = vec![];
        let mut dropped = vec![false; n];
        for d in 1..n {
            if rng.random_bool(0.4) || d == n - 1 {
                let first = loop {
                    let f = rng.random_range(0..d);
                    if !dropped[f] {
                        break f;
                    }
                };
                dropped[d] = true;
                dups.push([first as u32, d as u32]);
            }
        }
        let kept = n - dups.len();
        // The plain map: a kept record is the next kept point; a duplicate, its first's.
        let mut oracle = vec![0usize; n];
        let mut next = 0;
        for i in 0..n {
            oracle[i] = match dups.iter().find(|d| d[1] as usize == i) {
                Some(d) => oracle[d[0] as usize],
                None => {
                    next += 1;
                    next - 1
                }
            };
        }
        let labels: Vec<u32> = (0..kept as u32).map(|i| i % 7).collect();
        // Distances of 5 working points carried to the kept points.
        let working: Vec<f32> = (0..5).map(|w| w as f32 * 1.5).collect();
        // Mapped, as in a run: the writer hands its pages back batch by batch.
        let assign: Vec<u32> = (0..kept as u32).map(|k| (k * 3) % 5).collect();
        let assign_file = dir.path().join("assign.npy");
        Column::write_npy(&assign_file, &assign).unwrap();
        let assign: Column<u32> = Column::map_npy(&assign_file).unwrap();
        let fields = [Field {
            name: "distance_0".into(),
            description: "d".into(),
            values: Values::F32(PerPoint::Carried {
                values: &working,
                assign: &assign,
            }),
        }];
        let out = dir.path().join("out.las");
        super::write_back(&input, &out, &PerPoint::Each(&labels), &fields, &dups).unwrap();
        let seg = field(&out, "segment_ms", u32::from_le_bytes);
        let dist = field(&out, "distance_0", f32::from_le_bytes);
        assert_eq!(seg.len(), pts.len());
        for i in 0..n {
            assert_eq!(seg[i], labels[oracle[i]], "record {i}");
            assert_eq!(dist[i], working[assign[oracle[i]] as usize], "record {i}");
        }
        // A count that does not match the input is refused, naming the file.
        let e = super::write_back(&input, &out, &PerPoint::Each(&labels), &[], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("in.las") && e.contains(&format!("declares {n} points")),
            "{e}"
        );
    }

    #[test]
    fn a_new_file_holds_the_cloud_to_its_quantum() {
        use crate::data::PointSet;
        let dir = tempfile::tempdir().unwrap();
        let abs: Vec<[f64; 3]> = (0..1000)
            .map(|i| {
                let t = i as f64 * 0.01;
                [1e5 + t.cos(), -3.0 + t.sin(), 2.0 * t]
            })
            .collect();
        let normals: Vec<[f64; 3]> = (0..1000).map(|_| [0.0, 0.0, 1.0]).collect();
        let points = PointSet::from_absolute(abs.clone(), Some(normals));
        let labels: Vec<u32> = (0..1000).map(|i| i / 100).collect();
        let nz: Vec<f32> = vec![1.0; 1000];
        let fields = [Field {
            name: "nz".into(),
            description: "normal".into(),
            values: Values::F32(PerPoint::Each(&nz)),
        }];
        // The same fields looked up through mapped columns: the parts of 10 working points
        // carried back, the normal's component read from the column.
        let assign_file = dir.path().join("assign.npy");
        let assign: Vec<u32> = (0..1000).map(|i| i / 100).collect();
        Column::write_npy(&assign_file, &assign).unwrap();
        let assign: Column<u32> = Column::map_npy(&assign_file).unwrap();
        let normals_file = dir.path().join("normals.npy");
        Column::write_npy(&normals_file, points.normals.as_ref().unwrap()).unwrap();
        let mapped_normals: Column<Vec3> = Column::map_npy(&normals_file).unwrap();
        let parts: Vec<u32> = (0..10).collect();
        let carried = PerPoint::Carried {
            values: &parts,
            assign: &assign,
        };
        let looked_up = [Field {
            name: "nz".into(),
            description: "normal".into(),
            values: Values::Axis {
                column: &mapped_normals,
                axis: 2,
            },
        }];
        for name in ["new.las", "new.laz"] {
            let out = dir.path().join(name);
            let each = PerPoint::Each(&labels);
            let w = super::write_new(&out, &points, &each, &fields, name.ends_with("z")).unwrap();
            assert!(w.classification_is_segment);
            let r = ::las::Reader::from_path(&out).unwrap();
            let scale = r.header().transforms().x.scale;
            let diagonal = points.bbox().unwrap().diagonal();
            assert!(
                scale <= diagonal * 1e-6 && scale > diagonal * 1e-7,
                "{scale}"
            );
            assert_eq!(r.header().date(), None);
            for (i, p) in all_points(&out).into_iter().enumerate() {
                for (k, v) in [p.x, p.y, p.z].into_iter().enumerate() {
                    assert!((v - abs[i][k]).abs() <= 0.5 * scale + 1e-9, "{i} {k}");
                }
                assert_eq!(u8::from(p.classification) as u32, labels[i]);
            }
            assert_eq!(field(&out, "segment", u32::from_le_bytes), labels);
            assert_eq!(field(&out, "nz", f32::from_le_bytes), nz);
            // The same cloud gives the same bytes.
            let again = dir.path().join(format!("again-{name}"));
            super::write_new(&again, &points, &each, &fields, name.ends_with("z")).unwrap();
            assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
            // And the same values looked up give the same bytes.
            let other = dir.path().join(format!("looked-up-{name}"));
            super::write_new(&other, &points, &carried, &looked_up, name.ends_with("z")).unwrap();
            assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&other).unwrap());
        }
    }
}
