//! Engine against the brute-force references, determinism, degenerate inputs, speed.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::reference::{
    brute_force_dub, brute_force_heat, brute_force_heat_dub, brute_force_kernel, brute_force_phi,
};
use super::*;
use crate::config::KernelConfig;
use crate::data::point_set::{add, dist2, norm, scale, Aabb, Vec3};
use crate::data::PointSet;

type Cloud = (Vec<Vec3>, Vec<Vec3>);

fn unit(v: Vec3) -> Vec3 {
    scale(v, 1.0 / norm(v))
}

fn random_unit(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let l = norm(v);
        if l > 0.1 && l < 1.0 {
            return scale(v, 1.0 / l);
        }
    }
}

fn sphere(n: usize, centre: Vec3, radius: f64, rng: &mut ChaCha8Rng) -> Cloud {
    (0..n)
        .map(|_| {
            let u = random_unit(rng);
            (add(centre, scale(u, radius)), u)
        })
        .unzip()
}

fn ellipsoid(n: usize, axes: Vec3, rng: &mut ChaCha8Rng) -> Cloud {
    (0..n)
        .map(|_| {
            let u = random_unit(rng);
            let p = [axes[0] * u[0], axes[1] * u[1], axes[2] * u[2]];
            (p, unit([u[0] / axes[0], u[1] / axes[1], u[2] / axes[2]]))
        })
        .unzip()
}

fn torus(n: usize, big: f64, small: f64, rng: &mut ChaCha8Rng) -> Cloud {
    (0..n)
        .map(|_| {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let b: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let nrm = [b.cos() * a.cos(), b.cos() * a.sin(), b.sin()];
            let p = [
                (big + small * b.cos()) * a.cos(),
                (big + small * b.cos()) * a.sin(),
                small * b.sin(),
            ];
            (p, nrm)
        })
        .unzip()
}

fn two_spheres(n: usize, rng: &mut ChaCha8Rng) -> Cloud {
    let (mut p, mut q) = sphere(n / 2, [-0.6, 0.0, 0.0], 0.5, rng);
    let (p2, q2) = sphere(n - n / 2, [0.5, 0.1, 0.0], 0.35, rng);
    p.extend(p2);
    q.extend(q2);
    (p, q)
}

fn random_cloud(n: usize, rng: &mut ChaCha8Rng) -> Cloud {
    (0..n)
        .map(|_| {
            let p = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ];
            (p, random_unit(rng))
        })
        .unzip()
}

fn diagonal(points: &[Vec3]) -> f64 {
    Aabb::of(points)
        .map(|b| b.diagonal())
        .unwrap_or(1.0)
        .max(1e-9)
}

fn params_for(points: &[Vec3]) -> KernelParams {
    KernelParams::paper(diagonal(points))
}

fn engine<'a>(cloud: &'a Cloud, params: KernelParams) -> KernelEngine<'a> {
    KernelEngine::new(
        KernelInput {
            points: &cloud.0,
            normals: &cloud.1,
        },
        params,
    )
    .unwrap()
}

/// Same sparsity pattern, values within `tol`.
fn assert_same_kernel(got: &[(u32, u32, f64)], want: &[(u32, u32, f64)], tol: f64, what: &str) {
    let gp: Vec<(u32, u32)> = got.iter().map(|t| (t.0, t.1)).collect();
    let wp: Vec<(u32, u32)> = want.iter().map(|t| (t.0, t.1)).collect();
    if gp != wp {
        let extra: Vec<_> = gp.iter().filter(|p| !wp.contains(p)).take(5).collect();
        let missing: Vec<_> = wp.iter().filter(|p| !gp.contains(p)).take(5).collect();
        panic!(
            "{what}: pattern differs ({} vs {} entries); extra {extra:?}, missing {missing:?}",
            gp.len(),
            wp.len()
        );
    }
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g.2 - w.2).abs() <= tol,
            "{what}: φ({},{}) = {} vs brute force {}",
            g.0,
            g.1,
            g.2,
            w.2
        );
    }
}

