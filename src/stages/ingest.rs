//! Stage `ingest`: read the input (a file or a `builtin:` demo shape), validate it, apply the
//! duplicate policy, and recentre it in f64 (see [`crate::data::PointSet`]).
//!
//! Output: the full-resolution cloud in the local frame, the scanner positions (in the same
//! frame) when the input carries them, and the ground-truth part labels of demo shapes.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{DuplicatePolicy, IngestConfig};
use rayon::prelude::*;

use crate::data::point_set::sub;
use crate::data::scratch::Appender;
use crate::data::{Column, PointSet, Vec3};
use crate::error::{Error, IoContext, Result};
use crate::io::stream::VertexBlock;
use crate::{demo, io};

/// Everything later stages need from the input.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Ingested {
    /// The cloud, recentred; normals unit when given.
    pub points: PointSet,
    /// Scanner positions in the local frame.
    pub viewpoints: Vec<Vec3>,
    /// Per point, the index of the viewpoint of its scan (E57).
    pub point_view: Option<Vec<u32>>,
    /// Ground-truth part per point (demo shapes only).
    pub truth: Option<Vec<u32>>,
    /// Extra per-point properties of the input, by name.
    pub scalars: Vec<(String, Vec<f32>)>,
    /// The input's points dropped as duplicates: `[first, dup]` in input indices, ordered
    /// by `dup` ([`io::validate::find_duplicates`]); empty when none were. Not in
    /// `cloud.bin`: it is `duplicates.npy`, mapped, for whatever maps the input's records
    /// to the kept points ([`io::validate::StandIns`]: the LAS write-back).
    #[serde(skip)]
    pub duplicates: Column<[u32; 2]>,
}

impl Ingested {
    /// The scanner positions in the local frame: the input's own, then `extra` (given in the
    /// input's coordinates, as `normals.viewpoints` is).
    pub fn scanner_positions(&self, extra: &[[f64; 3]]) -> Vec<Vec3> {
        let origin = self.points.origin;
        let mut out = self.viewpoints.clone();
        out.extend(
            extra
                .iter()
                .map(|v| crate::data::point_set::sub(*v, origin)),
        );
        out
    }
}

/// What `ingest` reports.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct IngestReport {
    /// The input as named in the job.
    pub input: String,
    /// Format description.
    pub format: String,
    /// Points read.
    pub points_read: usize,
    /// Points dropped as exact duplicates (policy `drop`).
    pub duplicates_dropped: usize,
    /// Points kept.
    pub points: usize,
    /// Whether the input had normals.
    pub had_normals: bool,
    /// Scanner positions known.
    pub viewpoints: usize,
    /// Bounding-box diagonal.
    pub bbox_diagonal: f64,
    /// The local frame's origin in the input's coordinates (the bounding-box centre): what
    /// `points.npy` holds is each point minus this.
    pub origin: Vec3,
}

/// Read and validate the input. `path` is `None` for `builtin:` inputs.
///
/// # Errors
/// Reader and validation errors naming the file and the element; duplicate points under the
/// `error` policy.
pub fn read(
    input: &str,
    path: Option<&Path>,
    cfg: &IngestConfig,
    seed: u64,
) -> Result<(Ingested, IngestReport)> {
    let (mut ing, format, origin_name) = match path {
        None => {
            let name = input.trim_start_matches("builtin:");
            let shape = demo::builtin(name, cfg.builtin_points, seed)?;
            let points = PointSet::from_absolute(shape.points, Some(shape.normals));
            let ing = Ingested {
                points,
                viewpoints: vec![],
                point_view: None,
                truth: Some(shape.labels),
                scalars: vec![],
                duplicates: Column::default(),
            };
            (ing, format!("built-in shape `{name}`"), input.to_string())
        }
        Some(p) => {
            let cloud = io::read_cloud(p)?;
            let origin = cloud.points.origin;
            let ing = Ingested {
                viewpoints: cloud.viewpoints.iter().map(|v| sub(*v, origin)).collect(),
                points: cloud.points,
                point_view: cloud.point_view,
                truth: None,
                scalars: cloud.scalars,
                duplicates: Column::default(),
            };
            (ing, cloud.info.format, p.display().to_string())
        }
    };
    let points_read = ing.points.len();
    let dups = io::validate::find_duplicates(&ing.points.positions);
    if !dups.is_empty() {
        duplicates_allowed(cfg, &origin_name, &dups)?;
        drop_points(&mut ing, &dups);
        ing.duplicates = pairs(&dups);
    }
    let report = finish_report(input, format, points_read, &ing, &origin_name)?;
    Ok((ing, report))
}

