//! Ingest throughput: `io::read_cloud` on a 2-million-point binary PLY (float xyz + normals)
//! from the page cache (issue 2; target ≥ 500 MB/s).
//!
//! `cargo bench --bench ingest [-- POINTS [KEEP_PATH]]`: the file is written into a temporary
//! directory (or to KEEP_PATH, left there, for command-level measurements), read once to warm
//! the cache, then timed `MS_BENCH_RUNS` (default 5) times.

mod common;

use medial_stream::data::Vec3;
use medial_stream::io::{read_cloud, write_ply, PlyData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Points on a unit sphere with their outward normals, jittered in radius so no two coincide.
fn cloud(n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = Vec::with_capacity(n);
    let mut nr = Vec::with_capacity(n);
    while p.len() < n {
        let v: Vec3 = [
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
        ];
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if !(0.1..=1.0).contains(&l) {
            continue;
        }
        let u = [v[0] / l, v[1] / l, v[2] / l];
        let r = 1.0 + 0.01 * rng.random::<f64>();
        p.push([u[0] * r, u[1] * r, u[2] * r]);
        nr.push(u);
    }
    (p, nr)
}

fn main() {
    common::print_machine("ingest");
    let args = common::args();
    let n: usize = args
        .first()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2_000_000);
    let tmp = tempfile::tempdir().expect("temp dir");
    let path = args
        .get(1)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| tmp.path().join("cloud.ply"));
    {
        let (p, nr) = cloud(n, 7);
        let data = PlyData {
            normals: Some(&nr),
            ..PlyData::new(&p)
        };
        write_ply(&path, &data).expect("write PLY");
    }
    let bytes = std::fs::metadata(&path).expect("stat").len() as f64;
    let warm = read_cloud(&path).expect("read");
    assert_eq!(warm.points.len(), n);
    drop(warm);

    let runs = common::runs(5);
    let base = common::rss_mib();
    let reset = common::reset_peak_rss();
    let (t, cloud) = common::time(runs, || read_cloud(&path).expect("read"));
    let peak = common::peak_rss_mib();
    let mb = bytes / 1e6;
    println!(
        "ingest: {n} points, {mb:.1} MB file, {}; throughput {:.0} MB/s (min time) / {:.0} MB/s \
         (median time), {:.2} M points/s (median)",
        t.show(),
        mb / t.min(),
        mb / t.median(),
        n as f64 / t.median() / 1e6
    );
    println!(
        "ingest: peak RSS during the reads {peak:.0} MiB (process before: {base:.0} MiB; \
         peak counter reset: {reset}); the Cloud holds {:.0} MiB of f64 positions + normals",
        (cloud.points.len() * 48) as f64 / (1024.0 * 1024.0)
    );
}
