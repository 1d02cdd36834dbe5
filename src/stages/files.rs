//! What the stages share to write their files the same way: full-cloud PLYs in the input's
//! point order and coordinates, working-set values carried to every input point, the preview
//! size, and a stage's list of files with its report ([`crate::pipeline::StageOutput`]).

use std::path::{Path, PathBuf};

use crate::data::PointSet;
use crate::error::Result;
use crate::io::ply::{write_ply, PlyData};
use crate::pipeline::StageOutput;
use crate::stages::{diffusion, sample};

/// Side of each of the three views of a preview picture.
pub const PREVIEW_PIXELS: u32 = 360;

/// A stage's files and report.
pub fn outputs(files: Vec<PathBuf>, report: serde_json::Value) -> StageOutput {
    StageOutput { files, report }
}

/// Working-set values carried to every point of the full cloud, as f32.
pub fn to_full(values: &[f64], set: &sample::WorkingSet) -> Vec<f32> {
    diffusion::carry_back(values, &set.assign)
        .iter()
        .map(|&v| v as f32)
        .collect()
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
    scalars: Vec<(&str, &[f32])>,
    ints: Vec<(&str, &[i32])>,
    colors_of_first_int: Option<fn(i32) -> [u8; 3]>,
) -> Result<()> {
    let release = |r: std::ops::Range<usize>| {
        points.positions.release(r.start, r.len());
        if let Some(n) = &points.normals {
            n.release(r.start, r.len());
        }
    };
    write_ply(
        path,
        &PlyData {
            positions: &points.positions,
            double: needs_double(points),
            normals: points.normals.as_deref(),
            scalars,
            ints,
            colors: None,
            colors_of_first_int,
            faces: None,
            comments: vec!["medial-stream".to_string()],
            origin: Some(points.origin),
            written: Some(crate::io::ply::Written(&release)),
        },
    )
}
