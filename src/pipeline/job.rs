//! Running a job: every stage of the graph ([`super::graph::STAGES`]) in order, each with
//! the fingerprint [`super::graph::fingerprints`] gives it, through [`Runner::stage`].

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::graph::{self, Fingerprints, STAGE_DATA_VERSION};
use super::manifest::hash_file;
use super::progress::Progress;
use super::{RunOptions, Runner, StageOutput, StageTiming};
use crate::config::{JobConfig, Source};
use crate::data::blob;
use crate::data::PointSet;
use crate::error::{Error, IoContext, Result};
use crate::io::ply::{write_ply, PlyData};
use crate::render;
use crate::stages::{diffusion, dub, eigen, ingest, kernel, normals, reconstruct, sample, segment};

/// Magic of the stage blobs this module writes.
const CLOUD_MAGIC: [u8; 4] = *b"MSPC";
const NORMALS_MAGIC: [u8; 4] = *b"MSNO";
const WORKING_MAGIC: [u8; 4] = *b"MSWS";
const SEGMENT_MAGIC: [u8; 4] = *b"MSSG";
/// Side of each of the three views of a preview picture.
const PREVIEW_PIXELS: u32 = 360;

/// What a finished run tells the user.
#[derive(Debug, Serialize)]
pub struct RunSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Per-stage timings.
    pub stages: Vec<StageTiming>,
    /// User-facing output files, relative to the run directory.
    pub outputs: Vec<(String, String)>,
}

impl RunSummary {
    /// A short human-readable summary.
    pub fn render(&self) -> String {
        let mut s = format!("run directory: {}\n", self.run_dir.display());
        for t in &self.stages {
            let how = if t.reused { "reused" } else { "ran" };
            let peak = t
                .peak_rss_bytes
                .map(|b| format!("{:>8.1} MiB peak", b as f64 / (1 << 20) as f64))
                .unwrap_or_default();
            s += &format!(
                "  {:<12} {how:<6} {:>8.2} s {peak}\n",
                t.stage, t.wall_seconds
            );
        }
        s += "outputs:\n";
        for (what, path) in &self.outputs {
            s += &format!("  {what:<28} {path}\n");
        }
        s
    }
}

/// Fingerprint of the job's input: the content hash of a file, or the name of a demo shape.
///
/// # Errors
/// [`Error::Io`] when the file cannot be read.
pub fn input_fingerprint(cfg: &JobConfig, source: &Source) -> Result<String> {
    match cfg.input_path(source) {
        None => Ok(cfg.job.input.clone()),
        Some(p) => {
            if !p.exists() {
                return Err(Error::input(&p, "file", "does not exist"));
            }
            Ok(format!("blake3:{}", hash_file(&p)?.1))
        }
    }
}

/// Run the whole job.
///
/// # Errors
/// The first stage error.
pub fn run(cfg: &JobConfig, source: &Source, opts: &RunOptions) -> Result<RunSummary> {
    run_reporting(cfg, source, opts, &Progress::default())
}

/// Run the whole job, reporting the stages' progress to `progress`.
///
/// # Errors
/// The first stage error.
pub fn run_reporting(
    cfg: &JobConfig,
    source: &Source,
    opts: &RunOptions,
    progress: &Progress,
) -> Result<RunSummary> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.job.threads)
        .build()
        .map_err(|e| Error::config("job.threads", e.to_string()))?;
    pool.install(|| run_in_pool(cfg, source, opts, progress))
}

