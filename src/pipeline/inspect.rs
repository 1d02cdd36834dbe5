//! Commands on a finished run directory: export the kernel for outside tools, compute the
//! diffusion distance field from any point. They read only what the manifest lists as
//! complete and verified, and refuse anything else with a message naming the stage.

use crate::pipeline::graph::Stage;
use std::path::{Path, PathBuf};

use super::job;
use super::manifest::StageEntry;
use crate::data::chunk::{read_chunk_header, ChunkKind};
use crate::data::matrix::{write_matrix_market, ChunkEntry, ChunkedMatrix};
use crate::data::Vec3;
use crate::error::{Error, Result};
use crate::stages::diffusion::DiffusionMap;

/// The verified entry of `stage` in the run directory `run`.
fn finished_stage(run: &Path, stage: &str) -> Result<StageEntry> {
    // A damaged manifest is rebuilt (in memory: this command writes nothing) from the
    // stage records.
    let manifest = super::manifest::load_or_rebuild(run)?
        .map(super::manifest::Found::into_manifest)
        .ok_or_else(|| Error::RunDir {
            path: run.to_path_buf(),
            reason: "no manifest.json: not a medial-stream run directory".into(),
        })?;
    let entry = manifest
        .stages
        .get(stage)
        .filter(|e| e.complete)
        .ok_or_else(|| Error::RunDir {
            path: run.to_path_buf(),
            reason: format!("stage `{stage}` has not finished in this run (run the job first)"),
        })?;
    for a in &entry.outputs {
        super::manifest::verify_artifact(run, a)?;
    }
    Ok(entry.clone())
}

/// The kernel's full-row chunks of a finished run, as a matrix.
///
/// # Errors
/// [`Error::RunDir`] when the kernel stage has not finished; chunk errors.
pub fn kernel_matrix(run: &Path) -> Result<ChunkedMatrix> {
    let entry = finished_stage(run, "kernel")?;
    let mut chunks: Vec<&str> = entry
        .outputs
        .iter()
        .filter(|a| a.path.ends_with(".msch"))
        .map(|a| a.path.as_str())
        .collect();
    chunks.sort();
    let entries = chunks
        .iter()
        .map(|p| read_chunk_header(&run.join(p)).map(|m| ChunkEntry::from_meta(p, &m)))
        .collect::<Result<Vec<_>>>()?;
    ChunkedMatrix::open(run, ChunkKind::Full, entries)
}

/// `medial-stream export kernel`: the kernel as a MatrixMarket coordinate file (general,
/// real, 1-based), or, when `mtx` ends in `.npz`, as SciPy's CSR archive
/// (`scipy.sparse.load_npz`); optionally the DUB balls as CSV.
///
/// # Errors
/// As [`kernel_matrix`]; I/O errors.
pub fn export_kernel(run: &Path, mtx: &Path, dub_csv: Option<&Path>) -> Result<u64> {
    let m = kernel_matrix(run)?;
    let npz = mtx
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npz"));
    if npz {
        crate::io::npz::write_csr(mtx, &m)?;
    } else {
        write_matrix_market(&m, mtx, false)?;
    }
    if let Some(csv) = dub_csv {
        let src = Stage::Kernel.path(run, "dub.csv");
        let bytes = std::fs::read(&src).map_err(|e| Error::io(&src, e))?;
        crate::io::atomic::write_bytes_atomic(csv, &bytes)?;
    }
    Ok(m.nnz())
}

/// Where a distance field starts.
#[derive(Debug, Clone, Copy)]
pub enum SourcePoint {
    /// An index into the input cloud.
    Index(usize),
    /// The input point nearest to this position (input coordinates).
    Near(Vec3),
}

/// `medial-stream distance`: the diffusion distance from one point to every point of the
/// full-resolution cloud, written as a PLY with `scalar_distance` to `out` (default
/// `RUN/distance-INDEX.ply`). Returns the source index and the file written.
///
/// # Errors
/// [`Error::RunDir`] when the diffusion stage has not finished; [`Error::Config`] for a source
/// index out of range; I/O errors.
pub fn distance_field(
    run: &Path,
    source: SourcePoint,
    out: Option<&Path>,
) -> Result<(usize, PathBuf)> {
    finished_stage(run, "diffusion")?;
    let points = job::load_oriented_cloud(run, &finished_stage(run, "normals")?)?;
    let working = crate::stages::sample::load(run)?;
    let map = DiffusionMap::read(&Stage::Diffusion.path(run, "map.f64"))?;
    let s = match source {
        SourcePoint::Index(i) if i < points.len() => i,
        SourcePoint::Index(i) => {
            return Err(Error::config(
                "--source",
                format!(
                    "point {i} does not exist: the cloud has {} points",
                    points.len()
                ),
            ))
        }
        SourcePoint::Near(q) => {
            let index = crate::spatial::KnnIndex::build(&points.positions);
            index
                .nearest(crate::data::point_set::sub(q, points.origin))
                .0 as usize
        }
    };
    let field = map.distances_f32(working.assign[s] as usize);
    let full = crate::data::PerPoint::Carried {
        values: &field,
        assign: &working.assign,
    };
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| run.join(format!("distance-{s}.ply")));
    crate::stages::files::write_full_ply(
        &out,
        &points,
        vec![("scalar_distance", full)],
        vec![],
        None,
    )?;
    Ok((s, out))
}