fn check_against_brute_force(cloud: &Cloud, params: KernelParams, what: &str) -> UpperBlock {
    let e = engine(cloud, params);
    let block = e.evaluate_upper_block(0..cloud.0.len() as u32);
    let want = brute_force_kernel(&cloud.0, &cloud.1, &params);
    assert_same_kernel(&block.triplets(), &want, 1e-9, what);
    let s = block.stats;
    assert_eq!(
        s.evaluated,
        s.coincident
            + s.exterior
            + s.no_intersection
            + s.too_large
            + s.tau_rejected
            + s.early_exit
            + s.below_threshold
            + s.kept,
        "{what}: stats do not add up: {s:?}"
    );
    let n = cloud.0.len() as u64;
    assert_eq!(s.evaluated, n * (n.saturating_sub(1)) / 2, "{what}");
    assert_eq!(s.kept as usize, want.len(), "{what}");
    block
}

#[test]
fn matches_brute_force_on_closed_shapes() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let shapes: Vec<(&str, Cloud)> = vec![
        ("sphere", sphere(200, [0.0; 3], 1.0, &mut rng)),
        ("ellipsoid", ellipsoid(220, [1.0, 0.5, 0.3], &mut rng)),
        ("torus", torus(250, 1.0, 0.3, &mut rng)),
        ("two spheres", two_spheres(240, &mut rng)),
    ];
    for (what, cloud) in &shapes {
        let block = check_against_brute_force(cloud, params_for(&cloud.0), what);
        assert!(block.stats.kept > 0, "{what}: nothing kept");
        // On a sphere every candidate ball is the sphere itself: empty, nothing to cut.
        if *what != "sphere" {
            assert!(block.stats.early_exit > 0, "{what}: no early exit");
        }
    }
}

#[test]
fn matches_brute_force_on_random_clouds_with_random_normals() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for n in [2, 3, 10, 150] {
        let cloud = random_cloud(n, &mut rng);
        check_against_brute_force(&cloud, params_for(&cloud.0), &format!("random {n}"));
    }
}

#[test]
fn matches_brute_force_with_radius_cap() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let cloud = ellipsoid(200, [1.0, 0.6, 0.2], &mut rng);
    let mut p = params_for(&cloud.0);
    p.max_radius = Some(0.3);
    let block = check_against_brute_force(&cloud, p, "capped ellipsoid");
    assert!(block.stats.too_large > 0);
}

#[test]
fn matches_brute_force_after_recentring_far_from_origin() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (pts, nrm) = torus(220, 1.0, 0.35, &mut rng);
    let far: Vec<Vec3> = pts.iter().map(|p| add(*p, [1e6, -2e6, 5e5])).collect();
    let ps = PointSet::from_absolute(far, Some(nrm));
    assert!(ps.origin[0] > 9.9e5);
    let cloud = (
        ps.positions.to_vec(),
        ps.normals.as_deref().unwrap().to_vec(),
    );
    let block = check_against_brute_force(&cloud, params_for(&cloud.0), "recentred torus");
    // And the recentred kernel is the kernel of the shape itself.
    let orig = (pts, cloud.1.clone());
    let base = engine(&orig, params_for(&orig.0)).evaluate_upper_block(0..220);
    let bt = base.triplets();
    let rt = block.triplets();
    let same = bt
        .iter()
        .filter(|t| rt.iter().any(|u| (u.0, u.1) == (t.0, t.1)))
        .count();
    assert!(
        same as f64 >= 0.99 * bt.len() as f64,
        "{same} of {}",
        bt.len()
    );
}

