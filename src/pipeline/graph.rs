//! The stage graph, declared once: the stages ([`Stage`]), each one's name, directory,
//! upstream stages and what it produces ([`STAGES`]), and its fingerprint
//! ([`fingerprints`]). The runner ([`super::job`]) and `medial-stream plan` ([`plan`]) both
//! read it. Code elsewhere names a stage by its [`Stage`] and reaches its files through
//! [`Stage::path`], so no stage directory is spelled out anywhere else.
//!
//! ```text
//!                                        ┌─► 08-dub                                   ┌─► 09-reconstruct
//! 01-ingest ─► 02-normals ─► 03-sample ─► 04-kernel ─► 05-eigen ─► 06-diffusion ─┬─► 07-segment ─┴─► 11-export
//!                                                                                └─► 10-medialize
//! ```
//!
//! (`09-reconstruct` also reads the kernel and the input's scanner positions, `10-medialize`
//! the kernel and the eigenpairs,
//! `11-export` the normals and the diffusion map.)
//! Stages on different branches run at the same time ([`super::dag`]); the directories are
//! numbered in one topological order.
//!
//! A fingerprint is a hash of the stage's own parameters, the format versions it writes and
//! its upstream stages' fingerprints (docs/method.md §12), so it depends on the job and on the input's
//! fingerprint only, never on data computed by a stage: a plan can compute every fingerprint
//! without running anything, and changing a parameter changes the fingerprints of exactly
//! that stage and its descendants.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::manifest::{self, fingerprint, Manifest, StageEntry, MANIFEST_FILE};
use crate::config::{JobConfig, Source};
use crate::error::{Error, Result};
use crate::stages::{diffusion, eigen, kernel};

/// Version of the stage blobs `job` writes (cloud, normals, working set, labels); part of
/// their stages' fingerprints.
pub const STAGE_DATA_VERSION: u16 = 1;

/// Version of the NumPy outputs (`.npy`) of the sample, eigen, diffusion and segment stages,
/// in their fingerprints: a run directory made before a stage wrote them redoes the stage
/// once, so that every run directory holds the files the docs list.
pub const NPY_OUTPUTS_VERSION: u32 = 1;

/// Version of the cloud's column files (`points.npy`, `normals.npy`: ingest and normals write
/// the cloud as memory-mappable `.npy` files rather than inside their blobs; the sample
/// stage's carry-back map is `nearest_working.npy` only, not also in `working.bin`; 2:
/// ingest writes the duplicates it dropped, `duplicates.npy`).
pub const CLOUD_COLUMNS_VERSION: u32 = 2;

/// The stages, in run order. This is the one place that names them. Everything else reaches a
/// stage's name, directory and upstream stages through its [`StageSpec`] in [`STAGES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    /// `01-ingest`.
    Ingest,
    /// `02-normals`.
    Normals,
    /// `03-sample`.
    Sample,
    /// `04-kernel`.
    Kernel,
    /// `05-eigen`.
    Eigen,
    /// `06-diffusion`.
    Diffusion,
    /// `07-segment`.
    Segment,
    /// `08-dub`.
    Dub,
    /// `09-reconstruct`.
    Reconstruct,
    /// `10-medialize`.
    Medialize,
    /// `11-export`.
    Export,
}

impl Stage {
    /// Its entry in [`STAGES`] (a test checks that the two orders agree).
    pub fn spec(self) -> &'static StageSpec {
        &STAGES[self as usize]
    }

    /// Its name: its manifest key, its job-file table where it has one.
    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// Its directory inside a run directory, `NN-name`.
    pub fn dir(self) -> &'static str {
        self.spec().dir
    }

    /// `file` in this stage's directory of the run directory `run`.
    pub fn path(self, run: &Path, file: &str) -> PathBuf {
        run.join(self.dir()).join(file)
    }

    /// `NN-name/file`, relative to the run directory (for listings).
    pub fn rel(self, file: &str) -> String {
        format!("{}/{file}", self.dir())
    }

    /// The stage called `name`, if there is one.
    pub fn named(name: &str) -> Option<Stage> {
        STAGES.iter().find(|s| s.name == name).map(|s| s.stage)
    }
}