fn run_in_pool(
    cfg: &JobConfig,
    source: &Source,
    opts: &RunOptions,
    progress: &Progress,
) -> Result<RunSummary> {
    let input_path = cfg.input_path(source);
    let input_fp = input_fingerprint(cfg, source)?;
    let fps = graph::fingerprints(cfg, &input_fp);
    let mut runner = Runner::open(&cfg.job.run_dir, &cfg.job.input, &input_fp, opts)?;
    runner.set_progress(progress.clone());
    let mut outputs = vec![];

    // 01-ingest
    let seed = cfg.job.seed;
    let ing: ingest::Ingested = stage(
        &mut runner,
        &fps,
        "ingest",
        |run, _| load_ingested(run),
        |ctx| {
            let (ing, report) =
                ingest::run(&cfg.job.input, input_path.as_deref(), &cfg.ingest, seed)?;
            let f = ctx.dir.join("cloud.bin");
            blob::write_bincode(&f, CLOUD_MAGIC, STAGE_DATA_VERSION, &ing)?;
            Ok((
                ing,
                StageOutput {
                    files: vec![f],
                    report: to_json(&report),
                },
            ))
        },
    )?;

    // 02-normals
    let points: PointSet = stage(
        &mut runner,
        &fps,
        "normals",
        |run, _| {
            Ok(PointSet {
                normals: Some(load_normals(run)?),
                ..ing.points.clone()
            })
        },
        |ctx| {
            let mut points = ing.points.clone();
            let mut viewpoints = ing.viewpoints.clone();
            let origin = points.origin;
            for v in &cfg.normals.viewpoints {
                viewpoints.push(crate::data::point_set::sub(*v, origin));
            }
            let report = normals::run(
                &cfg.normals,
                &mut points,
                &viewpoints,
                ing.point_view.as_deref(),
            )?;
            let f = ctx.dir.join("normals.bin");
            let n = points.normals.as_ref().expect("normals stage sets normals");
            blob::write_bincode(&f, NORMALS_MAGIC, STAGE_DATA_VERSION, n)?;
            Ok((
                points,
                StageOutput {
                    files: vec![f],
                    report: to_json(&report),
                },
            ))
        },
    )?;

    // 03-sample
    let working: sample::WorkingSet = stage(
        &mut runner,
        &fps,
        "sample",
        |run, _| load_working_set(run),
        |ctx| {
            let ws = sample::run(&cfg.sample, &points.positions, seed);
            let f = ctx.dir.join("working.bin");
            blob::write_bincode(&f, WORKING_MAGIC, STAGE_DATA_VERSION, &ws)?;
            let ply = ctx.dir.join("working.ply");
            write_working_ply(&ply, &points, &ws, ing.truth.as_deref())?;
            let report = to_json(&ws.report);
            Ok((
                ws,
                StageOutput {
                    files: vec![f, ply],
                    report,
                },
            ))
        },
    )?;
    outputs.push((
        "oriented working cloud".to_string(),
        "03-sample/working.ply".to_string(),
    ));
    let work_points = points.select(&working.indices);

    // 04-kernel
    let kernel_out = kernel::stage::run_stage(&mut runner, cfg, &work_points, fps.get("sample"))?;
    debug_assert_eq!(kernel_out.fingerprint, fps.get("kernel"));
    outputs.extend(kernel_out.outputs.iter().cloned());

    // 05-eigen
    let (spectrum, fp_eigen) = eigen::stage::run_stage(&mut runner, cfg, &kernel_out)?;
    debug_assert_eq!(fp_eigen, fps.get("eigen"));
    outputs.push(("spectrum (text)".into(), "05-eigen/eigenvalues.txt".into()));

    // 06-diffusion
    let sources = resolve_sources(cfg, &points)?;
    let map: diffusion::DiffusionMap = stage(
        &mut runner,
        &fps,
        "diffusion",
        |run, _| diffusion::DiffusionMap::read(&run.join("06-diffusion/map.f64")),
        |ctx| {
            let map = diffusion::DiffusionMap::build(
                &work_points.positions,
                &spectrum.connected,
                &spectrum.degree,
                &spectrum.values,
                spectrum.vectors(),
                cfg.diffusion.t,
            );
            let f = ctx.dir.join("map.f64");
            map.write(&f)?;
            let mut files = vec![f];
            for &s in &sources {
                let d = map.distances_from(working.assign[s] as usize);
                let full: Vec<f32> = diffusion::carry_back(&d, &working.assign)
                    .iter()
                    .map(|&v| v as f32)
                    .collect();
                let ply = ctx.dir.join(format!("distance-{s}.ply"));
                write_full_ply(
                    &ply,
                    &points,
                    vec![("scalar_distance", &full)],
                    vec![],
                    None,
                )?;
                files.push(ply);
            }
            if let Some(&first) = sources.first() {
                let d = map.distances_from(working.assign[first] as usize);
                let field: Vec<f32> = d.iter().map(|&v| v as f32).collect();
                let img = render::points_sheet(
                    &work_points.positions,
                    work_points.normals.as_deref(),
                    &render::colormap(&field),
                    PREVIEW_PIXELS,
                );
                let png = ctx.dir.join("preview.png");
                render::write_png(&png, &img)?;
                files.push(png);
            }
            let report = serde_json::json!({"rows": map.rows, "cols": map.cols, "t": map.t, "sources": sources});
            Ok((map, StageOutput { files, report }))
        },
    )?;
    for &s in &sources {
        outputs.push((
            format!("diffusion distance from {s}"),
            format!("06-diffusion/distance-{s}.ply"),
        ));
    }
    if !sources.is_empty() {
        outputs.push((
            "pictures: distance field".into(),
            "06-diffusion/preview.png".into(),
        ));
    }

    // 07-segment
    let truth = ing.truth.clone();
    let labels: segment::Clustering = stage(
        &mut runner,
        &fps,
        "segment",
        |run, _| {
            blob::read_bincode(
                &run.join("07-segment/labels.bin"),
                SEGMENT_MAGIC,
                STAGE_DATA_VERSION,
            )
        },
        |ctx| {
            let mut data = map.data.clone();
            segment::normalize(&mut data, map.cols, cfg.segment.normalize);
            let c = segment::kmeans(
                &data,
                map.cols,
                cfg.segment.parts,
                cfg.segment.restarts,
                seed,
            );
            let full: Vec<i32> = diffusion::carry_back(&c.labels, &working.assign)
                .iter()
                .map(|&l| l as i32)
                .collect();
            let colours: Vec<[u8; 3]> = full
                .iter()
                .map(|&l| segment::part_colour(l as u32))
                .collect();
            let f = ctx.dir.join("labels.bin");
            blob::write_bincode(&f, SEGMENT_MAGIC, STAGE_DATA_VERSION, &c)?;
            let img = render::points_sheet(
                &work_points.positions,
                work_points.normals.as_deref(),
                &render::label_colors(&c.labels),
                PREVIEW_PIXELS,
            );
            let png = ctx.dir.join("preview.png");
            render::write_png(&png, &img)?;
            let ply = ctx.dir.join("segments.ply");
            write_full_ply(
                &ply,
                &points,
                vec![],
                vec![("label", &full)],
                Some(&colours),
            )?;
            let ari = truth.as_ref().map(|t| {
                let t_work: Vec<u32> = working.indices.iter().map(|&i| t[i as usize]).collect();
                segment::adjusted_rand_index(&c.labels, &t_work)
            });
            let report = serde_json::json!({
                "parts": cfg.segment.parts,
                "objective": c.objective,
                "iterations": c.iterations,
                "ari_vs_truth": ari,
            });
            Ok((
                c,
                StageOutput {
                    files: vec![f, ply, png],
                    report,
                },
            ))
        },
    )?;
    outputs.push((
        "segmentation (label + colours)".into(),
        "07-segment/segments.ply".into(),
    ));
    outputs.push(("pictures: segments".into(), "07-segment/preview.png".into()));

    // 08-dub
    stage(
        &mut runner,
        &fps,
        "dub",
        |_, _| Ok(()),
        |ctx| {
            let matrix = kernel::stage::open_matrix(&kernel_out.chunks)?;
            let balls = dub::diffuse_balls(&matrix, &kernel_out.balls, cfg.dub.t)?;
            let kept: Vec<(crate::data::Vec3, f64)> = balls.iter().flatten().cloned().collect();
            let centres: Vec<_> = kept
                .iter()
                .map(|(c, _)| crate::data::point_set::add(*c, points.origin))
                .collect();
            let radii: Vec<f32> = kept.iter().map(|(_, r)| *r as f32).collect();
            let ply = ctx.dir.join("balls.ply");
            let mut data = PlyData::new(&centres);
            data.double = needs_double(&points);
            data.scalars.push(("radius", &radii));
            data.comments.push(format!(
                "medial-stream union of balls, DUB t = {}",
                cfg.dub.t
            ));
            write_ply(&ply, &data)?;
            let mut files = vec![ply];
            if !cfg.dub.medialize.is_empty() {
                files.push(medialize(
                    ctx, cfg, &ing, &points, &working, &matrix, &spectrum, &map, &sources,
                )?);
            }
            let report = serde_json::json!({"t": cfg.dub.t, "balls": kept.len(), "medialized": cfg.dub.medialize});
            Ok(((), StageOutput { files, report }))
        },
    )?;
    outputs.push((
        "union of balls (centres + radius)".into(),
        "08-dub/balls.ply".into(),
    ));

    // 09-reconstruct
    if cfg.reconstruct.enabled {
        let fp_rec = fps.get("reconstruct").to_string();
        runner.stage(
            "reconstruct",
            "09-reconstruct",
            &fp_rec,
            |_, _| Ok(()),
            |ctx| {
                let matrix = kernel::stage::open_matrix(&kernel_out.chunks)?;
                let settings = reconstruct::PartSettings {
                    normalize: cfg.segment.normalize,
                    restarts: cfg.segment.restarts,
                    seed,
                    dub_t: cfg.dub.t,
                };
                let (mesh, report) = reconstruct::reconstruct_by_parts(
                    &cfg.reconstruct,
                    &settings,
                    &work_points,
                    &map,
                    &matrix,
                    &kernel_out.balls,
                )?;
                if report.components > 1 {
                    tracing::warn!(
                        "reconstruct: the mesh has {} components{}",
                        report.components,
                        if cfg.kernel.max_radius.is_none() {
                            "; on scans with missing data, huge nearly-empty balls can pull \
                             parts apart: try kernel.max_radius = 0.5"
                        } else {
                            ""
                        }
                    );
                }
                let abs: Vec<_> = mesh
                    .mesh
                    .vertices
                    .iter()
                    .map(|v| crate::data::point_set::add(*v, points.origin))
                    .collect();
                let normals = mesh.mesh.vertex_normals();
                let parts: Vec<i32> = mesh.vertex_part.iter().map(|&p| p as i32).collect();
                // Colour by the segmentation (what the user looks at); `part` is the
                // reconstruction part (reconstruct.parts clusters).
                let segments: Vec<i32> = mesh
                    .vertex_owner
                    .iter()
                    .map(|&i| labels.labels[i as usize] as i32)
                    .collect();
                let colours: Vec<[u8; 3]> = segments
                    .iter()
                    .map(|&s| segment::part_colour(s as u32))
                    .collect();
                let ply = ctx.dir.join("mesh.ply");
                let mut data = PlyData::new(&abs);
                data.double = needs_double(&points);
                data.normals = Some(&normals);
                data.ints.push(("part", &parts));
                data.ints.push(("segment", &segments));
                data.colors = Some(&colours);
                data.faces = Some(&mesh.mesh.faces);
                data.comments.push(
                    "medial-stream reconstruction by parts (union of per-part DUB balls)".into(),
                );
                write_ply(&ply, &data)?;
                let img = render::mesh_sheet(
                    &mesh.mesh.vertices,
                    &mesh.mesh.faces,
                    Some(&colours),
                    PREVIEW_PIXELS,
                );
                let png = ctx.dir.join("preview.png");
                render::write_png(&png, &img)?;
                Ok((
                    (),
                    StageOutput {
                        files: vec![ply, png],
                        report: to_json(&report),
                    },
                ))
            },
        )?;
        outputs.push((
            "reconstructed mesh".into(),
            "09-reconstruct/mesh.ply".into(),
        ));
        outputs.push(("pictures: mesh".into(), "09-reconstruct/preview.png".into()));
    }

    let summary = RunSummary {
        run_dir: runner.run_dir().to_path_buf(),
        stages: runner.timings.clone(),
        outputs,
    };
    if runner.is_root() {
        write_report(&runner, &summary)?;
    }
    Ok(summary)
}

