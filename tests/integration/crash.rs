//! Crash and corruption tests (issue 6, "Must show"): the binary is killed with SIGKILL at
//! many deterministic points — in every stage, inside the kernel's blocks and merge, inside
//! the Lanczos iteration, in the reconstruction's tiles, around every rename and manifest save
//! — and resumed; the outputs must equal an uninterrupted run's byte for byte. Damaged outputs
//! must be detected and only the work behind them redone.
//!
//! Kill points come from the fault-injection hook (`medial_stream::faults`): checkpoint `N`
//! of a process is the same place in every run of the same job, so no test sleeps.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::sync::OnceLock;

use serde_json::Value;

use crate::cli::bin;

/// Every stage, in DAG order.
const STAGES: [&str; 9] = [
    "ingest",
    "normals",
    "sample",
    "kernel",
    "eigen",
    "diffusion",
    "segment",
    "dub",
    "reconstruct",
];

/// A small demo job with every stage, the kernel in eight blocks, nine Lanczos restarts:
/// about 0.4 s of CPU in the debug build.
fn job(run_dir: &str) -> Vec<String> {
    [
        "job.input=builtin:hand-missing",
        "ingest.builtin_points=800",
        "eigen.count=24",
        "diffusion.sources=[0, 5]",
        "segment.parts=6",
        "reconstruct.voxel=0.03",
        "kernel.block_rows=100",
        "dub.medialize=[\"distance_5\"]",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("job.run_dir={run_dir}")])
    .flat_map(|s| ["--set".to_string(), s])
    .chain(["--quiet".to_string()])
    .collect()
}

/// Run the job in `dir` into `dir/run_dir`; with `kill_at`, the process kills itself at that
/// checkpoint. The checkpoint trace is on stderr.
fn run(dir: &Path, run_dir: &str, kill_at: Option<u64>) -> Output {
    run_on(dir, run_dir, kill_at, 0)
}

/// [`run`] on `threads` worker threads (0: one per core). The thread count is not part of
/// the job's identity: a run may be resumed on another machine.
fn run_on(dir: &Path, run_dir: &str, kill_at: Option<u64>, threads: usize) -> Output {
    let mut cmd = bin();
    cmd.current_dir(dir)
        .args(job(run_dir))
        .args(["--set".to_string(), format!("job.threads={threads}")])
        .env("MEDIAL_STREAM_CHECKPOINTS", "1")
        .env_remove("MEDIAL_STREAM_KILL_AT");
    if let Some(k) = kill_at {
        cmd.env("MEDIAL_STREAM_KILL_AT", k.to_string());
    }
    cmd.output().expect("binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn assert_finished(o: &Output, what: &str) {
    assert!(o.status.success(), "{what}: run failed:\n{}", stderr(o));
}

fn assert_killed(o: &Output, what: &str) {
    assert_eq!(
        o.status.signal(),
        Some(9),
        "{what}: expected death by SIGKILL, got {:?}:\n{}",
        o.status,
        stderr(o)
    );
}

/// The checkpoints of a run's trace: number → label.
fn trace(o: &Output) -> Vec<(u64, String)> {
    stderr(o)
        .lines()
        .filter_map(|l| {
            let rest = l.strip_prefix("checkpoint ")?;
            let (n, label) = rest.split_once(' ')?;
            Some((n.parse().ok()?, label.to_string()))
        })
        .collect()
}

/// The checkpoint number at which each stage's completion reached the disk: the rename of the
/// manifest that the stage's commit wrote (the last manifest rename before `stage committed`).
fn commit_points(trace: &[(u64, String)]) -> BTreeMap<String, u64> {
    let mut last_rename = 0;
    let mut out = BTreeMap::new();
    for (n, label) in trace {
        if label.starts_with("write_atomic: after rename") && label.ends_with("manifest.json") {
            last_rename = *n;
        }
        if let Some(stage) = label.strip_prefix("stage committed ") {
            out.insert(stage.to_string(), last_rename);
        }
    }
    out
}

/// The range of checkpoints of each stage, from its start to its commit.
fn stage_ranges(trace: &[(u64, String)]) -> BTreeMap<String, (u64, u64)> {
    let mut start = BTreeMap::new();
    let mut out = BTreeMap::new();
    for (n, label) in trace {
        if let Some(s) = label.strip_prefix("stage start ") {
            start.insert(s.to_string(), *n);
        }
        if let Some(s) = label.strip_prefix("stage committed ") {
            out.insert(s.to_string(), (start[s], *n));
        }
    }
    out
}

fn manifest(run: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(run.join("manifest.json")).expect("manifest exists"))
        .expect("manifest parses")
}

