//! Ingest throughput: `io::read_cloud` on a 2-million-point binary PLY (float xyz + normals)
//! from the page cache (issue 2; target ≥ 500 MB/s).
//!
//! `cargo bench --bench ingest [-- POINTS [KEEP_PATH]]`: the file is written into a temporary
//! directory (or to KEEP_PATH, left there, for command-level measurements), read once to warm
//! the cache, then timed `MS_BENCH_RUNS` (default 5) times. Then the other layouts of the same
//! points, one line each: positions only, `double` positions and normals, and big-endian
//! `float` (the little-endian file byte-swapped).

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
    let (p, nr) = cloud(n, 7);
    let data = PlyData {
        normals: Some(&nr),
        ..PlyData::new(&p)
    };
    write_ply(&path, &data).expect("write PLY");
    let variants = [
        ("xyz only", false, false, false),
        ("double xyz + normals", true, true, false),
        ("big-endian float xyz + normals", true, false, true),
    ];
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
    drop(cloud);
    for (name, normals, double, big_endian) in variants {
        let f = tmp.path().join("variant.ply");
        let data = PlyData {
            normals: normals.then_some(&nr[..]),
            double,
            ..PlyData::new(&p)
        };
        write_ply(&f, &data).expect("write PLY");
        if big_endian {
            swap_to_big_endian(&f);
        }
        let bytes = std::fs::metadata(&f).expect("stat").len() as f64;
        drop(read_cloud(&f).expect("read"));
        let (t, c) = common::time(runs, || read_cloud(&f).expect("read"));
        assert_eq!(c.points.len(), n);
        drop(c);
        println!(
            "ingest ({name}): {:.1} MB file, {}; throughput {:.0} MB/s (min time) / {:.0} MB/s \
             (median time)",
            bytes / 1e6,
            t.show(),
            bytes / 1e6 / t.min(),
            bytes / 1e6 / t.median()
        );
    }
}

/// Rewrite a `binary_little_endian` PLY of 4-byte values only as `binary_big_endian`.
fn swap_to_big_endian(f: &std::path::Path) {
    let mut b = std::fs::read(f).expect("read back");
    let end = b
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("header")
        + 11;
    let header = String::from_utf8(b[..end].to_vec()).expect("ascii header");
    assert!(!header.contains("double") && !header.contains("uchar"));
    for v in b[end..].chunks_exact_mut(4) {
        v.reverse();
    }
    let header = header.replace("binary_little_endian", "binary_big_endian");
    let mut out = header.into_bytes();
    out.extend_from_slice(&b[end..]);
    b = out;
    std::fs::write(f, b).expect("write");
}
