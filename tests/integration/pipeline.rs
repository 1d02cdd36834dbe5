//! Whole runs of the binary: outputs, reuse on rerun, staleness, corruption, run-directory
//! guards, invariance of the kernel to block size and thread count, bad inputs.

use std::path::Path;

use crate::cli::{bin, run_in};

/// A small, fast demo job (debug builds run it in a few seconds).
const SMALL: &[&str] = &[
    "--set",
    "job.input=builtin:hand-missing",
    "--set",
    "ingest.builtin_points=1200",
    "--set",
    "eigen.count=24",
    "--set",
    "diffusion.sources=[0, 5]",
    "--set",
    "segment.parts=6",
    "--set",
    "reconstruct.voxel=0.02",
];

fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v: Vec<&str> = SMALL.to_vec();
    v.extend_from_slice(extra);
    v
}

fn ok(dir: &Path, a: &[&str]) -> String {
    let o = run_in(dir, a);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "run failed:\n{}\n{}",
        out,
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn stage_line<'a>(stdout: &'a str, stage: &str) -> &'a str {
    stdout
        .lines()
        .find(|l| l.split_whitespace().next() == Some(stage))
        .unwrap_or_else(|| panic!("no line for {stage} in\n{stdout}"))
}

fn reused(stdout: &str, stage: &str) -> bool {
    stage_line(stdout, stage).contains("reused")
}

const STAGES: [&str; 7] = [
    "ingest",
    "normals",
    "sample",
    "kernel",
    "eigen",
    "diffusion",
    "segment",
];

/// Every file of the run except those that hold its history (timings, the lock's pid).
fn outputs(run: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = vec![];
    for entry in walk(run) {
        let rel = entry
            .strip_prefix(run)
            .unwrap()
            .to_string_lossy()
            .into_owned();
        if !crate::cli::holds_history(&rel) {
            v.push((rel, std::fs::read(&entry).unwrap()));
        }
    }
    v.sort();
    v
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn demo_run_writes_every_output_and_a_rerun_reuses_everything() {
    let dir = tempfile::tempdir().unwrap();
    let first = ok(dir.path(), &args(&[]));
    for s in STAGES {
        assert!(!reused(&first, s), "{s} should have run:\n{first}");
    }
    let run = dir.path().join("run");
    for f in [
        "manifest.json",
        "report.json",
        "03-sample/working.ply",
        "04-kernel/chunk-00000.msch",
        "04-kernel/dub.csv",
        "05-eigen/eigenvalues.txt",
        "06-diffusion/map.f64",
        "06-diffusion/distance-0.ply",
        "06-diffusion/distance-5.ply",
        "07-segment/segments.ply",
        "07-segment/preview.png",
        "08-dub/balls.ply",
        "09-reconstruct/mesh.ply",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["stages"]["kernel"]["n"], 1200);
    assert!(report["stages"]["eigen"]["converged"].as_bool().unwrap());
    assert!(report["stages"]["reconstruct"]["closed_manifold"]
        .as_bool()
        .unwrap());
    let eigenvalues = std::fs::read_to_string(run.join("05-eigen/eigenvalues.txt")).unwrap();
    assert_eq!(eigenvalues.lines().count(), 24);
    let before = outputs(&run);

    let second = ok(dir.path(), &args(&[]));
    for s in STAGES {
        assert!(reused(&second, s), "{s} should be reused:\n{second}");
    }
    assert_eq!(outputs(&run), before, "a rerun changes nothing");
}

#[test]
fn changed_parameter_reruns_only_that_stage_and_its_descendants() {
    let dir = tempfile::tempdir().unwrap();
    ok(dir.path(), &args(&[]));
    let out = ok(dir.path(), &args(&["--set", "segment.parts=4"]));
    for s in [
        "ingest",
        "normals",
        "sample",
        "kernel",
        "eigen",
        "diffusion",
    ] {
        assert!(reused(&out, s), "{s} should be reused:\n{out}");
    }
    assert!(!reused(&out, "segment"), "{out}");
    let out = ok(
        dir.path(),
        &args(&["--set", "segment.parts=4", "--set", "kernel.sigma_e=2.5"]),
    );
    for s in ["ingest", "normals", "sample"] {
        assert!(reused(&out, s), "{s} should be reused:\n{out}");
    }
    for s in ["kernel", "eigen", "diffusion", "segment"] {
        assert!(!reused(&out, s), "{s} should rerun:\n{out}");
    }
}

#[test]
fn a_flipped_byte_in_a_chunk_is_detected_and_the_kernel_redone() {
    let dir = tempfile::tempdir().unwrap();
    ok(dir.path(), &args(&["--set", "kernel.block_rows=300"]));
    let run = dir.path().join("run");
    let before = outputs(&run);
    let chunk = run.join("04-kernel/chunk-00002.msch");
    let mut bytes = std::fs::read(&chunk).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&chunk, &bytes).unwrap();
    let out = ok(dir.path(), &args(&["--set", "kernel.block_rows=300"]));
    for s in ["ingest", "normals", "sample"] {
        assert!(reused(&out, s), "{s} should be reused:\n{out}");
    }
    assert!(
        !reused(&out, "kernel"),
        "the corrupt kernel must be recomputed:\n{out}"
    );
    assert_eq!(outputs(&run), before, "the redone run gives the same bytes");
}

