//! Measured peak heap of the memory-hungry steps against the estimates the runner budgets
//! with. Its own test binary because it installs a counting global allocator: every
//! allocation of every thread is counted, so the tests here run one at a time (`SERIAL`).
//!
//! A step whose estimate is below what it really allocates would let a job exceed its memory
//! budget; one far above it would refuse jobs that fit. Each test bounds both sides.

use std::sync::Mutex;

use medial_stream::config::JobConfig;
use medial_stream::pipeline::{job, process_share, RunOptions};
use medial_stream::stages::eigen::{
    block_lanczos, estimate_bytes, BlockOperator, CsrOperator, LanczosParams,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[path = "support/counting.rs"]
mod counting;
use counting::{peak_of, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The tests here measure the whole process: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// `S` of a random sparse symmetric graph with a ring through all points (connected).
fn operator(n: usize, seed: u64) -> CsrOperator {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Vec::new();
    for i in 0..n as u32 {
        let ring = (i + 1) % n as u32;
        t.push((i, ring, 1.0));
        t.push((ring, i, 1.0));
        for _ in 0..4 {
            let j = rng.random_range(0..n as u32);
            if j != i {
                let w: f64 = rng.random();
                t.push((i, j, w));
                t.push((j, i, w));
            }
        }
    }
    CsrOperator::from_triplets(n, &t)
        .unwrap()
        .normalized()
        .unwrap()
}

#[test]
fn block_lanczos_allocates_within_its_estimate() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let op = operator(6000, 7);
    for (count, block_size) in [(40, 4), (80, 8)] {
        let params = LanczosParams {
            count,
            block_size,
            tolerance: 1e-8,
            seed: 1,
            ..Default::default()
        };
        let (peak, result) = peak_of(|| block_lanczos(&op, &params).unwrap());
        // Converged through a verification cycle: two true-residual checks, whose Ritz
        // vectors must not both be alive.
        assert!(
            result.converged && result.restarts >= 2,
            "{} restarts",
            result.restarts
        );
        drop(result);
        let estimate = estimate_bytes(op.dim(), &params) as usize;
        assert!(
            peak <= estimate,
            "k {count}, b {block_size}: the solver allocated {peak} bytes, over its estimate {estimate}"
        );
        assert!(
            peak as f64 >= 0.9 * estimate as f64,
            "k {count}, b {block_size}: the solver allocated {peak} bytes, far below its estimate {estimate}"
        );
    }
}

/// A whole job in this process, on the minimum budget, with the kernel's blocks and the
/// eigen operator's share following from it: the heap never exceeds the budget less the
/// share it keeps for the process itself (`pipeline::process_share`: the heap before the
/// job, thread stacks, the allocator's free lists).
#[test]
fn a_job_allocates_within_its_memory_budget() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let budget: u64 = 64 << 20;
    let dir = tempfile::tempdir().unwrap();
    let sets: Vec<String> = vec![
        format!(
            "job.run_dir={:?}",
            dir.path().join("run").display().to_string()
        ),
        "job.input=\"builtin:hand-missing\"".into(),
        format!("job.memory_budget={budget}"),
        "job.threads=2".into(),
        "ingest.builtin_points=12000".into(),
        // The kernel plans its blocks for the largest working set the job allows.
        "sample.size=12000".into(),
        "eigen.count=40".into(),
        "diffusion.sources=[0]".into(),
        "reconstruct.enabled=false".into(),
    ];
    let (cfg, source) = JobConfig::load(None, &sets).unwrap();
    let opts = RunOptions {
        quiet: true,
        ..Default::default()
    };
    let (peak, run) = peak_of(|| job::run(&cfg, &source, &opts));
    run.unwrap();
    let peak = peak as u64;
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("run/report.json")).unwrap())
            .unwrap();
    let chunks = report["stages"]["kernel"]["chunks"].as_u64().unwrap();
    assert!(
        chunks >= 3,
        "the kernel should spill several chunks, got {chunks}"
    );
    let limit = budget - process_share(budget);
    assert!(
        peak <= limit,
        "the job allocated {:.1} MiB at its peak, over the {:.1} MiB the 64 MiB budget gives stages \
         and values (faer packing buffers left out: {})",
        peak as f64 / 1048576.0,
        limit as f64 / 1048576.0,
        counting::packing_buffers()
    );
}