/// The duplicate pairs as [`Ingested::duplicates`] holds them.
fn pairs(dups: &[(u32, u32)]) -> Column<[u32; 2]> {
    dups.iter().map(|&(a, b)| [a, b]).collect()
}

/// `Ok` when `dups` (not empty) may be dropped, the error of the `error` policy otherwise.
fn duplicates_allowed(cfg: &IngestConfig, origin_name: &str, dups: &[(u32, u32)]) -> Result<()> {
    let (first, dup) = dups[0];
    match cfg.duplicates {
        DuplicatePolicy::Error => Err(Error::input(
            origin_name,
            format!("vertex {dup}"),
            format!(
                "duplicate of vertex {first} ({} duplicate points in all; set \
                 ingest.duplicates = \"drop\" to keep only the first of each)",
                dups.len()
            ),
        )),
        DuplicatePolicy::Drop => Ok(()),
    }
}

/// The report of a cloud read and deduplicated; the error for one of fewer than 2 points.
fn finish_report(
    input: &str,
    format: String,
    points_read: usize,
    ing: &Ingested,
    origin_name: &str,
) -> Result<IngestReport> {
    if ing.points.len() < 2 {
        return Err(Error::input(
            origin_name,
            "whole file",
            "fewer than 2 distinct points",
        ));
    }
    Ok(IngestReport {
        input: input.to_string(),
        format,
        points_read,
        duplicates_dropped: points_read - ing.points.len(),
        points: ing.points.len(),
        had_normals: ing.points.normals.is_some(),
        viewpoints: ing.viewpoints.len(),
        bbox_diagonal: ing.points.bbox().map(|b| b.diagonal()).unwrap_or(0.0),
        origin: ing.points.origin,
    })
}

/// Points per bucket of the streaming duplicate search (one pass over the positions per
/// bucket) under `budget`: the bucket whose table fills a quarter of what the budget leaves
/// for plans ([`crate::pipeline::plan_share`]), 35 MB to 1.1 GB (0.87M to 28M points). A
/// 100M-point cloud takes 8 passes in 2 GiB. The result does not depend on it.
fn duplicate_bucket(budget: u64) -> usize {
    let share = crate::pipeline::plan_share(budget) / 4;
    io::validate::bucket_fitting(share.clamp(33 << 20, 33 << 25))
}

