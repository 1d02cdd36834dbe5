//! Kernel figures (issue 3): exact kernel time against n (demo hand and the real hand), the
//! log-log slope and pairs/s; the speed-up over the O(n³) brute force; scale mode
//! (`kernel.pairs = "local"`) at 100k points and the fraction of the exact kernel's mass Σφ
//! it keeps.
//!
//! `cargo bench --bench kernel [-- exact|brute|local|mass ...]` (default: all). Knobs:
//! `MS_KERNEL_NS` (exact sizes, default `5000,10000,20000,40000`), `MS_BRUTE_NS` (default
//! `1000,1500`; add 3000 to time it directly), `MS_LOCAL_N` (100000), `MS_MASS_N` (4000),
//! `MS_MASS_MAX` (data clouds larger than this are FPS-subsampled to it, default 10000),
//! `MS_MASS_DATA=0` (mass on the demo shapes only), `MS_MASS_FILES=a.ply,b.ply` (only these
//! data-set clouds), `MS_MASS_FACTORS` (local factors, default `1.25`), `bound` (not in the
//! default set: partner bounds compared on kept mass and pairs admitted, `MS_MASS_N` 3000),
//! `MS_BENCH_RUNS`.

mod common;

use medial_stream::config::{KernelConfig, PairMode};
use medial_stream::data::PointSet;
use medial_stream::stages::kernel::reference::brute_force_kernel;
use medial_stream::stages::kernel::{KernelEngine, KernelInput, KernelParams, PairStats};

fn list(key: &str, default: &str) -> Vec<usize> {
    std::env::var(key)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn params(ps: &PointSet, cfg: &KernelConfig) -> KernelParams {
    KernelParams::from_config(cfg, common::diagonal(&ps.positions)).expect("kernel params")
}

/// What one whole-kernel evaluation gave.
struct Eval {
    stats: PairStats,
    nnz: usize,
    mass: f64,
}

/// Build the engine (tree, and the partner radii in scale mode) and evaluate every row.
fn evaluate(ps: &PointSet, p: KernelParams) -> Eval {
    let input = KernelInput {
        points: &ps.positions,
        normals: ps.normals.as_deref().expect("normals"),
    };
    let engine = KernelEngine::new(input, p).expect("engine");
    let blk = engine.evaluate_upper_block(0..ps.len() as u32);
    // Ordered sum: deterministic.
    let mass = blk.vals.iter().sum();
    Eval {
        stats: blk.stats,
        nnz: blk.nnz(),
        mass,
    }
}

fn runs_for(n: usize) -> usize {
    common::runs(if n <= 10_000 { 3 } else { 2 })
}

fn exact_row(label: &str, ps: &PointSet) -> (usize, f64) {
    let n = ps.len();
    let p = params(ps, &KernelConfig::default());
    common::reset_peak_rss();
    let (t, e) = common::time(runs_for(n), || evaluate(ps, p));
    let pairs = (n * (n - 1) / 2) as f64;
    println!(
        "exact: {label} n={n}: {}; {:.2} M pairs/s wall (median), {:.2} M pairs/s per cpu-s; \
         nnz {} ({:.2}% of pairs), early exits {:.1}%, peak RSS {:.0} MiB",
        t.show(),
        pairs / t.median() / 1e6,
        pairs / t.cpu_median() / 1e6,
        e.nnz,
        100.0 * e.nnz as f64 / pairs,
        100.0 * e.stats.early_exit as f64 / e.stats.evaluated.max(1) as f64,
        common::peak_rss_mib()
    );
    (n, t.median())
}

/// Least-squares slope of ln t against ln n.
fn slope(pts: &[(usize, f64)]) -> f64 {
    let xs: Vec<f64> = pts.iter().map(|p| (p.0 as f64).ln()).collect();
    let ys: Vec<f64> = pts.iter().map(|p| p.1.ln()).collect();
    let k = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / k, ys.iter().sum::<f64>() / k);
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
    sxy / sxx
}

fn bench_exact() {
    let mut pts = vec![];
    for n in list("MS_KERNEL_NS", "5000,10000,20000,40000") {
        pts.push(exact_row("demo hand", &common::demo("hand", n, 1)));
    }
    if pts.len() >= 2 {
        println!(
            "exact: demo hand log-log slope of time against n: {:.2}",
            slope(&pts)
        );
        for w in pts.windows(2) {
            println!(
                "exact: demo hand slope {}..{}: {:.2}",
                w[0].0,
                w[1].0,
                slope(w)
            );
        }
    }
    if let Some(dir) = common::data_dir() {
        let hand = common::load(&dir.join("hand_10k.ply"));
        let small = common::fps_subset(&hand, 5000);
        let a = exact_row("hand_10k.ply (FPS 5k)", &small);
        let b = exact_row("hand_10k.ply", &hand);
        println!("exact: hand_10k.ply slope 5k..10k: {:.2}", slope(&[a, b]));
    }
}

