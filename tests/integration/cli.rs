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