/// [`read`] and write a streamed input ([`io::stream::CloudStream`]: PLY, LAS/LAZ, text,
/// E57) without holding the cloud: one pass validates the
/// points, takes the bounding box (whose centre is the origin) and the extra properties; a
/// second writes them, recentred, to `points.npy` and `normals.npy`, which are then mapped. A
/// binary PLY with fixed-size records is decoded again for the second pass; any other input
/// (ascii PLY, PLY records with lists, LAS/LAZ, text, E57), dear to decode, is decoded once,
/// the first pass keeping a raw copy of its positions and normals in the stage directory
/// (`Scratch`, 24 or 48 bytes a point of disk, removed before the stage returns) that the
/// second reads back. The duplicate search runs over the mapped positions bucket by
/// bucket; under `ingest.duplicates = "drop"` the columns are then copied without the
/// duplicates. Gives the bits [`read`] gives (tests).
///
/// Still on the heap: the extra properties (`4n` bytes each), an E57 point's scan (`4n`)
/// and, with duplicates, their list (8 bytes each) until it is written. A block is validated as the whole-file reader validates the whole
/// cloud, so of several bad values in different blocks the first block's is named (the
/// whole-file PLY reader names the first non-finite coordinate of the file before any
/// out-of-range one).
fn read_streamed(
    dir: &Path,
    input: &str,
    path: &Path,
    cfg: &IngestConfig,
    s: &io::stream::CloudStream,
    budget: u64,
) -> Result<(Ingested, IngestReport, Vec<std::path::PathBuf>)> {
    let out = (|| {
        let origin_name = path.display().to_string();
        // Progress in points: the two passes over the file, then the duplicate search's passes
        // over the positions. Set again when the first pass has counted the points.
        let prog = crate::pipeline::progress::current();
        let bucket = duplicate_bucket(budget);
        let total = |n: usize| (2 + n.div_ceil(bucket) as u64) * n as u64;
        prog.set_total(total(s.len_hint()), "points");
        let mut scratch = if s.rereads_cheaply() {
            None
        } else {
            Some(Scratch::create(dir, s.has_normals())?)
        };
        let mut n = 0;
        let mut bbox: Option<crate::data::Aabb> = None;
        // Each point's scan (E57): the one per-point array held on the heap.
        let mut point_view: Option<Vec<u32>> = None;
        let mut scalars: Vec<(String, Vec<f32>)> = s
            .extra_names()
            .into_iter()
            .map(|name| (name, Vec::with_capacity(s.len_hint())))
            .collect();
        s.for_each_block(|_, b| {
            if let Some(bb) = io::par_bbox(&b.positions) {
                bbox = Some(bbox.map_or(bb, |a| a.union(bb)));
            }
            for ((_, all), e) in scalars.iter_mut().zip(&b.extras) {
                all.extend(e);
            }
            if let Some(v) = &b.views {
                point_view
                    .get_or_insert_with(|| Vec::with_capacity(s.len_hint()))
                    .extend(v);
            }
            n += b.positions.len();
            prog.inc(b.positions.len() as u64);
            match scratch.as_mut() {
                Some(sc) => sc.put(&b),
                None => Ok(()),
            }
        })?;
        prog.set_total(total(n), "points");
        let origin = bbox.expect("a stream has at least one vertex").centre();
        let pf = dir.join(POINTS_FILE);
        let nf = dir.join(NORMALS_FILE);
        let recentred =
            |p: &[Vec3]| -> Vec<Vec3> { p.par_iter().map(|&q| sub(q, origin)).collect() };
        // The second pass: the stream again, or the first pass's copy.
        let mut second = |f: &mut dyn FnMut(VertexBlock) -> Result<()>| match scratch.take() {
            Some(sc) => sc.read_back(n, f),
            None => s.for_each_block(|_, b| f(b)),
        };
        if s.has_normals() {
            Column::write_npy_with(&pf, n, |put_p| {
                Column::write_npy_with(&nf, n, |put_n| {
                    second(&mut |b| {
                        prog.inc(b.positions.len() as u64);
                        put_p(&recentred(&b.positions))?;
                        put_n(b.normals.as_deref().expect("the stream has normals"))
                    })
                })
            })?;
        } else {
            Column::write_npy_with(&pf, n, |put_p| {
                second(&mut |b| {
                    prog.inc(b.positions.len() as u64);
                    put_p(&recentred(&b.positions))
                })
            })?;
        }
        let mut ing = Ingested {
            points: PointSet {
                positions: Column::map_npy(&pf)?,
                normals: if s.has_normals() {
                    Some(Column::map_npy(&nf)?)
                } else {
                    None
                },
                origin,
            },
            viewpoints: s.viewpoints().iter().map(|&v| sub(v, origin)).collect(),
            point_view,
            truth: None,
            scalars,
            duplicates: Column::default(),
        };
        let mut files = vec![pf.clone()];
        if s.has_normals() {
            files.push(nf.clone());
        }
        let dups =
            io::validate::find_duplicates_bucketed(&ing.points.positions, bucket, &|k| prog.inc(k));
        if !dups.is_empty() {
            duplicates_allowed(cfg, &origin_name, &dups)?;
            ing.points.positions = copy_without(&pf, &ing.points.positions, &dups)?;
            if let Some(nrm) = &ing.points.normals {
                ing.points.normals = Some(copy_without(&nf, nrm, &dups)?);
            }
            drop_from_heap_arrays(&mut ing, &dups);
            ing.duplicates = pairs(&dups);
        }
        let report = finish_report(input, s.format(), n, &ing, &origin_name)?;
        Ok((ing, report, files))
    })();
    Scratch::remove(dir);
    if out.is_err() {
        // Nothing of a refused or failed input stays behind (the columns can be gigabytes).
        for f in [POINTS_FILE, NORMALS_FILE] {
            let _ = std::fs::remove_file(dir.join(f));
        }
    }
    out
}

/// The first pass's absolute positions and normals as raw `f64` triples in the stage
/// directory ([`Appender`]), for streams that are dear to decode twice (`read_streamed`). Named as
/// temporary files (`.NAME.tmp`), so a run that crashes mid-pass removes them when it resumes.
struct Scratch {
    files: Vec<(std::path::PathBuf, Appender)>,
}

/// The scratch files' names, positions first.
const SCRATCH_FILES: [&str; 2] = [".points.abs.tmp", ".normals.abs.tmp"];