/// [`Runner::stage`] for stage `name` of the graph, in its directory, with its fingerprint.
fn stage<T>(
    runner: &mut Runner,
    fps: &Fingerprints,
    name: &str,
    reuse: impl FnOnce(&Path, &super::manifest::StageEntry) -> Result<T>,
    compute: impl FnOnce(&mut super::StageCtx) -> Result<(T, StageOutput)>,
) -> Result<T> {
    let dir = graph::spec(name).dir;
    runner.stage(name, dir, fps.get(name), reuse, compute)
}

/// The working cloud with its normals (and ground-truth parts for demo shapes) as PLY.
fn write_working_ply(
    path: &Path,
    points: &PointSet,
    ws: &sample::WorkingSet,
    truth: Option<&[u32]>,
) -> Result<()> {
    let sel = points.select(&ws.indices);
    let abs: Vec<_> = (0..sel.len()).map(|i| sel.absolute(i)).collect();
    let labels: Option<Vec<i32>> =
        truth.map(|t| ws.indices.iter().map(|&i| t[i as usize] as i32).collect());
    let mut data = PlyData {
        positions: &abs,
        double: needs_double(&sel),
        normals: sel.normals.as_deref(),
        scalars: vec![],
        ints: vec![],
        colors: None,
        faces: None,
        comments: vec!["medial-stream working set".to_string()],
    };
    if let Some(l) = labels.as_deref() {
        data.ints.push(("truth_part", l));
    }
    write_ply(path, &data)
}