fn bench_brute() {
    let mut brute = vec![];
    for n in list("MS_BRUTE_NS", "1000,1500") {
        let ps = common::demo("hand", n, 1);
        let p = params(&ps, &KernelConfig::default());
        let normals = ps.normals.as_deref().unwrap();
        let (t, k) = common::time(common::runs(2), || {
            brute_force_kernel(&ps.positions, normals, &p).len()
        });
        println!("brute: demo hand n={n}: {}; nnz {k}", t.show());
        brute.push((n, t.median()));
    }
    let n = 3000;
    let ps = common::demo("hand", n, 1);
    let p = params(&ps, &KernelConfig::default());
    let (t, _) = common::time(common::runs(3), || evaluate(&ps, p));
    println!("brute: engine n={n}: {}", t.show());
    for &(m, tb) in &brute {
        let est = if m == n {
            tb
        } else {
            tb * (n as f64 / m as f64).powi(3)
        };
        println!(
            "brute: at n={n} from brute force at n={m}{}: {est:.1} s -> speed-up {:.0}x",
            if m == n { " (timed)" } else { " x (3000/n)^3" },
            est / t.median()
        );
    }
}

fn local_config(factor: f64) -> KernelConfig {
    KernelConfig {
        pairs: PairMode::Local,
        local_factor: factor,
        ..Default::default()
    }
}

fn bench_local() {
    let n: usize = list("MS_LOCAL_N", "100000")[0];
    let ps = common::demo("hand", n, 1);
    let mut p = params(&ps, &local_config(1.25));
    let cos: f64 = list_f64("MS_LOCAL_COS", "0.95")[0];
    if let medial_stream::stages::kernel::PairSelection::Local { huge_cos, .. } = &mut p.pairs {
        *huge_cos = cos;
    }
    common::reset_peak_rss();
    let (t, e) = common::time(common::runs(1), || evaluate(&ps, p));
    println!(
        "local: demo hand n={n}, factor 1.25, huge-ball cos {cos} (engine build incl. partner \
         radii): {}; pairs evaluated {} ({:.3}% of all), nnz {}, peak RSS {:.0} MiB; {:?}",
        t.show(),
        e.stats.evaluated,
        100.0 * e.stats.evaluated as f64 / (n as f64 * (n - 1) as f64 / 2.0),
        e.nnz,
        common::peak_rss_mib(),
        e.stats
    );
}

fn mass_row(label: &str, ps: &PointSet) {
    let exact = evaluate(ps, params(ps, &KernelConfig::default()));
    let mut cells = vec![];
    for f in list_f64("MS_MASS_FACTORS", "1.25") {
        let loc = evaluate(ps, params(ps, &local_config(f)));
        cells.push(format!(
            "factor {f}: {:.2}% of exact Σφ ({:.1}% of the exact mode's pairs evaluated)",
            100.0 * loc.mass / exact.mass,
            100.0 * loc.stats.evaluated as f64 / exact.stats.evaluated as f64
        ));
    }
    println!("mass: {label} n={} | {}", ps.len(), cells.join(" | "));
}

