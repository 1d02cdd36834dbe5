//! Eigen figures (issue 4) on the kernel of a 20k-point cloud: the matvec throughput of the
//! chunk-streaming operator (`ChunkOperator`) against the in-memory CSR product
//! (`load_in_memory`; target ≥ 0.5×), and block Lanczos for 300 pairs (block 8, tolerance
//! 1e-8) with its passes and peak memory.
//!
//! `cargo bench --bench eigen [-- matvec|lanczos|lanczos-disk|export ...]` (default: matvec,
//! lanczos). `MS_EIGEN_N` (20000) points of the demo hand; `MS_EIGEN_CACHE=DIR` keeps the
//! kernel chunks in DIR and reuses them on the next run (the kernel takes a while);
//! `export` writes `DIR/M.mtx` (MatrixMarket, symmetric) and `DIR/eigenvalues.txt` for
//! `benches/arpack_compare.py` (it needs `MS_EIGEN_CACHE`).

mod common;
#[path = "../tests/support/counting.rs"]
mod counting;

/// Counts the heap, to set the solver's peak beside its estimate (an atomic add per
/// allocation: nothing the timings can see).
#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

use std::path::{Path, PathBuf};

use medial_stream::config::KernelConfig;
use medial_stream::data::chunk::{read_chunk_header, write_chunk, ChunkKind, RowBlock};
use medial_stream::data::matrix::{assemble_full, write_matrix_market, ChunkEntry, ChunkedMatrix};
use medial_stream::stages::eigen::disk::{
    load_in_memory, ChunkOperator, Normalisation, Residence, SplitOperator,
};
use medial_stream::stages::eigen::{block_lanczos, BlockOperator, LanczosParams};
use medial_stream::stages::kernel::{KernelEngine, KernelInput, KernelParams};

const BLOCK_ROWS: usize = 1000;