/// Medialize the job's `dub.medialize` input properties: `M̂^t f` on the working set
/// (exactly by streamed products for `t ≤` [`dub::EXACT_T_MAX`], else through the eigenpairs),
/// carried back to the full cloud as `scalar_<name>_medial`.
fn medialize(
    ctx: &super::StageCtx,
    cfg: &JobConfig,
    ing: &ingest::Ingested,
    points: &PointSet,
    working: &sample::WorkingSet,
    matrix: &crate::data::matrix::ChunkedMatrix,
    spectrum: &eigen::stage::Spectrum,
    map: &diffusion::DiffusionMap,
    sources: &[usize],
) -> Result<PathBuf> {
    let mut fields: Vec<(String, Vec<f32>)> = vec![];
    for (k, name) in cfg.dub.medialize.iter().enumerate() {
        let mut f = medialize_input(name, ing, working, map, sources).ok_or_else(|| {
            let mut known: Vec<String> = ing.scalars.iter().map(|(n, _)| n.clone()).collect();
            known.extend(sources.iter().map(|s| format!("distance_{s}")));
            Error::config(
                format!("dub.medialize[{k}]"),
                format!(
                    "no per-point property `{name}` (the input's properties and the run's \
                     distance fields: {})",
                    if known.is_empty() {
                        "none".to_string()
                    } else {
                        known.join(", ")
                    }
                ),
            )
        })?;
        if cfg.dub.t <= dub::EXACT_T_MAX {
            let mut known = vec![true; f.len()];
            dub::diffuse(matrix, &mut f, &mut known, 1, cfg.dub.t)?;
        } else {
            f = dub::medialize_spectral(
                &f,
                &spectrum.degree,
                &spectrum.connected,
                &spectrum.values,
                spectrum.vectors(),
                cfg.dub.t as f64,
            );
        }
        let full = diffusion::carry_back(&f, &working.assign)
            .iter()
            .map(|&v| v as f32)
            .collect();
        fields.push((format!("scalar_{name}_medial"), full));
    }
    let ply = ctx.dir.join("medialized.ply");
    let scalars = fields
        .iter()
        .map(|(n, v)| (n.as_str(), v.as_slice()))
        .collect();
    write_full_ply(&ply, points, scalars, vec![], None)?;
    Ok(ply)
}

