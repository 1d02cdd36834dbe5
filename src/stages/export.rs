//! Stage `export`: every input point with its part, its distance fields and its normal, as
//! LAS/LAZ. A LAS/LAZ input is written back record for record ([`las::write_back`]: its
//! scale, offset, CRS and extra bytes kept, the part as the classification where it fits);
//! any other input becomes a new LAS 1.4 file ([`las::write_new`]). Points dropped at ingest
//! as duplicates take the part of the point they repeat.

use std::path::Path;

use crate::data::{PerPoint, PointSet};
use crate::error::Result;
use crate::io::las::{self, Field, Values};
use crate::pipeline::{StageCtx, StageOutput};
use crate::stages::{diffusion, files, sample};

/// What the stage reads.
pub struct Inputs<'a> {
    /// The file's name in the stage directory ([`file_name`]).
    pub file: &'static str,
    /// The LAS/LAZ input to write back, when the input is one.
    pub las_input: Option<&'a Path>,
    /// The full cloud with its oriented normals.
    pub cloud: &'a PointSet,
    /// The input's points dropped at ingest as duplicates
    /// ([`crate::stages::ingest::Ingested::duplicates`]).
    pub duplicates: &'a [[u32; 2]],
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

/// Peak bytes for `working` working points, `sources` distance fields and `duplicates`
/// dropped points: the fields per working point (f64 while computed, then f32), the pages of
/// the duplicate pairs, and one batch of records in and out. Nothing per input point: parts,
/// distances and normals are looked up per record through the mapped carry-back map and
/// normals ([`PerPoint`]), whose pages are handed back batch by batch.
pub fn min_bytes(working: usize, sources: usize, duplicates: usize) -> u64 {
    let fields = working as u64 * (8 + 4 * sources as u64);
    fields + 8 * duplicates as u64 + 2 * las::WRITE_BATCH * las::MAX_RECORD
}

/// Write the cloud with its parts and fields.
///
/// # Errors
/// I/O errors naming the file; LAS errors of the input being written back.
pub fn run(ctx: &StageCtx, x: &Inputs<'_>) -> Result<((), StageOutput)> {
    let assign = &x.working.assign;
    let labels = PerPoint::Carried {
        values: x.labels,
        assign,
    };
    // Per working point (the diffusion stage's `distance-N` fields, carried back as written).
    let distances: Vec<(usize, Vec<f32>)> = x
        .sources
        .iter()
        .map(|&s| (s, x.map.distances_f32(assign[s] as usize)))
        .collect();
    let mut fields: Vec<Field<'_>> = distances
        .iter()
        .map(|(s, v)| Field {
            name: format!("distance_{s}"),
            description: format!("diffusion distance from {s}"),
            values: Values::F32(PerPoint::Carried { values: v, assign }),
        })
        .collect();
    if let Some(column) = &x.cloud.normals {
        for (axis, name) in ["nx", "ny", "nz"].into_iter().enumerate() {
            fields.push(Field {
                name: name.into(),
                description: "oriented normal".into(),
                values: Values::Axis { column, axis },
            });
        }
    }
    let file = ctx.dir.join(x.file);
    let written = match x.las_input {
        // Points dropped as duplicates take the part of the point they repeat.
        Some(input) => las::write_back(input, &file, &labels, &fields, x.duplicates)?,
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
