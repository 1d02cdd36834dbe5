//! E57 (terrestrial scanners) through the `e57` crate.
//!
//! An E57 file holds several scans, each in its own frame with a pose (rotation quaternion
//! and translation) into the file's frame. All scans are transformed by their poses into
//! that one frame; each scan's translation is its scanner position, which stage `normals`
//! uses to orient normals toward the scanner (docs/method.md §1): [`Cloud::viewpoints`] holds them
//! and [`Cloud::point_view`] maps each point to its scan. A scan without a pose has the
//! identity pose (scanner at the origin), as the E57 standard says. Spherical coordinates are
//! converted to Cartesian; points with no valid Cartesian position (direction-only returns)
//! carry no position and are skipped.
//!
//! [`Cloud::viewpoints`]: super::Cloud::viewpoints
//! [`Cloud::point_view`]: super::Cloud::point_view

use std::path::{Path, PathBuf};

use ::e57::{CartesianCoordinate, E57Reader, PointCloud};

use super::stream::VertexBlock;
use super::{validate, Loaded};
use crate::data::Vec3;
use crate::error::{Error, Result};

/// Read an E57 file whole: every scan, posed into the file's frame ([`E57Stream`], collected).
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let s = E57Stream::open(path)?;
    let mut positions: Vec<Vec3> = Vec::with_capacity(s.len());
    let mut point_view: Vec<u32> = Vec::with_capacity(s.len());
    s.for_each_block(|_, b| {
        positions.extend(b.positions);
        point_view.extend(b.views.expect("E57 blocks carry their scans"));
        Ok(())
    })?;
    Ok(Loaded {
        positions,
        viewpoints: s.viewpoints(),
        point_view: Some(point_view),
        format: s.format(),
        properties: s.properties(),
        ..Default::default()
    })
}

/// Valid points decoded per block when streaming (24 bytes each and their scan's index).
#[cfg(not(test))]
const STREAM_BATCH: usize = 1 << 16;
/// Unit tests use small blocks so that their scans span several.
#[cfg(test)]
const STREAM_BATCH: usize = 5;

/// An E57 file read a block of points at a time (stage `ingest`), or whole ([`read`], the
/// same code). The XML section (scans, poses, record counts) is read when the stream is
/// opened; each pass opens the file again and decodes the scans in order. A block never
/// spans two scans, and every point of a block carries its scan's index
/// ([`VertexBlock::views`]).
pub(crate) struct E57Stream {
    path: PathBuf,
    scans: Vec<PointCloud>,
    /// The file's size in bytes.
    bytes: u64,
}

impl E57Stream {
    /// Read the XML section of `path`.
    ///
    /// # Errors
    /// [`Error::Input`] naming the file when it is no E57 file or holds too many scans.
    pub(crate) fn open(path: &Path) -> Result<E57Stream> {
        let reader = E57Reader::from_file(path).map_err(|e| map_err(path, "file", e))?;
        let scans = reader.pointclouds();
        if scans.len() > u32::MAX as usize {
            return Err(Error::input(path, "file", "more than 2^32 scans"));
        }
        let bytes = std::fs::metadata(path).map_or(0, |m| m.len());
        Ok(E57Stream {
            path: path.to_path_buf(),
            scans,
            bytes,
        })
    }

    /// The records the scans declare (some may carry no position and be skipped), capped at
    /// one a byte of the file (a record holds three coordinates): a lying header makes no
    /// memory plan refuse a small file, and no reservation larger than a few times the file.
    pub(crate) fn len(&self) -> usize {
        let n = self
            .scans
            .iter()
            .fold(0u64, |a, s| a.saturating_add(s.records))
            .min(self.bytes);
        usize::try_from(n).unwrap_or(usize::MAX)
    }

    /// Each scan's scanner position: its pose's translation (the origin without a pose).
    pub(crate) fn viewpoints(&self) -> Vec<Vec3> {
        self.scans
            .iter()
            .map(|scan| {
                let t = scan.transform.clone().unwrap_or_default().translation;
                [t.x, t.y, t.z]
            })
            .collect()
    }

    /// As the whole-file reader reports it.
    pub(crate) fn format(&self) -> String {
        format!("E57 ({} scans)", self.scans.len())
    }

    /// The record fields of every scan, each named once, in order of appearance.
    pub(crate) fn properties(&self) -> Vec<String> {
        let mut properties: Vec<String> = Vec::new();
        for scan in &self.scans {
            for r in &scan.prototype {
                let name = format!("{:?}", r.name);
                if !properties.contains(&name) {
                    properties.push(name);
                }
            }
        }
        properties
    }

