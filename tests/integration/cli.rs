//! Command-line behaviour: exit codes and one-line errors for bad jobs and bad inputs.

use std::path::Path;
use std::process::{Command, Output};

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_medial-stream"))
}

pub fn run_in(dir: &Path, args: &[&str]) -> Output {
    bin()
        .current_dir(dir)
        .args(args)
        .output()
        .expect("binary runs")
}

/// Whether a file of a run directory (path relative to it) records the run's history rather
/// than its results: the manifest, the report and the stages' own records hold timings, the
/// lock the process id. Tests comparing two runs' bytes leave them out.
pub fn holds_history(rel: &str) -> bool {
    matches!(rel, "manifest.json" | "report.json" | "lock") || rel.ends_with("/stage.json")
}

/// The test Python (`MEDIAL_TEST_PYTHON`, else `python3`) when it can `import` all of
/// `modules` (comma-separated, as Python writes them). Without one the caller skips its
/// Python part, except in CI (`CI` set), where `.ci/run` provides one and its absence fails.
pub fn python_with(modules: &str) -> Option<String> {
    let python = std::env::var("MEDIAL_TEST_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&python)
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(python);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must provide a Python with {modules} (MEDIAL_TEST_PYTHON)"
    );
    eprintln!("skipped: no `{python}` with {modules} (set MEDIAL_TEST_PYTHON)");
    None
}

/// Run `script` with `python` in `dir`; its stdout, after asserting that it succeeded.
pub fn run_python(python: &str, dir: &Path, script: &str) -> String {
    let o = Command::new(python)
        .current_dir(dir)
        .args(["-c", script])
        .output()
        .expect("python runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{stdout}{}", stderr(&o));
    stdout
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The last stderr line: errors are one line.
fn error_line(o: &Output) -> String {
    let s = stderr(o);
    let lines: Vec<&str> = s.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(lines.len(), 1, "expected exactly one error line, got:\n{s}");
    lines[0].to_string()
}

#[test]
fn unknown_config_key_is_a_usage_error_naming_key_and_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("job.toml"),
        "[job]\ninput = \"builtin:torus\"\n[kernel]\nsigma = 2\n",
    )
    .unwrap();
    let o = run_in(dir.path(), &["--config", "job.toml"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = error_line(&o);
    assert!(e.contains("sigma") && e.contains("line 4"), "{e}");
    assert!(
        !dir.path().join("run").exists(),
        "nothing is written for a bad job"
    );
}

#[test]
fn wrong_type_from_set_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(
        dir.path(),
        &[
            "--set",
            "job.input=builtin:torus",
            "--set",
            "eigen.tolerance=tight",
        ],
    );
    assert_eq!(o.status.code(), Some(2));
    let e = error_line(&o);
    assert!(e.contains("eigen.tolerance"), "{e}");
}

#[test]
fn missing_input_file_is_one_line_and_nonzero() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(dir.path(), &["--set", "job.input=nope.ply"]);
    assert_eq!(o.status.code(), Some(1));
    let e = error_line(&o);
    assert!(
        e.contains("nope.ply") && e.contains("does not exist"),
        "{e}"
    );
    assert!(!stderr(&o).contains("panicked"));
}

#[test]
fn no_job_at_all_explains_itself() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(dir.path(), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_line(&o).contains("--config"));
}

#[test]
fn help_documents_every_flag() {
    let o = bin().arg("--help").output().unwrap();
    let s = String::from_utf8_lossy(&o.stdout);
    for flag in ["--config", "--set", "--force", "--quiet", "info", "check"] {
        assert!(s.contains(flag), "--help lacks {flag}:\n{s}");
    }
}

/// A small job for the plan and progress tests (no mesh: it is the slow part).
const PLAN_JOB: &[&str] = &[
    "--set",
    "job.input=builtin:hand-missing",
    "--set",
    "ingest.builtin_points=1200",
    "--set",
    "eigen.count=24",
    "--set",
    "reconstruct.enabled=false",
];

fn with<'a>(base: &[&'a str], extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = base.to_vec();
    v.extend_from_slice(extra);
    v
}

