//! Reconstruction figures (issue 5): time and peak memory of the `reconstruct` stage against
//! the number of balls (working-set size) and the grid resolution (`reconstruct.voxel`).
//!
//! `cargo bench --bench reconstruct`. Each figure runs the release binary on the demo hand
//! with its undersides missing in a child process; the upstream stages of one size are
//! computed once and reused (only `reconstruct` reruns when the voxel changes), so the
//! child's peak RSS is the reconstruction's. `MS_REC_SIZES` (2000,4000,8000) and
//! `MS_REC_VOXELS` (0.01,0.007,0.005) change the grid of figures.

mod common;

use std::path::Path;
use std::process::Command;

fn list<T: std::str::FromStr>(var: &str, default: &str) -> Vec<T> {
    std::env::var(var)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn run(run_dir: &Path, n: usize, voxel: f64) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_medial-stream"))
        .args(["--config", "config/demo.toml", "--quiet"])
        .arg("--set")
        .arg(format!("job.run_dir=\"{}\"", run_dir.display()))
        .arg("--set")
        .arg(format!("ingest.builtin_points={n}"))
        .arg("--set")
        .arg(format!("sample.size={n}"))
        .arg("--set")
        .arg(format!("reconstruct.voxel={voxel}"))
        .output()
        .expect("run the medial-stream binary");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = std::fs::read(run_dir.join("report.json")).expect("report.json");
    serde_json::from_slice(&report).expect("report.json parses")
}

fn main() {
    let sizes: Vec<usize> = list("MS_REC_SIZES", "2000,4000,8000");
    let voxels: Vec<f64> = list("MS_REC_VOXELS", "0.01,0.007,0.005");
    let scratch = tempfile::tempdir().expect("scratch dir");
    common::print_machine("reconstruct");
    println!(
        "| points | balls | voxel | vertices | reconstruct s | parts | padding | dub | \
         isosurface | refine | peak RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for &n in &sizes {
        let dir = scratch.path().join(format!("n{n}"));
        for &voxel in &voxels {
            let report = run(&dir, n, voxel);
            let rec = &report["stages"]["reconstruct"];
            let timing = report["timings"]
                .as_array()
                .and_then(|t| t.iter().find(|s| s["stage"] == "reconstruct"))
                .cloned()
                .unwrap_or_default();
            let s = &rec["step_seconds"];
            let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
            println!(
                "| {n} | {} | {voxel} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} |",
                rec["balls"],
                rec["vertices"],
                f(&timing["wall_seconds"]),
                f(&s["parts"]),
                f(&s["padding"]),
                f(&s["dub"]),
                f(&s["isosurface"]),
                f(&s["refine"]),
                f(&timing["peak_rss_bytes"]) / (1024.0 * 1024.0),
            );
        }
    }
}