    /// Call `f(first, block)` on consecutive blocks of valid points, each posed into the
    /// file's frame and validated; points with no valid Cartesian position are skipped (a
    /// warning counts them).
    ///
    /// # Errors
    /// The reader's errors naming the scan and point; the first invalid point; no valid
    /// point at all; `f`'s errors.
    pub(crate) fn for_each_block(
        &self,
        mut f: impl FnMut(usize, VertexBlock) -> Result<()>,
    ) -> Result<()> {
        let path = self.path.as_path();
        let mut reader = E57Reader::from_file(path).map_err(|e| map_err(path, "file", e))?;
        let mut done = 0usize;
        let mut skipped = 0u64;
        for (k, scan) in self.scans.iter().enumerate() {
            let mut points = reader
                .pointcloud_simple(scan)
                .map_err(|e| map_err(path, &format!("scan {k}"), e))?;
            points.apply_pose(true);
            points.spherical_to_cartesian(true);
            // Valid points of this scan before the block: points are named by their place
            // among the scan's valid points.
            let mut in_scan = 0usize;
            let mut block: Vec<Vec3> = Vec::with_capacity(STREAM_BATCH);
            let mut flush = |block: &mut Vec<Vec3>, in_scan: &mut usize| -> Result<()> {
                if block.is_empty() {
                    return Ok(());
                }
                let base = *in_scan;
                validate::check_points(path, block, None, |i| {
                    format!("scan {k} point {}", base + i)
                })?;
                let positions = std::mem::replace(block, Vec::with_capacity(STREAM_BATCH));
                let len = positions.len();
                f(
                    done,
                    VertexBlock {
                        views: Some(vec![k as u32; len]),
                        positions,
                        normals: None,
                        extras: vec![],
                    },
                )?;
                done += len;
                *in_scan += len;
                Ok(())
            };
            for (j, p) in points.enumerate() {
                let p = p.map_err(|e| map_err(path, &format!("scan {k} point {j}"), e))?;
                match p.cartesian {
                    CartesianCoordinate::Valid { x, y, z } => {
                        block.push([x, y, z]);
                        if block.len() == STREAM_BATCH {
                            flush(&mut block, &mut in_scan)?;
                        }
                    }
                    CartesianCoordinate::Direction { .. } | CartesianCoordinate::Invalid => {
                        skipped += 1;
                    }
                }
            }
            flush(&mut block, &mut in_scan)?;
        }
        if skipped > 0 {
            tracing::warn!(
                "{}: skipped {skipped} points without a valid Cartesian position",
                path.display()
            );
        }
        validate::non_empty(path, done, "file", "no scan holds a valid point")
    }
}

fn map_err(path: &Path, location: &str, e: ::e57::Error) -> Error {
    Error::input(path, location, e.to_string())
}

#[cfg(test)]
pub(crate) mod tests {
    use ::e57::{E57Writer, Quaternion, Record, RecordValue, Transform, Translation};

    /// Write `scans` as E57: each its scanner position (the pose's translation, no rotation)
    /// and its points in the file's frame (stored relative to the scanner).
    pub(crate) fn write(path: &std::path::Path, scans: &[([f64; 3], &[[f64; 3]])]) {
        let mut w = E57Writer::from_file(path, "file-guid").unwrap();
        for (k, (t, pts)) in scans.iter().enumerate() {
            let proto = vec![
                Record::CARTESIAN_X_F64,
                Record::CARTESIAN_Y_F64,
                Record::CARTESIAN_Z_F64,
            ];
            let mut pc = w.add_pointcloud(&format!("scan-{k}"), proto).unwrap();
            pc.set_transform(Some(Transform {
                rotation: Quaternion::default(),
                translation: Translation {
                    x: t[0],
                    y: t[1],
                    z: t[2],
                },
            }));
            for p in pts.iter() {
                let local = [0, 1, 2].map(|c| RecordValue::Double(p[c] - t[c]));
                pc.add_point(local.to_vec()).unwrap();
            }
            pc.finalize().unwrap();
        }
        w.finalize().unwrap();
    }