/// Full-row kernel chunks of the demo hand in `dir` (computed unless already there).
fn kernel_chunks(dir: &Path, n: usize) -> Vec<PathBuf> {
    let names: Vec<PathBuf> = (0..n.div_ceil(BLOCK_ROWS))
        .map(|b| dir.join(format!("chunk-{b:05}.msch")))
        .collect();
    if names.iter().all(|p| p.exists()) {
        println!("# kernel chunks reused from {}", dir.display());
        return names;
    }
    let ps = common::demo("hand", n, 1);
    let diag = common::diagonal(&ps.positions);
    let params = KernelParams::from_config(&KernelConfig::default(), diag).unwrap();
    let input = KernelInput {
        points: &ps.positions,
        normals: ps.normals.as_deref().unwrap(),
    };
    let t0 = std::time::Instant::now();
    let engine = KernelEngine::new(input, params).unwrap();
    let upper_dir = dir.join("upper");
    std::fs::create_dir_all(&upper_dir).unwrap();
    let mut uppers = vec![];
    for (b, a) in (0..n).step_by(BLOCK_ROWS).enumerate() {
        let blk = engine.evaluate_upper_block(a as u32..(a + BLOCK_ROWS).min(n) as u32);
        let rb = RowBlock {
            row_start: blk.row_start,
            ncols: n as u32,
            row_ptr: blk.row_ptr.clone(),
            cols: blk.cols.clone(),
            vals: blk.vals.iter().map(|&v| v as f32).collect(),
        };
        let p = upper_dir.join(format!("upper-{b:05}.msch"));
        write_chunk(&p, ChunkKind::Upper, &rb).unwrap();
        uppers.push(p);
    }
    assemble_full(
        &uppers,
        n as u32,
        dir,
        |b| format!("chunk-{b:05}.msch"),
        1 << 30,
    )
    .unwrap();
    std::fs::remove_dir_all(&upper_dir).unwrap();
    println!(
        "# kernel of the demo hand n={n} computed in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    names
}

fn matvec(op: &dyn BlockOperator, b: usize, runs: usize) -> common::Timings {
    let m = op.dim();
    // Stored row by row, as the solver gathers its blocks (`tall::Gathered`): a `b × m`
    // matrix seen transposed.
    let xt = faer::Mat::from_fn(b, m, |k, i| ((i * 7 + k * 3) % 11) as f64 - 5.0);
    let x = xt.as_ref().transpose();
    let mut y = faer::Mat::zeros(m, b);
    op.apply(x, y.as_mut()).unwrap(); // warm (page cache, allocator)
    common::time(runs, || op.apply(x, y.as_mut()).unwrap()).0
}

fn lanczos(label: &str, op: &dyn BlockOperator, out: Option<&Path>) {
    let params = LanczosParams {
        count: 300,
        block_size: 8,
        tolerance: 1e-8,
        seed: 1,
        ..Default::default()
    };
    common::reset_peak_rss();
    let base = common::rss_mib();
    let (heap, (t, r)) =
        counting::peak_of(|| common::time(common::runs(1), || block_lanczos(op, &params).unwrap()));
    println!(
        "lanczos ({label}): dim {}, 300 pairs, block 8, tol 1e-8: {}; passes {} ({:.3} s per \
         pass incl. orthogonalisation), restarts {}, converged {}, max residual {:.1e}, \
         lambda_1 {:.9} lambda_300 {:.6}; peak RSS {:.0} MiB (before {base:.0} MiB); peak heap of \
         the solver {:.0} MiB, estimate {:.0} MiB",
        op.dim(),
        t.show(),
        r.applications,
        t.median() / r.applications as f64,
        r.restarts,
        r.converged,
        r.residuals.iter().cloned().fold(0.0, f64::max),
        r.values[0],
        r.values[r.values.len() - 1],
        common::peak_rss_mib(),
        heap as f64 / 1048576.0,
        medial_stream::stages::eigen::estimate_bytes(op.dim(), &params) as f64 / 1048576.0
    );
    if let Some(dir) = out {
        let text: String = r.values.iter().map(|v| format!("{v:.17e}\n")).collect();
        std::fs::write(dir.join("eigenvalues.txt"), text).unwrap();
        std::fs::write(
            dir.join("lanczos_seconds.txt"),
            format!("{} {}\n", t.median(), r.applications),
        )
        .unwrap();
    }
}

fn main() {
    common::print_machine("eigen");
    let args = common::args();
    let want = |s: &str| {
        if args.is_empty() {
            s == "matvec" || s == "lanczos"
        } else {
            args.iter().any(|a| a == s)
        }
    };
    let n: usize = std::env::var("MS_EIGEN_N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    let tmp = tempfile::tempdir().unwrap();
    let cache = std::env::var("MS_EIGEN_CACHE").ok().map(PathBuf::from);
    let dir = cache.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir).unwrap();
    let chunks = kernel_chunks(&dir, n);
    let nnz: u64 = chunks
        .iter()
        .map(|c| read_chunk_header(c).unwrap().nnz)
        .sum();
    let bytes: u64 = chunks
        .iter()
        .map(|c| std::fs::metadata(c).unwrap().len())
        .sum();
    let norm = Normalisation::compute(&chunks, n).unwrap();
    println!(
        "# kernel: n {n}, connected {}, nnz {nnz} ({:.2}%), {} chunks, {:.1} MB compressed on disk",
        norm.connected.len(),
        100.0 * nnz as f64 / (n as f64 * n as f64),
        chunks.len(),
        bytes as f64 / 1e6
    );

    if want("matvec") {
        let disk = ChunkOperator::new(
            chunks.clone(),
            norm.clone(),
            2 * rayon::current_num_threads(),
        );
        let scratch = tempfile::tempdir().unwrap();
        let mapped = SplitOperator::new(
            &chunks,
            &norm,
            Residence::Mapped(scratch.path().to_path_buf()),
            std::sync::Arc::new(medial_stream::cluster::Local),
        )
        .unwrap();
        let mem = load_in_memory(&chunks, &norm).unwrap();
        for b in [1, 8] {
            let td = matvec(&disk, b, common::runs(5));
            let tp = matvec(&mapped, b, common::runs(5));
            let tm = matvec(&mem, b, common::runs(5));
            let rate = |t: &common::Timings| (nnz * b as u64) as f64 / t.median() / 1e6;
            println!(
                "matvec b={b}: chunks streamed {} | mapped scratch {} | memory {} | \
                 throughput vs memory (median): streamed {:.2}x, mapped {:.2}x; M nnz.vec/s: \
                 memory {:.0}, mapped {:.0}, streamed {:.0}",
                td.show(),
                tp.show(),
                tm.show(),
                tm.median() / td.median(),
                tm.median() / tp.median(),
                rate(&tm),
                rate(&tp),
                rate(&td)
            );
        }
    }
    if want("lanczos") {
        let mem = load_in_memory(&chunks, &norm).unwrap();
        lanczos("memory", &mem, cache.as_deref());
    }
    if want("lanczos-disk") {
        let disk = ChunkOperator::new(
            chunks.clone(),
            norm.clone(),
            2 * rayon::current_num_threads(),
        );
        lanczos("disk", &disk, None);
    }
    if want("export") {
        let Some(dir) = cache.as_deref() else {
            println!("# export needs MS_EIGEN_CACHE=DIR");
            return;
        };
        let entries: Vec<ChunkEntry> = chunks
            .iter()
            .map(|c| ChunkEntry::from_meta(c.file_name().unwrap(), &read_chunk_header(c).unwrap()))
            .collect();
        let m = ChunkedMatrix::open(dir, ChunkKind::Full, entries).unwrap();
        let t0 = std::time::Instant::now();
        write_matrix_market(&m, &dir.join("M.mtx"), true).unwrap();
        println!(
            "export: {} written in {:.1} s",
            dir.join("M.mtx").display(),
            t0.elapsed().as_secs_f64()
        );
    }
}