/// The first stage that the manifest does not hold as complete (`"none"` when all are).
fn first_incomplete(run: &Path) -> String {
    if !run.join("manifest.json").exists() {
        return STAGES[0].into();
    }
    let m = manifest(run);
    STAGES
        .iter()
        .find(|s| m["stages"][**s]["complete"].as_bool() != Some(true))
        .map_or("none".into(), |s| s.to_string())
}

/// Every file of the run directory with its bytes, except those that hold its history
/// (timings, the pid; the manifest and report are compared by [`manifest_outputs`] and
/// [`report_without_timings`]).
fn files(run: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut paths = vec![];
    walk(run, &mut paths);
    paths
        .into_iter()
        .map(|p| {
            let rel = p.strip_prefix(run).unwrap().to_string_lossy().into_owned();
            let bytes = std::fs::read(&p).unwrap();
            (rel, bytes)
        })
        .filter(|(rel, _)| !crate::cli::holds_history(rel))
        .collect()
}

/// Per stage, the outputs the manifest lists (path, size, checksum).
fn manifest_outputs(run: &Path) -> BTreeMap<String, Value> {
    let m = manifest(run);
    STAGES
        .iter()
        .map(|s| (s.to_string(), m["stages"][*s]["outputs"].clone()))
        .collect()
}

/// Report keys that depend on the run's history, not on the job.
const HISTORY: [&str; 7] = [
    "timings",
    "run_dir",
    "blocks_computed",
    "blocks_reused",
    "chunks_kept",
    "chunks_rebuilt",
    "resumed_at_restart",
];

/// `report.json` without what depends on the run's history: timings, peak memory, and the
/// kernel's counts of reused and recomputed work.
fn report_without_timings(run: &Path) -> Value {
    fn strip(v: &mut Value) {
        match v {
            Value::Object(map) => {
                map.retain(|k, _| !k.ends_with("_seconds") && !HISTORY.contains(&k.as_str()));
                map.values_mut().for_each(strip);
            }
            Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut r: Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    strip(&mut r);
    r
}

/// What an uninterrupted run gives, to compare resumed runs with.
struct Reference {
    dir: PathBuf,
    files: BTreeMap<String, Vec<u8>>,
    outputs: BTreeMap<String, Value>,
    report: Value,
    trace: Vec<(u64, String)>,
}

/// The uninterrupted run, made once per test binary in `CARGO_TARGET_TMPDIR` and shared by
/// the tests (read-only: a test that damages a run works on a copy, [`copy_reference`]).
fn reference() -> &'static Reference {
    static REFERENCE: OnceLock<Reference> = OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("crash-reference");
        if dir.exists() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
        std::fs::create_dir_all(&dir).unwrap();
        let o = run(&dir, "clean", None);
        assert_finished(&o, "uninterrupted run");
        let run = dir.join("clean");
        Reference {
            dir: run.clone(),
            files: files(&run),
            outputs: manifest_outputs(&run),
            report: report_without_timings(&run),
            trace: trace(&o),
        }
    })
}

/// A copy of the uninterrupted run in `dir/clean`, to damage.
fn copy_reference(dir: &Path) -> PathBuf {
    let run = dir.join("clean");
    copy_dir(&reference().dir, &run);
    run
}

fn assert_same_as(reference: &Reference, run: &Path, what: &str) {
    let got = files(run);
    let names = |m: &BTreeMap<String, Vec<u8>>| m.keys().cloned().collect::<BTreeSet<_>>();
    assert_eq!(
        names(&got),
        names(&reference.files),
        "{what}: other files than an uninterrupted run"
    );
    for (name, bytes) in &reference.files {
        assert!(
            got[name] == *bytes,
            "{what}: {name} differs from the uninterrupted run's"
        );
    }
    assert_eq!(
        manifest_outputs(run),
        reference.outputs,
        "{what}: manifest outputs differ"
    );
    assert_eq!(
        report_without_timings(run),
        reference.report,
        "{what}: report differs"
    );
}

/// The crash runs are serial (fault injection orders the stages); a run without it runs
/// independent stages at the same time, and must give the same bytes.
#[test]
fn a_concurrent_run_gives_the_bytes_of_the_serial_reference() {
    let dir = tempfile::tempdir().unwrap();
    let o = bin()
        .current_dir(dir.path())
        .args(job("concurrent"))
        .env_remove("MEDIAL_STREAM_CHECKPOINTS")
        .env_remove("MEDIAL_STREAM_KILL_AT")
        .output()
        .expect("binary runs");
    assert_finished(&o, "concurrent run");
    assert!(trace(&o).is_empty(), "no fault injection in this run");
    assert_same_as(
        reference(),
        &dir.path().join("concurrent"),
        "concurrent run",
    );
}

