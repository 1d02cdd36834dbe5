//! Normals and sampling (issue 2): PCA + MST orientation of 1 million points
//! (`stages::normals::estimate`, recompute; target ≤ 30 s on 2 cores), farthest point sampling of
//! 2 million points down to 100k (`stages::sample::choose`), and the data-set check: every cloud
//! of the developer data loads, and its re-estimated normals agree in orientation with the
//! given ones for ≥ 98% of points.
//!
//! `cargo bench --bench normals [-- normals|fps|check ...]` (default: all three). Sizes:
//! `MS_NORMALS_N` (1000000), `MS_FPS_N` (2000000), `MS_FPS_M` (100000).

mod common;

use medial_stream::config::{NormalsConfig, Orientation, SampleConfig};
use medial_stream::stages::{normals, sample};

fn env_usize(key: &str, default: usize) -> usize {
    std::env::var(key)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn mst_config() -> NormalsConfig {
    NormalsConfig {
        recompute: true,
        orient: Orientation::Mst,
        ..Default::default()
    }
}

fn bench_normals() {
    let n = env_usize("MS_NORMALS_N", 1_000_000);
    let cloud = common::demo("hand", n, 1);
    let cfg = mst_config();
    common::reset_peak_rss();
    let base = common::rss_mib();
    let (t, rep) = common::time(common::runs(3), || {
        let mut p = cloud.clone();
        normals::estimate(&cfg, &mut p, &[], None).expect("normals")
    });
    let peak = common::peak_rss_mib();
    let dis = rep.disagree_with_input.unwrap_or(0);
    println!(
        "normals: hand n={n}, knn {}, pca+mst: {}; {:.2} us/point (median); components {}, \
         disagree with exact normals {dis} ({:.3}%); peak RSS {peak:.0} MiB (cloud + clone \
         before: {base:.0} MiB)",
        cfg.knn,
        t.show(),
        t.median() / n as f64 * 1e6,
        rep.components,
        100.0 * dis as f64 / n as f64
    );
}

fn bench_fps() {
    let n = env_usize("MS_FPS_N", 2_000_000);
    let m = env_usize("MS_FPS_M", 100_000);
    let cloud = common::demo("hand", n, 2);
    for (label, prebin_above) in [("exact", usize::MAX), ("prebinned", n - 1)] {
        let cfg = SampleConfig {
            size: m,
            prebin_above,
        };
        common::reset_peak_rss();
        let base = common::rss_mib();
        let dir = tempfile::tempdir().expect("a temporary directory");
        let map = dir.path().join("nearest_working.npy");
        let (t, ws) = common::time(common::runs(3), || {
            sample::choose(&cfg, &cloud.positions, 1, &map).expect("the map written")
        });
        let peak = common::peak_rss_mib();
        println!(
            "fps: hand {n} -> {m} ({label}{}), incl. carry-back map: {}; covering radius {:.5} \
             (diag {:.3}); peak RSS {peak:.0} MiB (before: {base:.0} MiB)",
            ws.report
                .prebinned
                .map(|r| format!(", {r} voxel representatives"))
                .unwrap_or_default(),
            t.show(),
            ws.report.covering_radius,
            common::diagonal(&cloud.positions)
        );
    }
}

fn check_data() {
    let Some(dir) = common::data_dir() else {
        return;
    };
    let cfg = mst_config();
    println!(
        "check: file | points | normals re-estimated (knn {}, MST) agreeing with the given ones",
        cfg.knn
    );
    for path in common::data_clouds(&dir) {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let mut p = match medial_stream::io::read_cloud(&path) {
            Ok(c) => c.points,
            Err(e) => {
                println!("check: {name} | LOAD FAILED: {e}");
                continue;
            }
        };
        let n = p.len();
        if p.normals.is_none() {
            println!("check: {name} | {n} | loads, no normals to compare");
            continue;
        }
        let t0 = std::time::Instant::now();
        match normals::estimate(&cfg, &mut p, &[], None) {
            Ok(r) => {
                let dis = r.disagree_with_input.unwrap_or(0);
                let agree = 100.0 * (n - dis) as f64 / n as f64;
                println!(
                    "check: {name} | {n} | {agree:.2}% agree ({dis} disagree, {} components, \
                     {:.2} s) {}",
                    r.components,
                    t0.elapsed().as_secs_f64(),
                    if agree >= 98.0 { "ok" } else { "BELOW 98%" }
                );
            }
            Err(e) => println!("check: {name} | {n} | normals failed: {e}"),
        }
    }
}

fn main() {
    common::print_machine("normals");
    let args = common::args();
    let all = args.is_empty();
    let want = |s: &str| all || args.iter().any(|a| a == s);
    if want("check") {
        check_data();
    }
    if want("normals") {
        bench_normals();
    }
    if want("fps") {
        bench_fps();
    }
}
