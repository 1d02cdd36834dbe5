//! Running a job: every stage of the graph ([`super::graph::STAGES`]) as an actor of
//! [`super::dag`], each with the fingerprint [`super::graph::fingerprints`] gives it, through
//! [`Runner::stage`]. One method of `Job` per stage: what it reads, what it computes, the
//! files it writes.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde::Serialize;

use super::dag;
use super::graph::{self, Fingerprints, Stage};
use super::progress::Progress;
use super::{RunOptions, Runner, StageOutput, StageTiming};
use crate::config::{JobConfig, Source};
use crate::data::PointSet;
use crate::error::{Error, IoContext, Result};
use crate::stages::{
    diffusion, dub, eigen, export, ingest, kernel, medialize, normals, reconstruct, sample, segment,
};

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
    let input_fp = graph::input_fingerprint(cfg, source)?;
    let mut runner = Runner::open(&cfg.job.run_dir, &cfg.job.input, &input_fp, opts)?;
    runner.set_progress(progress.clone());
    runner.set_memory_budget(cfg.job.memory_budget.0);
    let job = Job {
        cfg,
        source,
        input_path: cfg.input_path(source),
        fps: graph::fingerprints(cfg, &input_fp),
        runner: &runner,
        kernel_outputs: OnceLock::new(),
        sources: OnceLock::new(),
    };
    // Serial under MPI (collectives in one order on every rank) and under fault injection
    // (reproducible checkpoint numbers); see `dag`.
    let serial = runner.comm().size() > 1 || crate::faults::active();
    // One port per stage; each actor names the ports it reads, which the graph checks
    // against the registry's `reads` before it runs.
    let (ing_out, ing) = dag::port(Stage::Ingest);
    let (pts_out, pts) = dag::port(Stage::Normals);
    let (work_out, work) = dag::port(Stage::Sample);
    let (kern_out, kern) = dag::port(Stage::Kernel);
    let (eig_out, eig) = dag::port(Stage::Eigen);
    let (map_out, map) = dag::port(Stage::Diffusion);
    let (seg_out, seg) = dag::port(Stage::Segment);
    let (dub_out, _) = dag::port(Stage::Dub);
    let (rec_out, _) = dag::port(Stage::Reconstruct);
    let (med_out, _) = dag::port(Stage::Medialize);
    let (exp_out, _) = dag::port(Stage::Export);
    let job = &job;
    let (i, p, w, k, e, m, s) = (&ing, &pts, &work, &kern, &eig, &map, &seg);
    dag::run(&pool, serial, |d| {
        d.block_on(async {
            tokio::join!(
                d.actor(Stage::Ingest, (), ing_out, |()| job.ingest()),
                d.actor(Stage::Normals, i.clone(), pts_out, |i| job.normals(&i)),
                d.actor(Stage::Sample, (i.clone(), p.clone()), work_out, |(i, p)| {
                    job.sample(&i, &p)
                }),
                d.actor(Stage::Kernel, w.clone(), kern_out, |w| job.kernel(&w)),
                d.actor(Stage::Eigen, k.clone(), eig_out, |k| job.eigen(&k)),
                d.actor(
                    Stage::Diffusion,
                    (p.clone(), w.clone(), e.clone()),
                    map_out,
                    |(p, w, e)| job.diffusion(&p, &w, &e)
                ),
                d.actor(
                    Stage::Segment,
                    (i.clone(), p.clone(), w.clone(), m.clone()),
                    seg_out,
                    |(i, p, w, m)| job.segment(&i, &p, &w, &m)
                ),
                d.actor(Stage::Dub, (w.clone(), k.clone()), dub_out, |(w, k)| job
                    .dub(&w, &k)),
                d.actor_if(
                    graph::enabled(Stage::Reconstruct, cfg),
                    Stage::Reconstruct,
                    (
                        i.clone(),
                        p.clone(),
                        w.clone(),
                        k.clone(),
                        m.clone(),
                        s.clone()
                    ),
                    rec_out,
                    |(i, p, w, k, m, s)| job.reconstruct(&i, &p, &w, &k, &m, &s)
                ),
                d.actor_if(
                    graph::enabled(Stage::Medialize, cfg),
                    Stage::Medialize,
                    (
                        i.clone(),
                        p.clone(),
                        w.clone(),
                        k.clone(),
                        e.clone(),
                        m.clone()
                    ),
                    med_out,
                    |(i, p, w, k, e, m)| job.medialize(&i, &p, &w, &k, &e, &m)
                ),
                d.actor_if(
                    graph::enabled(Stage::Export, cfg),
                    Stage::Export,
                    (i.clone(), p.clone(), w.clone(), m.clone(), s.clone()),
                    exp_out,
                    |(i, p, w, m, s)| job.export(&i, &p, &w, &m, &s)
                ),
            );
        })
    })?;
    let summary = RunSummary {
        run_dir: runner.run_dir().to_path_buf(),
        stages: in_graph_order(runner.timings()),
        outputs: output_list(
            cfg,
            job.kernel_outputs.get().expect("the kernel ran"),
            job.sources.get().expect("the diffusion stage ran"),
        ),
    };
    if runner.is_root() {
        write_report(&runner, &summary)?;
    }
    Ok(summary)
}