/// Kill points spread over the whole run: `per_stage[s]` evenly spaced checkpoints strictly
/// inside stage `s`, the checkpoints right after the kernel's and the eigen stage's commits,
/// three in the middle of Lanczos restart cycles,
/// the torn and the renamed first manifest (2, 3) and the very last checkpoint (the report).
fn kill_points(trace: &[(u64, String)], per_stage: &[(&str, usize)]) -> Vec<u64> {
    let ranges = stage_ranges(trace);
    let mut points = BTreeSet::from([2, 3, trace.last().expect("a trace").0]);
    for &(stage, count) in per_stage {
        let (a, b) = ranges[stage];
        let inside = b - a - 1; // checkpoints a+1 ..= b-1
        assert!(
            inside as usize >= count,
            "{stage} has only {inside} inner checkpoints"
        );
        for i in 0..count as u64 {
            points.insert(a + 1 + i * inside / count as u64 + inside / (2 * count as u64));
        }
    }
    points.extend(["kernel", "eigen"].map(|s| ranges[s].1));
    // A few block steps after the first, a middle and the last saved Lanczos restart.
    let restarts: Vec<u64> = trace
        .iter()
        .filter(|(_, l)| l == "eigen: restart")
        .map(|(n, _)| *n)
        .collect();
    assert!(
        restarts.len() >= 3,
        "the eigen stage restarts: {restarts:?}"
    );
    for r in [0, restarts.len() / 2, restarts.len() - 1] {
        points.insert(restarts[r] + 3);
    }
    points.into_iter().collect()
}

#[test]
fn killed_at_any_point_and_resumed_gives_the_bytes_of_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let reference = reference();
    let commits = commit_points(&reference.trace);
    let points = kill_points(
        &reference.trace,
        &[
            ("ingest", 2),
            ("normals", 1),
            ("kernel", 5),
            ("eigen", 3),
            ("diffusion", 1),
            ("reconstruct", 3),
        ],
    );
    let mut landed: BTreeMap<String, usize> = BTreeMap::new();
    let mut kills = 0;
    let mut lanczos_resumes = 0;
    for (i, &k) in points.iter().enumerate() {
        let name = format!("kill{i}");
        let run_dir = dir.path().join(&name);
        let what = format!(
            "killed at checkpoint {k} ({})",
            reference.trace[k as usize - 1].1
        );
        let o = run(dir.path(), &name, Some(k));
        assert_killed(&o, &what);
        kills += 1;
        let last = trace(&o).pop().map(|(n, l)| (n, l.replace(&name, "clean")));
        assert_eq!(
            last.as_ref(),
            reference.trace.get(k as usize - 1),
            "{what}: kill points are deterministic"
        );
        // The stages complete on disk are exactly those whose commit reached the disk.
        let expected = STAGES
            .iter()
            .find(|s| commits[**s] > k)
            .map_or("none", |s| s);
        let stage = first_incomplete(&run_dir);
        assert_eq!(stage, expected, "{what}");
        *landed.entry(stage).or_default() += 1;

        // Some resumes are killed again, early, before they finish.
        if i % 3 == 1 {
            let o = run(dir.path(), &name, Some(12));
            if !o.status.success() {
                assert_killed(&o, &format!("{what}, resumed and killed again"));
                kills += 1;
            }
        }
        // Every other resume runs on one thread (the killed runs use one per core).
        let o = run_on(dir.path(), &name, None, i % 2);
        assert_finished(&o, &format!("{what}, resumed"));
        assert_same_as(reference, &run_dir, &format!("{what}, resumed"));
        let eigen = &report(&run_dir)["stages"]["eigen"];
        if eigen["resumed_at_restart"].as_u64().unwrap_or(0) > 0 {
            lanczos_resumes += 1;
        }
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
    eprintln!(
        "kills: {kills}; stage each kill landed in: {landed:?}; Lanczos resumed from a \
         restart {lanczos_resumes} times"
    );
    assert!(kills >= 20, "only {kills} kills");
    assert!(
        lanczos_resumes >= 3,
        "the eigen stage continued from a saved restart only {lanczos_resumes} times"
    );
    for stage in ["ingest", "kernel", "eigen", "reconstruct"] {
        assert!(
            landed.get(stage).copied().unwrap_or(0) >= 3,
            "too few kills landed in {stage}: {landed:?}"
        );
    }
}

