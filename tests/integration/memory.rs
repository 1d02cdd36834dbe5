//! The memory budget: a run with a small `job.memory_budget` stays under it (peak RSS of the
//! child process, `VmHWM`, as report.json records it per stage) and gives the same results as
//! a run with a large one; a job whose stage cannot fit its minimum fails before that stage
//! starts, with one line naming the stage and the amounts.

use std::path::Path;

use crate::cli::run_in;

const MIB: u64 = 1 << 20;

/// The demo hand at 4000 points, no mesh. `sample.size` bounds the working set the kernel
/// plans its blocks for (the block size follows from the job alone): at 20000 points and a
/// 64 MiB budget a block holds 775 rows (planned in three quarters of it), so the 4000-row
/// kernel spills 6 chunks.
fn job(budget: &str) -> Vec<String> {
    [
        "job.input=builtin:hand-missing",
        "ingest.builtin_points=4000",
        "sample.size=20000",
        "eigen.count=40",
        "diffusion.sources=[0]",
        "reconstruct.enabled=false",
        &format!("job.memory_budget=\"{budget}\""),
    ]
    .iter()
    .flat_map(|s| ["--set".to_string(), s.to_string()])
    .collect()
}

fn run(dir: &Path, args: &[String]) -> serde_json::Value {
    let mut a: Vec<&str> = args.iter().map(String::as_str).collect();
    a.push("--quiet");
    let o = run_in(dir, &a);
    assert!(
        o.status.success(),
        "run failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&std::fs::read(dir.join("run/report.json")).unwrap()).unwrap()
}

/// Every result file except the kernel chunks (their boundaries follow the block size) and
/// the manifest and report (they hold timings and checksums of the chunks).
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
            let chunk = rel.starts_with("04-kernel/chunk-");
            if !chunk && !crate::cli::holds_history(&rel) {
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// The run's peak RSS: the largest `VmHWM` its report records after a stage.
fn peak_rss(report: &serde_json::Value) -> u64 {
    report["timings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            t["peak_rss_bytes"]
                .as_u64()
                .expect("VmHWM is read on Linux")
        })
        .max()
        .unwrap()
}

#[test]
fn a_small_budget_bounds_peak_memory_and_changes_no_result() {
    let small = tempfile::tempdir().unwrap();
    let report = run(small.path(), &job("64MiB"));
    let chunks = report["stages"]["kernel"]["chunks"].as_u64().unwrap();
    assert!(
        chunks >= 3,
        "the kernel should spill several chunks, got {chunks}"
    );
    let peak = peak_rss(&report);
    assert!(
        peak < 64 * MIB,
        "peak RSS {:.1} MiB exceeds the 64 MiB budget",
        peak as f64 / MIB as f64
    );

    let large = tempfile::tempdir().unwrap();
    let report = run(large.path(), &job("4GiB"));
    assert_eq!(report["stages"]["kernel"]["chunks"], 1);
    let (a, b) = (
        results(&small.path().join("run")),
        results(&large.path().join("run")),
    );
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b));
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(
            x == y,
            "{name} differs between the 64 MiB and the 4 GiB run"
        );
    }
}