/// `plan`'s status word per stage name.
fn plan_status(dir: &Path, extra: &[&str]) -> Vec<(String, String)> {
    let o = run_in(dir, &with(&with(&["plan"], PLAN_JOB), extra));
    assert!(o.status.success(), "plan failed: {}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    out.lines()
        .filter_map(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            let dir = w.first()?;
            let stage = dir.strip_prefix(|c: char| c.is_ascii_digit())?;
            let stage = stage
                .strip_prefix(|c: char| c.is_ascii_digit())?
                .strip_prefix('-')?;
            Some((stage.to_string(), w.get(2)?.to_string()))
        })
        .collect()
}

fn status_of<'a>(plan: &'a [(String, String)], stage: &str) -> &'a str {
    &plan
        .iter()
        .find(|(s, _)| s == stage)
        .unwrap_or_else(|| panic!("no {stage} in plan {plan:?}"))
        .1
}

#[test]
fn plan_shows_what_a_run_would_do_before_after_and_after_a_change() {
    let dir = tempfile::tempdir().unwrap();
    let fresh = plan_status(dir.path(), &[]);
    assert_eq!(
        fresh.len(),
        medial_stream::pipeline::graph::STAGES.len(),
        "{fresh:?}"
    );
    for (s, st) in &fresh {
        let want = if s == "reconstruct" || s == "medialize" || s == "export" {
            "disabled"
        } else {
            "not-started"
        };
        assert_eq!(st, want, "{s}");
    }
    assert!(!dir.path().join("run").exists(), "plan writes nothing");

    let o = run_in(dir.path(), &with(PLAN_JOB, &["--quiet"]));
    assert!(o.status.success(), "{}", stderr(&o));
    for (s, st) in &plan_status(dir.path(), &[]) {
        let want = if s == "reconstruct" || s == "medialize" || s == "export" {
            "disabled"
        } else {
            "done"
        };
        assert_eq!(st, want, "{s}");
    }

    let changed = plan_status(dir.path(), &["--set", "kernel.sigma_t=0.6"]);
    for s in ["ingest", "normals", "sample"] {
        assert_eq!(status_of(&changed, s), "done", "{s}");
    }
    for s in ["kernel", "eigen", "diffusion", "segment", "dub"] {
        assert_eq!(status_of(&changed, s), "stale", "{s}");
    }

    // A damaged output is found, and only its stage is redone.
    let values = dir.path().join("run/05-eigen/eigenvalues.txt");
    let mut bytes = std::fs::read(&values).unwrap();
    bytes[3] ^= 1;
    std::fs::write(&values, bytes).unwrap();
    let damaged = plan_status(dir.path(), &[]);
    assert_eq!(status_of(&damaged, "eigen"), "corrupt");
    for s in ["kernel", "diffusion", "dub"] {
        assert_eq!(status_of(&damaged, s), "done", "{s}");
    }
}