/// One stage of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageSpec {
    /// Which stage this is.
    pub stage: Stage,
    /// The stage's name: its `[table]` in the job file, its module, its manifest key.
    pub name: &'static str,
    /// Its directory inside the run directory, `NN-name`.
    pub dir: &'static str,
    /// The stages whose fingerprints its fingerprint includes (what it depends on directly;
    /// what they depend on comes with their fingerprints).
    pub upstream: &'static [Stage],
    /// The stages whose values its actor reads: the graph's edges. The actor runtime checks
    /// the job's wiring against it ([`super::dag::Inputs`]), and a test that everything read
    /// is covered by the fingerprint through [`StageSpec::upstream`].
    pub reads: &'static [Stage],
    /// What it produces, for people.
    pub produces: &'static str,
    /// True when an interrupted run keeps its committed parts (the kernel, per row block).
    pub resumable: bool,
}

/// The stage graph, in run order (every stage after its upstream stages).
pub const STAGES: &[StageSpec] = &[
    StageSpec {
        stage: Stage::Ingest,
        name: "ingest",
        dir: "01-ingest",
        upstream: &[],
        reads: &[],
        produces: "the validated, recentred cloud",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Normals,
        name: "normals",
        dir: "02-normals",
        upstream: &[Stage::Ingest],
        reads: &[Stage::Ingest],
        produces: "oriented normals",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Sample,
        name: "sample",
        dir: "03-sample",
        upstream: &[Stage::Normals],
        reads: &[Stage::Ingest, Stage::Normals],
        produces: "the working set and the carry-back map",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Kernel,
        name: "kernel",
        dir: "04-kernel",
        upstream: &[Stage::Sample],
        reads: &[Stage::Sample],
        produces: "kernel chunks and initial DUB balls",
        resumable: true,
    },
    StageSpec {
        stage: Stage::Eigen,
        name: "eigen",
        dir: "05-eigen",
        upstream: &[Stage::Kernel],
        reads: &[Stage::Kernel],
        produces: "eigenpairs of the normalised kernel",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Diffusion,
        name: "diffusion",
        dir: "06-diffusion",
        upstream: &[Stage::Eigen],
        reads: &[Stage::Normals, Stage::Sample, Stage::Eigen],
        produces: "the diffusion map and distance fields",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Segment,
        name: "segment",
        dir: "07-segment",
        upstream: &[Stage::Diffusion],
        reads: &[
            Stage::Ingest,
            Stage::Normals,
            Stage::Sample,
            Stage::Diffusion,
        ],
        produces: "volumetric parts",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Dub,
        name: "dub",
        dir: "08-dub",
        upstream: &[Stage::Kernel],
        reads: &[Stage::Sample, Stage::Kernel],
        produces: "the diffused union of balls",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Reconstruct,
        name: "reconstruct",
        dir: "09-reconstruct",
        // The kernel (per-part DUB), the diffusion map (parts, padding), the segments (colours).
        upstream: &[Stage::Kernel, Stage::Diffusion, Stage::Segment],
        reads: &[
            Stage::Ingest,
            Stage::Normals,
            Stage::Sample,
            Stage::Kernel,
            Stage::Diffusion,
            Stage::Segment,
        ],
        produces: "the reconstructed mesh",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Medialize,
        name: "medialize",
        dir: "10-medialize",
        // Its parameters are `dub.medialize` and `dub.t`; the diffusion stage gives the
        // distance fields (`distance_N`) and the eigenpairs the spectral path for large t.
        upstream: &[Stage::Kernel, Stage::Eigen, Stage::Diffusion],
        reads: &[
            Stage::Ingest,
            Stage::Normals,
            Stage::Sample,
            Stage::Kernel,
            Stage::Eigen,
            Stage::Diffusion,
        ],
        produces: "medialized per-point fields",
        resumable: false,
    },
    StageSpec {
        stage: Stage::Export,
        name: "export",
        dir: "11-export",
        // The normals and the distance fields go into the file beside the parts.
        upstream: &[Stage::Normals, Stage::Diffusion, Stage::Segment],
        // Ingest: the duplicates dropped, whose records take their first's values.
        reads: &[
            Stage::Ingest,
            Stage::Normals,
            Stage::Sample,
            Stage::Diffusion,
            Stage::Segment,
        ],
        produces: "the full cloud with its parts and fields as LAS/LAZ",
        resumable: false,
    },
];

/// Version of the export stage's LAS/LAZ layout (its extra-bytes fields), in its
/// fingerprint.
pub const LAS_EXPORT_VERSION: u32 = 1;