/// Kill the process (SIGKILL, from outside) when its log says `line`; the log is read as it
/// comes, so the kill follows the event, not a timer.
fn kill_on_log_line(dir: &Path, run_dir: &str, line: &str) -> std::process::ExitStatus {
    let args: Vec<String> = job(run_dir)
        .into_iter()
        .filter(|a| a != "--quiet")
        .collect();
    let mut child = bin()
        .current_dir(dir)
        .args(args)
        .env_remove("MEDIAL_STREAM_KILL_AT")
        .env_remove("MEDIAL_STREAM_CHECKPOINTS")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary starts");
    let err = child.stderr.take().unwrap();
    for l in BufReader::new(err).lines() {
        if l.expect("stderr is text").contains(line) {
            child.kill().expect("kill");
            break;
        }
    }
    child.wait().unwrap()
}

#[test]
fn killed_from_outside_when_a_stage_starts_and_resumed_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let reference = reference();
    for (i, stage) in ["kernel", "eigen", "reconstruct"].iter().enumerate() {
        let name = format!("ext{i}");
        let status = kill_on_log_line(dir.path(), &name, &format!("{stage}: running"));
        // The kill may come after the child is gone; either way the resume must finish.
        let what = format!("killed from outside at `{stage}: running` ({status:?})");
        let o = run(dir.path(), &name, None);
        assert_finished(&o, &what);
        assert_same_as(reference, &dir.path().join(&name), &what);
    }
}

/// For each stage, whether the last run reused it (from `report.json`).
fn reused(run: &Path) -> BTreeMap<String, bool> {
    report(run)["timings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["stage"].as_str().unwrap().to_string(),
                t["reused"].as_bool().unwrap(),
            )
        })
        .collect()
}

fn report(run: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap()
}

fn kernel_report(run: &Path) -> Value {
    report(run)["stages"]["kernel"].clone()
}

/// Damage the run, rerun, and check that exactly `redone` stages ran and the result equals
/// the reference.
fn damage_and_rerun(
    dir: &Path,
    reference: &Reference,
    what: &str,
    damage: impl FnOnce(&Path),
    redone: &[&str],
) -> Value {
    let run_dir = dir.join("clean");
    damage(&run_dir);
    let o = run(dir, "clean", None);
    assert_finished(&o, what);
    let reused = reused(&run_dir);
    for s in STAGES {
        assert_eq!(
            !reused[s],
            redone.contains(&s),
            "{what}: {s} should {}",
            if redone.contains(&s) {
                "be redone"
            } else {
                "be reused"
            }
        );
    }
    assert_same_as(reference, &run_dir, what);
    kernel_report(&run_dir)
}

fn flip_byte(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(path, &bytes).unwrap();
}

fn truncate(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..bytes.len() / 3]).unwrap();
}

