//! What a hostile but fair user tries (issue 16): absurd values, a second run in the same
//! directory, damaged or deleted manifests, overflowing and out-of-range numbers in clouds.
//! Each case asserts the exit code, one error line naming the cause (and no backtrace), and
//! that nothing already made is lost.

use std::path::Path;
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

use crate::cli::{bin, holds_history, run_in};

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The one error line of a failed command, checked free of panics and backtraces.
fn the_error(o: &Output, code: i32) -> String {
    let s = stderr(o);
    assert_eq!(o.status.code(), Some(code), "exit code; stderr:\n{s}");
    assert!(
        !s.contains("panicked") && !s.contains("backtrace") && !s.contains("RUST_BACKTRACE"),
        "{s}"
    );
    let errors: Vec<&str> = s.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(errors.len(), 1, "one error line expected:\n{s}");
    errors[0].to_string()
}

fn sets(pairs: &[&str]) -> Vec<String> {
    pairs
        .iter()
        .flat_map(|s| ["--set".to_string(), s.to_string()])
        .collect()
}

fn run_args(dir: &Path, args: &[String]) -> Output {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    run_in(dir, &a)
}

/// The issue's `D`: the demo at 2000 points, made quick (no mesh, few eigenpairs).
fn small(extra: &[&str]) -> Vec<String> {
    let mut v = sets(&[
        "job.input=builtin:hand-missing",
        "ingest.builtin_points=2000",
        "sample.size=2000",
        "eigen.count=24",
        "reconstruct.enabled=false",
    ]);
    v.extend(sets(extra));
    v
}