impl Scratch {
    fn create(dir: &Path, normals: bool) -> Result<Scratch> {
        let mut files = Vec::new();
        for name in &SCRATCH_FILES[..1 + usize::from(normals)] {
            let path = dir.join(name);
            let w = Appender::create(&path)?;
            files.push((path, w));
        }
        Ok(Scratch { files })
    }

    fn put(&mut self, b: &VertexBlock) -> Result<()> {
        let columns = std::iter::once(&b.positions).chain(b.normals.as_ref());
        for ((_, w), col) in self.files.iter_mut().zip(columns) {
            w.put(col)?;
        }
        Ok(())
    }

    /// Hand the `n` points back in blocks, in order (normals when written).
    fn read_back(self, n: usize, f: &mut dyn FnMut(VertexBlock) -> Result<()>) -> Result<()> {
        use std::io::Read;
        const BLOCK: usize = 1 << 16;
        let mut readers = Vec::new();
        for (path, w) in self.files {
            drop(w.flush()?);
            let r = std::fs::File::open(&path).at(&path)?;
            readers.push((path, std::io::BufReader::with_capacity(1 << 20, r)));
        }
        let normals = readers.len() > 1;
        let mut read = |k: usize, len: usize| -> Result<Vec<Vec3>> {
            let (path, r) = &mut readers[k];
            let mut v = vec![[0.0; 3]; len];
            r.read_exact(bytemuck::cast_slice_mut(&mut v))
                .at(path.as_path())?;
            Ok(v)
        };
        for first in (0..n).step_by(BLOCK) {
            let len = BLOCK.min(n - first);
            let positions = read(0, len)?;
            let normals = if normals { Some(read(1, len)?) } else { None };
            f(VertexBlock {
                positions,
                normals,
                extras: vec![],
                views: None,
            })?;
        }
        Ok(())
    }

    /// Remove whatever scratch files `dir` holds.
    fn remove(dir: &Path) {
        for name in SCRATCH_FILES {
            let _ = std::fs::remove_file(dir.join(name));
        }
    }
}

/// Rewrite column file `path` (mapped as `col`) without the points `dups` names (ordered by
/// their second index), chunk by chunk, and map the result.
fn copy_without(path: &Path, col: &Column<Vec3>, dups: &[(u32, u32)]) -> Result<Column<Vec3>> {
    let kept = col.len() - dups.len();
    Column::write_npy_with(path, kept, |put| {
        let mut d = dups.iter().map(|&(_, d)| d as usize).peekable();
        let mut out = Vec::new();
        col.try_for_each_chunk(|start, chunk| {
            out.clear();
            for (i, &p) in chunk.iter().enumerate() {
                if d.next_if_eq(&(start + i)).is_none() {
                    out.push(p);
                }
            }
            put(&out)
        })
    })?;
    Column::map_npy(path)
}

/// A lower bound on the peak memory of [`run`] for an input of `n` points (bytes), for the
/// runner to refuse a job whose memory budget is smaller. A `streamed` input
/// (`read_streamed`) holds a block of points (PLY: 2^19 records; LAS, E57: 2^16 records;
/// text: 4 MiB of lines, at most 700 000 points) and a bucket of the duplicate search, whose size
/// follows `budget`, and each point's scan when the file gives it (`views`, E57: `4n`; not
/// counted: its extra properties, `4n` each). Otherwise: the cloud in memory, `24n` for the
/// f64 positions and `24n` more for normals when the input has them, plus the duplicate
/// search's index array (`4n`, [`io::find_duplicates`]), plus the input file's `file_bytes`:
/// a file read whole is mapped and every page of it is touched before the first is let go,
/// so all of it is resident at once (20M points of ascii PLY, before it streamed: 1.28 GB of
/// a 2149 MiB peak). Not counted: extra per-point properties (`4n` each, as f32).
pub fn min_bytes(
    n: usize,
    has_normals: bool,
    streamed: bool,
    views: bool,
    budget: u64,
    file_bytes: u64,
) -> u64 {
    let views = if views { 4 * n as u64 } else { 0 };
    if streamed {
        // Two decoded blocks (a block and its recentred copy), 48 bytes a record each, or
        // the duplicate search.
        let block = 2 * 48 * n.min(1 << 19) as u64;
        return views + block.max(io::validate::bucketed_bytes(n, duplicate_bucket(budget)));
    }
    (24 + if has_normals { 24 } else { 0 } + 4u64)
        .saturating_mul(n as u64)
        .saturating_add(views)
        .saturating_add(file_bytes)
}