/// The timings in the order of [`graph::STAGES`] (they end in the order the schedule gave).
fn in_graph_order(mut timings: Vec<StageTiming>) -> Vec<StageTiming> {
    timings.sort_by_key(|t| Stage::named(&t.stage));
    timings
}

/// The user-facing outputs of a finished run, in stage order.
fn output_list(
    cfg: &JobConfig,
    kernel_outputs: &[(String, String)],
    sources: &[usize],
) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = vec![(
        "oriented working cloud".into(),
        Stage::Sample.rel("working.ply"),
    )];
    out.extend(kernel_outputs.iter().cloned());
    out.push((
        "spectrum (text)".into(),
        Stage::Eigen.rel("eigenvalues.txt"),
    ));
    out.push((
        "spectrum (NumPy)".into(),
        Stage::Eigen.rel("{eigenvalues,eigenvectors,connected,degree}.npy"),
    ));
    out.push((
        "diffusion map (NumPy)".into(),
        Stage::Diffusion.rel("map.npy"),
    ));
    for &s in sources {
        out.push((
            format!("diffusion distance from {s}"),
            Stage::Diffusion.rel(&format!("distance-{s}.ply")),
        ));
    }
    if !sources.is_empty() {
        out.push((
            "pictures: distance field".into(),
            Stage::Diffusion.rel("preview.png"),
        ));
    }
    out.push((
        "segmentation (label + colours)".into(),
        Stage::Segment.rel("segments.ply"),
    ));
    out.push((
        "labels per input point (NumPy)".into(),
        Stage::Segment.rel("labels.npy"),
    ));
    out.push((
        "pictures: segments".into(),
        Stage::Segment.rel("preview.png"),
    ));
    out.push((
        "union of balls (centres + radius)".into(),
        Stage::Dub.rel("balls.ply"),
    ));
    if graph::enabled(Stage::Reconstruct, cfg) {
        out.push((
            "reconstructed mesh".into(),
            Stage::Reconstruct.rel("mesh.ply"),
        ));
        out.push((
            "pictures: mesh".into(),
            Stage::Reconstruct.rel("preview.png"),
        ));
    }
    if graph::enabled(Stage::Medialize, cfg) {
        out.push((
            "medialized fields".into(),
            Stage::Medialize.rel("medialized.ply"),
        ));
    }
    if graph::enabled(Stage::Export, cfg) {
        out.push((
            "cloud with parts and fields (LAS)".into(),
            Stage::Export.rel(export_name(cfg)),
        ));
    }
    out
}

/// The export stage's file for this job ([`export::file_name`]).
fn export_name(cfg: &JobConfig) -> &'static str {
    export::file_name(cfg.input_is_las(), &cfg.job.input)
}