/// One error line; the run exits with 1.
fn budget_error(dir: &Path, args: &[&str]) -> String {
    let o = run_in(dir, args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    lines[0].to_string()
}

#[test]
fn a_kernel_that_cannot_fit_fails_before_it_starts() {
    // 150k working points: even 64-row blocks need more than the 64 MiB budget leaves beside
    // the process's share and the cloud, normals and working set the run holds.
    let dir = tempfile::tempdir().unwrap();
    let e = budget_error(
        dir.path(),
        &[
            "--set",
            "job.input=builtin:hand-missing",
            "--set",
            "ingest.builtin_points=150000",
            "--set",
            "sample.size=150000",
            "--set",
            "job.memory_budget=\"64MiB\"",
            "--quiet",
        ],
    );
    assert!(e.contains("kernel: needs at least"), "{e}");
    let amount = |after: &str| -> f64 {
        e.split(after)
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no amount after `{after}` in {e}"))
    };
    let (need, left) = (amount("needs at least "), amount("leaves it "));
    assert!(need > left && left < 64.0 * 7.0 / 8.0, "{e}");
    assert!(
        !dir.path().join("run/04-kernel").exists(),
        "the kernel stage must not have started"
    );
}

/// The Lanczos basis depends on the working set's size alone, so a basis that cannot fit
/// fails before the kernel, not after its minutes (at 200k points in scale mode the kernel
/// took 11 minutes before the eigen stage refused the default budget).
#[test]
fn an_eigen_basis_that_cannot_fit_fails_before_the_kernel_starts() {
    let dir = tempfile::tempdir().unwrap();
    let e = budget_error(
        dir.path(),
        &[
            "--set",
            "job.input=builtin:hand-missing",
            "--set",
            "ingest.builtin_points=1200",
            "--set",
            "eigen.count=1000",
            "--set",
            "job.memory_budget=\"64MiB\"",
            "--quiet",
        ],
    );
    assert!(e.contains("eigen: needs at least"), "{e}");
    assert!(dir.path().join("run/03-sample").is_dir(), "the sample ran");
    for stage in ["04-kernel", "05-eigen"] {
        assert!(
            !dir.path().join("run").join(stage).exists(),
            "{stage} must not have started"
        );
    }
}

/// Issue 16, row 14: the demo job (mesh included) at 3000 points, its Poisson grid solved
/// whole (`reconstruct.poisson_tile = "off"`), does not fit 64 MiB: the grid alone needs
/// more. The run says so before the stage starts, naming the stage and both amounts, and
/// keeps what it made. Issue 14: at 160 MiB the whole grid still does not fit the grid's
/// share, so the default solves it by tiles; the rerun reuses every stage before the mesh
/// and stays within the budget.
#[test]
fn the_demo_mesh_that_cannot_fit_64_mib_says_so_and_fits_the_budget_it_asks_for() {
    let dir = tempfile::tempdir().unwrap();
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/config/demo.toml");
    let args = |budget: &str, tile: &str| {
        vec![
            "--config".to_string(),
            demo.to_string(),
            "--set".into(),
            "ingest.builtin_points=3000".into(),
            "--set".into(),
            format!("job.memory_budget=\"{budget}\""),
            "--set".into(),
            "job.run_dir=\"run\"".into(),
            "--set".into(),
            format!("reconstruct.poisson_tile={tile}"),
        ]
    };
    let a = args("64MiB", "\"off\"");
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let e = budget_error(dir.path(), &a);
    assert!(e.contains("reconstruct: needs at least"), "{e}");
    let needs: f64 = e
        .split("needs at least ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no amount in {e}"));
    assert!(needs > 64.0 * 0.75, "{e}");
    let budget = "160MiB";
    let report = run(dir.path(), &args(budget, "\"auto\""));
    let tiles = &report["stages"]["reconstruct"]["poisson"]["tiles"];
    assert!(tiles["tiles"].as_u64().unwrap() > 1, "{tiles}");
    assert_eq!(report["stages"]["reconstruct"]["genus"][0], 0);
    let timings = report["timings"].as_array().unwrap();
    for t in timings {
        let stage = t["stage"].as_str().unwrap();
        assert_eq!(
            t["reused"].as_bool(),
            Some(stage != "reconstruct"),
            "{stage}: only the mesh is left to make"
        );
        let peak = t["peak_rss_bytes"]
            .as_u64()
            .expect("VmHWM is read on Linux");
        assert!(
            peak <= 160 * MIB,
            "{stage}: peak RSS {:.1} MiB exceeds the {budget} budget",
            peak as f64 / MIB as f64
        );
    }
}

/// Points on an ellipsoid's surface around (100, 100, 100), uniform in direction, in no
/// spatial order, with their outward normals.
fn ellipsoid(n: usize, seed: u64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut pos, mut nrm) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let axes = [1.0, 0.6, 0.35];
    for _ in 0..n {
        let g: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() * 2.0 - 1.0);
        let len = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-9);
        let u = g.map(|c| c / len);
        pos.push([0, 1, 2].map(|k| 100.0 + axes[k] * u[k]));
        nrm.push([0, 1, 2].map(|k| u[k] / axes[k]));
    }
    (pos, nrm)
}