/// The working-set values of a field to medialize: an input property, or `distance_N`, the
/// diffusion distance from source point `N` of `diffusion.sources`.
fn medialize_input(
    name: &str,
    ing: &ingest::Ingested,
    working: &sample::WorkingSet,
    map: &diffusion::DiffusionMap,
    sources: &[usize],
) -> Option<Vec<f64>> {
    if let Some((_, values)) = ing.scalars.iter().find(|(n, _)| n == name) {
        return Some(
            working
                .indices
                .iter()
                .map(|&i| values[i as usize] as f64)
                .collect(),
        );
    }
    let source: usize = name.strip_prefix("distance_")?.parse().ok()?;
    sources
        .contains(&source)
        .then(|| map.distances_from(working.assign[source] as usize))
}

/// The validated, recentred input of a run (`01-ingest`).
///
/// # Errors
/// Blob errors naming the file.
pub fn load_ingested(run: &Path) -> Result<ingest::Ingested> {
    blob::read_bincode(
        &run.join("01-ingest/cloud.bin"),
        CLOUD_MAGIC,
        STAGE_DATA_VERSION,
    )
}

/// The full-resolution cloud of a run with its oriented normals (`01-ingest` + `02-normals`).
///
/// # Errors
/// Blob errors naming the file.
pub fn load_oriented_cloud(run: &Path) -> Result<PointSet> {
    let ing = load_ingested(run)?;
    Ok(PointSet {
        normals: Some(load_normals(run)?),
        ..ing.points
    })
}

