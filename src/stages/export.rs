//! Stage `export`: every input point with its part, its distance fields and its normal, as
//! LAS/LAZ. A LAS/LAZ input is written back record for record ([`las::write_back`]: its
//! scale, offset, CRS and extra bytes kept, the part as the classification where it fits);
//! any other input becomes a new LAS 1.4 file ([`las::write_new`]). Points dropped at ingest
//! as duplicates take the part of the point they repeat.

use std::path::Path;

use crate::data::PointSet;
use crate::error::Result;
use crate::io::las::{self, Field, Values};
use crate::pipeline::{StageCtx, StageOutput};
use crate::stages::{diffusion, files, ingest, sample};

/// What the stage reads.
pub struct Inputs<'a> {
    /// The file's name in the stage directory ([`file_name`]).
    pub file: &'static str,
    /// The LAS/LAZ input to write back, when the input is one.
    pub las_input: Option<&'a Path>,
    /// The full cloud with its oriented normals.
    pub cloud: &'a PointSet,
    /// The working set and its carry-back map.
    pub working: &'a sample::WorkingSet,
    /// The diffusion map, for the distance fields.
    pub map: &'a diffusion::DiffusionMap,
    /// The distance sources (input indices).
    pub sources: &'a [usize],
    /// The part of every working point.
    pub labels: &'a [u32],
}

/// The stage's file: `cloud.laz` for a LAZ input, else `cloud.las`.
pub fn file_name(las_input: bool, input: &str) -> &'static str {
    if las_input && input.to_ascii_lowercase().ends_with(".laz") {
        "cloud.laz"
    } else {
        "cloud.las"
    }
}

/// Peak bytes for `points` input points and `sources` distance fields: per point the part,
/// each distance and the normal as 4-byte values, and the part index of the duplicates'
/// stand-ins; one batch of records in and out on top. A LAS input of `read` points, more
/// than `points` (duplicates were dropped), is read again whole to map each of its points
/// to its stand-in ([`ingest::input_to_kept`]: the positions, their sort order, the map
/// and its scratch, 40 bytes a point).
pub fn min_bytes(points: usize, sources: usize, read: Option<usize>) -> u64 {
    let columns = 2 + sources as u64 + 3;
    let kept = read.filter(|&m| m != points).map_or(0, |m| 40 * m as u64);
    points as u64 * 4 * columns + kept + 2 * las::WRITE_BATCH * las::MAX_RECORD
}

/// Write the cloud with its parts and fields.
///
/// # Errors
/// I/O errors naming the file; LAS errors of the input being written back.
pub fn run(ctx: &StageCtx, x: &Inputs<'_>) -> Result<((), StageOutput)> {
    let n = x.cloud.len() as u64;
    let labels = diffusion::carry_back(x.labels, &x.working.assign);
    let distances: Vec<(usize, Vec<f32>)> = x
        .sources
        .iter()
        .map(|&s| {
            let field = x.map.distances_from(x.working.assign[s] as usize);
            (s, files::to_full(&field, x.working))
        })
        .collect();
    let normals: Option<[Vec<f32>; 3]> = x
        .cloud
        .normals
        .as_ref()
        .map(|nv| [0, 1, 2].map(|k| nv.iter().map(|v| v[k] as f32).collect()));
    let mut fields: Vec<Field<'_>> = distances
        .iter()
        .map(|(s, v)| Field {
            name: format!("distance_{s}"),
            description: format!("diffusion distance from {s}"),
            values: Values::F32(v),
        })
        .collect();
    if let Some(nv) = &normals {
        for (k, name) in ["nx", "ny", "nz"].into_iter().enumerate() {
            fields.push(Field {
                name: name.into(),
                description: "oriented normal".into(),
                values: Values::F32(&nv[k]),
            });
        }
    }
    let file = ctx.dir.join(x.file);
    let written = match x.las_input {
        Some(input) => {
            // Points dropped as duplicates take the part of the point they repeat.
            let kept = match las::declared_points(input) {
                Some((m, _)) if m != n => Some(ingest::input_to_kept(input)?),
                _ => None,
            };
            las::write_back(input, &file, &labels, &fields, kept.as_deref())?
        }
        None => las::write_new(&file, x.cloud, &labels, &fields, false)?,
    };
    let report = serde_json::json!({
        "file": x.file,
        "written_back": x.las_input.is_some(),
        "points": written.points,
        "classification_is_segment": written.classification_is_segment,
        "extra_bytes": written.extra_bytes,
    });
    Ok(((), files::outputs(vec![file], report)))
}