#[test]
fn degenerate_inputs() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    // Coincident points: a sphere with three duplicated points.
    let (mut p, mut n) = sphere(80, [0.0; 3], 1.0, &mut rng);
    for k in [3, 17, 40] {
        p.push(p[k]);
        n.push(n[k]);
    }
    let block = check_against_brute_force(&(p.clone(), n.clone()), params_for(&p), "duplicates");
    assert_eq!(block.stats.coincident, 3);

    // A flat sheet with normals +z: every normal is parallel to every bisecting plane.
    let sheet: Vec<Vec3> = (0..60)
        .map(|_| {
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                0.0,
            ]
        })
        .collect();
    let up = vec![[0.0, 0.0, 1.0]; 60];
    let block =
        check_against_brute_force(&(sheet.clone(), up.clone()), params_for(&sheet), "sheet");
    assert_eq!(block.stats.no_intersection, 60 * 59 / 2);
    assert_eq!(block.nnz(), 0);

    // Two parallel sheets facing away from each other: a thin plate.
    let mut plate = sheet.clone();
    let mut pn = up.clone();
    for q in &sheet {
        plate.push([q[0] + 0.013, q[1] - 0.007, -0.1]);
        pn.push([0.0, 0.0, -1.0]);
    }
    let block = check_against_brute_force(&(plate.clone(), pn), params_for(&plate), "plate");
    assert!(block.stats.kept > 0);

    // Collinear points, with normals across the line and random ones.
    let line: Vec<Vec3> = (0..50).map(|k| [k as f64 * 0.02 - 0.5, 0.0, 0.0]).collect();
    let across: Vec<Vec3> = (0..50)
        .map(|k| {
            if k % 2 == 0 {
                [0.0, 1.0, 0.0]
            } else {
                unit([0.0, -1.0, 0.3])
            }
        })
        .collect();
    check_against_brute_force(&(line.clone(), across), params_for(&line), "line across");
    let random: Vec<Vec3> = (0..50).map(|_| random_unit(&mut rng)).collect();
    check_against_brute_force(&(line.clone(), random), params_for(&line), "line random");

    // Two points only, facing each other's backs: one ball, nothing inside.
    let two = (
        vec![[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]],
        vec![[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]],
    );
    let block = check_against_brute_force(&two, params_for(&two.0), "two points");
    assert_eq!(block.triplets().len(), 1);
    assert!((block.vals[0] - 1.0).abs() < 1e-12);

    // One point and none.
    let one = (vec![[0.0; 3]], vec![[1.0, 0.0, 0.0]]);
    let e = engine(&one, KernelParams::paper(1.0));
    assert_eq!(e.evaluate_upper_block(0..1).nnz(), 0);
    let none: Cloud = (vec![], vec![]);
    let e = engine(&none, KernelParams::paper(1.0));
    let b = e.evaluate_upper_block(0..0);
    assert_eq!((b.rows(), b.nnz()), (0, 0));
}

#[test]
fn bad_input_is_an_error() {
    let p = vec![[0.0; 3], [1.0, 0.0, 0.0]];
    let params = KernelParams::paper(1.0);
    let short = vec![[1.0, 0.0, 0.0]];
    assert!(KernelEngine::new(
        KernelInput {
            points: &p,
            normals: &short
        },
        params
    )
    .is_err());
    let zero = vec![[1.0, 0.0, 0.0], [0.0; 3]];
    let e = KernelEngine::new(
        KernelInput {
            points: &p,
            normals: &zero,
        },
        params,
    )
    .unwrap_err();
    assert!(e.to_string().contains("normal 1"), "{e}");
    let nan = vec![[0.0; 3], [f64::NAN, 0.0, 0.0]];
    let ok = vec![[1.0, 0.0, 0.0]; 2];
    let e = KernelEngine::new(
        KernelInput {
            points: &nan,
            normals: &ok,
        },
        params,
    )
    .unwrap_err();
    assert!(e.to_string().contains("point 1"), "{e}");
    let mut bad = params;
    bad.sigma_e = 0.0;
    let e = KernelEngine::new(
        KernelInput {
            points: &p,
            normals: &ok,
        },
        bad,
    )
    .unwrap_err();
    assert!(e.to_string().contains("kernel.sigma_e"), "{e}");
    assert!(KernelParams::from_config(&KernelConfig::default(), 0.0).is_err());
}

#[test]
fn phi_pair_is_symmetric_and_agrees_with_blocks() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let cloud = torus(150, 1.0, 0.4, &mut rng);
    let e = engine(&cloud, params_for(&cloud.0));
    let block = e.evaluate_upper_block(0..150);
    for (i, j, phi) in block.triplets() {
        assert_eq!(e.phi_pair(i, j).kept_phi(), Some(phi));
        assert_eq!(e.phi_pair(j, i).kept_phi(), Some(phi));
    }
}