#[test]
fn progress_file_has_start_monotone_counts_and_finish_for_every_stage() {
    let dir = tempfile::tempdir().unwrap();
    let job = with(
        PLAN_JOB,
        &[
            "--set",
            "kernel.block_rows=300",
            "--set",
            "normals.recompute=true",
            "--progress",
            "progress.jsonl",
            "--quiet",
        ],
    );
    let o = run_in(dir.path(), &job);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        o.stderr.is_empty(),
        "--quiet prints nothing: {}",
        stderr(&o)
    );
    let check = |expect_reused: bool| {
        let text = std::fs::read_to_string(dir.path().join("progress.jsonl")).unwrap();
        let events: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
            .collect();
        let stages = [
            "ingest",
            "normals",
            "sample",
            "kernel",
            "eigen",
            "diffusion",
            "segment",
            "dub",
        ];
        for s in stages {
            let mine: Vec<&serde_json::Value> = events.iter().filter(|e| e["stage"] == s).collect();
            assert_eq!(
                mine.first().map(|e| &e["event"]),
                Some(&"start".into()),
                "{s}"
            );
            let last = mine.last().unwrap();
            assert_eq!(last["event"], "finish", "{s}");
            assert_eq!(last["reused"], expect_reused, "{s}");
            assert_eq!(
                mine.iter().filter(|e| e["event"] == "start").count(),
                1,
                "{s}"
            );
            let done: Vec<u64> = mine.iter().filter_map(|e| e["done"].as_u64()).collect();
            assert!(done.windows(2).all(|w| w[0] <= w[1]), "{s}: {done:?}");
            let times: Vec<f64> = mine
                .iter()
                .map(|e| e["elapsed_s"].as_f64().unwrap())
                .collect();
            assert!(times.windows(2).all(|w| w[0] <= w[1]), "{s}: {times:?}");
            if let (Some(t), false) = (last["total"].as_u64(), expect_reused) {
                assert_eq!(last["done"].as_u64(), Some(t), "{s} counts all its work");
            }
        }
        // Each stage starts after every stage it reads has finished (independent ones may
        // overlap).
        let at = |stage: &str, event: &str| {
            events
                .iter()
                .position(|e| e["stage"] == stage && e["event"] == event)
        };
        for s in stages {
            let spec = medial_stream::pipeline::graph::spec(s);
            for up in spec.upstream {
                let up = up.name();
                assert!(
                    at(up, "finish") < at(s, "start"),
                    "{s} started before {up} finished"
                );
            }
        }
        events
    };
    let events = check(false);
    let kernel_total = events
        .iter()
        .find(|e| e["stage"] == "kernel" && e["event"] == "finish")
        .unwrap()["total"]
        .as_u64();
    assert_eq!(kernel_total, Some(1200 * 1199 / 2), "kernel counts pairs");
    let normals_total = events
        .iter()
        .find(|e| e["stage"] == "normals" && e["event"] == "finish")
        .unwrap()["total"]
        .as_u64();
    assert_eq!(normals_total, Some(3 * 1200));
    // A rerun reuses everything and says so.
    let o = run_in(dir.path(), &job);
    assert!(o.status.success(), "{}", stderr(&o));
    check(true);
}

#[test]
fn info_plan_and_check_speak_json_for_scripts() {
    let dir = tempfile::tempdir().unwrap();
    let json = |args: &[&str]| -> serde_json::Value {
        let o = run_in(dir.path(), args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{args:?}: {e}"))
    };
    let info = json(&["info", "--json", "builtin:torus"]);
    assert_eq!(info["points"], 6000);
    assert_eq!(info["normals"], true);
    assert!(info["bbox"]["diagonal"].as_f64().unwrap() > 0.0);
    let plan = json(&with(&["plan", "--json"], PLAN_JOB));
    let stages = plan["stages"].as_array().unwrap();
    assert_eq!(stages.len(), medial_stream::pipeline::graph::STAGES.len());
    assert_eq!(stages[0]["stage"], "ingest");
    assert_eq!(stages[0]["status"], "not-started");
    assert_eq!(
        stages[8]["status"], "disabled",
        "reconstruct is off in PLAN_JOB"
    );
    assert!(plan["refusal"].is_null());
    let check = json(&with(&["check", "--json"], PLAN_JOB));
    assert_eq!(check["ingest"]["builtin_points"], 1200);
    assert_eq!(check["eigen"]["count"], 24);
    assert_eq!(check["kernel"]["max_radius"], "none");
}

#[test]
fn rust_log_sets_the_log_filter_and_medial_log_still_does() {
    let dir = tempfile::tempdir().unwrap();
    let run = |var: Option<(&str, &str)>| {
        let mut cmd = bin();
        cmd.current_dir(dir.path())
            .args(PLAN_JOB)
            .env_remove("RUST_LOG")
            .env_remove("MEDIAL_LOG");
        if let Some((k, v)) = var {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        stderr(&o)
    };
    let logged = |s: &str| s.lines().any(|l| l.contains("INFO"));
    assert!(logged(&run(None)), "info by default");
    assert!(!logged(&run(Some(("RUST_LOG", "warn")))));
    assert!(!logged(&run(Some(("MEDIAL_LOG", "warn")))));
    assert!(run(Some(("RUST_LOG", "debug"))).contains("DEBUG"));
}