#[test]
fn run_directory_of_another_input_is_refused_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    ok(dir.path(), &args(&[]));
    let other = [
        "--set",
        "job.input=builtin:torus",
        "--set",
        "ingest.builtin_points=600",
        "--set",
        "eigen.count=8",
    ];
    let o = run_in(dir.path(), &other);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("builtin:hand-missing") && e.contains("--force"),
        "{e}"
    );
    let mut forced = other.to_vec();
    forced.push("--force");
    ok(dir.path(), &forced);
}

#[test]
fn non_run_directory_is_never_written_into() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("run")).unwrap();
    std::fs::write(dir.path().join("run/thesis.tex"), "precious").unwrap();
    let o = run_in(dir.path(), &args(&[]));
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a medial-stream run directory"));
    assert_eq!(
        std::fs::read_dir(dir.path().join("run")).unwrap().count(),
        1
    );
}

#[test]
fn exported_kernel_is_identical_for_any_block_size_and_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let mut exports = vec![];
    let mut chunk_sets = vec![];
    for (i, (rows, threads)) in [("0", "1"), ("250", "1"), ("250", "2"), ("97", "2")]
        .iter()
        .enumerate()
    {
        let run = format!("run{i}");
        ok(
            dir.path(),
            &args(&[
                "--set",
                &format!("job.run_dir={run}"),
                "--set",
                &format!("kernel.block_rows={rows}"),
                "--set",
                &format!("job.threads={threads}"),
            ]),
        );
        let mtx = dir.path().join(format!("{run}.mtx"));
        let o = bin()
            .current_dir(dir.path())
            .args([
                "export",
                "kernel",
                "--run",
                &run,
                "-o",
                mtx.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        exports.push(std::fs::read(&mtx).unwrap());
        chunk_sets.push(
            outputs(&dir.path().join(&run))
                .into_iter()
                .filter(|(p, _)| p.ends_with(".msch"))
                .collect::<Vec<_>>(),
        );
    }
    assert!(exports.windows(2).all(|w| w[0] == w[1]), "exports differ");
    assert!(
        chunk_sets[1].len() > 1,
        "block_rows=250 gives several chunks"
    );
    assert_eq!(
        chunk_sets[1], chunk_sets[2],
        "same block size, other thread count: same chunks"
    );
}

#[test]
fn malformed_inputs_fail_with_one_line_and_leave_no_outputs() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    for (file, expect) in [
        ("bad_nan.ply", "vertex"),
        ("bad_zero_normal.ply", "normal"),
        ("bad_empty.ply", "bad_empty.ply"),
        ("bad_ascii_short.ply", "bad_ascii_short.ply"),
        ("bad_magic.ply", "bad_magic.ply"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let input = format!("job.input=\"{}\"", fixtures.join(file).display());
        let o = run_in(dir.path(), &["--set", &input]);
        assert_eq!(o.status.code(), Some(1), "{file}");
        let e = String::from_utf8_lossy(&o.stderr);
        let lines: Vec<&str> = e.lines().filter(|l| l.contains("error")).collect();
        assert_eq!(lines.len(), 1, "{file}: {e}");
        assert!(
            lines[0].contains(file) && lines[0].contains(expect),
            "{file}: {e}"
        );
        assert!(!e.contains("panicked"), "{file}: {e}");
        let run = dir.path().join("run");
        let stray: Vec<_> = if run.exists() { walk(&run) } else { vec![] };
        assert!(
            stray
                .iter()
                .all(|p| p.ends_with("manifest.json") || p.ends_with("lock")),
            "{file}: no stage output may be left: {stray:?}"
        );
    }
}

#[test]
fn distance_subcommand_writes_a_field_over_the_full_cloud() {
    let dir = tempfile::tempdir().unwrap();
    ok(dir.path(), &args(&[]));
    let o = bin()
        .current_dir(dir.path())
        .args(["distance", "--run", "run", "--source", "7", "-o", "d.ply"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let info = bin()
        .current_dir(dir.path())
        .args(["info", "d.ply"])
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&info.stdout);
    assert!(
        s.contains("points:   1200") && s.contains("scalar_distance"),
        "{s}"
    );
    let o = bin()
        .current_dir(dir.path())
        .args(["distance", "--run", "run", "--source", "5000"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not exist"));
}

/// Issue 18: the run's arrays as `.npy`, joined to the input cloud by index, equal to what
/// the run's own files hold.
#[test]
fn numpy_outputs_hold_the_runs_arrays_joined_to_the_input_cloud() {
    use medial_stream::io::npy::{read, Order};
    let dir = tempfile::tempdir().unwrap();
    ok(dir.path(), &args(&["--set", "reconstruct.enabled=false"]));
    let run = dir.path().join("run");
    let index = read::<u32>(&run.join("03-sample/input_index.npy")).unwrap();
    let nearest = read::<u32>(&run.join("03-sample/nearest_working.npy")).unwrap();
    let n_work = index.data.len();
    assert_eq!(nearest.data.len(), 1200, "one entry per input point");
    // A working point is its own nearest working point.
    for (w, &i) in index.data.iter().enumerate() {
        assert_eq!(nearest.data[i as usize] as usize, w);
    }
    let values = read::<f64>(&run.join("05-eigen/eigenvalues.npy")).unwrap();
    let vectors = read::<f64>(&run.join("05-eigen/eigenvectors.npy")).unwrap();
    let connected = read::<u32>(&run.join("05-eigen/connected.npy")).unwrap();
    let k = values.data.len();
    assert_eq!(k, 24);
    assert_eq!(vectors.shape, vec![connected.data.len(), k]);
    assert_eq!(vectors.order, Order::Fortran);
    let text = std::fs::read_to_string(run.join("05-eigen/eigenvalues.txt")).unwrap();
    let listed: Vec<f64> = text.lines().map(|l| l.parse().unwrap()).collect();
    assert_eq!(listed, values.data);
    // Unit eigenvectors.
    for j in 0..k {
        let col = &vectors.data[j * connected.data.len()..(j + 1) * connected.data.len()];
        let norm: f64 = col.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-9, "column {j}: {norm}");
    }
    let map = read::<f64>(&run.join("06-diffusion/map.npy")).unwrap();
    assert_eq!(map.shape, vec![n_work, k]);
    let raw = std::fs::read(run.join("06-diffusion/map.f64")).unwrap();
    let from_raw: Vec<f64> = raw[64..]
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(map.data, from_raw);
    let labels = read::<i32>(&run.join("07-segment/labels.npy")).unwrap();
    let working = read::<u32>(&run.join("07-segment/labels_working.npy")).unwrap();
    assert_eq!(labels.data.len(), 1200);
    for (p, &l) in labels.data.iter().enumerate() {
        assert_eq!(l as u32, working.data[nearest.data[p] as usize]);
    }
    let field = read::<f32>(&run.join("06-diffusion/distance-5.npy")).unwrap();
    assert_eq!(field.data.len(), 1200);
    assert_eq!(field.data[5], 0.0, "the source's distance to itself");
    // The ingested cloud's columns: plus the reported origin, the points of segments.ply.
    let points = read::<f64>(&run.join("01-ingest/points.npy")).unwrap();
    let normals = read::<f64>(&run.join("01-ingest/normals.npy")).unwrap();
    assert_eq!(
        (points.shape.clone(), normals.shape),
        (vec![1200, 3], vec![1200, 3])
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let origin = &report["stages"]["ingest"]["origin"];
    let origin: Vec<f64> = (0..3).map(|k| origin[k].as_f64().unwrap()).collect();
    let seg = medial_stream::io::read_cloud(&run.join("07-segment/segments.ply")).unwrap();
    for i in 0..1200 {
        let a = seg.points.absolute(i);
        for k in 0..3 {
            let p = points.data[3 * i + k] + origin[k];
            assert!(
                (p - a[k]).abs() <= 1e-6 * (1.0 + p.abs()),
                "point {i}: {p} vs {}",
                a[k]
            );
        }
    }
}

/// The README's Python snippet, run on a finished run with NumPy. Without a Python that has
/// NumPy the test says so and passes, except in CI (`CI` set), where `.ci/run` provides one
/// (`MEDIAL_TEST_PYTHON`) and its absence is a failure.
#[test]
fn the_readmes_python_snippet_loads_the_map_and_labels() {
    let Some(python) = crate::cli::python_with("numpy") else {
        return;
    };
    let readme = include_str!("../../README.md");
    let snippet = readme
        .split("```python\n")
        .nth(1)
        .and_then(|r| r.split("```").next())
        .expect("the README has a ```python snippet");
    let dir = tempfile::tempdir().unwrap();
    ok(
        dir.path(),
        &args(&[
            "--set",
            "reconstruct.enabled=false",
            "--set",
            "job.run_dir=runs/demo",
        ]),
    );
    let out = crate::cli::run_python(&python, dir.path(), snippet);
    assert!(out.contains("parts:") && out.contains("map:"), "{out}");
}