    /// Rotate `v` by the unit quaternion `(w, x, y, z)`: `v + 2w(q×v) + 2 q×(q×v)` with `q` the
    /// vector part. Written out independently of the `e57` crate's matrix.
    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        use crate::data::point_set::{add, cross, scale};
        let u = [q[1], q[2], q[3]];
        let t = scale(cross(u, v), 2.0);
        add(add(v, scale(t, q[0])), cross(u, t))
    }

    #[test]
    fn scans_are_posed_into_one_frame() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("two.e57");
        let h = std::f64::consts::FRAC_1_SQRT_2;
        // Scan 0: identity rotation at (10, 0, 0); scan 1: 90° about z at (0, 5, 1).
        let poses = [
            ([1.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0]),
            ([h, 0.0, 0.0, h], [0.0, 5.0, 1.0]),
        ];
        let local: Vec<Vec<[f64; 3]>> = vec![
            (0..7).map(|i| [i as f64, 1.0, -2.0]).collect(),
            (0..5).map(|i| [1.0, 0.5 * i as f64, 3.0]).collect(),
        ];
        {
            let mut w = E57Writer::from_file(&f, "file-guid").unwrap();
            for (k, (pose, pts)) in poses.iter().zip(&local).enumerate() {
                let proto = vec![
                    Record::CARTESIAN_X_F64,
                    Record::CARTESIAN_Y_F64,
                    Record::CARTESIAN_Z_F64,
                ];
                let mut pc = w.add_pointcloud(&format!("scan-{k}"), proto).unwrap();
                let (q, t) = pose;
                pc.set_transform(Some(Transform {
                    rotation: Quaternion {
                        w: q[0],
                        x: q[1],
                        y: q[2],
                        z: q[3],
                    },
                    translation: Translation {
                        x: t[0],
                        y: t[1],
                        z: t[2],
                    },
                }));
                for p in pts {
                    pc.add_point(p.iter().map(|&c| RecordValue::Double(c)).collect())
                        .unwrap();
                }
                pc.finalize().unwrap();
            }
            w.finalize().unwrap();
        }
        let c = crate::io::read_cloud(&f).unwrap();
        assert_eq!(c.viewpoints, vec![[10.0, 0.0, 0.0], [0.0, 5.0, 1.0]]);
        assert_eq!(
            c.point_view.as_deref().unwrap(),
            &[0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
        );
        assert_eq!(c.info.count, 12);
        assert!(c.info.format.starts_with("E57"));
        let mut i = 0;
        for ((q, t), pts) in poses.iter().zip(&local) {
            for p in pts {
                let r = rotate(*q, *p);
                let want = [r[0] + t[0], r[1] + t[1], r[2] + t[2]];
                let got = c.points.absolute(i);
                for k in 0..3 {
                    assert!(
                        (got[k] - want[k]).abs() < 1e-12,
                        "point {i}: {got:?} vs {want:?}"
                    );
                }
                i += 1;
            }
        }
    }

    /// Scans of `(valid, invalid)` records: `[x, 0, 0]` for the valid, `x` numbering them
    /// within the scan, and records with an invalid position after every third.
    fn write_with_invalid(path: &std::path::Path, scans: &[usize], bad: Option<(usize, usize)>) {
        let mut w = E57Writer::from_file(path, "file-guid").unwrap();
        for (k, &valid) in scans.iter().enumerate() {
            let proto = vec![
                Record::CARTESIAN_X_F64,
                Record::CARTESIAN_Y_F64,
                Record::CARTESIAN_Z_F64,
                Record::CARTESIAN_INVALID_STATE,
            ];
            let mut pc = w.add_pointcloud(&format!("scan-{k}"), proto).unwrap();
            for j in 0..valid {
                let x = if bad == Some((k, j)) {
                    f64::NAN
                } else {
                    j as f64
                };
                let v = |c: f64| RecordValue::Double(c);
                pc.add_point(vec![v(x), v(k as f64), v(0.0), RecordValue::Integer(0)])
                    .unwrap();
                if j % 3 == 2 {
                    let v = |c: f64| RecordValue::Double(c);
                    pc.add_point(vec![v(-1.0), v(-1.0), v(-1.0), RecordValue::Integer(2)])
                        .unwrap();
                }
            }
            pc.finalize().unwrap();
        }
        w.finalize().unwrap();
    }

    #[test]
    fn invalid_records_are_skipped_and_points_named_in_their_scan() {
        // Blocks of 5 points in tests: scan 1's 13 valid points span three, and the invalid
        // records do not count.
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("s.e57");
        write_with_invalid(&f, &[4, 13, 6], None);
        let c = crate::io::read_cloud(&f).unwrap();
        assert_eq!(c.info.count, 23);
        assert_eq!(c.viewpoints.len(), 3);
        let views = c.point_view.as_deref().unwrap();
        let want: Vec<u32> = [(0, 4), (1, 13), (2, 6)]
            .iter()
            .flat_map(|&(k, n)| std::iter::repeat_n(k, n))
            .collect();
        assert_eq!(views, want);
        let mut i = 0;
        for (k, n) in [(0, 4), (1, 13), (2, 6)] {
            for j in 0..n {
                assert_eq!(c.points.absolute(i), [j as f64, k as f64, 0.0], "point {i}");
                i += 1;
            }
        }
        // A bad value in scan 1's third block is named by its place among scan 1's points.
        let bad = dir.path().join("bad.e57");
        write_with_invalid(&bad, &[4, 13, 6], Some((1, 11)));
        let e = crate::io::read_cloud(&bad).unwrap_err().to_string();
        assert!(
            e.contains("bad.e57") && e.contains("scan 1 point 11"),
            "{e}"
        );
    }

    #[test]
    fn garbage_e57_is_an_input_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("g.e57");
        std::fs::write(&f, vec![7u8; 3000]).unwrap();
        let e = crate::io::read_cloud(&f).unwrap_err().to_string();
        assert!(e.contains("g.e57"), "{e}");
    }
}
