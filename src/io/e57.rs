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

use std::path::Path;

use ::e57::{CartesianCoordinate, E57Reader};

use super::{validate, Loaded};
use crate::data::Vec3;
use crate::error::{Error, Result};

/// Read an E57 file: every scan, posed into the file's frame.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let mut reader = E57Reader::from_file(path).map_err(|e| map_err(path, "file", e))?;
    let scans = reader.pointclouds();
    if scans.len() > u32::MAX as usize {
        return Err(Error::input(path, "file", "more than 2^32 scans"));
    }
    let mut positions: Vec<Vec3> = Vec::new();
    let mut point_view: Vec<u32> = Vec::new();
    let mut viewpoints = Vec::with_capacity(scans.len());
    let mut skipped = 0u64;
    for (k, scan) in scans.iter().enumerate() {
        let t = scan.transform.clone().unwrap_or_default().translation;
        viewpoints.push([t.x, t.y, t.z]);
        let scan_at = |j: usize| format!("scan {k} point {j}");
        let mut points = reader
            .pointcloud_simple(scan)
            .map_err(|e| map_err(path, &format!("scan {k}"), e))?;
        points.apply_pose(true);
        points.spherical_to_cartesian(true);
        for (j, p) in points.enumerate() {
            let p = p.map_err(|e| map_err(path, &scan_at(j), e))?;
            match p.cartesian {
                CartesianCoordinate::Valid { x, y, z } => {
                    positions.push([x, y, z]);
                    point_view.push(k as u32);
                }
                CartesianCoordinate::Direction { .. } | CartesianCoordinate::Invalid => {
                    skipped += 1;
                }
            }
        }
    }
    if skipped > 0 {
        tracing::warn!(
            "{}: skipped {skipped} points without a valid Cartesian position",
            path.display()
        );
    }
    validate::non_empty(path, positions.len(), "file", "no scan holds a valid point")?;
    validate::check_points(path, &positions, None, |i| {
        // Scans are read in order, so `point_view` is sorted and a scan's points contiguous.
        let k = point_view[i];
        format!(
            "scan {k} point {}",
            i - point_view.partition_point(|&v| v < k)
        )
    })?;
    let mut properties: Vec<String> = Vec::new();
    for scan in &scans {
        for r in &scan.prototype {
            let name = format!("{:?}", r.name);
            if !properties.contains(&name) {
                properties.push(name);
            }
        }
    }
    Ok(Loaded {
        positions,
        viewpoints,
        point_view: Some(point_view),
        format: format!("E57 ({} scans)", scans.len()),
        properties,
        ..Default::default()
    })
}

fn map_err(path: &Path, location: &str, e: ::e57::Error) -> Error {
    Error::input(path, location, e.to_string())
}

#[cfg(test)]
mod tests {
    use ::e57::{E57Writer, Quaternion, Record, RecordValue, Transform, Translation};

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

    #[test]
    fn garbage_e57_is_an_input_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("g.e57");
        std::fs::write(&f, vec![7u8; 3000]).unwrap();
        let e = crate::io::read_cloud(&f).unwrap_err().to_string();
        assert!(e.contains("g.e57"), "{e}");
    }
}
