//! Reader throughput on large generated files (`--ignored`, release builds).

use super::*;
use std::time::Instant;

/// Not a pass/fail test: prints decode throughput for a 2M-point float xyz+normals file
/// from the page cache. Run it optimised:
/// `cargo test --release --lib io::ply::throughput -- --ignored --nocapture`.
#[test]
#[ignore = "throughput report, run in an optimised build"]
fn report_decode_throughput() {
    let n = 2_000_000;
    let pos: Vec<Vec3> = (0..n)
        .map(|i| {
            let t = i as f64 * 1e-3;
            [t.sin(), t.cos(), t * 1e-3]
        })
        .collect();
    let nor: Vec<Vec3> = pos.iter().map(|p| [p[0], p[1], 0.0]).collect();
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("big.ply");
    write_ply(
        &f,
        &PlyData {
            normals: Some(&nor),
            ..PlyData::new(&pos)
        },
    )
    .unwrap();
    let size = std::fs::metadata(&f).unwrap().len() as f64;
    let mb = |secs: f64| size / secs / 1e6;
    let best = |mut run: Box<dyn FnMut()>| {
        run(); // warm the page cache
        (0..5)
            .map(|_| {
                let t = Instant::now();
                run();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let bytes = super::super::load(&f).unwrap();
    let decode = best(Box::new(|| {
        let h = parse_header(&f, &bytes).unwrap();
        let plan = Plan::new(&f, &h.elements[h.vertex]).unwrap();
        let (c, _) = decode_binary::<false>(&f, &bytes, &h, &plan, None).unwrap();
        assert_eq!(c.positions.len(), n);
    }));
    let h = parse_header(&f, &bytes).unwrap();
    let plan = Plan::new(&f, &h.elements[h.vertex]).unwrap();
    let (mut c, _) = decode_binary::<false>(&f, &bytes, &h, &plan, None).unwrap();
    let touch = best(Box::new(|| {
        let mut v = vec![[0.0f64; 3]; 2 * n];
        v.par_chunks_mut(BLOCK)
            .for_each(|c| c.iter_mut().for_each(|p| p[0] = 1.0));
        assert_eq!(v[5][0], 1.0);
    }));
    let m = super::super::load(&f).unwrap();
    let scan = best(Box::new(|| {
        let s: u64 = m
            .par_chunks(1 << 16)
            .map(|c| c.iter().step_by(64).map(|&b| b as u64).sum::<u64>())
            .sum();
        assert!(s > 0);
    }));
    eprintln!("allocate+touch 96 MB: {touch:.3} s; touch mmap: {scan:.3} s");
    let check = best(Box::new(|| {
        validate::check_points(&f, &c.positions, c.normals.as_deref_mut(), |i| {
            i.to_string()
        })
        .unwrap();
    }));
    eprintln!("check_points alone: {check:.3} s");
    let parsed = best(Box::new(|| {
        parse(&f, &bytes).unwrap();
    }));
    let full = best(Box::new(|| {
        crate::io::read_cloud(&f).unwrap();
    }));
    eprintln!(
        "{size:.0} bytes, {} threads: decode {:.0} MB/s ({decode:.3} s), + validation {:.0} \
         MB/s, read_cloud (map, decode, validate, recentre) {:.0} MB/s ({full:.3} s)",
        rayon::current_num_threads(),
        mb(decode),
        mb(parsed),
        mb(full)
    );
}