/// The oriented normals of a run (`02-normals`).
fn load_normals(run: &Path) -> Result<Vec<crate::data::Vec3>> {
    blob::read_bincode(
        &run.join("02-normals/normals.bin"),
        NORMALS_MAGIC,
        STAGE_DATA_VERSION,
    )
}

/// The working set of a run (`03-sample`).
///
/// # Errors
/// Blob errors naming the file.
pub fn load_working_set(run: &Path) -> Result<sample::WorkingSet> {
    blob::read_bincode(
        &run.join("03-sample/working.bin"),
        WORKING_MAGIC,
        STAGE_DATA_VERSION,
    )
}

/// The full-resolution cloud with per-point properties, in the input's point order.
pub fn write_full_ply(
    path: &Path,
    points: &PointSet,
    scalars: Vec<(&str, &[f32])>,
    ints: Vec<(&str, &[i32])>,
    colors: Option<&[[u8; 3]]>,
) -> Result<()> {
    let abs: Vec<_> = (0..points.len()).map(|i| points.absolute(i)).collect();
    write_ply(
        path,
        &PlyData {
            positions: &abs,
            double: needs_double(points),
            normals: points.normals.as_deref(),
            scalars,
            ints,
            colors,
            faces: None,
            comments: vec!["medial-stream".to_string()],
        },
    )
}

/// Input-point indices of the job's distance sources (`diffusion.sources` and the points
/// nearest to `diffusion.sources_near`), validated.
fn resolve_sources(cfg: &JobConfig, points: &PointSet) -> Result<Vec<usize>> {
    let mut out = vec![];
    for (k, &s) in cfg.diffusion.sources.iter().enumerate() {
        if s >= points.len() {
            return Err(Error::config(
                format!("diffusion.sources[{k}]"),
                format!(
                    "point {s} does not exist: the input has {} points",
                    points.len()
                ),
            ));
        }
        out.push(s);
    }
    if !cfg.diffusion.sources_near.is_empty() {
        let index = crate::spatial::KnnIndex::build(&points.positions);
        for q in &cfg.diffusion.sources_near {
            let local = crate::data::point_set::sub(*q, points.origin);
            out.push(index.nearest(local).0 as usize);
        }
    }
    Ok(out)
}

/// Coordinates far from the origin lose precision in f32: write doubles then.
pub fn needs_double(p: &PointSet) -> bool {
    p.origin.iter().any(|c| c.abs() > 1e4)
}

fn write_report(runner: &Runner, summary: &RunSummary) -> Result<()> {
    let stages: serde_json::Map<String, serde_json::Value> = runner
        .manifest()
        .stages
        .iter()
        .map(|(k, v)| (k.clone(), v.report.clone()))
        .collect();
    let report = serde_json::json!({
        "run_dir": summary.run_dir,
        "timings": summary.stages,
        "stages": stages,
        "outputs": summary.outputs.iter().map(|(w, p)| serde_json::json!({"what": w, "path": p})).collect::<Vec<_>>(),
    });
    let path = runner.run_dir().join("report.json");
    let text = serde_json::to_string_pretty(&report).expect("report serialises");
    crate::io::atomic::write_bytes_atomic(&path, text.as_bytes())?;
    let _ = std::fs::metadata(&path).at(&path)?;
    Ok(())
}

/// Serialise a stage report.
pub fn to_json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("reports serialise")
}