/// One job in its run directory: what every stage's computation needs besides its inputs.
struct Job<'a> {
    cfg: &'a JobConfig,
    source: &'a Source,
    input_path: Option<PathBuf>,
    fps: Fingerprints,
    runner: &'a Runner,
    /// What the run's summary lists from the kernel and the diffusion stage, kept aside:
    /// their values are dropped once their last reader is done.
    kernel_outputs: OnceLock<Vec<(String, String)>>,
    sources: OnceLock<Vec<usize>>,
}

/// A stage's value that the runner keeps for the stages reading it, counted against the
/// budget ([`Runner::hold`]) until it is dropped, which the graph does when the last of them
/// has ended ([`dag`]).
struct Kept<'r, T> {
    value: T,
    bytes: u64,
    stage: Stage,
    runner: &'r Runner,
}

impl<T> std::ops::Deref for Kept<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        &self.value
    }
}

impl<T> Drop for Kept<'_, T> {
    fn drop(&mut self) {
        self.runner.release(self.stage.name(), self.bytes);
    }
}

/// The working set and its points (positions and oriented normals), in working order.
struct Working {
    set: sample::WorkingSet,
    points: PointSet,
}

/// Run (or reuse) the kernel stage on the working set `points`, whose stage's fingerprint is
/// `upstream`: a job that cannot fit the stage's minimum, or the eigen stage's Lanczos basis
/// (known from the working set's size alone), fails before the kernel starts, naming the
/// stage and both amounts. A free function, so that the rank tests can drive it without a
/// whole job.
///
/// # Errors
/// [`crate::error::Error::Budget`]; as [`kernel::stage::run`].
pub(crate) fn run_kernel(
    runner: &Runner,
    cfg: &JobConfig,
    points: &PointSet,
    upstream: &str,
) -> Result<kernel::stage::KernelArtifacts> {
    let n = points.len();
    let block_rows = kernel::stage::planned_block_rows(cfg).min(n).max(1);
    let fp = kernel::stage::stage_fingerprint(cfg, upstream);
    if runner.valid_entry(Stage::Kernel.name(), &fp).is_none() {
        let need = kernel::stage::min_bytes(n, block_rows);
        let available = runner.available_bytes().unwrap_or(cfg.job.memory_budget.0);
        if need > available {
            return Err(Error::Budget {
                stage: Stage::Kernel.name().into(),
                requested: need,
                available,
            });
        }
        let eigen_fp = eigen::stage::stage_fingerprint(cfg, &fp);
        if runner.valid_entry(Stage::Eigen.name(), &eigen_fp).is_none() {
            eigen::stage::basis_plan(cfg, n, runner.comm().size())?;
        }
    }
    let value = runner.stage_collective(
        Stage::Kernel.name(),
        Stage::Kernel.dir(),
        &fp,
        kernel::stage::load,
        |ctx| kernel::stage::run(ctx, cfg, points, block_rows),
    )?;
    Ok(kernel::stage::artifacts(n, value, fp))
}

/// Run (or reuse) the eigen stage on `kernel`; returns the spectrum and the stage's
/// fingerprint. The memory plan (which reads the chunks) is made before the stage starts, so
/// that a basis that cannot fit fails first, and not at all when the stage is reused.
///
/// # Errors
/// As [`eigen::stage::memory_plan`] and [`eigen::stage::run`].
pub(crate) fn run_eigen(
    runner: &Runner,
    cfg: &JobConfig,
    kernel: &kernel::stage::KernelArtifacts,
) -> Result<(eigen::stage::Spectrum, String)> {
    let fp = eigen::stage::stage_fingerprint(cfg, &kernel.fingerprint);
    let memory = match runner.valid_entry(Stage::Eigen.name(), &fp) {
        Some(_) => None,
        None => Some(eigen::stage::memory_plan(
            cfg,
            &kernel.chunks,
            kernel.n,
            runner.comm().as_ref(),
        )?),
    };
    let spectrum = runner.stage_collective(
        Stage::Eigen.name(),
        Stage::Eigen.dir(),
        &fp,
        |run, _| eigen::stage::load(run),
        |ctx| eigen::stage::run(ctx, cfg, kernel, memory),
    )?;
    Ok((spectrum, fp))
}