/// Whether the job runs stage `name` at all (`reconstruct.enabled`; `medialize` when
/// `dub.medialize` lists fields; `export` when it writes LAS, [`JobConfig::exports_las`]).
pub fn enabled(stage: Stage, cfg: &JobConfig) -> bool {
    match stage {
        Stage::Reconstruct => cfg.reconstruct.enabled,
        Stage::Medialize => !cfg.dub.medialize.is_empty(),
        Stage::Export => cfg.exports_las(),
        _ => true,
    }
}

/// The spec of stage `name`.
///
/// # Panics
/// When `name` is not a stage of [`STAGES`] (a programming error).
pub fn spec(name: &str) -> &'static StageSpec {
    STAGES
        .iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("`{name}` is not a stage of the graph"))
}

/// Every stage's fingerprint for one job.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Fingerprints(BTreeMap<&'static str, String>);

impl Fingerprints {
    /// The fingerprint of `stage`.
    pub fn of(&self, stage: Stage) -> &str {
        self.get(stage.name())
    }

    /// The fingerprint of stage `name`.
    ///
    /// # Panics
    /// When `name` is not a stage of [`STAGES`].
    pub fn get(&self, name: &str) -> &str {
        self.0
            .get(name)
            .unwrap_or_else(|| panic!("`{name}` is not a stage of the graph"))
    }
}

/// Every stage's fingerprint, from the job and the input's fingerprint alone.
pub fn fingerprints(cfg: &JobConfig, input_fingerprint: &str) -> Fingerprints {
    let mut fps = Fingerprints::default();
    for s in STAGES {
        let up: Vec<&str> = s.upstream.iter().map(|&u| fps.of(u)).collect();
        let fp = own_fingerprint(s.stage, cfg, input_fingerprint, &up);
        fps.0.insert(s.name, fp);
    }
    fps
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
            // Hashing a directory fails and a device (`/dev/zero`) never ends.
            if !p.is_file() {
                return Err(Error::input(&p, "file", "is not a regular file"));
            }
            Ok(format!("blake3:{}", manifest::hash_file(&p)?.1))
        }
    }
}

/// One stage's fingerprint from its parameters and its upstream fingerprints (in the order
/// of [`StageSpec::upstream`]).
fn own_fingerprint(stage: Stage, cfg: &JobConfig, input_fp: &str, up: &[&str]) -> String {
    let v = [STAGE_DATA_VERSION as u32];
    let cloud_v = [STAGE_DATA_VERSION as u32, CLOUD_COLUMNS_VERSION];
    let seed = cfg.job.seed;
    let name = stage.name();
    match stage {
        Stage::Ingest => fingerprint(name, &(&cfg.ingest, input_fp, seed), &cloud_v, up),
        Stage::Normals => fingerprint(name, &cfg.normals, &cloud_v, up),
        Stage::Sample => fingerprint(
            name,
            &(&cfg.sample, seed),
            &[
                STAGE_DATA_VERSION as u32,
                NPY_OUTPUTS_VERSION,
                CLOUD_COLUMNS_VERSION,
            ],
            up,
        ),
        Stage::Kernel => kernel::stage::stage_fingerprint(cfg, up[0]),
        Stage::Eigen => eigen::stage::stage_fingerprint(cfg, up[0]),
        Stage::Diffusion => fingerprint(
            name,
            &cfg.diffusion,
            &[
                diffusion::MAP_FORMAT_VERSION,
                STAGE_DATA_VERSION as u32,
                NPY_OUTPUTS_VERSION,
            ],
            up,
        ),
        Stage::Segment => fingerprint(
            name,
            &(&cfg.segment, seed),
            &[
                STAGE_DATA_VERSION as u32,
                crate::stages::segment::METHOD_VERSION,
                NPY_OUTPUTS_VERSION,
            ],
            up,
        ),
        Stage::Dub => fingerprint(name, &cfg.dub.t, &v, up),
        Stage::Medialize => fingerprint(name, &(&cfg.dub.medialize, cfg.dub.t), &v, up),
        Stage::Reconstruct => fingerprint(
            name,
            // dub.t: the per-part DUB runs for the job's DUB time.
            &(&cfg.reconstruct, cfg.dub.t),
            &[
                STAGE_DATA_VERSION as u32,
                crate::stages::reconstruct::METHOD_VERSION,
            ],
            up,
        ),
        Stage::Export => fingerprint(
            name,
            &cfg.export,
            &[STAGE_DATA_VERSION as u32, LAS_EXPORT_VERSION],
            up,
        ),
    }
}

