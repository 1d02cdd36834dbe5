//! [`Runner`]: one run directory's stages — reuse or compute, commit, and the guards on the
//! directory (see the module docs of [`super`]) — and the [`StageCtx`] a stage computes in.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use super::budget::{peak_rss_bytes, return_large_blocks_on_free, MemoryBudget, Reservation};
use super::manifest::{self, artifact, Manifest, StageEntry, MANIFEST_FILE};
use super::{lock, progress, RunOptions, StageOutput, StageTiming};
use crate::cluster::{self, Comm};
use crate::error::{Error, IoContext, Result};

/// Per-stage context handed to a stage's computation.
pub struct StageCtx<'a> {
    /// The stage's own directory, `run_dir/NN-name/`; a stage writes only here.
    pub dir: PathBuf,
    runner: &'a Runner,
    name: &'a str,
    fingerprint: &'a str,
    /// Outputs of an earlier attempt with the same fingerprint that still verify: of an
    /// interrupted attempt, or of a finished one of which some output is damaged or missing.
    /// Resumable stages reuse them and redo only the rest.
    pub resumable: Vec<PathBuf>,
    /// The report of that earlier attempt when it had finished (`Null` otherwise): what a
    /// stage that repairs only part of its outputs needs of the statistics it does not redo.
    pub previous_report: serde_json::Value,
}

impl StageCtx<'_> {
    /// Commit one finished output of a resumable stage now, so that a crash after this point
    /// does not lose it (the kernel commits chunk by chunk).
    ///
    /// # Errors
    /// [`Error::Io`] while hashing the file or writing the manifest.
    /// Only rank 0 writes the manifest: on the other ranks this does nothing, and rank 0
    /// commits their files after the stage's barrier.
    ///
    /// Takes `&self`: a stage's writer thread commits while its compute threads go on.
    pub fn commit_partial(&self, file: &Path) -> Result<()> {
        if !self.is_root() {
            return Ok(());
        }
        let a = artifact(&self.runner.run_dir, file)?;
        let mut manifest = self.runner.lock_manifest();
        let entry = manifest
            .stages
            .entry(self.name.to_string())
            .or_insert_with(|| StageEntry {
                fingerprint: self.fingerprint.to_string(),
                complete: false,
                outputs: vec![],
                report: serde_json::Value::Null,
            });
        entry.outputs.retain(|o| o.path != a.path);
        entry.outputs.push(a);
        manifest.save(&self.runner.run_dir)
    }

    /// The run directory (to read upstream outputs).
    pub fn run_dir(&self) -> &Path {
        &self.runner.run_dir
    }

    /// The ranks this stage runs on ([`cluster::Local`] outside MPI).
    pub fn comm(&self) -> Arc<dyn Comm> {
        self.runner.comm.clone()
    }

    /// Whether this is rank 0, the one that writes shared outputs and the manifest.
    pub fn is_root(&self) -> bool {
        self.runner.is_root()
    }
}

/// Drives stages in one run directory.
///
/// Every method takes `&self`: independent stages run at the same time on one runner
/// ([`super::dag`]). The manifest is behind a lock held only while it is read or saved,
/// never while a stage computes, so each commit is one consistent manifest on disk.
pub struct Runner {
    run_dir: PathBuf,
    manifest: Mutex<Manifest>,
    timings: Mutex<Vec<StageTiming>>,
    quiet: bool,
    progress: progress::Progress,
    comm: Arc<dyn Comm>,
    budget: Option<MemoryBudget>,
    /// Each stage's estimated peak, reserved from the budget while it computes.
    needs: Mutex<BTreeMap<String, u64>>,
    /// The run directory's lock, held by rank 0 until the run ends.
    _lock: Option<lock::RunLock>,
}

impl Runner {
    /// Open (or create) `run_dir` for a job on the input with `input_fingerprint`, on the
    /// process's ranks ([`cluster::world`]).
    ///
    /// # Errors
    /// [`Error::RunDir`] when the directory belongs to another input (without `force`) or is
    /// a non-empty directory that is not a run directory; I/O errors.
    pub fn open(
        run_dir: &Path,
        input: &str,
        input_fingerprint: &str,
        opts: &RunOptions,
    ) -> Result<Runner> {
        Runner::open_with_comm(run_dir, input, input_fingerprint, opts, cluster::world())
    }