/// Split `0..n` into blocks at the given cut points.
fn blocks_of(n: u32, cuts: &[u32]) -> Vec<std::ops::Range<u32>> {
    let mut c: Vec<u32> = cuts.iter().map(|&x| x % (n + 1)).collect();
    c.push(0);
    c.push(n);
    c.sort_unstable();
    c.dedup();
    c.windows(2).map(|w| w[0]..w[1]).collect()
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    /// The early exit never drops a pair whose brute-force φ reaches the threshold, and never
    /// changes a kept value.
    #[test]
    fn early_exit_never_drops_a_kept_pair(seed in 0u64..10_000, n in 20usize..90, shape in 0u8..3) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cloud = match shape {
            0 => torus(n, 1.0, 0.3, &mut rng),
            1 => ellipsoid(n, [1.0, 0.4, 0.7], &mut rng),
            _ => random_cloud(n, &mut rng),
        };
        let params = params_for(&cloud.0);
        let e = engine(&cloud, params);
        for i in 0..n {
            for j in i + 1..n {
                let want = brute_force_phi(&cloud.0, &cloud.1, i, j, &params);
                let got = e.phi_pair(i as u32, j as u32);
                match (want, got) {
                    (Some(w), PairOutcome::Kept { phi, .. }) => {
                        prop_assert!(w >= params.threshold && (w - phi).abs() <= 1e-9)
                    }
                    (Some(w), PairOutcome::EarlyExit { .. } | PairOutcome::TauRejected(_)
                        | PairOutcome::BelowThreshold { .. }) => {
                        prop_assert!(w < params.threshold, "({i},{j}) dropped, φ = {w}")
                    }
                    (None, PairOutcome::Exterior | PairOutcome::NoIntersection
                        | PairOutcome::Coincident) => {}
                    (w, g) => prop_assert!(false, "({i},{j}): brute {w:?}, engine {g:?}"),
                }
            }
        }
    }

    /// Blocks and thread counts change nothing: entries, DUB sums and statistics are
    /// bit-identical for any split of the rows, on 1 or 2 threads.
    #[test]
    fn output_is_identical_for_any_block_split_and_thread_count(
        seed in 0u64..10_000, cuts in prop::collection::vec(0u32..400, 0..6),
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cloud = two_spheres(300, &mut rng);
        let e = engine(&cloud, params_for(&cloud.0));
        let whole = in_pool(1, || e.evaluate_upper_block(0..300));
        let parts: Vec<UpperBlock> = in_pool(2, || {
            blocks_of(300, &cuts).into_iter().map(|r| e.evaluate_upper_block(r)).collect()
        });
        let joined: Vec<(u32, u32, f64)> = parts.iter().flat_map(|b| b.triplets()).collect();
        let wt = whole.triplets();
        prop_assert_eq!(joined.len(), wt.len());
        for (a, b) in joined.iter().zip(&wt) {
            prop_assert!(a.0 == b.0 && a.1 == b.1 && a.2.to_bits() == b.2.to_bits());
        }
        let stats = parts.iter().fold(PairStats::default(), |s, b| s + b.stats);
        prop_assert_eq!(stats, whole.stats);
        let mut t1 = DubTotals::new(300, e.dub_scale());
        t1.add_block(&whole.dub_rows, &whole.dub_partners);
        let mut t2 = DubTotals::new(300, e.dub_scale());
        for b in parts.iter().rev() {
            t2.add_block(&b.dub_rows, &b.dub_partners);
        }
        prop_assert_eq!(t1.rows(), t2.rows());
    }
}

/// The AVX2 row walks give the bytes of the baseline ones, in both pair modes (on a
/// processor without AVX2 there is only one unit and nothing to compare).
#[test]
fn the_wide_unit_gives_the_baseline_bytes() {
    if !super::eval::wide::detected() {
        return;
    }
    for seed in 0..6u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let cloud = two_spheres(400, &mut rng);
        let mut params = params_for(&cloud.0);
        if seed % 2 == 1 {
            params.pairs = PairSelection::Local {
                factor: 1.25,
                max_ball: 4.0,
                huge_cos: super::local::HUGE_COS,
            };
        }
        let e = engine(&cloud, params);
        let plain = e.evaluate_upper_block_on(0..400, false);
        let wide = e.evaluate_upper_block_on(0..400, true);
        assert!(plain.nnz() > 100, "seed {seed}: {} entries", plain.nnz());
        assert_eq!(plain.cols, wide.cols, "seed {seed}");
        assert_eq!(plain.row_ptr, wide.row_ptr, "seed {seed}");
        let bits = |b: &UpperBlock| b.vals.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&plain), bits(&wide), "seed {seed}");
        assert_eq!(plain.stats, wide.stats, "seed {seed}");
        assert_eq!(plain.dub_rows.rows, wide.dub_rows.rows, "seed {seed}");
        assert_eq!(plain.dub_partners, wide.dub_partners, "seed {seed}");
    }
}