/// A stage's state in a run directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    /// Complete, same fingerprint, every output verifies: a run reuses it.
    Done,
    /// Recorded with another fingerprint: its parameters or an upstream stage's changed.
    Stale,
    /// Complete and current, but an output is missing or damaged (the reason says which).
    Corrupt(String),
    /// An interrupted resumable stage with the current fingerprint: `kept` parts verify (of
    /// `total` when known).
    Partial {
        /// Parts that verify and will be kept.
        kept: usize,
        /// All parts, when the plan can tell.
        total: Option<usize>,
    },
    /// No trace in the manifest.
    NotStarted,
    /// Switched off by the job ([`enabled`]).
    Disabled,
}

impl Status {
    /// One word for the status column.
    pub fn word(&self) -> &'static str {
        match self {
            Status::Done => "done",
            Status::Stale => "stale",
            Status::Corrupt(_) => "corrupt",
            Status::Partial { .. } => "partial",
            Status::NotStarted => "not-started",
            Status::Disabled => "disabled",
        }
    }

    /// What a run would do with a stage in this state.
    pub fn action(&self) -> String {
        match self {
            Status::Done => "reuse".into(),
            Status::Stale => "rerun (parameters changed)".into(),
            Status::Corrupt(why) => format!("redo ({why})"),
            Status::Partial { kept, total } => match total {
                Some(t) => format!("resume ({kept} of {t} blocks kept)"),
                None => format!("resume ({kept} blocks kept)"),
            },
            Status::NotStarted => "run".into(),
            Status::Disabled => "skip".into(),
        }
    }
}

/// One stage of a [`Plan`].
#[derive(Debug, Clone)]
pub struct PlannedStage {
    /// The stage.
    pub spec: &'static StageSpec,
    /// Its fingerprint for this job.
    pub fingerprint: String,
    /// Its state in the run directory.
    pub status: Status,
}

/// What a run of a job would do in its run directory.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Why a run would refuse to start (another input; not a run directory), if it would.
    pub refusal: Option<String>,
    /// Every stage, in run order.
    pub stages: Vec<PlannedStage>,
}

/// The plan of a job: every stage with its state in the run directory. Reads only; writes
/// nothing.
///
/// # Errors
/// [`crate::Error::Io`] reading the input or the run directory; a manifest that does not parse.
pub fn plan(cfg: &JobConfig, source: &Source) -> Result<Plan> {
    let run_dir = cfg.job.run_dir.clone();
    let input_fp = input_fingerprint(cfg, source)?;
    let fps = fingerprints(cfg, &input_fp);
    let mut refusal = None;
    // What a run would find: a damaged or missing manifest is rebuilt from the stage records.
    let found = match manifest::load_or_rebuild(&run_dir) {
        Ok(found) => found,
        Err(e @ crate::Error::Corrupt { .. }) => {
            refusal = Some(format!(
                "{e}, and no stage record is left to rebuild it from: a run refuses \
                 (--force starts over and runs every stage)"
            ));
            None
        }
        Err(e) => return Err(e),
    };
    let manifest = match found.map(manifest::Found::into_manifest) {
        Some(m) if m.input_fingerprint == input_fp => Some(m),
        Some(m) => {
            let what = if m.input == cfg.job.input {
                format!("from `{}` before its content changed", m.input)
            } else {
                format!("from input `{}`, not `{}`", m.input, cfg.job.input)
            };
            refusal = Some(format!(
                "the run directory was made {what}: a run refuses (--force starts over and \
                 runs every stage)"
            ));
            None
        }
        None => {
            if has_entries(&run_dir) {
                refusal = Some(format!(
                    "{} exists, is not empty and has no {MANIFEST_FILE}: a run refuses to \
                     write into it",
                    run_dir.display()
                ));
            }
            None
        }
    };
    let stages = STAGES
        .iter()
        .map(|s| {
            let fp = fps.get(s.name).to_string();
            let status = if !enabled(s.stage, cfg) {
                Status::Disabled
            } else {
                match manifest.as_ref().and_then(|m| m.stages.get(s.name)) {
                    None => Status::NotStarted,
                    Some(e) => status_of(&run_dir, cfg, manifest.as_ref(), s, e, &fp),
                }
            };
            PlannedStage {
                spec: s,
                fingerprint: fp,
                status,
            }
        })
        .collect();
    Ok(Plan {
        run_dir,
        refusal,
        stages,
    })
}