/// Every result file of a run directory with its bytes (history files left out).
fn results(run: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = vec![];
    let mut dirs = vec![run.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
                continue;
            }
            let rel = p.strip_prefix(run).unwrap().to_string_lossy().into_owned();
            if !holds_history(&rel) {
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn finished(dir: &Path, args: &[String]) -> String {
    let o = run_args(dir, args);
    assert!(o.status.success(), "run failed: {}", stderr(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Stage lines of a run's summary that say `ran` (not `reused`).
fn ran(stdout: &str) -> Vec<String> {
    stdout
        .lines()
        .filter(|l| l.split_whitespace().nth(1) == Some("ran"))
        .map(|l| l.split_whitespace().next().unwrap().to_string())
        .collect()
}

#[test]
fn row01_absurd_thread_counts_are_refused_by_check_and_run() {
    let dir = tempfile::tempdir().unwrap();
    for cmd in [&["check"][..], &[][..]] {
        let mut a: Vec<String> = cmd.iter().map(|s| s.to_string()).collect();
        a.extend(sets(&["job.input=builtin:torus", "job.threads=100000"]));
        let e = the_error(&run_args(dir.path(), &a), 2);
        assert!(e.contains("job.threads") && e.contains("per core"), "{e}");
        assert!(e.contains("--set job.threads=100000"), "{e}");
    }
    assert!(!dir.path().join("run").exists());
}

#[test]
fn row02_a_cloud_larger_than_the_budget_is_refused_before_it_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let a = sets(&[
        "job.input=builtin:hand",
        "ingest.builtin_points=1000000000000",
        "job.memory_budget=512MiB",
    ]);
    let e = the_error(&run_args(dir.path(), &a), 2);
    assert!(
        e.contains("ingest.builtin_points") && e.contains("at most"),
        "{e}"
    );
    // Within the ceiling but not within the budget: the ingest stage's plan refuses it.
    let a = sets(&[
        "job.input=builtin:hand",
        "ingest.builtin_points=40000000",
        "job.memory_budget=512MiB",
    ]);
    let e = the_error(&run_args(dir.path(), &a), 1);
    assert!(
        e.contains("ingest") && e.contains("needs at least") && e.contains("memory_budget"),
        "{e}"
    );
}

/// Wait until process `pid` is stopped (state `T` in /proc), at most `limit`.
fn wait_stopped(child: &mut Child, limit: Duration) {
    let start = Instant::now();
    let stat = format!("/proc/{}/stat", child.id());
    loop {
        let s = std::fs::read_to_string(&stat).unwrap_or_default();
        // `pid (comm) S ...`: the state follows the last `)`.
        let state = s
            .rsplit(')')
            .next()
            .and_then(|r| r.split_whitespace().next());
        if state == Some("T") {
            return;
        }
        if let Ok(Some(status)) = child.try_wait() {
            panic!("the first run ended ({status}) before it stopped");
        }
        assert!(
            start.elapsed() < limit,
            "the first run did not stop within {limit:?}"
        );
        std::thread::yield_now();
        std::thread::park_timeout(Duration::from_millis(20));
    }
}

#[test]
fn row03_a_second_run_in_the_same_directory_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let args = small(&[]);
    // The first run stops itself at its first checkpoint (its first manifest save, the lock
    // taken), so the second certainly starts while the first is part-way.
    let mut first = bin()
        .current_dir(dir.path())
        .args(&args)
        .arg("--quiet")
        .env("MEDIAL_STREAM_STOP_AT", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_stopped(&mut first, Duration::from_secs(120));
    let second = run_args(dir.path(), &args);
    let cont = std::process::Command::new("kill")
        .args(["-CONT", &first.id().to_string()])
        .status()
        .unwrap();
    assert!(cont.success());
    let e = the_error(&second, 1);
    assert!(
        e.contains("in use") && e.contains(&format!("pid {}", first.id())),
        "{e}"
    );
    let out = first.wait_with_output().unwrap();
    assert!(out.status.success(), "first run: {}", stderr(&out));
    // The first run's results are whole: a rerun reuses every stage.
    let again = finished(dir.path(), &args);
    assert!(ran(&again).is_empty(), "{again}");
}

#[test]
fn row04_an_empty_run_dir_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.txt"), "mine").unwrap();
    for force in [false, true] {
        let mut a = small(&["job.run_dir=\"\""]);
        if force {
            a.push("--force".into());
        }
        let e = the_error(&run_args(dir.path(), &a), 2);
        assert!(e.contains("job.run_dir") && e.contains("empty"), "{e}");
    }
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(names.len(), 1, "nothing written beside notes.txt");
}

#[test]
fn row05_row06_a_damaged_or_deleted_manifest_is_rebuilt_from_the_stage_records() {
    let dir = tempfile::tempdir().unwrap();
    let args = small(&[]);
    finished(dir.path(), &args);
    let run = dir.path().join("run");
    let before = results(&run);
    let manifest = run.join("manifest.json");
    let text = std::fs::read(&manifest).unwrap();
    for damage in ["truncate", "empty", "delete"] {
        match damage {
            "truncate" => std::fs::write(&manifest, &text[..text.len() / 2]).unwrap(),
            "empty" => std::fs::write(&manifest, b"").unwrap(),
            _ => std::fs::remove_file(&manifest).unwrap(),
        }
        // `plan` sees what a run would: every stage done.
        let mut plan_args = vec!["plan".to_string()];
        plan_args.extend(args.iter().cloned());
        let o = run_args(dir.path(), &plan_args);
        assert!(o.status.success(), "{damage}: plan: {}", stderr(&o));
        let plan = String::from_utf8_lossy(&o.stdout);
        for stage in ["ingest", "kernel", "eigen", "segment"] {
            let line = plan
                .lines()
                .find(|l| {
                    l.split_whitespace()
                        .next()
                        .is_some_and(|w| w.ends_with(&format!("-{stage}")))
                })
                .unwrap_or_else(|| panic!("{damage}: no {stage} in\n{plan}"));
            assert!(line.contains("done"), "{damage}: {line}");
        }
        let o = run_args(dir.path(), &args);
        assert!(o.status.success(), "{damage}: {}", stderr(&o));
        assert!(stderr(&o).contains("rebuilt"), "{damage}: {}", stderr(&o));
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(ran(&out).is_empty(), "{damage}: stages reran:\n{out}");
        assert_eq!(results(&run), before, "{damage}: results changed");
    }
}

#[test]
fn row07_a_diffusion_time_that_overflows_is_an_error_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_args(
        dir.path(),
        &small(&["diffusion.t=1e300", "diffusion.sources=[0]"]),
    );
    let e = the_error(&o, 1);
    assert!(e.contains("diffusion") && e.contains("diffusion.t"), "{e}");
    assert!(
        !dir.path().join("run/06-diffusion/map.f64").exists()
            && !dir.path().join("run/06-diffusion/distance-0.ply").exists(),
        "no output of a failed stage"
    );
}

#[test]
fn row08_row15_counts_beyond_the_working_set_are_errors_and_defaults_adapt() {
    let dir = tempfile::tempdir().unwrap();
    // Beyond sample.size: refused by the job check itself.
    for key in ["segment.parts=100000", "eigen.count=100000"] {
        let e = the_error(&run_args(dir.path(), &small(&[key])), 2);
        let name = key.split('=').next().unwrap();
        assert!(e.contains(name) && e.contains("working points"), "{e}");
    }
    // Within sample.size but beyond this cloud of 500 points: refused once it is known.
    for key in ["segment.parts=600", "eigen.count=600"] {
        let a = small(&["ingest.builtin_points=500", "sample.size=10000", key]);
        let e = the_error(&run_args(dir.path(), &a), 2);
        let name = key.split('=').next().unwrap();
        assert!(
            e.contains(name) && e.contains("500 working points") && e.contains("--set"),
            "{e}"
        );
    }
    // The defaults (eigen.count = 300) on a 200-point cloud: lowered, with a warning.
    let o = run_args(
        dir.path(),
        &sets(&[
            "job.input=builtin:hand-missing",
            "ingest.builtin_points=200",
            "reconstruct.enabled=false",
            "job.run_dir=small-cloud",
        ]),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("eigen.count: the default 300 is more than the 200"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn row09_errors_in_set_values_name_the_set_argument_not_a_file_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("small.toml"),
        "[job]\ninput = \"builtin:torus\"\nseed = 3\nmemory_budget = \"1GiB\"\n\n[eigen]\ncount = 40\n",
    )
    .unwrap();
    for (set, key) in [
        ("eigen.count=\"ten\"", "eigen.count"),
        ("eigen.count=10.5", "eigen.count"),
        ("job.memory_budget=\"lots\"", "job.memory_budget"),
        ("job.memory_budget=\"1MiB\"", "job.memory_budget"),
        ("job.seed=-1", "job.seed"),
    ] {
        let o = run_in(
            dir.path(),
            &["check", "--config", "small.toml", "--set", set],
        );
        let e = the_error(&o, 2);
        assert!(
            e.contains(key) && e.contains(&format!("--set {set}")),
            "{set}: {e}"
        );
        assert!(!e.contains("line"), "{set}: blames the file: {e}");
    }
    // A bad value in the file itself is still located in the file.
    std::fs::write(
        dir.path().join("bad.toml"),
        "[job]\ninput = \"builtin:torus\"\n\n[eigen]\ncount = 10.5\n",
    )
    .unwrap();
    let e = the_error(&run_in(dir.path(), &["check", "--config", "bad.toml"]), 2);
    assert!(e.contains("bad.toml line 5"), "{e}");
}

/// An ascii PLY of a jittered grid on a sphere-ish cap: `n` points, with normals.
fn write_cloud(path: &Path, n: usize, edit: Option<(usize, &str)>) {
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n\
         property float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n"
    );
    let side = (n as f64).sqrt().ceil() as usize;
    for i in 0..n {
        let (u, v) = (
            (i % side) as f64 / side as f64,
            (i / side) as f64 / side as f64,
        );
        let (th, ph) = (u * std::f64::consts::TAU, 0.2 + 2.7 * v);
        let p = [ph.sin() * th.cos(), ph.sin() * th.sin(), ph.cos()];
        let line = format!("{} {} {} {} {} {}\n", p[0], p[1], p[2], p[0], p[1], p[2]);
        match edit {
            Some((k, text)) if k == i => s += &format!("{text}\n"),
            _ => s += &line,
        }
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn row10_a_changed_input_is_named_as_changed_content() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("scan.ply");
    write_cloud(&cloud, 600, None);
    let args = sets(&[
        "job.input=scan.ply",
        "eigen.count=24",
        "reconstruct.enabled=false",
    ]);
    finished(dir.path(), &args);
    let before = results(&dir.path().join("run"));
    write_cloud(&cloud, 600, Some((7, "0.5 0.5 0.5 0 0 1")));
    let e = the_error(&run_args(dir.path(), &args), 1);
    assert!(
        e.contains("scan.ply") && e.contains("content has changed") && e.contains("--force"),
        "{e}"
    );
    assert_eq!(results(&dir.path().join("run")), before, "nothing lost");
}

#[test]
fn row11_a_huge_coordinate_is_named_with_its_vertex_by_info_and_run() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("far.ply");
    write_cloud(&cloud, 300, Some((41, "1e300 0 0 0 0 1")));
    // f32 cannot hold 1e300 at all: the reader names it as out of range.
    let e = the_error(&run_in(dir.path(), &["info", "far.ply"]), 1);
    assert!(e.contains("far.ply") && e.contains("float"), "{e}");
    // As double it is read, and refused as too far out, naming the vertex.
    let text = std::fs::read_to_string(&cloud)
        .unwrap()
        .replace("property float", "property double");
    std::fs::write(&cloud, text).unwrap();
    let e = the_error(&run_in(dir.path(), &["info", "far.ply"]), 1);
    assert!(
        e.contains("far.ply") && e.contains("vertex 41") && e.contains("beyond"),
        "{e}"
    );
    let e = the_error(&run_args(dir.path(), &sets(&["job.input=far.ply"])), 1);
    assert!(e.contains("vertex 41") && e.contains("beyond"), "{e}");
}

#[test]
fn row12_ascii_values_outside_their_declared_type_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let header = |props: &str| {
        format!("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n{props}end_header\n")
    };
    for (props, bad, what) in [
        ("", "1e39 0 0", "float"),
        ("property uchar red\n", "0 0 1 300", "uchar"),
        ("property int id\n", "0 0 1 1.5", "whole number"),
    ] {
        let fill = |v: &str| {
            if props.is_empty() {
                v.to_string()
            } else {
                format!("{v} 7")
            }
        };
        let body = format!("{}\n{}\n{bad}\n", fill("0 0 0"), fill("1 0 0"));
        std::fs::write(dir.path().join("t.ply"), header(props) + &body).unwrap();
        let e = the_error(&run_in(dir.path(), &["info", "t.ply"]), 1);
        assert!(
            e.contains("t.ply") && e.contains("line") && e.contains(what),
            "{bad}: {e}"
        );
    }
}

#[test]
fn row13_a_budget_beyond_64_bits_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let e = the_error(
        &run_args(
            dir.path(),
            &sets(&[
                "job.input=builtin:torus",
                "job.memory_budget=\"99999999999999999999\"",
            ]),
        ),
        2,
    );
    assert!(
        e.contains("job.memory_budget") && e.contains("64-bit"),
        "{e}"
    );
}