#[test]
fn dub_sums_match_plain_weighted_means() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let cloud = two_spheres(200, &mut rng);
    let mut params = params_for(&cloud.0);
    params.dub_max_radius = 0.45;
    let e = engine(&cloud, params);
    let mut totals = DubTotals::new(200, e.dub_scale());
    for r in blocks_of(200, &[37, 101, 150]) {
        let b = e.evaluate_upper_block(r);
        assert!(b.dub_partners.windows(2).all(|w| w[0].0 < w[1].0));
        totals.add_block(&b.dub_rows, &b.dub_partners);
    }
    let want = brute_force_dub(&cloud.0, &cloud.1, &params);
    let got = totals.balls();
    let some = assert_same_balls(&got, &want);
    assert!(got.iter().flatten().all(|&(_, r)| r <= 0.45 + 1e-12));
    // The small sphere (rows 100..) has radius 0.35 < cap: every row has a ball; the big
    // one's own balls (r = 0.5) are over the cap.
    assert!(
        got[100..].iter().all(|g| g.is_some()) && some >= 100,
        "{some}"
    );
}

/// Per row: both have a ball, equal to 1e-9 in centre and radius, or neither has one.
/// Returns how many rows have a ball.
fn assert_same_balls(got: &[Option<(Vec3, f64)>], want: &[Option<(Vec3, f64)>]) -> usize {
    assert_eq!(got.len(), want.len());
    let mut some = 0;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        match (g, w) {
            (Some((gc, gr)), Some((wc, wr))) => {
                some += 1;
                assert!(
                    dist2(*gc, *wc).sqrt() < 1e-9 && (gr - wr).abs() < 1e-9,
                    "row {i}"
                );
            }
            (None, None) => {}
            _ => panic!("row {i}: {g:?} vs {w:?}"),
        }
    }
    some
}

#[test]
fn heat_kernel_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let cloud = torus(400, 1.0, 0.3, &mut rng);
    let cfg = KernelConfig {
        heat_sigma_p: 0.05,
        ..KernelConfig::default()
    };
    let params = HeatParams::from_config(&cfg, diagonal(&cloud.0)).unwrap();
    let input = KernelInput {
        points: &cloud.0,
        normals: &cloud.1,
    };
    let e = HeatEngine::new(input, params).unwrap();
    let whole = e.evaluate_upper_block(0..400);
    let want = brute_force_heat(&cloud.0, &cloud.1, &params);
    assert!(want.len() > 400);
    assert_same_kernel(&whole.triplets(), &want, 1e-12, "heat");
    // DUB sums: eq. 9 with the heat kernel weighting each pair's candidate ball.
    let mut totals = DubTotals::new(400, e.dub_scale());
    totals.add_block(&whole.dub_rows, &whole.dub_partners);
    let want_balls = brute_force_heat_dub(&cloud.0, &cloud.1, &params);
    let some = assert_same_balls(&totals.balls(), &want_balls);
    assert!(some > 300, "{some} rows with a heat DUB ball");
    let parts: Vec<(u32, u32, f64)> = in_pool(2, || {
        blocks_of(400, &[13, 200, 201])
            .into_iter()
            .flat_map(|r| e.evaluate_upper_block(r).triplets())
            .collect()
    });
    assert_eq!(parts, whole.triplets());
}

#[test]
fn local_mode_evaluates_exactly_the_partner_pairs() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let cloud = two_spheres(300, &mut rng);
    let diag = diagonal(&cloud.0);
    let cfg = KernelConfig {
        pairs: crate::config::PairMode::Local,
        ..KernelConfig::default()
    };
    let params = KernelParams::from_config(&cfg, diag).unwrap();
    let e = engine(&cloud, params);
    let radii = e.local_radii().unwrap().to_vec();
    let block = e.evaluate_upper_block(0..300);
    let rule = local::PartnerRule::new(cfg.local_factor, diag);
    let full = brute_force_kernel(&cloud.0, &cloud.1, &params);
    let (p, q) = (&cloud.0, &cloud.1);
    let want: Vec<(u32, u32, f64)> = full
        .iter()
        .copied()
        .filter(|&(i, j, _)| {
            let (i, j) = (i as usize, j as usize);
            rule.admits(p[i], q[i], radii[i], p[j], q[j], radii[j])
        })
        .collect();
    assert_same_kernel(&block.triplets(), &want, 1e-9, "local");
    let n = 300u64;
    assert!(block.stats.evaluated < n * (n - 1) / 2);
    // The two spheres (radii 0.5, 0.35) bound their soft balls.
    for (i, &r) in radii.iter().enumerate() {
        let own = if i < 150 { 0.5 } else { 0.35 };
        assert!(r > 0.9 * own && r < 2.0 * own, "R_{i} = {r}");
    }
    // Mass kept against the full kernel.
    let kept: f64 = want.iter().map(|t| t.2).sum();
    let total: f64 = full.iter().map(|t| t.2).sum();
    assert!(kept > 0.9 * total, "{kept} of {total}");
}