fn status_of(
    run_dir: &Path,
    cfg: &JobConfig,
    manifest: Option<&Manifest>,
    spec: &StageSpec,
    e: &StageEntry,
    fp: &str,
) -> Status {
    if e.fingerprint != fp {
        return Status::Stale;
    }
    if !e.complete {
        let good: Vec<&str> = e
            .outputs
            .iter()
            .filter(|a| manifest::verify_artifact(run_dir, a).is_ok())
            .map(|a| a.path.as_str())
            .collect();
        let (kept, total) = if spec.stage == Stage::Kernel {
            kernel_blocks(cfg, manifest, &good)
        } else {
            (good.len(), None)
        };
        return Status::Partial { kept, total };
    }
    match e
        .outputs
        .iter()
        .find_map(|a| manifest::verify_artifact(run_dir, a).err())
    {
        None => Status::Done,
        Some(err) => Status::Corrupt(err.to_string()),
    }
}

/// Kernel blocks of an interrupted run that a resumed run keeps (both the upper chunk and
/// its side file verify), and the number of blocks when the working set is known.
fn kernel_blocks(
    cfg: &JobConfig,
    manifest: Option<&Manifest>,
    good: &[&str],
) -> (usize, Option<usize>) {
    let kept = good
        .iter()
        .filter_map(|p| p.strip_prefix("04-kernel/upper/upper-"))
        .filter_map(|rest| rest.strip_suffix(".msch"))
        .filter(|b| good.contains(&format!("04-kernel/upper/side-{b}.bin").as_str()))
        .count();
    let n = manifest
        .and_then(|m| m.stages.get("sample"))
        .and_then(|s| s.report.get("working_points"))
        .and_then(|v| v.as_u64())
        .map(|n| n as usize);
    let total = n.map(|n| {
        let rows = kernel::stage::planned_block_rows(cfg).min(n).max(1);
        n.div_ceil(rows)
    });
    (kept, total)
}

fn has_entries(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .is_ok_and(|mut it| it.any(|e| e.is_ok_and(|e| e.file_name() != super::lock::LOCK_FILE)))
}

impl Plan {
    /// The plan as one JSON object, for scripts: the run directory, the refusal (or `null`),
    /// and per stage (in run order) its name, directory, upstream stages, fingerprint,
    /// status word, what a run would do, and the detail of a corrupt or partial stage.
    pub fn to_json(&self) -> serde_json::Value {
        let stages: Vec<serde_json::Value> = self
            .stages
            .iter()
            .map(|s| {
                let (reason, kept, total) = match &s.status {
                    Status::Corrupt(why) => (Some(why.clone()), None, None),
                    Status::Partial { kept, total } => (None, Some(*kept), *total),
                    _ => (None, None, None),
                };
                serde_json::json!({
                    "stage": s.spec.name,
                    "dir": s.spec.dir,
                    "upstream": s.spec.upstream.iter().map(|u| u.name()).collect::<Vec<_>>(),
                    "fingerprint": s.fingerprint,
                    "status": s.status.word(),
                    "action": s.status.action(),
                    "reason": reason,
                    "blocks_kept": kept,
                    "blocks_total": total,
                })
            })
            .collect();
        serde_json::json!({
            "run_dir": self.run_dir,
            "refusal": self.refusal,
            "stages": stages,
        })
    }