#[test]
fn row16_info_describes_builtin_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(dir.path(), &["info", "builtin:hand-missing"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("points:   6000") && out.contains("normals:  yes"),
        "{out}"
    );
    let e = the_error(&run_in(dir.path(), &["info", "builtin:teapot"]), 2);
    assert!(e.contains("teapot") && e.contains("builtin:hand"), "{e}");
}

#[test]
fn a_missing_job_file_and_endless_counts_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = the_error(&run_in(dir.path(), &["--config", "nope.toml"]), 2);
    assert!(
        e.contains("nope.toml") && e.contains("does not exist"),
        "{e}"
    );
    for (set, key) in [
        ("segment.restarts=1000000000", "segment.restarts"),
        ("dub.t=1000000000", "dub.t"),
        ("eigen.max_restarts=1000000000", "eigen.max_restarts"),
    ] {
        let e = the_error(
            &run_args(dir.path(), &sets(&["job.input=builtin:torus", set])),
            2,
        );
        assert!(e.contains(key) && e.contains("at most"), "{e}");
    }
}

/// The next ones, found while closing the sixteen: a NaN source position panicked, a device
/// as input was hashed for ever, unreachable tolerances and cuts ran every restart and a
/// grid of a millionth of the diagonal was only refused by the memory plan.
#[test]
fn the_next_hostile_values_we_found_are_refused_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    for (set, key, code) in [
        (
            "diffusion.sources_near=[[nan, 0, 0]]",
            "diffusion.sources_near[0]",
            2,
        ),
        ("eigen.tolerance=1e-300", "eigen.tolerance", 2),
        ("eigen.auto_cut=5", "eigen.auto_cut", 2),
        ("reconstruct.voxel=1e-6", "reconstruct.voxel", 2),
        ("job.input=/dev/zero", "regular file", 1),
        ("job.input=.", "regular file", 1),
    ] {
        let a = small(&[set]);
        let e = the_error(&run_args(dir.path(), &a), code);
        assert!(e.contains(key), "{set}: {e}");
    }
    std::fs::create_dir(dir.path().join("cloud.ply")).unwrap();
    let e = the_error(&run_in(dir.path(), &["info", "cloud.ply"]), 1);
    assert!(e.contains("is a directory"), "{e}");
}