/// The diffusion map and the source points of the job's distance fields.
struct Diffused {
    map: diffusion::DiffusionMap,
    sources: Vec<usize>,
}

/// Heap bytes of a stage value the runner keeps for later stages ([`Runner::hold`]).
trait Held {
    fn held_bytes(&self) -> u64;
}

/// Heap bytes of a vector's allocation.
fn vec_bytes<T>(v: &[T]) -> u64 {
    std::mem::size_of_val(v) as u64
}

impl Held for PointSet {
    fn held_bytes(&self) -> u64 {
        // A mapped column is page cache, not heap (`data::column`).
        self.positions.heap_bytes() + self.normals.as_ref().map_or(0, |n| n.heap_bytes())
    }
}

impl Held for ingest::Ingested {
    fn held_bytes(&self) -> u64 {
        self.points.held_bytes()
            + vec_bytes(&self.viewpoints)
            + self.point_view.as_deref().map_or(0, vec_bytes)
            + self.truth.as_deref().map_or(0, vec_bytes)
            + self
                .scalars
                .iter()
                .map(|(name, v)| (name.len() as u64) + vec_bytes(v))
                .sum::<u64>()
            + self.duplicates.heap_bytes()
    }
}

impl Held for Working {
    fn held_bytes(&self) -> u64 {
        self.points.held_bytes() + vec_bytes(&self.set.indices) + self.set.assign.heap_bytes()
    }
}

impl Held for kernel::stage::KernelArtifacts {
    fn held_bytes(&self) -> u64 {
        vec_bytes(&self.balls)
            + self
                .chunks
                .iter()
                .map(|c| c.as_os_str().len() as u64)
                .sum::<u64>()
    }
}

impl Held for eigen::stage::Spectrum {
    fn held_bytes(&self) -> u64 {
        vec_bytes(&self.values)
            + self.vectors.heap_bytes()
            + vec_bytes(&self.degree)
            + vec_bytes(&self.connected)
    }
}

impl Held for Diffused {
    fn held_bytes(&self) -> u64 {
        self.map.data.heap_bytes() + vec_bytes(&self.sources)
    }
}

impl Held for segment::Clustering {
    fn held_bytes(&self) -> u64 {
        vec_bytes(&self.labels)
    }
}

