//! LAS and LAZ (airborne and terrestrial LiDAR) through the `las` crate, LAZ decompression
//! included. Positions are read as `f64` (the crate applies each file's scale and offset);
//! LAS has no normals, so stage `normals` estimates them. Other attributes (intensity,
//! classification, colour) are listed in [`CloudInfo::properties`](super::CloudInfo) but not
//! read.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use super::{validate, Loaded};
use crate::data::Vec3;
use crate::error::{Error, IoContext, Result};

/// Points decoded per call into the `las` crate: bounds the temporary buffer.
const BATCH: u64 = 1 << 20;

/// Read a LAS or LAZ file.
/// The point count a LAS/LAZ header declares (capped at what an uncompressed file's size can
/// hold), and `false`: LAS carries no normals. `None` when the header does not parse.
pub(crate) fn declared_points(path: &Path) -> Option<(u64, bool)> {
    let file = File::open(path).ok()?;
    let len = file.metadata().ok()?.len();
    let reader = ::las::Reader::new(BufReader::new(file)).ok()?;
    let header = reader.header();
    let n = header.number_of_points();
    let compressed = header.point_format().is_compressed;
    Some((if compressed { n } else { n.min(len / 20 + 1) }, false))
}

pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let file = File::open(path).at(path)?;
    let file_len = file.metadata().at(path)?.len();
    let mut reader = ::las::Reader::new(BufReader::new(file))
        .map_err(|e| Error::input(path, "header", e.to_string()))?;
    let header = reader.header().clone();
    let declared = header.number_of_points();
    let format = header.point_format();
    // A LAS record is at least 20 bytes: no honest header declares more points than that
    // allows (LAZ compresses, so it is only bounded by the decoder running out of data).
    let cap = declared.min(file_len / 20 + 1) as usize;
    let mut positions: Vec<Vec3> = Vec::with_capacity(cap);
    while (positions.len() as u64) < declared {
        let first = positions.len();
        let batch = reader
            .read_points(BATCH.min(declared - first as u64))
            .map_err(|e| {
                Error::input(
                    path,
                    format!("point {first}"),
                    format!("cannot decode: {e}"),
                )
            })?;
        if batch.is_empty() {
            break;
        }
        positions.extend(
            batch
                .x()
                .zip(batch.y())
                .zip(batch.z())
                .map(|((x, y), z)| [x, y, z]),
        );
    }
    if (positions.len() as u64) < declared {
        return Err(Error::input(
            path,
            format!("point {}", positions.len()),
            format!(
                "truncated: header declares {declared} points but the file holds {}",
                positions.len()
            ),
        ));
    }
    validate::non_empty(
        path,
        positions.len(),
        "header",
        "number of point records is 0",
    )?;
    validate::check_points(path, &positions, None, |i| format!("point {i}"))?;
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
    Ok(Loaded {
        positions,
        format: format!("{kind} {} point format {id}", header.version()),
        properties,
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use ::las::{point::Format, Builder, Point, Transform, Vector, Writer};

    fn write(path: &std::path::Path, pts: &[[f64; 3]], scale: f64, offset: [f64; 3]) {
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
}