    /// The plan as text: the graph in run order, each stage with its upstream stages, its
    /// status and what a run would do, then a one-line summary.
    pub fn render(&self) -> String {
        let mut s = format!("run directory: {}\n", self.run_dir.display());
        if let Some(r) = &self.refusal {
            s += &format!("note: {r}\n");
        }
        s += &format!(
            "  {:<16} {:<18} {:<12} {:<34} {}\n",
            "stage", "reads", "status", "a run would", "produces"
        );
        for p in &self.stages {
            let reads = if p.spec.upstream.is_empty() {
                "(input)".to_string()
            } else {
                p.spec
                    .upstream
                    .iter()
                    .map(|u| u.name())
                    .collect::<Vec<_>>()
                    .join(",")
            };
            s += &format!(
                "  {:<16} {:<18} {:<12} {:<34} {}\n",
                p.spec.dir,
                reads,
                p.status.word(),
                p.status.action(),
                p.spec.produces
            );
        }
        let (reuse, run): (Vec<_>, Vec<_>) = self
            .stages
            .iter()
            .filter(|p| p.status != Status::Disabled)
            .partition(|p| p.status == Status::Done);
        let names =
            |v: &[&PlannedStage]| v.iter().map(|p| p.spec.name).collect::<Vec<_>>().join(", ");
        s += &match (reuse.is_empty(), run.is_empty()) {
            (_, true) => "a run would reuse every stage: nothing to do\n".to_string(),
            (true, false) => format!("a run would run every stage: {}\n", names(&run)),
            (false, false) => format!(
                "a run would reuse {} and run {}\n",
                names(&reuse),
                names(&run)
            ),
        };
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn graph_is_in_run_order_with_numbered_directories() {
        for (i, s) in STAGES.iter().enumerate() {
            assert_eq!(s.dir, format!("{:02}-{}", i + 1, s.name));
            // The enum and the table list the stages in the same order.
            assert_eq!(s.stage as usize, i, "{}", s.name);
            assert_eq!(Stage::named(s.name), Some(s.stage));
            for &u in s.upstream {
                assert!(
                    (u as usize) < i,
                    "{} reads {}, which comes later",
                    s.name,
                    u.name()
                );
            }
        }
    }

    /// What a stage reads must be in its fingerprint: every stage in `reads` is one of its
    /// `upstream` stages or upstream of one of them, and comes earlier in the graph. Otherwise
    /// a changed input would leave the stage's committed output looking current.
    #[test]
    fn everything_a_stage_reads_is_in_its_fingerprint() {
        fn covered(s: Stage) -> Vec<Stage> {
            let mut out = vec![];
            for &u in s.spec().upstream {
                out.push(u);
                out.extend(covered(u));
            }
            out
        }
        for s in STAGES {
            let covers = covered(s.stage);
            for &r in s.reads {
                assert!(
                    (r as usize) < s.stage as usize,
                    "{} reads a later stage",
                    s.name
                );
                assert!(
                    covers.contains(&r),
                    "{} reads {}, which its fingerprint does not cover",
                    s.name,
                    r.name()
                );
            }
            // And the fingerprint depends on nothing the stage does not read, directly or
            // through what it reads.
            for &u in s.upstream {
                assert!(
                    s.reads.iter().any(|&r| r == u || covered(r).contains(&u)),
                    "{} is fingerprinted on {}, which it never reads",
                    s.name,
                    u.name()
                );
            }
        }
    }

    fn cfg(sets: &[&str]) -> JobConfig {
        let mut v = vec!["job.input=builtin:torus".to_string()];
        v.extend(sets.iter().map(|s| s.to_string()));
        JobConfig::load(None, &v).unwrap().0
    }

    /// Stages whose fingerprint differs between two jobs.
    fn changed(a: &JobConfig, b: &JobConfig) -> Vec<&'static str> {
        let (fa, fb) = (fingerprints(a, "x"), fingerprints(b, "x"));
        STAGES
            .iter()
            .map(|s| s.name)
            .filter(|n| fa.get(n) != fb.get(n))
            .collect()
    }

