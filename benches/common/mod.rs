//! Helpers shared by the bench binaries: repeated timing with min/median, process CPU time and
//! peak RSS from /proc, the machine description, and the developer data set.
//!
//! The benches are plain `harness = false` binaries (`cargo bench --bench NAME`): most figures
//! take seconds to minutes per run, where criterion's sampling would take hours.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::Instant;

use medial_stream::data::{PointSet, Vec3};

/// Runs per figure unless `MS_BENCH_RUNS` says otherwise.
pub fn runs(default: usize) -> usize {
    std::env::var("MS_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
        .max(1)
}

/// Wall and CPU seconds of several runs of one figure.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    /// Wall seconds per run.
    pub wall: Vec<f64>,
    /// Process CPU seconds (user + system, all threads) per run.
    pub cpu: Vec<f64>,
}

impl Timings {
    pub fn min(&self) -> f64 {
        self.wall.iter().cloned().fold(f64::INFINITY, f64::min)
    }
    pub fn median(&self) -> f64 {
        median(&self.wall)
    }
    pub fn cpu_median(&self) -> f64 {
        median(&self.cpu)
    }
    /// `min / median` wall and median CPU, e.g. `1.23 / 1.30 s (cpu 2.41 s, 3 runs)`.
    pub fn show(&self) -> String {
        format!(
            "{:.3} / {:.3} s wall (cpu {:.2} s, {} runs)",
            self.min(),
            self.median(),
            self.cpu_median(),
            self.wall.len()
        )
    }
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// Time `f` `runs` times; returns the timings and the last result.
pub fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (Timings, T) {
    let mut t = Timings::default();
    let mut last = None;
    for _ in 0..runs {
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let r = f();
        t.wall.push(t0.elapsed().as_secs_f64());
        t.cpu.push(cpu_seconds() - c0);
        last = Some(std::hint::black_box(r));
    }
    (t, last.expect("at least one run"))
}

/// Process CPU time (user + system) in seconds, from /proc/self/stat.
pub fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |k: usize| f.get(k).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn status_kib(key: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Peak resident set of this process so far (VmHWM), MiB.
pub fn peak_rss_mib() -> f64 {
    status_kib("VmHWM:").unwrap_or(f64::NAN) / 1024.0
}

/// Current resident set (VmRSS), MiB.
pub fn rss_mib() -> f64 {
    status_kib("VmRSS:").unwrap_or(f64::NAN) / 1024.0
}

/// Reset the peak-RSS counter to the current RSS (Linux ≥ 4.0: write 5 to clear_refs), so
/// that [`peak_rss_mib`] afterwards is the peak of what follows. Returns false when refused.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// `nproc`, CPU model and load average, printed at the start of every bench.
pub fn print_machine(bench: &str) {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("?")
        .trim()
        .to_string();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    println!(
        "# bench {bench}: {threads} cpus, {model}, loadavg {}, rayon threads {}",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
        rayon::current_num_threads()
    );
}

/// The developer data set (`MS_DATA`, else `../shared/data` from the crate root, else
/// `/work/shared/data`), or `None` with a printed notice.
pub fn data_dir() -> Option<PathBuf> {
    let candidates = [
        std::env::var("MS_DATA").ok().map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data")),
        Some(PathBuf::from("/work/shared/data")),
    ];
    let found = candidates
        .into_iter()
        .flatten()
        .find(|p| p.join("hand_10k.ply").exists());
    if found.is_none() {
        println!(
            "# notice: no developer data set (set MS_DATA); the real-cloud figures are skipped"
        );
    }
    found
}

/// The point clouds of the data set (not the meshes), sorted by name.
pub fn data_clouds(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    v.retain(|p| {
        let name = p.file_name().and_then(|s| s.to_str()).unwrap_or("");
        name.ends_with(".ply") && !name.contains("_mesh")
    });
    v.sort();
    v
}

/// A demo shape, recentred, with its exact normals.
pub fn demo(name: &str, n: usize, seed: u64) -> PointSet {
    let s = medial_stream::demo::builtin(name, n, seed).expect("builtin shape");
    PointSet::from_absolute(s.points, Some(s.normals))
}

/// A cloud file, recentred (readers already recentre).
pub fn load(path: &Path) -> PointSet {
    medial_stream::io::read_cloud(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .points
}

/// Bounding-box diagonal.
pub fn diagonal(p: &[Vec3]) -> f64 {
    medial_stream::data::Aabb::of(p)
        .map(|b| b.diagonal())
        .unwrap_or(0.0)
}

/// `k` points by farthest point sampling from point 0.
pub fn fps_subset(ps: &PointSet, k: usize) -> PointSet {
    let fps = medial_stream::stages::sample::farthest_point_sample(&ps.positions, k, 0);
    let mut idx = fps.order;
    idx.sort_unstable();
    ps.select(&idx)
}

/// Arguments for the bench (cargo passes `--bench`; flags are dropped).
pub fn args() -> Vec<String> {
    std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect()
}
