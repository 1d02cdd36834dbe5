//! Running the stages in a run directory.
//!
//! Every stage goes through [`Runner::stage`], the same way: compute its
//! fingerprint → if the manifest holds a complete entry with that fingerprint whose outputs
//! verify, load the outputs instead of recomputing → otherwise run it in its own directory
//! `NN-name/` and commit its outputs to the manifest. Fingerprints chain (each includes its
//! upstream stages' fingerprints), so changing a parameter reruns exactly the affected stage
//! and its descendants.
//!
//! The run directory is guarded: one made from another input refuses to run (unless
//! `--force`), and a non-empty directory that is not a run directory is never written into.
//!
//! Under MPI ([`crate::cluster`]) every rank has a `Runner` on the same (shared) run
//! directory, but only rank 0 writes the manifest. [`Runner::stage`] runs a stage on rank 0
//! alone; the other ranks wait for its commit and load the outputs. [`Runner::stage_collective`]
//! runs a stage's computation on every rank (the kernel and eigen stages split their work),
//! and rank 0 commits it.

mod budget;
pub mod dag;
pub mod graph;
pub mod inspect;
pub mod job;
pub mod lock;
pub mod manifest;
pub mod progress;
mod runner;

use std::path::PathBuf;

use serde::Serialize;

pub use budget::{peak_rss_bytes, plan_share, process_share};
pub use runner::{Runner, StageCtx};

/// Options of a run that are not part of the job (they do not change results).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Start over in a run directory made from another input or job.
    pub force: bool,
    /// Print nothing but errors.
    pub quiet: bool,
}

/// What a stage's computation hands back to the runner besides its value.
#[derive(Debug, Default)]
pub struct StageOutput {
    /// Files written (inside the stage directory); they go into the manifest.
    pub files: Vec<PathBuf>,
    /// The stage's report (statistics) for `report.json`.
    pub report: serde_json::Value,
}

/// How a stage was satisfied.
#[derive(Debug, Clone, Serialize)]
pub struct StageTiming {
    /// Stage name.
    pub stage: String,
    /// True when the stage's outputs were reused from an earlier run.
    pub reused: bool,
    /// Wall-clock seconds (loading time when reused).
    pub wall_seconds: f64,
    /// Peak resident memory of the process so far, in bytes, read when the stage ended
    /// (`VmHWM`; `None` where /proc is not available). Monotone over the run: the stage
    /// whose figure jumps is the one that raised the peak.
    pub peak_rss_bytes: Option<u64>,
}
