//! One module per pipeline stage, in DAG order.
//!
//! A stage module owns its computation and what it writes, in one shape (`kernel` and `eigen`
//! take their few inputs as arguments rather than as an `Inputs` struct):
//!
//! - `Inputs<'_>`: what it reads, borrowed from the values of the stages before it;
//! - `min_bytes(..)`: its peak memory, which the job reserves from the budget before it runs;
//! - `run(ctx, &Inputs) -> (value, StageOutput)`: compute in the [`crate::pipeline::StageCtx`]
//!   it is handed (its directory; the earlier attempt's verified files for a resumable stage)
//!   and write its files there;
//! - `load(run_dir)`, when a later stage reads its value back from a finished run.
//!
//! A stage does not read files of other stages, spawn tasks, call the runner or choose its
//! directory; [`crate::pipeline::job`] plans its memory, gives it its context and passes its
//! value on. [`files`] holds what the stages share to write their files. A collective stage
//! (`kernel`, `segment`, `reconstruct`: every MPI rank runs it, splitting the work over
//! `ctx.comm()`) writes its files on the root rank alone (`ctx.is_root()`).
//!
//! # Adding a stage
//! What it takes (`medialize` was moved this way):
//!
//! 1. **The module**, `src/stages/<name>.rs`, with its config struct in `src/config.rs` (a
//!    `[<name>]` table with `deny_unknown_fields`, its range checks in `JobConfig::validate`,
//!    and every key in `config/example.toml`, which a test compares with the defaults).
//! 2. **The registry**, `src/pipeline/graph.rs`: a [`crate::pipeline::graph::Stage`] variant, its
//!    `StageSpec` line in `STAGES` (name, directory `NN-<name>`, the stages it `reads` and
//!    the `upstream` stages its fingerprint includes, outputs), its arm in `enabled` (when
//!    it runs) and in `fingerprints` (its own parameters and format versions). The
//!    directory is spelled nowhere else: code reaches its files through `Stage::path`. A
//!    test checks that everything a stage reads is covered by its fingerprint.
//! 3. **The wiring**, `src/pipeline/job.rs`: a `Job::<name>` method that plans the stage's
//!    memory from the module's `min_bytes` and calls `Job::stage` (`Job::stage_collective`
//!    for a collective stage) with the module's `load` as the *reuse* closure and its `run`
//!    as the *compute* closure; then, in `run`, its port
//!    (`dag::port(Stage::<Name>)`) and an actor given the ports it reads and the method
//!    (`Dag::actor`, or `Dag::actor_if` with `graph::enabled` for a stage the job can switch
//!    off). The graph checks those ports against the registry's `reads` before the actor
//!    runs, so wiring that disagrees with step 2 fails the first run of the job.
//! 4. **The docs**: the stage's row in the README's status table and, for a new method,
//!    its reasoning in `docs/`.

pub mod diffusion;
pub mod dub;
pub mod eigen;
pub mod export;
pub mod files;
pub mod ingest;
pub mod kernel;
pub mod medialize;
pub mod normals;
pub mod reconstruct;
pub mod sample;
pub mod segment;