/// `Ok` when `dups` is a list [`io::validate::StandIns`] can follow for `kept` kept points:
/// pairs `[first, dup]` ordered by `dup`, each `first` an earlier point that is no duplicate
/// itself, every index among the `kept + dups.len()` points read.
fn check_duplicates(path: &Path, dups: &[[u32; 2]], kept: usize) -> Result<()> {
    let read = kept + dups.len();
    let mut after = None;
    let bad = dups.iter().position(|&[first, dup]| {
        let bad = first >= dup
            || dup as usize >= read
            || after.is_some_and(|a| dup <= a)
            || dups.binary_search_by_key(&first, |d| d[1]).is_ok();
        after = Some(dup);
        bad
    });
    match bad {
        Some(k) => Err(Error::corrupt(
            path,
            format!(
                "pair {k} is not a later duplicate of a kept earlier point of {read}, in order"
            ),
        )),
        None => Ok(()),
    }
}

/// Remove the later copy of every duplicate pair from every per-point array.
fn drop_points(ing: &mut Ingested, dups: &[(u32, u32)]) {
    without_duplicates(ing.points.positions.make_mut(), dups);
    if let Some(n) = ing.points.normals.as_mut() {
        without_duplicates(n.make_mut(), dups);
    }
    drop_from_heap_arrays(ing, dups);
}

/// [`drop_points`] for the per-point arrays held on the heap (not the cloud's columns, which
/// the streamed ingest copies file to file, `copy_without`).
fn drop_from_heap_arrays(ing: &mut Ingested, dups: &[(u32, u32)]) {
    if let Some(v) = ing.point_view.as_mut() {
        without_duplicates(v, dups);
    }
    if let Some(t) = ing.truth.as_mut() {
        without_duplicates(t, dups);
    }
    for (_, s) in ing.scalars.iter_mut() {
        without_duplicates(s, dups);
    }
}

/// Remove from `v` the points `dups` names (ordered by their second index), in one pass.
fn without_duplicates<T>(v: &mut Vec<T>, dups: &[(u32, u32)]) {
    let mut d = dups.iter().map(|&(_, d)| d as usize).peekable();
    let mut i = 0;
    v.retain(|_| {
        let gone = d.next_if_eq(&i).is_some();
        i += 1;
        !gone
    });
}

/// Magic of the stage's blob, `cloud.bin`.
const CLOUD_MAGIC: [u8; 4] = *b"MSPC";

/// The local-frame positions, `points.npy` (`n × 3` doubles, [`Column`]).
const POINTS_FILE: &str = "points.npy";
/// The input's unit normals, `normals.npy`, when it has them.
const NORMALS_FILE: &str = "normals.npy";
/// The duplicate pairs, `duplicates.npy` (`d × 2` u32, [`Ingested::duplicates`]).
const DUPLICATES_FILE: &str = "duplicates.npy";

/// `cloud.bin`: everything of [`Ingested`] but its columns (positions, normals, duplicates),
/// which are `.npy` files
/// beside it so that later stages map them instead of holding them (`data::column`).
#[derive(Serialize)]
struct MetaRef<'a> {
    origin: &'a Vec3,
    has_normals: bool,
    viewpoints: &'a [Vec3],
    point_view: &'a Option<Vec<u32>>,
    truth: &'a Option<Vec<u32>>,
    scalars: &'a [(String, Vec<f32>)],
}

/// [`MetaRef`] read back (the same fields in the same order).
#[derive(Deserialize)]
struct Meta {
    origin: Vec3,
    has_normals: bool,
    viewpoints: Vec<Vec3>,
    point_view: Option<Vec<u32>>,
    truth: Option<Vec<u32>>,
    scalars: Vec<(String, Vec<f32>)>,
}

/// What the stage reads: the job's input.
pub struct Inputs<'a> {
    /// `job.input` as written (a file or `builtin:<shape>`).
    pub input: &'a str,
    /// The input file, `None` for a built-in shape.
    pub path: Option<&'a Path>,
    /// `[ingest]`.
    pub cfg: &'a IngestConfig,
    /// `job.seed`.
    pub seed: u64,
    /// `job.memory_budget`, bytes (the streamed duplicate search's bucket follows it).
    pub budget: u64,
}