fn list_f64(key: &str, default: &str) -> Vec<f64> {
    std::env::var(key)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn bench_mass() {
    let n: usize = list("MS_MASS_N", "4000")[0];
    for name in medial_stream::demo::NAMES {
        mass_row(&format!("demo {name}"), &common::demo(name, n, 1));
    }
    if std::env::var("MS_MASS_DATA").as_deref() == Ok("0") {
        return;
    }
    let Some(dir) = common::data_dir() else {
        return;
    };
    let max: usize = list("MS_MASS_MAX", "10000")[0];
    let only = std::env::var("MS_MASS_FILES").unwrap_or_default();
    for path in common::data_clouds(&dir) {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if !only.is_empty() && !only.split(',').any(|f| f == name) {
            continue;
        }
        let ps = common::load(&path);
        if ps.len() > max {
            let sub = common::fps_subset(&ps, max);
            mass_row(&format!("{name} (FPS {max} of {})", ps.len()), &sub);
        } else {
            mass_row(&name, &ps);
        }
    }
}

/// Partner bounds compared on one cloud: for every pair (i < j) that the candidate step does
/// not reject, which bounds admit it, and how much of the exact kernel's mass they keep.
fn bound_row(label: &str, ps: &PointSet) {
    use medial_stream::data::point_set::{dot, sub};
    use medial_stream::stages::kernel::{candidate_ball, BallOutcome};
    let n = ps.len();
    let diag = common::diagonal(&ps.positions);
    let nrm = ps.normals.as_deref().unwrap();
    let pts = &ps.positions;
    let exact = {
        let input = KernelInput {
            points: pts,
            normals: nrm,
        };
        let e = KernelEngine::new(input, params(ps, &KernelConfig::default())).unwrap();
        e.evaluate_upper_block(0..n as u32).triplets()
    };
    let radii = {
        let input = KernelInput {
            points: pts,
            normals: nrm,
        };
        let e = KernelEngine::new(input, params(ps, &local_config(1.0))).unwrap();
        e.local_radii().unwrap().to_vec()
    };
    let total: f64 = exact.iter().map(|t| t.2).sum();
    let factors = [1.0, 1.25, 1.5];
    // (L/diag, least n_i·n_j) of the huge-ball slab.
    let huge = [(0.5, 0.0), (0.5, 0.8), (0.5, 0.9), (0.5, 0.95), (0.25, 0.9)];
    // Bound k: local factor f, optionally OR the huge-ball slab of L·diag.
    let mut names = vec![];
    for f in factors {
        names.push(format!("L{f}"));
        for h in huge {
            names.push(format!("L{f}+H{}/{}", h.0, h.1));
        }
    }
    for h in huge {
        names.push(format!("H{}/{}", h.0, h.1));
    }
    let admits = |i: usize, j: usize| -> Vec<bool> {
        let d = sub(pts[j], pts[i]);
        let d2 = dot(d, d);
        let (ai, aj) = (dot(nrm[i], d).abs(), dot(nrm[j], d).abs());
        let mut v = vec![];
        let h_of = |(h, c): (f64, f64)| {
            let lim = d2 / (2.0 * h * diag);
            ai < lim && aj < lim && dot(nrm[i], nrm[j]) >= c
        };
        for f in factors {
            let lim = 2.0 * f * radii[i].min(radii[j]);
            let l = d2 <= lim * lim;
            v.push(l);
            for h in huge {
                v.push(l || h_of(h));
            }
        }
        for h in huge {
            v.push(h_of(h));
        }
        v
    };
    let mut mass = vec![0.0; names.len()];
    for &(i, j, phi) in &exact {
        for (k, a) in admits(i as usize, j as usize).into_iter().enumerate() {
            if a {
                mass[k] += phi;
            }
        }
    }
    let mut cost = vec![0u64; names.len()];
    let mut balls = 0u64;
    for i in 0..n {
        for j in i + 1..n {
            if !matches!(
                candidate_ball(pts[i], nrm[i], pts[j], nrm[j]),
                BallOutcome::Ball(_)
            ) {
                continue;
            }
            balls += 1;
            for (k, a) in admits(i, j).into_iter().enumerate() {
                cost[k] += a as u64;
            }
        }
    }
    let cells: Vec<String> = names
        .iter()
        .enumerate()
        .map(|(k, nm)| {
            format!(
                "{nm} {:.2}% mass, {:.1}% balls",
                100.0 * mass[k] / total,
                100.0 * cost[k] as f64 / balls as f64
            )
        })
        .collect();
    println!("bound: {label} n={n} balls {balls} | {}", cells.join(" | "));
}

fn bench_bound() {
    let n: usize = list("MS_MASS_N", "3000")[0];
    for name in medial_stream::demo::NAMES {
        bound_row(&format!("demo {name}"), &common::demo(name, n, 1));
    }
    if let Some(dir) = common::data_dir() {
        for f in ["hand_scan2v_noisy.ply", "camel_10k.ply", "plane_10k.ply"] {
            let ps = common::load(&dir.join(f));
            bound_row(f, &common::fps_subset(&ps, n));
        }
    }
}

fn main() {
    common::print_machine("kernel");
    let args = common::args();
    let all = args.is_empty();
    let want = |s: &str| all || args.iter().any(|a| a == s);
    if want("exact") {
        bench_exact();
    }
    if want("brute") {
        bench_brute();
    }
    if want("local") {
        bench_local();
    }
    if want("mass") {
        bench_mass();
    }
    if args.iter().any(|a| a == "bound") {
        bench_bound();
    }
}