/// Scale mode against the exact kernel on a flat, a curved and a random cloud: exactly the
/// pairs the partner rule admits, whichever kind (near or huge-ball) admits them.
#[test]
fn local_mode_pattern_on_varied_clouds() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let plate: Cloud = (0..200)
        .map(|k| {
            let z = if k % 2 == 0 { 0.0 } else { 0.08 };
            let n = if k % 2 == 0 {
                [0.0, 0.0, -1.0]
            } else {
                [0.0, 0.0, 1.0]
            };
            let tilt = rng.random_range(-0.05..0.05);
            (
                [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), z],
                unit(add(n, [tilt, 0.0, 0.0])),
            )
        })
        .unzip();
    let mut clouds = vec![
        plate,
        ellipsoid(250, [1.0, 0.5, 0.3], &mut rng),
        random_cloud(150, &mut rng),
    ];
    clouds.push(torus(250, 1.0, 0.3, &mut rng));
    for (k, cloud) in clouds.iter().enumerate() {
        let diag = diagonal(&cloud.0);
        let cfg = KernelConfig {
            pairs: crate::config::PairMode::Local,
            ..KernelConfig::default()
        };
        let params = KernelParams::from_config(&cfg, diag).unwrap();
        let e = engine(cloud, params);
        let radii = e.local_radii().unwrap().to_vec();
        let rule = local::PartnerRule::new(cfg.local_factor, diag);
        let (p, q) = (&cloud.0, &cloud.1);
        let want: Vec<(u32, u32, f64)> = brute_force_kernel(p, q, &params)
            .into_iter()
            .filter(|&(i, j, _)| {
                let (i, j) = (i as usize, j as usize);
                rule.admits(p[i], q[i], radii[i], p[j], q[j], radii[j])
            })
            .collect();
        let got = e.evaluate_upper_block(0..p.len() as u32);
        assert_same_kernel(&got.triplets(), &want, 1e-9, &format!("local cloud {k}"));
    }
}

/// Scale mode keeps ≥ 99% of the exact kernel's mass Σφ on the demo hands (issue 3; the
/// near bound alone keeps ~98% there: the huge-ball pairs carry the rest).
#[test]
fn local_mode_keeps_99_percent_of_the_mass_on_the_demo_hands() {
    for name in ["hand", "hand-missing"] {
        let s = crate::demo::builtin(name, 1000, 1).unwrap();
        let ps = PointSet::from_absolute(s.points, Some(s.normals));
        let cloud: Cloud = (
            ps.positions.to_vec(),
            ps.normals.as_deref().unwrap().to_vec(),
        );
        let diag = diagonal(&cloud.0);
        let mass = |pairs| {
            let cfg = KernelConfig {
                pairs,
                ..KernelConfig::default()
            };
            let e = engine(&cloud, KernelParams::from_config(&cfg, diag).unwrap());
            let b = e.evaluate_upper_block(0..cloud.0.len() as u32);
            (b.vals.iter().sum::<f64>(), b.stats.evaluated)
        };
        let (exact, all) = mass(crate::config::PairMode::All);
        let (local, some) = mass(crate::config::PairMode::Local);
        assert!(local <= exact * (1.0 + 1e-12), "{name}: {local} > {exact}");
        assert!(
            local >= 0.99 * exact,
            "{name}: kept {:.3}% of Σφ",
            100.0 * local / exact
        );
        assert!(some < all / 3, "{name}: {some} of {all} pairs evaluated");
    }
}

/// The block size derived from a budget leaves the stage within that budget: `min_bytes` of
/// the derived blocks fits, unless the budget cannot even hold the smallest block (then the
/// stage refuses the job before it starts).
#[test]
fn blocks_derived_from_a_budget_fit_that_budget() {
    use super::stage::{block_rows_for, min_bytes};
    for budget_mib in [64u64, 96, 256, 1024, 4096] {
        let budget = budget_mib << 20;
        for n in [4_000usize, 20_000, 100_000, 1_000_000] {
            let rows = block_rows_for(budget, n);
            let need = min_bytes(n, rows);
            assert!(
                need <= budget || rows == 64,
                "budget {budget_mib} MiB, n {n}: {rows} rows need {need} bytes"
            );
        }
    }
}