/// [`read`] the input and write it: `points.npy`, `normals.npy` (when the input has normals),
/// `duplicates.npy` and the rest as `cloud.bin`. The value handed on maps the `.npy` files,
/// so the heap copy of the cloud is gone when the stage returns. A binary PLY with fixed-size
/// records, a LAS/LAZ, a text or an E57 file is streamed instead (`read_streamed`): it is never whole on the
/// heap.
///
/// # Errors
/// As [`read`]; I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> Result<(Ingested, crate::pipeline::StageOutput)> {
    let stream = match x.path {
        Some(p) if io::streams(p) => Some(io::stream::CloudStream::open(p)?),
        _ => None,
    };
    let (mut ing, report, mut files) = match (stream, x.path) {
        (Some(s), Some(p)) => read_streamed(&ctx.dir, x.input, p, x.cfg, &s, x.budget)?,
        _ => {
            let (mut ing, report) = read(x.input, x.path, x.cfg, x.seed)?;
            let mut files = vec![ctx.dir.join(POINTS_FILE)];
            Column::write_npy(&files[0], &ing.points.positions)?;
            ing.points.positions = Column::map_npy(&files[0])?;
            if let Some(n) = &ing.points.normals {
                let f = ctx.dir.join(NORMALS_FILE);
                Column::write_npy(&f, n)?;
                ing.points.normals = Some(Column::map_npy(&f)?);
                files.push(f);
            }
            (ing, report, files)
        }
    };
    let f = ctx.dir.join(DUPLICATES_FILE);
    Column::write_npy(&f, &ing.duplicates)?;
    ing.duplicates = Column::map_npy(&f)?;
    files.push(f);
    let f = ctx.dir.join("cloud.bin");
    let meta = MetaRef {
        origin: &ing.points.origin,
        has_normals: ing.points.normals.is_some(),
        viewpoints: &ing.viewpoints,
        point_view: &ing.point_view,
        truth: &ing.truth,
        scalars: &ing.scalars,
    };
    crate::data::blob::write_bincode(
        &f,
        CLOUD_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
        &meta,
    )?;
    files.push(f);
    let report = serde_json::to_value(&report).expect("reports serialise");
    Ok((ing, crate::stages::files::outputs(files, report)))
}