    /// [`Runner::open`] on the ranks of `comm`: rank 0 opens (and cleans) the directory, the
    /// others then read its manifest.
    ///
    /// # Errors
    /// As [`Runner::open`]; on the other ranks, rank 0's failure.
    pub fn open_with_comm(
        run_dir: &Path,
        input: &str,
        input_fingerprint: &str,
        opts: &RunOptions,
        comm: Arc<dyn Comm>,
    ) -> Result<Runner> {
        let mut lock = None;
        let opened = if comm.rank() == 0 {
            Runner::open_root(run_dir, input, input_fingerprint, opts).map(|(m, held)| {
                lock = Some(held);
                m
            })
        } else {
            Ok(Manifest::new(input, input_fingerprint))
        };
        let manifest = cluster::share_outcome(comm.as_ref(), opened, |m| remote(run_dir, m))?;
        let manifest = if comm.rank() == 0 {
            manifest
        } else {
            committed_manifest(run_dir)?
        };
        Ok(Runner {
            run_dir: run_dir.to_path_buf(),
            manifest: Mutex::new(manifest),
            timings: Mutex::new(vec![]),
            quiet: opts.quiet,
            progress: progress::Progress::default(),
            comm,
            budget: None,
            needs: Mutex::new(BTreeMap::new()),
            _lock: lock,
        })
    }

    /// Rank 0's opening: take the directory's lock, find its manifest (rebuilding a damaged
    /// or deleted one from the stage records), check that it was made from this input, clean
    /// up what a crash left, and save the manifest.
    fn open_root(
        run_dir: &Path,
        input: &str,
        input_fingerprint: &str,
        opts: &RunOptions,
    ) -> Result<(Manifest, lock::RunLock)> {
        // A non-empty directory that is not a run directory is refused before anything (the
        // lock file included) is written into it.
        let is_run_dir = run_dir.join(MANIFEST_FILE).exists() || has_stage_records(run_dir);
        if !is_run_dir && dir_has_entries(run_dir)? {
            return Err(Error::RunDir {
                path: run_dir.to_path_buf(),
                reason: format!(
                    "exists, is not empty and has no {MANIFEST_FILE}: not a medial-stream \
                     run directory (choose another job.run_dir)"
                ),
            });
        }
        std::fs::create_dir_all(run_dir).at(run_dir)?;
        let held = lock::RunLock::acquire(run_dir)?;
        let found = match manifest::load_or_rebuild(run_dir) {
            Ok(found) => found,
            Err(e @ Error::Corrupt { .. }) if !opts.force => {
                return Err(Error::RunDir {
                    path: run_dir.to_path_buf(),
                    reason: format!(
                        "{e}, and no stage record is left to rebuild it from (use --force to \
                         start over)"
                    ),
                })
            }
            Err(Error::Corrupt { .. }) => {
                tracing::warn!("{}: starting over (damaged manifest)", run_dir.display());
                clear_stage_dirs(run_dir)?;
                None
            }
            Err(e) => return Err(e),
        };
        if let Some(manifest::Found::Rebuilt {
            why,
            stages,
            dropped,
            ..
        }) = &found
        {
            tracing::warn!(
                "{}: {why}; rebuilt it from the stage directories' records ({stages} stages \
                 verified{})",
                run_dir.display(),
                if *dropped > 0 {
                    format!(", {dropped} with damaged outputs to redo")
                } else {
                    String::new()
                }
            );
        }
        let manifest = match found.map(manifest::Found::into_manifest) {
            Some(m) if m.input_fingerprint == input_fingerprint => m,
            Some(m) if opts.force => {
                tracing::warn!(
                    "{}: starting over (was made from {})",
                    run_dir.display(),
                    m.input
                );
                clear_stage_dirs(run_dir)?;
                Manifest::new(input, input_fingerprint)
            }
            Some(m) => {
                let what = if m.input == input {
                    format!(
                        "was made from `{input}` as it was before: its content has changed \
                         since (fingerprint {} then, {} now)",
                        short(&m.input_fingerprint),
                        short(input_fingerprint)
                    )
                } else {
                    format!("was made from input `{}`, not `{input}`", m.input)
                };
                return Err(Error::RunDir {
                    path: run_dir.to_path_buf(),
                    reason: format!(
                        "this run directory {what} (use --force to start over, or choose \
                         another job.run_dir)"
                    ),
                });
            }
            None => Manifest::new(input, input_fingerprint),
        };
        let _ = manifest::remove_unlisted(run_dir, &manifest, &[])?;
        manifest.save(run_dir)?;
        Ok((manifest, held))
    }