    /// Every stage that reaches `from` through upstream links, `from` included.
    fn descendants(from: &str) -> Vec<&'static str> {
        let mut out: Vec<&'static str> = vec![];
        for s in STAGES {
            if s.name == from || s.upstream.iter().any(|u| out.contains(&u.name())) {
                out.push(s.name);
            }
        }
        out
    }

    #[test]
    fn a_parameter_change_moves_exactly_its_stage_and_descendants() {
        let base = cfg(&[]);
        for (set, stage) in [
            ("ingest.builtin_points=500", "ingest"),
            ("normals.knn=12", "normals"),
            ("sample.prebin_above=10", "sample"),
            ("kernel.sigma_e=1.5", "kernel"),
            ("eigen.count=20", "eigen"),
            ("diffusion.sources=[3]", "diffusion"),
            ("segment.parts=3", "segment"),
            ("reconstruct.voxel=0.01", "reconstruct"),
            ("dub.medialize=[\"distance_3\"]", "medialize"),
            ("export.las=\"always\"", "export"),
        ] {
            assert_eq!(changed(&base, &cfg(&[set])), descendants(stage), "{set}");
        }
        // The DUB time is also the time of reconstruct's per-part DUB and of medialize.
        let mut dub_t = descendants("dub");
        dub_t.extend(descendants("reconstruct"));
        dub_t.extend(descendants("medialize"));
        assert_eq!(changed(&base, &cfg(&["dub.t=2"])), dub_t);
        // Options that do not change results move nothing.
        assert!(changed(&base, &cfg(&["job.threads=1"])).is_empty());
        assert!(changed(&base, &cfg(&["job.run_dir=elsewhere"])).is_empty());
        // The seed feeds every random choice.
        assert_eq!(changed(&base, &cfg(&["job.seed=9"])), descendants("ingest"));
    }

    #[test]
    fn an_interrupted_kernel_is_partial_with_its_verified_blocks() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let c = cfg(&[
            &format!("job.run_dir=\"{}\"", run.display()),
            "kernel.block_rows=100",
        ]);
        let fps = fingerprints(&c, &c.job.input);
        let mut m = Manifest::new(&c.job.input, &c.job.input);
        let upper = run.join("04-kernel/upper");
        std::fs::create_dir_all(&upper).unwrap();
        let mut outputs = vec![];
        for (name, body) in [
            ("upper-00000.msch", "a"),
            ("side-00000.bin", "b"),
            ("upper-00001.msch", "c"),
            ("side-00001.bin", "d"),
            ("upper-00002.msch", "e"),
        ] {
            let p = upper.join(name);
            std::fs::write(&p, body).unwrap();
            outputs.push(manifest::artifact(&run, &p).unwrap());
        }
        // Block 1's side file is damaged afterwards: only block 0 is kept.
        std::fs::write(upper.join("side-00001.bin"), "x").unwrap();
        m.stages.insert(
            "sample".into(),
            StageEntry {
                fingerprint: fps.get("sample").into(),
                complete: true,
                outputs: vec![],
                report: serde_json::json!({"working_points": 450}),
            },
        );
        m.stages.insert(
            "kernel".into(),
            StageEntry {
                fingerprint: fps.get("kernel").into(),
                complete: false,
                outputs,
                report: serde_json::Value::Null,
            },
        );
        m.save(&run).unwrap();
        let p = plan(&c, &Source::default()).unwrap();
        let status = |n: &str| {
            p.stages
                .iter()
                .find(|s| s.spec.name == n)
                .unwrap()
                .status
                .clone()
        };
        assert_eq!(status("sample"), Status::Done);
        assert_eq!(
            status("kernel"),
            Status::Partial {
                kept: 1,
                total: Some(5)
            }
        );
        assert_eq!(status("ingest"), Status::NotStarted);
        assert!(p.render().contains("resume (1 of 5 blocks kept)"));
    }

    /// Today's fingerprints of the default job on a demo shape, pinned: run directories made by
    /// this version resume only while these stay. A stage whose method or outputs change on
    /// purpose bumps its version constant, and its line here (and its descendants') changes
    /// with it; a failure without such a change is an accident (a config field renamed,
    /// reordered or added to a stage's table, a fingerprint input moved) that would make every
    /// user's run directory recompute that stage.
    #[test]
    fn fingerprints_of_the_default_job_are_pinned() {
        let fps = fingerprints(&cfg(&[]), "builtin:torus");
        let got: Vec<(&str, &str)> = STAGES.iter().map(|s| (s.name, fps.get(s.name))).collect();
        let want: &[(&str, &str)] = &[
            ("ingest", "c3b7d95306ba3b3c273a843f6ae167e7"),
            ("normals", "44bba1a8d23f80d676bf1eb8158b0236"),
            ("sample", "c87787353eecf74864717fef35f0ca56"),
            ("kernel", "c3ab5ae027e9a77468843faace8fc6ba"),
            ("eigen", "a796c5570f57b40833bae12bc4b8614c"),
            ("diffusion", "7e6bbc79ea956553974195682e99b879"),
            ("segment", "9d40319d0e863f99256b88adf959a5d2"),
            ("dub", "5376297ec5525fe2fcb39e4087beb399"),
            ("reconstruct", "6cc7e2fbb0261eb1f6ba8f4c0c8a0428"),
            ("medialize", "b90f82462176fbd7798b5294a0c0f655"),
            ("export", "7b8c3a67ef8563e7981d1351eaa784f9"),
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn input_fingerprint_moves_everything() {
        let c = cfg(&[]);
        let (a, b) = (fingerprints(&c, "x"), fingerprints(&c, "y"));
        assert!(STAGES.iter().all(|s| a.get(s.name) != b.get(s.name)));
    }
}