fn count(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

#[test]
fn damaged_outputs_are_detected_and_only_their_work_is_redone() {
    let dir = tempfile::tempdir().unwrap();
    let reference = reference();
    copy_reference(dir.path());
    let chunks = count(&kernel_report(&dir.path().join("clean")), "chunks");
    assert_eq!(chunks, 8, "the job has eight kernel blocks");

    let k = damage_and_rerun(
        dir.path(),
        reference,
        "a flipped byte in chunk 5",
        |run| flip_byte(&run.join("04-kernel/chunk-00005.msch")),
        &["kernel"],
    );
    assert_eq!(count(&k, "blocks_computed"), 1, "{k}");
    assert_eq!(count(&k, "chunks_rebuilt"), 1, "{k}");
    assert_eq!(count(&k, "chunks_kept"), 7, "{k}");

    let k = damage_and_rerun(
        dir.path(),
        reference,
        "chunks 0 and 7 damaged, chunk 3 missing",
        |run| {
            flip_byte(&run.join("04-kernel/chunk-00000.msch"));
            truncate(&run.join("04-kernel/chunk-00007.msch"));
            std::fs::remove_file(run.join("04-kernel/chunk-00003.msch")).unwrap();
        },
        &["kernel"],
    );
    assert_eq!(count(&k, "blocks_computed"), 3, "{k}");
    assert_eq!(count(&k, "chunks_rebuilt"), 3, "{k}");

    let k = damage_and_rerun(
        dir.path(),
        reference,
        "dub.csv missing",
        |run| std::fs::remove_file(run.join("04-kernel/dub.csv")).unwrap(),
        &["kernel"],
    );
    assert_eq!(count(&k, "blocks_computed"), 0, "{k}");
    assert_eq!(count(&k, "chunks_rebuilt"), 0, "{k}");

    // The DUB sums need every block's pair terms, which the chunks do not hold: every block is
    // evaluated again, but no chunk is rewritten.
    let k = damage_and_rerun(
        dir.path(),
        reference,
        "dub.bin damaged",
        |run| flip_byte(&run.join("04-kernel/dub.bin")),
        &["kernel"],
    );
    assert_eq!(count(&k, "blocks_computed"), chunks, "{k}");
    assert_eq!(count(&k, "chunks_rebuilt"), 0, "{k}");

    damage_and_rerun(
        dir.path(),
        reference,
        "a truncated distance field",
        |run| truncate(&run.join("06-diffusion/distance-5.ply")),
        &["diffusion"],
    );
    damage_and_rerun(
        dir.path(),
        reference,
        "a truncated eigenvalue file",
        |run| truncate(&run.join("05-eigen/eigenvalues.txt")),
        &["eigen"],
    );
    damage_and_rerun(
        dir.path(),
        reference,
        "a truncated mesh",
        |run| truncate(&run.join("09-reconstruct/mesh.ply")),
        &["reconstruct"],
    );
}

#[test]
fn a_repair_killed_midway_resumes_and_still_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let reference = reference();
    let run_dir = copy_reference(dir.path());
    flip_byte(&run_dir.join("04-kernel/chunk-00002.msch"));
    flip_byte(&run_dir.join("04-kernel/chunk-00006.msch"));
    // Find the repair's checkpoints in a dry run on a copy, then kill the real one after the
    // first rebuilt chunk.
    let copy = dir.path().join("copy");
    copy_dir(&run_dir, &copy);
    let o = run(dir.path(), "copy", None);
    assert_finished(&o, "repair of a copy");
    let t = trace(&o);
    let first_rebuilt = t
        .iter()
        .find(|(_, l)| l == "kernel: chunk rebuilt")
        .expect("the repair rebuilds chunks")
        .0;
    let o = run(dir.path(), "clean", Some(first_rebuilt + 1));
    assert_killed(&o, "repair");
    let o = run(dir.path(), "clean", None);
    assert_finished(&o, "resumed repair");
    let k = kernel_report(&run_dir);
    assert_eq!(count(&k, "chunks_rebuilt"), 1, "one chunk was left: {k}");
    assert_eq!(count(&k, "blocks_computed"), 0, "its block was kept: {k}");
    assert_eq!(count(&k, "blocks_reused"), 1, "{k}");
    assert_same_as(reference, &run_dir, "resumed repair");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dest);
        } else {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

/// Failpoints of the manifest (issue 16): a run killed around each write of a stage record or
/// of the manifest, whose manifest is then lost as well (deleted, or truncated to half), comes
/// back from the stage records to the bytes of an uninterrupted run: a record never claims a
/// stage whose outputs are not all there, and one that the manifest never got is still whole.
#[test]
fn killed_around_a_commit_and_the_manifest_lost_too_still_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let reference = reference();
    // Every checkpoint of the commits of three stages (the record's and the manifest's
    // writes), from the reference trace.
    let ranges = stage_ranges(&reference.trace);
    let points: Vec<u64> = ["normals", "kernel", "segment"]
        .iter()
        .flat_map(|s| {
            let (_, committed) = ranges[*s];
            reference
                .trace
                .iter()
                .filter(move |(n, l)| {
                    *n + 8 > committed
                        && *n <= committed
                        && (l.contains("stage.json") || l.contains("manifest"))
                })
                .map(|(n, _)| *n)
        })
        .collect();
    assert!(points.len() >= 12, "commit checkpoints found: {points:?}");
    for (i, &k) in points.iter().enumerate() {
        let name = format!("fail{i}");
        let run_dir = dir.path().join(&name);
        let what = format!(
            "killed at checkpoint {k} ({}), then the manifest {}",
            reference.trace[k as usize - 1].1,
            if i % 2 == 0 { "deleted" } else { "truncated" }
        );
        assert_killed(&run(dir.path(), &name, Some(k)), &what);
        let manifest = run_dir.join("manifest.json");
        if i % 2 == 0 {
            let _ = std::fs::remove_file(&manifest);
        } else if let Ok(text) = std::fs::read(&manifest) {
            std::fs::write(&manifest, &text[..text.len() / 2]).unwrap();
        }
        let o = run_on(dir.path(), &name, None, 0);
        assert_finished(&o, &what);
        assert_same_as(reference, &run_dir, &what);
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
}
