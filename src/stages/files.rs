//! What the stages share to write their files the same way: full-cloud PLYs in the input's
//! point order and coordinates, working-set values carried to every input point, the preview
//! size, and a stage's list of files with its report ([`crate::pipeline::StageOutput`]).

use std::path::{Path, PathBuf};

use crate::data::column::Element;
use crate::data::{Column, PerPoint, PointSet};
use crate::error::Result;
use crate::io::ply::{write_ply, PlyData};
use crate::pipeline::StageOutput;

/// Side of each of the three views of a preview picture.
pub const PREVIEW_PIXELS: u32 = 360;

/// A stage's files and report.
pub fn outputs(files: Vec<PathBuf>, report: serde_json::Value) -> StageOutput {
    StageOutput { files, report }
}

/// Working-set `values` carried to every point of the full cloud (point `k` takes the value of
/// its working point `assign[k]`) and written as a 1-D `.npy` array, chunk by chunk: no array
/// as long as the cloud is made, and the carry-back map's pages are handed back as it goes.
///
/// # Errors
/// I/O errors naming the file.
pub fn write_full_npy<T: Element>(path: &Path, values: &[T], assign: &Column<u32>) -> Result<()> {
    Column::<T>::write_npy_with(path, assign.len(), |put| {
        let mut buf = Vec::new();
        assign.try_for_each_chunk(|_, chunk| {
            buf.clear();
            buf.extend(chunk.iter().map(|&w| values[w as usize]));
            put(&buf)
        })
    })
}

/// Coordinates far from the origin lose precision in f32: write doubles then.
pub fn needs_double(p: &PointSet) -> bool {
    p.origin.iter().any(|c| c.abs() > 1e4)
}

/// The full-resolution cloud with per-point properties, in the input's point order, coloured
/// (when `colors_of_first_int` is given) by a function of each point's first int. Written
/// from the local frame with the origin added as it goes, and the mapped pages of the cloud
/// handed back after each wave of records: no copy of the cloud is made, and what the write
/// keeps resident does not grow with the cloud.
///
/// # Errors
/// I/O errors naming the file.
pub fn write_full_ply(
    path: &Path,
    points: &PointSet,
    scalars: Vec<(&str, PerPoint<'_, f32>)>,
    ints: Vec<(&str, PerPoint<'_, i32>)>,
    colors_of_first_int: Option<fn(i32) -> [u8; 3]>,
) -> Result<()> {
    let release = |r: std::ops::Range<usize>| {
        points.positions.release(r.start, r.len());
        if let Some(n) = &points.normals {
            n.release(r.start, r.len());
        }
        for v in scalars.iter().map(|(_, v)| v) {
            v.release(r.start, r.len());
        }
        for v in ints.iter().map(|(_, v)| v) {
            v.release(r.start, r.len());
        }
    };
    write_ply(
        path,
        &PlyData {
            positions: &points.positions,
            double: needs_double(points),
            normals: points.normals.as_deref(),
            scalars: scalars.clone(),
            ints: ints.clone(),
            colors: None,
            colors_of_first_int,
            faces: None,
            comments: vec!["medial-stream".to_string()],
            origin: Some(points.origin),
            written: Some(crate::io::ply::Written(&release)),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_full_npy_is_its_values_carried_back_plainly() {
        // Long enough for the mapped carry-back map to span many chunks (64 KiB in tests).
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (n, m) = (100_003, 977);
        let assign: Vec<u32> = (0..n).map(|_| rng.random_range(0..m)).collect();
        let f = dir.path().join("assign.npy");
        Column::write_npy(&f, &assign).unwrap();
        let mapped: Column<u32> = Column::map_npy(&f).unwrap();
        let values: Vec<i32> = (0..m as i32).map(|w| w * 7 - 300).collect();
        let got = dir.path().join("got.npy");
        write_full_npy(&got, &values, &mapped).unwrap();
        let plain: Vec<i32> = assign.iter().map(|&w| values[w as usize]).collect();
        let want = dir.path().join("want.npy");
        crate::io::npy::write(&want, &[n], crate::io::npy::Order::C, &plain).unwrap();
        assert_eq!(std::fs::read(&got).unwrap(), std::fs::read(&want).unwrap());
        let carried = PerPoint::Carried {
            values: &values,
            assign: &mapped,
        };
        assert!((0..n).all(|k| carried.at(k) == plain[k]));
        assert_eq!(carried.len(), n);
    }
}