    /// Whether this is rank 0, the one that writes the manifest and the shared outputs.
    pub fn is_root(&self) -> bool {
        self.comm.rank() == 0
    }

    /// The ranks this run is on.
    pub fn comm(&self) -> Arc<dyn Comm> {
        self.comm.clone()
    }

    /// The run directory.
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    /// Report the stages' progress to `progress` (by default nothing is reported).
    pub fn set_progress(&mut self, progress: progress::Progress) {
        self.progress = progress;
    }

    /// Bound the memory of the stages that compute at the same time by `bytes` (the job's
    /// `memory_budget`); without it, stages reserve nothing.
    pub fn set_memory_budget(&mut self, bytes: u64) {
        return_large_blocks_on_free();
        self.budget = Some(MemoryBudget::new(bytes));
    }

    /// What the budget leaves a stage now, beside the values held for later stages (`None`
    /// without a budget).
    pub fn available_bytes(&self) -> Option<u64> {
        self.budget.as_ref().map(MemoryBudget::available)
    }

    /// Stage `name` produced a value of `bytes` that the runner keeps for later stages: it
    /// counts against the budget until [`Runner::release`] (when its last reader is done).
    pub fn hold(&self, name: &str, bytes: u64) {
        if let Some(budget) = &self.budget {
            tracing::debug!("{name}: holding {bytes} bytes for later stages");
            budget.hold(bytes);
        }
    }

    /// Stage `name`'s value of `bytes` that [`Runner::hold`] counted was dropped.
    pub fn release(&self, name: &str, bytes: u64) {
        if let Some(budget) = &self.budget {
            tracing::debug!("{name}: its value of {bytes} bytes is released");
            budget.release(bytes);
        }
    }

    /// Stage `name` needs `bytes` at its peak when it computes (not when it is reused): it
    /// reserves them from the budget first, waits while stages computing at the same time
    /// hold too much, and fails before it starts when they exceed the whole budget.
    pub fn plan_memory(&self, name: &str, bytes: u64) {
        self.needs
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .insert(name.into(), bytes);
    }