impl<'a> Job<'a> {
    /// Count `value` of `stage` against the budget for as long as it is kept: until the
    /// last stage reading it has ended.
    fn keep<T: Held>(&self, stage: Stage, value: T) -> Kept<'a, T> {
        let bytes = value.held_bytes();
        self.keep_bytes(stage, value, bytes)
    }

    /// [`Job::keep`] for a value whose own bytes are `bytes` (the rest shared with another).
    fn keep_bytes<T>(&self, stage: Stage, value: T, bytes: u64) -> Kept<'a, T> {
        self.runner.hold(stage.name(), bytes);
        Kept {
            value,
            bytes,
            stage,
            runner: self.runner,
        }
    }

    /// [`Runner::stage`] for `stage` of the graph, in its directory, with its fingerprint.
    fn stage<T>(
        &self,
        stage: Stage,
        reuse: impl FnOnce(&Path, &super::manifest::StageEntry) -> Result<T>,
        compute: impl FnOnce(&mut super::StageCtx) -> Result<(T, StageOutput)>,
    ) -> Result<T> {
        self.runner.stage(
            stage.name(),
            stage.dir(),
            self.fps.of(stage),
            reuse,
            compute,
        )
    }

    /// [`Runner::stage_collective`] for `stage`: every rank computes (splitting the work
    /// with `ctx.comm()`, writing the files on the root rank).
    fn stage_collective<T>(
        &self,
        stage: Stage,
        reuse: impl FnOnce(&Path, &super::manifest::StageEntry) -> Result<T>,
        compute: impl FnOnce(&super::StageCtx) -> Result<(T, StageOutput)>,
    ) -> Result<T> {
        self.runner.stage_collective(
            stage.name(),
            stage.dir(),
            self.fps.of(stage),
            reuse,
            |ctx| compute(ctx).map(Some),
        )
    }

    /// 01-ingest: the validated, recentred cloud.
    fn ingest(&self) -> Result<Kept<'a, ingest::Ingested>> {
        let cfg = self.cfg;
        // The point count is known before a point is read: a demo shape's from the job, a
        // file's from its header. So a cloud the budget cannot hold is refused here, not by
        // the allocator halfway through reading it.
        let count = match self.input_path.as_deref() {
            None => Some((cfg.ingest.builtin_points as u64, true)),
            // A text cloud declares no count. Streamed, its plan hardly depends on one, and
            // the bound its size sets will do (the shortest line, `0 0 0`, is 6 bytes).
            Some(p) => crate::io::declared_points(p).or_else(|| {
                let len = std::fs::metadata(p).ok()?.len();
                crate::io::streams(p).then_some((len / 6 + 1, false))
            }),
        };
        if let Some((n, normals)) = count {
            let n = usize::try_from(n).unwrap_or(usize::MAX);
            let streamed = self.input_path.as_deref().is_some_and(crate::io::streams);
            self.runner.plan_memory(
                Stage::Ingest.name(),
                ingest::min_bytes(
                    n,
                    normals,
                    streamed,
                    self.input_path
                        .as_deref()
                        .is_some_and(crate::io::has_point_views),
                    cfg.job.memory_budget.0,
                    self.input_path
                        .as_deref()
                        .and_then(|p| std::fs::metadata(p).ok())
                        .map_or(0, |m| m.len()),
                ),
            );
        }
        let x = ingest::Inputs {
            input: &cfg.job.input,
            path: self.input_path.as_deref(),
            cfg: &cfg.ingest,
            seed: cfg.job.seed,
            budget: cfg.job.memory_budget.0,
        };
        let ing = self.stage(
            Stage::Ingest,
            |run, _| ingest::load(run),
            |ctx| ingest::run(ctx, &x),
        )?;
        Ok(self.keep(Stage::Ingest, ing))
    }

    /// 02-normals: the full cloud with oriented normals.
    fn normals(&self, ing: &ingest::Ingested) -> Result<Kept<'a, PointSet>> {
        let cfg = self.cfg;
        if cfg.normals.recompute || ing.points.normals.is_none() {
            let need = normals::min_bytes(ing.points.len(), &cfg.normals, cfg.job.memory_budget.0);
            self.runner.plan_memory(Stage::Normals.name(), need);
        }
        let x = normals::Inputs {
            ing,
            cfg: &cfg.normals,
            budget: cfg.job.memory_budget.0,
        };
        let points = self.stage(
            Stage::Normals,
            |run, _| normals::load(run, normals::keeps_input(&cfg.normals, ing), ing),
            |ctx| normals::run(ctx, &x),
        )?;
        // Its positions are the ingested cloud's (shared), already held.
        let own = if crate::data::Column::ptr_eq(&points.positions, &ing.points.positions) {
            points.held_bytes() - points.positions.heap_bytes()
        } else {
            points.held_bytes()
        };
        Ok(self.keep_bytes(Stage::Normals, points, own))
    }

    /// 03-sample: the working set, the carry-back map and the working cloud as PLY.
    fn sample(&self, ing: &ingest::Ingested, points: &PointSet) -> Result<Kept<'a, Working>> {
        let cfg = self.cfg;
        self.runner.plan_memory(
            Stage::Sample.name(),
            sample::min_bytes(points.len(), &cfg.sample),
        );
        let x = sample::Inputs {
            cloud: points,
            truth: ing.truth.as_deref(),
            cfg: &cfg.sample,
            seed: cfg.job.seed,
        };
        let set = self.stage(
            Stage::Sample,
            |run, _| sample::load(run),
            |ctx| sample::run(ctx, &x),
        )?;
        self.check_counts(set.indices.len())?;
        let working = Working {
            points: points.select(&set.indices),
            set,
        };
        Ok(self.keep(Stage::Sample, working))
    }

    /// The counts the later stages take from the working set, against its size `n` (known
    /// only now: a cloud may be smaller than `sample.size`). A count the job chose itself that
    /// the cloud cannot give is an error; a default that does not fit a small cloud is
    /// lowered to `n` with a warning, so the default job still runs on any cloud.
    fn check_counts(&self, n: usize) -> Result<()> {
        let cfg = self.cfg;
        let eigen = match cfg.eigen.count {
            crate::config::EigenCount::Fixed(k) => Some(k),
            crate::config::EigenCount::Auto => None,
        };
        let rec = graph::enabled(Stage::Reconstruct, cfg);
        let counts = [
            ("eigen.count", eigen),
            ("segment.parts", Some(cfg.segment.parts)),
            ("reconstruct.parts", rec.then_some(cfg.reconstruct.parts)),
            (
                "reconstruct.padding",
                rec.then_some(cfg.reconstruct.padding),
            ),
        ];
        for (key, v) in counts {
            let Some(v) = v.filter(|&v| v > n) else {
                continue;
            };
            if self.source.is_explicit(key) {
                return Err(Error::config(
                    key,
                    format!(
                        "{v} is more than the {n} working points of this cloud{}",
                        self.source.origin_of(key)
                    ),
                ));
            }
            tracing::warn!(
                "{key}: the default {v} is more than the {n} working points of this cloud; \
                 using {n}"
            );
        }
        Ok(())
    }

    /// 04-kernel: the kernel chunks and the initial DUB balls.
    fn kernel(&self, w: &Working) -> Result<Kept<'a, kernel::stage::KernelArtifacts>> {
        let n = w.points.len();
        let rows = kernel::stage::planned_block_rows(self.cfg).min(n).max(1);
        self.runner
            .plan_memory(Stage::Kernel.name(), kernel::stage::min_bytes(n, rows));
        let k = run_kernel(self.runner, self.cfg, &w.points, self.fps.of(Stage::Sample))?;
        debug_assert_eq!(k.fingerprint, self.fps.of(Stage::Kernel));
        let _ = self.kernel_outputs.set(k.outputs.clone());
        Ok(self.keep(Stage::Kernel, k))
    }

    /// 05-eigen: the eigenpairs of the normalised kernel.
    fn eigen(
        &self,
        k: &kernel::stage::KernelArtifacts,
    ) -> Result<Kept<'a, eigen::stage::Spectrum>> {
        if self
            .runner
            .valid_entry(Stage::Eigen.name(), self.fps.of(Stage::Eigen))
            .is_none()
        {
            // The Lanczos basis and workspace, and the operator's share (a quarter of the
            // budget by the stage's own plan).
            let plan =
                eigen::stage::memory_plan(self.cfg, &k.chunks, k.n, self.runner.comm().as_ref())?;
            let need = plan.lanczos_bytes + self.cfg.job.memory_budget.0 / 4;
            self.runner.plan_memory(Stage::Eigen.name(), need);
        }
        let (spectrum, fp) = run_eigen(self.runner, self.cfg, k)?;
        debug_assert_eq!(fp, self.fps.of(Stage::Eigen));
        Ok(self.keep(Stage::Eigen, spectrum))
    }

    /// 06-diffusion: the diffusion map, the distance fields from the job's sources carried
    /// to the full cloud, and their picture.
    fn diffusion(
        &self,
        points: &PointSet,
        w: &Working,
        spectrum: &eigen::stage::Spectrum,
    ) -> Result<Kept<'a, Diffused>> {
        let sources = resolve_sources(self.cfg, points)?;
        let need = diffusion::min_bytes(w.points.len(), spectrum.values.len());
        self.runner.plan_memory(Stage::Diffusion.name(), need);
        let map = self.stage(
            Stage::Diffusion,
            |run, _| diffusion::load(run),
            |ctx| {
                diffusion::run(
                    ctx,
                    &diffusion::Inputs {
                        cloud: points,
                        working: &w.set,
                        working_points: &w.points,
                        spectrum,
                        t: self.cfg.diffusion.t,
                        sources: &sources,
                    },
                )
            },
        )?;
        let _ = self.sources.set(sources.clone());
        Ok(self.keep(Stage::Diffusion, Diffused { map, sources }))
    }

    /// 07-segment: k-means of the diffusion map, carried to the full cloud, with its picture.
    fn segment(
        &self,
        ing: &ingest::Ingested,
        points: &PointSet,
        w: &Working,
        d: &Diffused,
    ) -> Result<Kept<'a, segment::Clustering>> {
        let cfg = self.cfg;
        let map = &d.map;
        let need = segment::min_bytes(map.rows, map.cols, cfg.segment.parts);
        self.runner.plan_memory(Stage::Segment.name(), need);
        let x = segment::Inputs {
            ing,
            cloud: points,
            working: &w.set,
            working_points: &w.points,
            map,
            cfg: &cfg.segment,
            seed: cfg.job.seed,
        };
        // A collective: the k-means restarts are split over the ranks.
        let labels = self.stage_collective(
            Stage::Segment,
            |run, _| segment::load(run),
            |ctx| segment::run(ctx, &x),
        )?;
        Ok(self.keep(Stage::Segment, labels))
    }

    /// 08-dub: the diffused union of balls (centres and radii).
    fn dub(&self, w: &Working, k: &kernel::stage::KernelArtifacts) -> Result<()> {
        self.runner
            .plan_memory(Stage::Dub.name(), dub::min_bytes(&k.chunks, k.n)?);
        let x = dub::Inputs {
            working_points: &w.points,
            kernel: k,
            t: self.cfg.dub.t,
        };
        self.stage(Stage::Dub, |_, _| Ok(()), |ctx| dub::run(ctx, &x))
    }

    /// 09-reconstruct: the mesh by parts, coloured by segment, with its picture.
    fn reconstruct(
        &self,
        ing: &ingest::Ingested,
        cloud: &PointSet,
        w: &Working,
        k: &kernel::stage::KernelArtifacts,
        d: &Diffused,
        labels: &segment::Clustering,
    ) -> Result<()> {
        let x = reconstruct::stage::Inputs {
            cfg: self.cfg,
            ing,
            working_points: &w.points,
            cloud,
            kernel: k,
            map: &d.map,
            segments: labels,
            ranks: self.runner.comm().size(),
        };
        let need = reconstruct::stage::min_bytes(&x);
        self.runner.plan_memory(Stage::Reconstruct.name(), need);
        // A collective: the parts' k-means restarts, padding, DUB and projections are split
        // over the ranks.
        self.stage_collective(
            Stage::Reconstruct,
            |_, _| Ok(()),
            |ctx| reconstruct::stage::run(ctx, &x),
        )
    }

    /// 10-medialize: the job's `dub.medialize` fields through the medial basis.
    fn medialize(
        &self,
        ing: &ingest::Ingested,
        points: &PointSet,
        w: &Working,
        k: &kernel::stage::KernelArtifacts,
        spectrum: &eigen::stage::Spectrum,
        d: &Diffused,
    ) -> Result<()> {
        let fields = self.cfg.dub.medialize.len();
        let need = medialize::min_bytes(&k.chunks, k.n, fields)?;
        self.runner.plan_memory(Stage::Medialize.name(), need);
        self.stage(
            Stage::Medialize,
            |_, _| Ok(()),
            |ctx| {
                let matrix = kernel::stage::open_matrix(&k.chunks)?;
                medialize::run(
                    ctx,
                    &medialize::Inputs {
                        names: &self.cfg.dub.medialize,
                        t: self.cfg.dub.t,
                        ing,
                        working: &w.set,
                        matrix: &matrix,
                        spectrum,
                        map: &d.map,
                        sources: &d.sources,
                        cloud: points,
                    },
                )
            },
        )
    }
}