/// The Poisson surface step, whole and by tiles, against the estimates the stage budgets with
/// (`reconstruct::poisson_min_bytes`, `reconstruct::tiled_min_bytes`): the solve, then the
/// joins and the handles, which read the whole grid's values either way.
#[test]
fn the_poisson_step_allocates_within_its_estimate_whole_and_by_tiles() {
    use medial_stream::stages::reconstruct::{
        handles, join, poisson, poisson_min_bytes, tiled_min_bytes, tiles,
    };
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // A sampled unit sphere with its top cap unseen, on a grid of about 1.2 M nodes.
    let count = 20_000;
    let area = 4.0 * std::f64::consts::PI / count as f64;
    let (mut p, mut n) = (vec![], vec![]);
    for u in medial_stream::demo::fibonacci_sphere(count) {
        if u[1] < 0.6 {
            p.push(u);
            n.push(u);
        }
    }
    let areas = vec![area; p.len()];
    let splat = vec![0.0; p.len()];
    let grid = poisson::grid_around([-1.0; 3], [1.0; 3], 0.02, 0.1).unwrap();
    let nodes: usize = grid.nodes().iter().product();
    assert!(nodes > 1_000_000, "{nodes} nodes");
    let params = poisson::PoissonParams::default();
    let step = |ind: &mut poisson::Indicator| {
        join::join_pieces(ind, &p, &join::JoinParams::default());
        handles::open_thin_handles(ind, 0.5 * ind.iso);
    };
    let (whole_peak, whole) = peak_of(|| {
        let mut ind = poisson::solve(&grid, &p, &n, &areas, &splat, None, &params).unwrap();
        step(&mut ind);
        ind.iso
    });
    let whole_estimate = poisson_min_bytes(nodes, p.len()) as usize;
    assert!(
        whole_peak <= whole_estimate && whole_peak as f64 >= 0.7 * whole_estimate as f64,
        "whole: peak {whole_peak} bytes, estimate {whole_estimate}"
    );
    let tiling = tiles::Tiling::with_core(40);
    let (tiled_peak, tiled) = peak_of(|| {
        let (mut ind, report) = tiles::solve_tiled(
            &grid,
            (&p, &n, &areas, &splat),
            &|_, _| None,
            &params,
            tiling,
        )
        .unwrap();
        assert!(report.tiles >= 8, "{report:?}");
        step(&mut ind);
        ind.iso
    });
    let tiled_estimate = tiled_min_bytes(nodes, p.len(), tiling) as usize;
    assert!(
        tiled_peak <= tiled_estimate && tiled_peak as f64 >= 0.5 * tiled_estimate as f64,
        "tiled: peak {tiled_peak} bytes, estimate {tiled_estimate}"
    );
    assert!(
        (tiled_peak as f64) < 0.5 * whole_peak as f64,
        "tiles {tiled_peak} bytes, whole {whole_peak}"
    );
    assert!(
        (tiled - whole).abs() < 0.01 * whole,
        "levels {tiled} {whole}"
    );
}

/// The Poisson surface written as it is extracted (`reconstruct::stream`) holds a window of
/// layers and a component per vertex, within `stream::min_bytes`, and less than extracting
/// it whole, cleaning it up and taking its normals: far less on a ball, less on a cube whose
/// top face lies in one layer (the window then holds a sixth of the mesh).
#[test]
fn the_streamed_surface_allocates_within_its_estimate_and_far_below_the_whole_mesh() {
    use medial_stream::stages::reconstruct::isosurface::IsoGrid;
    use medial_stream::stages::reconstruct::poisson::{self, Indicator};
    use medial_stream::stages::reconstruct::{cleanup, stream};
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // On a 100³-cell grid: a bumpy ball of radius about 40 cells, whose layers hold about
    // the same share of it, and an axis-aligned cube, whose top face lies in one layer.
    let grid = IsoGrid {
        origin: [0.0; 3],
        h: 1.0,
        cells: [100, 100, 100],
    };
    let n = grid.nodes();
    let indicator =
        |f: &dyn Fn([f64; 3]) -> f64| Indicator::from_fn(grid, 0.5, |p| f(p.map(|c| c - 50.0)));
    let ball = indicator(&|x| {
        let r = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
        let bumps = 3.0 * (x[0] * 0.3).sin() * (x[1] * 0.3).sin() * (x[2] * 0.3).cos();
        0.5 + (40.0 + bumps - r) / 4.0
    });
    let cube = indicator(&|x| {
        let d = x.iter().map(|c| c.abs()).fold(0.0, f64::max);
        0.5 + (35.3 - d) / 4.0
    });
    let owner = |p: [f64; 3]| ((p[0] as u32) % 7, 0);
    // (name, indicator, how much of the estimate it must use at least, the most of the whole
    // path's heap it may take): a flat face in one layer fills the window.
    for (name, ind, spare, most) in [("ball", &ball, 0.05, 0.25), ("cube", &cube, 0.0, 0.8)] {
        let (stream_peak, (_, stats)) =
            peak_of(|| stream::stream_surface(ind, 0.01, &owner, &mut stream::NullSink).unwrap());
        let (whole_peak, vertices) = peak_of(|| {
            let mesh = poisson::extract(ind).unwrap();
            let (mesh, _) = cleanup::drop_small_components(&mesh, 0.01);
            let normals = mesh.vertex_normals();
            let owners: Vec<(u32, u32)> = mesh.vertices.iter().map(|&p| owner(p)).collect();
            assert_eq!(owners.len(), normals.len());
            mesh.vertices.len()
        });
        assert_eq!(stats.vertices, vertices);
        assert!(vertices > 50_000, "{name}: {vertices} vertices");
        // The estimate allows for a flat face in one layer, which the ball does not have.
        let estimate = stream::min_bytes(vertices, n[2]) as usize;
        assert!(
            stream_peak <= estimate && stream_peak as f64 >= spare * estimate as f64,
            "{name}: streamed peak {stream_peak} bytes, estimate {estimate}"
        );
        assert!(
            (stream_peak as f64) < most * whole_peak as f64,
            "{name}: streamed {stream_peak} bytes, whole {whole_peak}"
        );
    }
}