    fn reserve(&self, name: &str) -> Result<Option<Reservation<'_>>> {
        let need = self
            .needs
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .get(name)
            .copied();
        match (&self.budget, need) {
            (Some(budget), Some(bytes)) => budget.reserve(name, bytes).map(Some),
            _ => Ok(None),
        }
    }

    /// A copy of the manifest as it stands.
    pub fn manifest(&self) -> Manifest {
        self.lock_manifest().clone()
    }

    /// The per-stage timings so far, in the order the stages ended.
    pub fn timings(&self) -> Vec<StageTiming> {
        self.timings
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// The complete entry of stage `name` with this fingerprint whose outputs all verify.
    /// The outputs are hashed without holding the manifest lock.
    pub fn valid_entry(&self, name: &str, fingerprint: &str) -> Option<StageEntry> {
        let entry = self
            .lock_manifest()
            .stages
            .get(name)
            .filter(|e| e.complete && e.fingerprint == fingerprint)
            .cloned()?;
        entry
            .outputs
            .iter()
            .all(|a| manifest::verify_artifact(&self.run_dir, a).is_ok())
            .then_some(entry)
    }

    fn lock_manifest(&self) -> MutexGuard<'_, Manifest> {
        // A stage that panicked while holding the lock aborts the run anyway; the manifest
        // on disk is whatever it last saved, which is always consistent.
        self.manifest.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Run (or reuse) stage `name` in directory `dir_name` (`NN-name`).
    ///
    /// `reuse` loads the stage's value from a verified earlier entry; `compute` produces it
    /// (writing its files into `ctx.dir`). Either way the value comes back. Under MPI only
    /// rank 0 runs `compute`; the other ranks wait for its commit and `reuse` the outputs.
    ///
    /// # Errors
    /// Whatever the stage returns (on every rank); I/O errors committing it.
    pub fn stage<T>(
        &self,
        name: &str,
        dir_name: &str,
        fingerprint: &str,
        reuse: impl FnOnce(&Path, &StageEntry) -> Result<T>,
        compute: impl FnOnce(&mut StageCtx) -> Result<(T, StageOutput)>,
    ) -> Result<T> {
        if self.comm.size() == 1 {
            return self.stage_here(name, dir_name, fingerprint, reuse, compute);
        }
        let comm = self.comm.as_ref();
        if self.is_root() {
            let done = self.stage_here(name, dir_name, fingerprint, reuse, compute);
            return cluster::share_outcome(comm, done, |m| remote(&self.run_dir, m));
        }
        let start = Instant::now();
        cluster::share_outcome(comm, Ok(()), |m| remote(&self.run_dir, m))?;
        let value = self.load_committed(name, reuse)?;
        self.push_timing(name, true, start);
        Ok(value)
    }

    /// Run (or reuse) a stage whose computation every rank takes part in (it splits its work
    /// with [`StageCtx::comm`]); rank 0 decides whether to reuse, hands every rank the same
    /// resumable files, and commits the outputs. `compute` returns `Some` on rank 0 (the value
    /// and the files); another rank returns `Some` when it has the value too (its files are
    /// ignored) or `None` to load it with `reuse` once rank 0 has committed.
    ///
    /// A rank whose `compute` fails returns the error at once: the other ranks may be inside
    /// a collective, so the caller must end the whole job ([`Comm::abort`]), as `main` does.
    ///
    /// # Errors
    /// Whatever the stage returns; I/O errors committing it.
    pub fn stage_collective<T>(
        &self,
        name: &str,
        dir_name: &str,
        fingerprint: &str,
        reuse: impl FnOnce(&Path, &StageEntry) -> Result<T>,
        compute: impl FnOnce(&mut StageCtx) -> Result<Option<(T, StageOutput)>>,
    ) -> Result<T> {
        if self.comm.size() == 1 {
            return self.stage_here(name, dir_name, fingerprint, reuse, |ctx| {
                Ok(compute(ctx)?.expect("a single rank's compute returns the value"))
            });
        }
        let start = Instant::now();
        let comm = self.comm.as_ref();
        let remote_err = |m| remote(&self.run_dir, m);
        let dir = self.run_dir.join(dir_name);
        let prog = self.progress.stage(name);
        let mut reuse = Some(reuse);
        let mut previous_report = serde_json::Value::Null;
        // Rank 0's decision: `None` = reused, `Some(files)` = compute, resuming these.
        let decided: Result<(Option<T>, Option<Vec<PathBuf>>)> = if self.is_root() {
            let reused = self.valid_entry(name, fingerprint).and_then(|entry| {
                let f = reuse.take().expect("reuse is called once");
                f(&self.run_dir, &entry)
                    .inspect_err(|e| {
                        tracing::warn!("{name}: earlier outputs unusable ({e}); recomputing")
                    })
                    .ok()
            });
            if reused.is_some() {
                Ok((reused, None))
            } else {
                let resumable;
                (resumable, previous_report) = self.take_resumable(name, fingerprint);
                std::fs::create_dir_all(&dir)
                    .at(&dir)
                    .map(|()| (None, Some(resumable)))
            }
        } else {
            Ok((None, None))
        };
        let (value, plan) = cluster::share_outcome(comm, decided, remote_err)?;
        let plan = cluster::broadcast_json(comm, 0, self.is_root().then_some(plan));
        let Some(resumable) = plan else {
            let value = match value {
                Some(v) => v,
                None => {
                    let f = reuse.take().expect("reuse is called once");
                    self.load_committed(name, f)?
                }
            };
            self.log(format_args!("{name}: done earlier, reused"));
            prog.finish_reused();
            self.push_timing(name, true, start);
            return Ok(value);
        };
        if self.is_root() {
            self.log(format_args!("{name}: running on {} ranks", comm.size()));
        }
        let _held = self.reserve(name)?;
        let mut ctx = self.ctx(name, fingerprint, dir.clone(), resumable, previous_report);
        crate::faults::checkpoint_file("stage start", Path::new(name));
        let computed = {
            let _current = prog.enter();
            compute(&mut ctx)
        }
        .inspect_err(|_| prog.fail())?;
        prog.finish();
        if self.is_root() {
            let (value, out) =
                computed.expect("rank 0's compute of a collective stage returns the value");
            let committed = self.commit(name, fingerprint, &dir, out, start);
            cluster::share_outcome(comm, committed, remote_err)?;
            return Ok(value);
        }
        cluster::share_outcome(comm, Ok(()), remote_err)?;
        let value = match computed {
            Some((v, _)) => v,
            None => {
                let f = reuse.take().expect("reuse is called once");
                self.load_committed(name, f)?
            }
        };
        self.push_timing(name, false, start);
        Ok(value)
    }

    /// The context a stage's computation gets.
    fn ctx<'a>(
        &'a self,
        name: &'a str,
        fingerprint: &'a str,
        dir: PathBuf,
        resumable: Vec<PathBuf>,
        previous_report: serde_json::Value,
    ) -> StageCtx<'a> {
        StageCtx {
            dir,
            runner: self,
            name,
            fingerprint,
            resumable,
            previous_report,
        }
    }

    /// The value of a stage rank 0 has committed, through `reuse` (on the other ranks).
    fn load_committed<T>(
        &self,
        name: &str,
        reuse: impl FnOnce(&Path, &StageEntry) -> Result<T>,
    ) -> Result<T> {
        let committed = committed_manifest(&self.run_dir)?;
        let entry = committed
            .stages
            .get(name)
            .filter(|e| e.complete)
            .cloned()
            .ok_or_else(|| remote(&self.run_dir, format!("rank 0 committed no `{name}` stage")))?;
        *self.lock_manifest() = committed;
        reuse(&self.run_dir, &entry)
    }

    fn push_timing(&self, name: &str, reused: bool, start: Instant) {
        self.timings
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(StageTiming {
                stage: name.into(),
                reused,
                wall_seconds: start.elapsed().as_secs_f64(),
                peak_rss_bytes: peak_rss_bytes(),
            });
    }

    /// Record a computed stage's outputs in the manifest and save it (rank 0).
    fn commit(
        &self,
        name: &str,
        fingerprint: &str,
        dir: &Path,
        out: StageOutput,
        start: Instant,
    ) -> Result<()> {
        let mut outputs = Vec::with_capacity(out.files.len());
        for f in &out.files {
            outputs.push(artifact(&self.run_dir, f)?);
        }
        let wall = start.elapsed().as_secs_f64();
        {
            let mut manifest = self.lock_manifest();
            manifest.stages.insert(
                name.to_string(),
                StageEntry {
                    fingerprint: fingerprint.to_string(),
                    complete: true,
                    outputs,
                    report: out.report,
                },
            );
            // The stage's own record first: a manifest damaged later is rebuilt from it.
            manifest::write_stage_record(dir, name, &manifest)?;
            manifest.save(&self.run_dir)?;
            crate::faults::checkpoint_file("stage committed", Path::new(name));
            // Intermediate files of the stage (the kernel's upper chunks) are garbage now.
            manifest::remove_unlisted_under(&self.run_dir, &manifest, dir)?;
        }
        self.log(format_args!("{name}: done in {wall:.2} s"));
        self.push_timing(name, false, start);
        Ok(())
    }

    /// [`Runner::stage`] in this process alone.
    fn stage_here<T>(
        &self,
        name: &str,
        dir_name: &str,
        fingerprint: &str,
        reuse: impl FnOnce(&Path, &StageEntry) -> Result<T>,
        compute: impl FnOnce(&mut StageCtx) -> Result<(T, StageOutput)>,
    ) -> Result<T> {
        let start = Instant::now();
        let prog = self.progress.stage(name);
        if let Some(entry) = self.valid_entry(name, fingerprint) {
            match reuse(&self.run_dir, &entry) {
                Ok(v) => {
                    self.log(format_args!("{name}: done earlier, reused"));
                    prog.finish_reused();
                    self.push_timing(name, true, start);
                    return Ok(v);
                }
                Err(e) => tracing::warn!("{name}: earlier outputs unusable ({e}); recomputing"),
            }
        }
        let _held = self.reserve(name)?;
        let dir = self.run_dir.join(dir_name);
        let (resumable, previous_report) = self.take_resumable(name, fingerprint);
        std::fs::create_dir_all(&dir).at(&dir)?;
        self.log(format_args!("{name}: running"));
        crate::faults::checkpoint_file("stage start", Path::new(name));
        let mut ctx = self.ctx(name, fingerprint, dir.clone(), resumable, previous_report);
        let computed = {
            let _current = prog.enter();
            compute(&mut ctx)
        };
        let (value, out) = computed.inspect_err(|_| prog.fail())?;
        self.commit(name, fingerprint, &dir, out, start)?;
        prog.finish();
        Ok(value)
    }

    /// Verified outputs of an earlier attempt with this fingerprint (interrupted, or finished
    /// but no longer valid as a whole) and the report of that attempt if it had finished. The
    /// entry stays in the manifest, incomplete, with only the verified outputs, so that a
    /// crash during the redo keeps them; an entry with another fingerprint is dropped (its
    /// files become garbage and are removed).
    fn take_resumable(&self, name: &str, fingerprint: &str) -> (Vec<PathBuf>, serde_json::Value) {
        let mut manifest = self.lock_manifest();
        let Some(entry) = manifest.stages.get_mut(name) else {
            return (vec![], serde_json::Value::Null);
        };
        if entry.fingerprint != fingerprint {
            manifest.stages.remove(name);
            return (vec![], serde_json::Value::Null);
        }
        let run_dir = &self.run_dir;
        entry
            .outputs
            .retain(|a| manifest::verify_artifact(run_dir, a).is_ok());
        entry.complete = false;
        let paths = entry
            .outputs
            .iter()
            .map(|a| run_dir.join(&a.path))
            .collect();
        (paths, entry.report.clone())
    }

    fn log(&self, args: std::fmt::Arguments) {
        if !self.quiet {
            tracing::info!("{args}");
        }
    }
}