impl<'a> Job<'a> {
    /// 11-export: every input point with its part, its distance fields and its normal, as
    /// LAS/LAZ ([`crate::io::las::write_back`] for LAS inputs, else
    /// [`crate::io::las::write_new`]).
    fn export(
        &self,
        ing: &ingest::Ingested,
        points: &PointSet,
        w: &Working,
        d: &Diffused,
        c: &segment::Clustering,
    ) -> Result<()> {
        let cfg = self.cfg;
        let las_input = self.input_path.as_deref().filter(|_| cfg.input_is_las());
        let need = export::min_bytes(w.set.indices.len(), d.sources.len(), ing.duplicates.len());
        self.runner.plan_memory(Stage::Export.name(), need);
        let x = export::Inputs {
            file: export_name(cfg),
            las_input,
            cloud: points,
            duplicates: &ing.duplicates,
            working: &w.set,
            map: &d.map,
            sources: &d.sources,
            labels: &c.labels,
        };
        self.stage(Stage::Export, |_, _| Ok(()), |ctx| export::run(ctx, &x))
    }
}

/// The full-resolution cloud of a run with its oriented normals (`01-ingest` + `02-normals`),
/// `normals` the normals stage's manifest entry.
///
/// # Errors
/// Blob errors naming the file.
pub fn load_oriented_cloud(run: &Path, normals: &super::manifest::StageEntry) -> Result<PointSet> {
    let ing = ingest::load(run)?;
    // The stage reports whether it estimated the normals; when not, it kept the input's.
    let keep_input = normals.report.get("estimated") == Some(&serde_json::Value::Bool(false));
    normals::load(run, keep_input, &ing)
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
    out.extend(nearest_points(points, &cfg.diffusion.sources_near));
    Ok(out)
}