/// `--set` arguments for a job on `input` under `budget` that stops before the mesh.
fn streaming_job(input: &Path, budget: &str) -> Vec<String> {
    [
        format!("job.input=\"{}\"", input.display()),
        // Points rounded to f32 coincide now and then: the drop path streams too.
        "ingest.duplicates=\"drop\"".into(),
        "sample.size=1500".into(),
        // Sampling by voxel representatives streams; exact FPS over all points would not.
        "sample.prebin_above=100000".into(),
        "eigen.count=16".into(),
        "diffusion.sources=[0]".into(),
        "reconstruct.enabled=false".into(),
        format!("job.memory_budget=\"{budget}\""),
    ]
    .into_iter()
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

/// The job on `input` in 128 MiB (peak RSS checked) and in 4 GiB give the same bytes;
/// returns the small run's report.
fn same_bytes_in_128_mib_and_4_gib(input: &Path) -> serde_json::Value {
    let (small, large) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let report = run(small.path(), &streaming_job(input, "128MiB"));
    let peak = peak_rss(&report);
    assert!(
        peak < 128 * MIB,
        "peak RSS {:.1} MiB exceeds the 128 MiB budget",
        peak as f64 / MIB as f64
    );
    run(large.path(), &streaming_job(input, "4GiB"));
    let (a, b) = (
        results(&small.path().join("run")),
        results(&large.path().join("run")),
    );
    assert_eq!(a.len(), b.len());
    for ((name, x), (other, y)) in a.iter().zip(&b) {
        assert_eq!(name, other);
        assert!(
            x == y,
            "{name} differs between the 128 MiB and the 4 GiB run"
        );
    }
    report
}

/// Issue 14: a 2.1-million-point binary PLY with normals, in no spatial order, runs through
/// every stage but the mesh in 128 MiB, less than holding its cloud once took before the
/// stages streamed (positions and normals as doubles are 100 MB, the sampling's sort of
/// every point's voxel key 50 MB more, beside the mapped input), with the bytes of a 4 GiB
/// run.
#[test]
fn a_two_million_point_scan_streams_through_a_budget_below_its_size() {
    let dir = tempfile::tempdir().unwrap();
    let n = 2_100_000;
    let (pos, nrm) = ellipsoid(n, 14);
    let input = dir.path().join("scan.ply");
    medial_stream::io::write_ply(
        &input,
        &medial_stream::io::PlyData {
            normals: Some(&nrm),
            ..medial_stream::io::PlyData::new(&pos)
        },
    )
    .unwrap();
    drop((pos, nrm));
    let report = same_bytes_in_128_mib_and_4_gib(&input);
    assert_eq!(report["stages"]["ingest"]["points_read"], n);
    assert!(report["stages"]["sample"]["prebinned"].is_u64(), "{report}");
}

/// Issue 14: a cloud without normals whose k-NN graph (about 280 bytes a point in core)
/// is several times the budget: the normals are estimated and oriented tile by tile in
/// 128 MiB, with the bytes of a 4 GiB run (whose tiles are four times larger; the unit
/// tests hold the tiles to the in-core estimate).
#[test]
fn normals_of_a_cloud_beyond_the_budget_are_estimated_in_tiles_with_the_in_core_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let n = 1_200_000;
    let (pos, _) = ellipsoid(n, 15);
    let input = dir.path().join("scan.ply");
    medial_stream::io::write_ply(&input, &medial_stream::io::PlyData::new(&pos)).unwrap();
    drop(pos);
    let report = same_bytes_in_128_mib_and_4_gib(&input);
    let normals = &report["stages"]["normals"];
    assert_eq!(normals["estimated"], true, "{report}");
    assert_eq!(normals["components"], 1, "{report}");
}

/// Issue 14: text and LAS/LAZ stream as binary PLY does. A 2-million-point `x y z nx ny nz`
/// text file (140 MB; read whole, its parsed cloud alone was 96 MB beside the mapped file)
/// runs through every stage but the mesh in 128 MiB, with the bytes of a 4 GiB run.
#[test]
fn a_two_million_point_text_scan_streams_through_a_budget_below_its_size() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let n = 2_000_000;
    let (pos, nrm) = ellipsoid(n, 16);
    let input = dir.path().join("scan.xyz");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&input).unwrap());
    writeln!(w, "# x y z nx ny nz").unwrap();
    for (p, q) in pos.iter().zip(&nrm) {
        writeln!(
            w,
            "{:.6} {:.6} {:.6} {:.5} {:.5} {:.5}",
            p[0], p[1], p[2], q[0], q[1], q[2]
        )
        .unwrap();
    }
    drop(w);
    drop((pos, nrm));
    let report = same_bytes_in_128_mib_and_4_gib(&input);
    assert_eq!(report["stages"]["ingest"]["points_read"], n);
    assert_eq!(
        report["stages"]["ingest"]["format"], "text (xyz)",
        "{report}"
    );
}

/// Issue 14: a binary PLY with a list in every vertex record (a record's place is known only
/// by walking the ones before it; read whole, such a file once held its cloud on the heap)
/// streams too: 2 million points, lists of 0–2 items, through every stage but the mesh in
/// 128 MiB, with the bytes of a 4 GiB run.
#[test]
fn a_two_million_point_ply_with_lists_in_its_vertices_streams_through_a_budget() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let n = 2_000_000;
    let (pos, nrm) = ellipsoid(n, 17);
    let input = dir.path().join("lists.ply");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&input).unwrap());
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty list uchar int ids\nproperty float nx\n\
         property float ny\nproperty float nz\nend_header\n"
    )
    .unwrap();
    for (i, (p, q)) in pos.iter().zip(&nrm).enumerate() {
        for v in p {
            w.write_all(&(*v as f32).to_le_bytes()).unwrap();
        }
        let k = (i % 3) as u8;
        w.write_all(&[k]).unwrap();
        for j in 0..i32::from(k) {
            w.write_all(&(i as i32 + j).to_le_bytes()).unwrap();
        }
        for v in q {
            w.write_all(&(*v as f32).to_le_bytes()).unwrap();
        }
    }
    drop(w);
    drop((pos, nrm));
    let report = same_bytes_in_128_mib_and_4_gib(&input);
    assert_eq!(report["stages"]["ingest"]["points_read"], n);
    assert_eq!(
        report["stages"]["ingest"]["format"], "PLY binary_little_endian",
        "{report}"
    );
}