/// The manifest rank 0 has saved (read by the other ranks).
fn committed_manifest(run_dir: &Path) -> Result<Manifest> {
    Manifest::load(run_dir)?.ok_or_else(|| remote(run_dir, "rank 0 saved no manifest".into()))
}

/// An error on a rank other than 0 about rank 0's work.
fn remote(run_dir: &Path, reason: String) -> Error {
    Error::RunDir {
        path: run_dir.to_path_buf(),
        reason,
    }
}

/// The first 12 characters of a fingerprint (after its `blake3:` prefix), for messages.
fn short(fingerprint: &str) -> &str {
    let f = fingerprint.strip_prefix("blake3:").unwrap_or(fingerprint);
    &f[..f.len().min(12)]
}

/// Whether some stage directory of `run_dir` has its record (a run directory whose manifest
/// was lost).
fn has_stage_records(run_dir: &Path) -> bool {
    std::fs::read_dir(run_dir).is_ok_and(|entries| {
        entries.filter_map(|e| e.ok()).any(|e| {
            manifest::is_stage_dir_name(&e.file_name().to_string_lossy())
                && e.path().join(manifest::STAGE_RECORD_FILE).is_file()
        })
    })
}

/// Whether `dir` holds anything but the temporary manifest that a run killed while writing
/// its first manifest leaves behind (that one is removed: the directory is then still new)
/// and the lock file of a run that ended before writing anything.
fn dir_has_entries(dir: &Path) -> Result<bool> {
    let torn = crate::io::atomic::temp_path(&dir.join(MANIFEST_FILE));
    let entries = match std::fs::read_dir(dir) {
        Ok(it) => it,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut any = false;
    for entry in entries {
        let path = entry.at(dir)?.path();
        if path == torn {
            std::fs::remove_file(&path).at(&path)?;
        } else if path == lock::lock_path(dir) {
        } else {
            any = true;
        }
    }
    Ok(any)
}

/// Remove the stage directories and the manifest of a run directory (for `--force`).
fn clear_stage_dirs(run_dir: &Path) -> Result<()> {
    for entry in std::fs::read_dir(run_dir).at(run_dir)? {
        let entry = entry.at(run_dir)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let stage_like = name.len() > 3 && name.as_bytes()[..2].iter().all(u8::is_ascii_digit);
        if stage_like && entry.path().is_dir() {
            std::fs::remove_dir_all(entry.path()).at(entry.path())?;
        } else if name == MANIFEST_FILE || name == "report.json" {
            std::fs::remove_file(entry.path()).at(entry.path())?;
        }
    }
    Ok(())
}