/// The validated, recentred input of a finished run, its columns mapped.
///
/// # Errors
/// Blob and `.npy` errors naming the file; [`Error::Corrupt`] when the columns and the
/// per-point arrays of `cloud.bin` disagree on the point count.
pub fn load(run: &Path) -> Result<Ingested> {
    use crate::pipeline::graph::Stage;
    let blob = Stage::Ingest.path(run, "cloud.bin");
    let meta: Meta = crate::data::blob::read_bincode(
        &blob,
        CLOUD_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
    )?;
    let positions: Column<Vec3> = Column::map_npy(&Stage::Ingest.path(run, POINTS_FILE))?;
    let normals = if meta.has_normals {
        let f = Stage::Ingest.path(run, NORMALS_FILE);
        let n: Column<Vec3> = Column::map_npy(&f)?;
        if n.len() != positions.len() {
            return Err(Error::corrupt(
                &f,
                format!("{} normals for {} points", n.len(), positions.len()),
            ));
        }
        Some(n)
    } else {
        None
    };
    let n = positions.len();
    let f = Stage::Ingest.path(run, DUPLICATES_FILE);
    // A run directory made before ingest kept its duplicates has none: its ingest stage is
    // stale (another fingerprint) and is redone by a run, but the read-only tools
    // (`distance`) still load it. Without the list a LAS write-back of such a cloud fails on
    // the point count; nothing else reads it.
    let duplicates: Column<[u32; 2]> = if f.exists() {
        Column::map_npy(&f)?
    } else {
        Column::default()
    };
    check_duplicates(&f, &duplicates, n)?;
    let lens = [
        meta.point_view.as_ref().map(Vec::len),
        meta.truth.as_ref().map(Vec::len),
    ]
    .into_iter()
    .flatten()
    .chain(meta.scalars.iter().map(|(_, v)| v.len()));
    if let Some(bad) = lens.into_iter().find(|&l| l != n) {
        return Err(Error::corrupt(
            &blob,
            format!("a per-point array of {bad} values for {n} points"),
        ));
    }
    Ok(Ingested {
        points: PointSet {
            positions,
            normals,
            origin: meta.origin,
        },
        viewpoints: meta.viewpoints,
        point_view: meta.point_view,
        truth: meta.truth,
        scalars: meta.scalars,
        duplicates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_duplicates_kept_map_every_input_point_to_its_stand_in() {
        // Random clouds on a coarse grid, so that many points coincide.
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let cfg = IngestConfig {
            duplicates: DuplicatePolicy::Drop,
            ..IngestConfig::default()
        };
        for seed in 0..20 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = rng.random_range(3..300);
            let mut pts: Vec<Vec3> = (0..n)
                .map(|_| [0, 1, 2].map(|_| rng.random_range(0..4) as f64))
                .collect();
            // At least two distinct points.
            pts[0] = [9.0; 3];
            let f = dir.path().join(format!("c{seed}.xyz"));
            let text: String = pts
                .iter()
                .map(|p| format!("{} {} {}\n", p[0], p[1], p[2]))
                .collect();
            std::fs::write(&f, text).unwrap();
            let (ing, report) = read("c.xyz", Some(&f), &cfg, 1).unwrap();
            assert_eq!(report.duplicates_dropped, ing.duplicates.len());
            let mut s = io::validate::StandIns::new(&ing.duplicates);
            for (i, p) in pts.iter().enumerate() {
                let k = s.of(i);
                assert_eq!(ing.points.absolute(k), *p, "seed {seed} point {i}");
            }
        }
    }

    #[test]
    fn a_damaged_duplicate_list_is_refused() {
        let f = Path::new("duplicates.npy");
        assert!(check_duplicates(f, &[[0, 2], [1, 3], [0, 5]], 4).is_ok());
        assert!(check_duplicates(f, &[], 4).is_ok());
        for (dups, kept) in [
            // A first that is itself dropped: its stand-in would be past the kept points.
            (vec![[0, 1], [1, 2]], 1),
            // A first after its duplicate, or the point itself.
            (vec![[3, 2]], 3),
            (vec![[2, 2]], 3),
            // Out of order, or past the points read.
            (vec![[0, 3], [0, 2]], 2),
            (vec![[0, 9]], 3),
        ] {
            let e = check_duplicates(f, &dups, kept).unwrap_err().to_string();
            assert!(
                e.contains("duplicates.npy") && e.contains("pair"),
                "{dups:?}: {e}"
            );
        }
    }

    #[test]
    fn min_bytes_covers_the_cloud_and_the_duplicate_search() {
        let cfg = IngestConfig {
            builtin_points: 3000,
            ..IngestConfig::default()
        };
        let (ing, _) = read("builtin:hand", None, &cfg, 1).unwrap();
        let n = ing.points.len();
        let cloud = std::mem::size_of_val(&ing.points.positions[..])
            + ing
                .points
                .normals
                .as_deref()
                .map_or(0, std::mem::size_of_val);
        let order = n * std::mem::size_of::<u32>();
        assert!(min_bytes(n, true, false, false, 1 << 30, 0) >= (cloud + order) as u64);
        assert!(min_bytes(n, false, false, false, 1 << 30, 0) >= (cloud / 2 + order) as u64);
        assert_eq!(
            min_bytes(n, false, false, false, 1 << 30, 1000),
            min_bytes(n, false, false, false, 1 << 30, 0) + 1000
        );
    }

    /// The streamed ingest of a binary PLY, a text file and a LAS/LAZ file gives exactly what
    /// the whole-file one gives: the same columns, properties and report, with and without
    /// normals, with duplicates dropped (in several blocks and buckets: unit tests use small
    /// ones) or refused with the same error, and no file left behind but the outputs.
    #[test]
    fn streamed_ingest_equals_the_whole_file_read() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for case in 0..6 {
            let n = [2, 2500, 4000, 3001, 10, 2999][case];
            let normals = case < 4;
            // Far from the origin, on a coarse grid in some cases so that points coincide.
            let pts: Vec<Vec3> = (0..n)
                .map(|_| {
                    let q: Vec3 = if case % 2 == 1 {
                        [0, 1, 2].map(|_| rng.random_range(0..12) as f64 * 0.25)
                    } else {
                        [rng.random(), rng.random(), rng.random()]
                    };
                    [q[0] + 5e5, q[1] - 3e6, q[2] + 12.0]
                })
                .collect();
            let nrm: Vec<Vec3> = (0..n)
                .map(|_| {
                    [
                        rng.random::<f64>() + 0.1,
                        rng.random(),
                        -rng.random::<f64>(),
                    ]
                })
                .collect();
            let extra: Vec<f32> = (0..n).map(|i| i as f32 * 0.5).collect();
            let ply = dir.path().join(format!("c{case}.ply"));
            io::write_ply(
                &ply,
                &io::PlyData {
                    positions: &pts,
                    double: case % 3 != 2,
                    normals: normals.then_some(&nrm[..]),
                    scalars: vec![("intensity", crate::data::PerPoint::Each(&extra))],
                    ints: vec![],
                    colors: None,
                    faces: None,
                    comments: vec![],
                    colors_of_first_int: None,
                    origin: None,
                    written: None,
                },
            )
            .unwrap();
            // The same as an ascii PLY.
            let ascii = dir.path().join(format!("c{case}_ascii.ply"));
            let mut body = format!("ply\nformat ascii 1.0\nelement vertex {n}\n");
            body += "property double x\nproperty double y\nproperty double z\n";
            if normals {
                body += "property double nx\nproperty double ny\nproperty double nz\n";
            }
            body += "property float intensity\nend_header\n";
            for i in 0..n {
                let [x, y, z] = pts[i];
                body += &format!("{x:?} {y:?} {z:?} ");
                if normals {
                    let [a, b, c] = nrm[i];
                    body += &format!("{a:?} {b:?} {c:?} ");
                }
                body += &format!("{:?}\n", extra[i]);
            }
            std::fs::write(&ascii, body).unwrap();
            // Text: `x y z nx ny nz`, or a `.pts` with intensity; a count line in some.
            let text = dir
                .path()
                .join(format!("c{case}.{}", if normals { "xyz" } else { "pts" }));
            let mut body = if case % 2 == 0 {
                format!("{n}\n")
            } else {
                "# a comment\n\n".to_string()
            };
            for i in 0..n {
                let [x, y, z] = pts[i];
                body += &if normals {
                    let [a, b, c] = nrm[i];
                    format!("{x:?} {y:?} {z:?} {a:?} {b:?} {c:?}\n")
                } else {
                    format!("{x:?},{y:?},{z:?},{:?}\r\n", extra[i])
                };
            }
            std::fs::write(&text, body).unwrap();
            let las = dir.path().join(format!(
                "c{case}.{}",
                if case % 2 == 0 { "laz" } else { "las" }
            ));
            io::las::tests::write(&las, &pts, 1e-4, [5e5, -3e6, 0.0]);
            // E57: two scans (one when there are two points), each from its own scanner.
            let e57 = dir.path().join(format!("c{case}.e57"));
            let half = n / 2;
            io::e57::tests::write(
                &e57,
                &[
                    ([5e5, -3e6, 20.0], &pts[..half]),
                    ([5e5 + 1.0, -3e6, 20.0], &pts[half..]),
                ],
            );
            for path in [&ply, &ascii, &text, &las, &e57] {
                for policy in [DuplicatePolicy::Drop, DuplicatePolicy::Error] {
                    let cfg = IngestConfig {
                        duplicates: policy,
                        ..IngestConfig::default()
                    };
                    let whole = read(&path.display().to_string(), Some(path), &cfg, 1);
                    let out = dir.path().join(format!("out{case}"));
                    let _ = std::fs::remove_dir_all(&out);
                    std::fs::create_dir_all(&out).unwrap();
                    assert!(io::streams(path), "{}", path.display());
                    let stream = io::stream::CloudStream::open(path).unwrap();
                    let input = path.display().to_string();
                    // The bucketed search itself is checked on several buckets in
                    // `io::validate`.
                    let streamed = read_streamed(&out, &input, path, &cfg, &stream, 64 << 20);
                    let what = format!("case {case} {}", path.display());
                    let left: Vec<_> = std::fs::read_dir(&out)
                        .unwrap()
                        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                        .collect();
                    match (whole, streamed) {
                        (Ok((w, wr)), Ok((s, sr, files))) => {
                            assert!(s.points.positions.is_mapped());
                            assert_eq!(s, w, "{what}");
                            assert_eq!(sr, wr, "{what}");
                            let with_normals = w.points.normals.is_some();
                            assert_eq!(files.len(), 1 + usize::from(with_normals), "{what}");
                            assert_eq!(left.len(), files.len(), "{what}: {left:?}");
                        }
                        (Err(we), Err(se)) => {
                            assert_eq!(se.to_string(), we.to_string());
                            assert!(left.is_empty(), "{what}: {left:?}");
                        }
                        (w, s) => panic!("{what}: {:?} vs {:?}", w.err(), s.err()),
                    }
                }
            }
        }
    }
}
