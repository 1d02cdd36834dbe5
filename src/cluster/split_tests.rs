//! The rank split of the pipeline, with ranks as threads ([`super::threads::ThreadComm`]):
//! the kernel and eigen stages on R = 1, 2, 3 ranks commit the same files, byte for byte, and
//! every rank ends with the same values; rank-0-only stages compute once.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::threads::run_ranks;
use crate::config::JobConfig;
use crate::data::PointSet;
use crate::pipeline::job;
use crate::pipeline::manifest::Manifest;
use crate::pipeline::{RunOptions, Runner, StageOutput};
use crate::stages::eigen;

fn job(run_dir: &Path) -> JobConfig {
    let sets = [
        "job.input=builtin:torus",
        "kernel.block_rows=37",
        "eigen.count=6",
        "eigen.block_size=3",
    ]
    .map(String::from);
    let (mut cfg, _) = JobConfig::load(None, &sets).unwrap();
    cfg.job.run_dir = run_dir.to_path_buf();
    cfg
}

fn cloud() -> PointSet {
    let (positions, normals) = crate::demo::sample_surface("torus", 400, 3);
    PointSet {
        positions: positions.into(),
        normals: Some(normals.into()),
        origin: [0.0; 3],
    }
}

fn opts() -> RunOptions {
    RunOptions {
        quiet: true,
        ..Default::default()
    }
}

/// (path, blake3) of every output the manifest lists for `stage`.
fn committed(run_dir: &Path, stage: &str) -> BTreeMap<String, String> {
    let m = Manifest::load(run_dir).unwrap().unwrap();
    let e = &m.stages[stage];
    assert!(e.complete, "{stage} is complete");
    e.outputs
        .iter()
        .map(|a| (a.path.clone(), a.blake3.clone()))
        .collect()
}

type RankResult = (
    Vec<Option<([f64; 3], f64)>>,
    eigen::stage::Spectrum,
    Vec<bool>,
);

fn run_kernel_and_eigen(run_dir: &Path, ranks: usize) -> Vec<RankResult> {
    let cfg = job(run_dir);
    let points = cloud();
    run_ranks(ranks, |c| {
        let runner = Runner::open_with_comm(run_dir, "test", "input-fp", &opts(), c).unwrap();
        let k = job::run_kernel(&runner, &cfg, &points, "upstream").unwrap();
        let (spectrum, _) = job::run_eigen(&runner, &cfg, &k).unwrap();
        let reused = runner.timings().iter().map(|t| t.reused).collect();
        (k.balls, spectrum, reused)
    })
}

#[test]
fn kernel_and_eigen_on_one_two_three_ranks_commit_identical_bytes() {
    let base = tempfile::tempdir().unwrap();
    let dirs: Vec<_> = (1..=3).map(|r| base.path().join(format!("r{r}"))).collect();
    let results: Vec<Vec<RankResult>> = dirs
        .iter()
        .enumerate()
        .map(|(i, d)| run_kernel_and_eigen(d, i + 1))
        .collect();
    let (balls, spectrum, _) = &results[0][0];
    assert!(spectrum.values.len() == 6 && spectrum.connected.len() > 100);
    let want_kernel = committed(&dirs[0], "kernel");
    let want_eigen = committed(&dirs[0], "eigen");
    assert!(want_kernel.len() > 10, "several chunks: {want_kernel:?}");
    for (r, d) in dirs.iter().enumerate() {
        assert_eq!(
            committed(d, "kernel"),
            want_kernel,
            "{} ranks: kernel",
            r + 1
        );
        assert_eq!(committed(d, "eigen"), want_eigen, "{} ranks: eigen", r + 1);
        assert!(!d.join("04-kernel/upper").exists(), "upper chunks removed");
        for (rank, (b, s, reused)) in results[r].iter().enumerate() {
            assert_eq!(b, balls, "{} ranks, rank {rank}: balls", r + 1);
            assert_eq!(s, spectrum, "{} ranks, rank {rank}: spectrum", r + 1);
            assert_eq!(reused, &[false, false]);
        }
    }
    // A rerun on another number of ranks reuses both stages everywhere.
    let again = run_kernel_and_eigen(&dirs[2], 2);
    for (b, s, reused) in &again {
        assert_eq!((b, s), (balls, spectrum));
        assert_eq!(reused, &[true, true]);
    }
    assert_eq!(committed(&dirs[2], "eigen"), want_eigen);
}

#[test]
fn a_rank_zero_stage_computes_once_and_every_rank_gets_its_value() {
    let dir = tempfile::tempdir().unwrap();
    let calls = AtomicUsize::new(0);
    let values = run_ranks(3, |c| {
        let runner = Runner::open_with_comm(dir.path(), "x", "fp", &opts(), c).unwrap();
        runner
            .stage(
                "ingest",
                "01-ingest",
                "f1",
                |run, _| Ok(std::fs::read_to_string(run.join("01-ingest/v.txt")).unwrap()),
                |ctx| {
                    calls.fetch_add(1, Ordering::SeqCst);
                    let f = ctx.dir.join("v.txt");
                    std::fs::write(&f, "forty-two").unwrap();
                    Ok((
                        "forty-two".to_string(),
                        StageOutput {
                            files: vec![f],
                            report: serde_json::Value::Null,
                        },
                    ))
                },
            )
            .unwrap()
    });
    assert_eq!(calls.load(Ordering::SeqCst), 1);
    assert!(values.iter().all(|v| v == "forty-two"));
    assert_eq!(committed(dir.path(), "ingest").len(), 1);
}

#[test]
fn a_rank_zero_failure_is_an_error_on_every_rank() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("stray"), "not a run directory").unwrap();
    let errors = run_ranks(2, |c| {
        Runner::open_with_comm(dir.path(), "x", "fp", &opts(), c)
            .err()
            .map(|e| e.to_string())
    });
    assert!(errors[0]
        .as_deref()
        .unwrap()
        .contains("not a medial-stream"));
    let other = errors[1].as_deref().unwrap();
    assert!(other.contains("rank 0 failed") && other.contains("not a medial-stream"));
}