/// The input point nearest to each of `queries` (given in the input's frame; lowest index on
/// ties), by one chunked scan of the mapped cloud: a handful of queries do not justify a tree
/// of the whole cloud, which would hold 24 bytes a point and more.
fn nearest_points(points: &PointSet, queries: &[crate::data::point_set::Vec3]) -> Vec<usize> {
    use rayon::prelude::*;
    if queries.is_empty() {
        return Vec::new();
    }
    let local: Vec<crate::data::point_set::Vec3> = queries
        .iter()
        .map(|&q| crate::data::point_set::sub(q, points.origin))
        .collect();
    let mut best = vec![(f64::INFINITY, usize::MAX); local.len()];
    points.positions.for_each_chunk(|start, chunk| {
        for (b, &q) in best.iter_mut().zip(&local) {
            let found = chunk
                .par_iter()
                .enumerate()
                .map(|(i, &p)| (crate::data::point_set::dist2(q, p), start + i))
                .min_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            // Strictly nearer only: on a tie the earlier chunk's point, the lower index, stays.
            if let Some(f) = found.filter(|f| f.0 < b.0 || b.1 == usize::MAX) {
                *b = f;
            }
        }
    });
    best.into_iter().map(|b| b.1).collect()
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn nearest_points_match_the_tree() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Integer coordinates: many points tie for the nearest, some are duplicates.
        let cloud: Vec<[f64; 3]> = (0..3000)
            .map(|_| std::array::from_fn(|_| rng.random_range(0..8) as f64 + 100.0))
            .collect();
        let points = PointSet::from_absolute(cloud, None);
        let queries: Vec<[f64; 3]> = (0..40)
            .map(|_| std::array::from_fn(|_| rng.random_range(0..20) as f64 * 0.5 + 98.0))
            .collect();
        let index = crate::spatial::KnnIndex::build(&points.positions);
        let want: Vec<usize> = queries
            .iter()
            .map(|&q| {
                index
                    .nearest(crate::data::point_set::sub(q, points.origin))
                    .0 as usize
            })
            .collect();
        assert_eq!(nearest_points(&points, &queries), want);
        assert!(nearest_points(&points, &[]).is_empty());
    }
}
