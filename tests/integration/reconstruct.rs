//! Reconstruction by parts end to end (issue 5): the demo hand with its finger undersides
//! missing must come out as one watertight genus-0 surface, fingers apart, close to the true
//! solid; and the whole chain must run on the heat kernel too.

use std::path::{Path, PathBuf};

use medial_stream::config::JobConfig;
use medial_stream::data::mesh::Mesh;
use medial_stream::data::point_set::{add, dist2, dot, norm, scale, sub, Vec3};
use medial_stream::demo;
use medial_stream::eval;
use medial_stream::io::ply::read_mesh;
use medial_stream::pipeline::{job, RunOptions};

fn run(dir: &Path, sets: &[&str]) -> PathBuf {
    let run = dir.join("run");
    let mut all: Vec<String> = vec![format!("job.run_dir=\"{}\"", run.display())];
    all.extend(sets.iter().map(|s| s.to_string()));
    let (cfg, source) = JobConfig::load(None, &all).unwrap();
    let opts = RunOptions {
        force: false,
        quiet: true,
    };
    job::run(&cfg, &source, &opts).unwrap();
    run
}

/// The demo job (config/demo.toml) at a coarser grid, so a debug build runs it in seconds.
const HAND: &[&str] = &[
    "job.input=builtin:hand-missing",
    "job.seed=1",
    "ingest.builtin_points=3000",
    "kernel.max_radius=0.5",
    "eigen.count=60",
    "segment.parts=6",
    "reconstruct.voxel=0.008",
];

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: Vec3, a: Vec3, b: Vec3) -> f64 {
    let ab = sub(b, a);
    let s = (dot(sub(p, a), ab) / dot(ab, ab)).clamp(0.0, 1.0);
    norm(sub(p, add(a, scale(ab, s))))
}

/// Points of the mesh (vertices and face centroids) that lie in the slab between two
/// neighbouring fingers (`|z|` below the finger radius, `x` between the two finger surfaces),
/// away from both by more than a quarter of the gap, above the palm: where a bridge would be.
fn points_between_fingers(mesh: &Mesh) -> usize {
    let fingers = demo::hand_fingers();
    let quarter = 0.25 * demo::HAND_FINGER_GAP;
    let centroids = (0..mesh.faces.len()).map(|f| {
        let [a, b, c] = mesh.triangle(f);
        scale(add(add(a, b), c), 1.0 / 3.0)
    });
    let palm_top = fingers[0].0[1] + 0.12 + 0.02;
    mesh.vertices
        .iter()
        .copied()
        .chain(centroids)
        .filter(|&p| {
            fingers.windows(2).any(|w| {
                let (fa, fb) = (w[0], w[1]);
                let (lo, hi) = (fa.0[0].min(fb.0[0]), fa.0[0].max(fb.0[0]));
                let tip = fa.1[1].min(fb.1[1]);
                p[0] > lo + fa.2 + quarter
                    && p[0] < hi - fb.2 - quarter
                    && p[2].abs() < fa.2
                    && p[1] > palm_top
                    && p[1] < tip
                    && segment_distance(p, fa.0, fa.1) > fa.2 + quarter
                    && segment_distance(p, fb.0, fb.1) > fb.2 + quarter
            })
        })
        .count()
}

#[test]
fn missing_data_hand_becomes_one_watertight_genus_zero_surface_close_to_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let run = run(dir.path(), HAND);
    assert_watertight_hand_close_to_the_truth(&run);
}

/// The same with the trusted balls as the Poisson solve's prior on their contacts alone
/// (`reconstruct.free_space = "off"`; the demo hand has no scanner, and its normals face every
/// way, so by default no line of sight vouches for the prior): the demo hand's balls sit
/// inside its fingers, so the prior must complete the undersides as well as the plain solve
/// does, and the report must say it trusted balls.
#[test]
fn the_ball_prior_also_gives_a_watertight_hand_close_to_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut sets = HAND.to_vec();
    sets.push("reconstruct.free_space=\"off\"");
    let run = run(dir.path(), &sets);
    assert_watertight_hand_close_to_the_truth(&run);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let poisson = &report["stages"]["reconstruct"]["poisson"];
    assert!(poisson["trusted_balls"].as_u64().unwrap() > 0, "{poisson}");
}

/// One closed genus-0 piece, fingers apart, within 1 % of the diagonal of the true solid, with
/// the `part` and `segment` vertex properties.
fn assert_watertight_hand_close_to_the_truth(run: &Path) {
    let mesh = read_mesh(&run.join("09-reconstruct/mesh.ply")).unwrap();
    assert!(
        mesh.edge_manifold_report().is_closed_oriented_manifold(),
        "{:?}",
        mesh.edge_manifold_report()
    );
    assert_eq!(mesh.components().count, 1, "components");
    assert_eq!(mesh.genus(), vec![Some(0)], "genus");
    assert_eq!(points_between_fingers(&mesh), 0, "mesh bridges two fingers");
    let (chamfer, diag) = chamfer_to_hand(&mesh);
    assert!(
        chamfer <= 0.01 * diag,
        "Chamfer {chamfer:.5} > 1% of diagonal {diag:.3}"
    );
    let cloud = medial_stream::io::read_cloud(&run.join("09-reconstruct/mesh.ply")).unwrap();
    let names: Vec<&str> = cloud.scalars.iter().map(|(n, _)| n.as_str()).collect();
    assert!(
        names.contains(&"part") && names.contains(&"segment"),
        "{names:?}"
    );
}

/// Symmetric Chamfer distance from `mesh` to the demo hand's true solid (mesh → truth by the
/// solid's signed distance, truth → mesh from samples of the complete hand) and the hand's
/// bounding-box diagonal.
fn chamfer_to_hand(mesh: &Mesh) -> (f64, f64) {
    let (truth, _) = demo::sample_surface("hand", 20_000, 3);
    let lo = truth.iter().fold([f64::MAX; 3], |m, p| {
        std::array::from_fn(|a| m[a].min(p[a]))
    });
    let hi = truth.iter().fold([f64::MIN; 3], |m, p| {
        std::array::from_fn(|a| m[a].max(p[a]))
    });
    let on_mesh = eval::sample_mesh(mesh, 20_000, 5);
    let mesh_to_truth = on_mesh
        .iter()
        .map(|&p| demo::signed_distance("hand", p).abs())
        .sum::<f64>()
        / on_mesh.len() as f64;
    let d = eval::point_to_mesh_distances(&truth, mesh);
    (
        mesh_to_truth + d.iter().sum::<f64>() / d.len() as f64,
        dist2(lo, hi).sqrt(),
    )
}

/// Refinement must never make the mesh worse (issue 13): on the hand with its undersides
/// missing, the refined mesh of `surface = "balls"` is closer to the true solid than the union
/// of balls it starts from, and its area is within a few percent of the true surface's (a
/// fine isosurface of the solid's signed distance).
#[test]
fn refinement_brings_the_mesh_closer_and_keeps_the_area() {
    let dir = tempfile::tempdir().unwrap();
    let area_and_chamfer = |extra: &[&str]| {
        let mut sets = HAND.to_vec();
        sets.push("reconstruct.surface=\"balls\"");
        sets.extend_from_slice(extra);
        let run = run(dir.path(), &sets);
        let mesh = read_mesh(&run.join("09-reconstruct/mesh.ply")).unwrap();
        (mesh.area(), chamfer_to_hand(&mesh).0)
    };
    let (refined_area, refined) = area_and_chamfer(&[]);
    let (union_area, union) = area_and_chamfer(&["reconstruct.refine_iterations=0"]);
    let (samples, _) = demo::sample_surface("hand", 20_000, 3);
    let lo = samples.iter().fold([f64::MAX; 3], |m, p| {
        std::array::from_fn(|a| m[a].min(p[a] - 0.03))
    });
    let hi = samples.iter().fold([f64::MIN; 3], |m, p| {
        std::array::from_fn(|a| m[a].max(p[a] + 0.03))
    });
    let truth = medial_stream::stages::reconstruct::isosurface::extract(
        &|p: Vec3| demo::signed_distance("hand", p),
        lo,
        hi,
        0.01,
        16,
    )
    .unwrap();
    let truth_area = truth.area();
    assert!(
        refined < union,
        "refined Chamfer {refined:.5} not below the union's {union:.5}"
    );
    let ratio = refined_area / truth_area;
    assert!(
        (0.9..=1.1).contains(&ratio),
        "refined area {refined_area:.4} vs true {truth_area:.4} (union {union_area:.4})"
    );
}

/// The same job on the heat kernel of Öztireli et al. runs through every stage, and shows
/// why the medial kernel exists: its parts leak across the finger gap and the union of their
/// balls (`surface = "balls"`) bridges the fingers (which also shows the bridge check can
/// fail).
#[test]
fn the_whole_chain_runs_on_the_heat_kernel_and_bridges_the_fingers() {
    let dir = tempfile::tempdir().unwrap();
    let mut sets = HAND.to_vec();
    sets.push("kernel.kind=heat");
    sets.push("reconstruct.surface=\"balls\"");
    let run = run(dir.path(), &sets);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let rec = &report["stages"]["reconstruct"];
    assert!(rec["closed_manifold"].as_bool().unwrap(), "{rec}");
    assert!(rec["balls"].as_u64().unwrap() > 0);
    let mesh = read_mesh(&run.join("09-reconstruct/mesh.ply")).unwrap();
    assert_eq!(mesh.faces.len() as u64, rec["faces"].as_u64().unwrap());
    assert!(
        points_between_fingers(&mesh) > 0,
        "the heat kernel's mesh keeps the fingers apart"
    );
}

/// A single view of the ellipsoid `x²/a² + y²/a² + z²/c² = 1` from far up the z axis: the
/// points of an even lattice on it whose normal is within 80° of the line of sight (the
/// simulated scans' grazing limit), with their outward normals, written as a binary PLY.
/// Returns the path.
fn write_one_view(dir: &Path, a: f64, c: f64, n: usize) -> PathBuf {
    let eye = [0.0, 0.0, 100.0];
    let (mut points, mut normals) = (vec![], vec![]);
    for u in demo::fibonacci_sphere(n) {
        let p = [a * u[0], a * u[1], c * u[2]];
        let g = [p[0] / (a * a), p[1] / (a * a), p[2] / (c * c)];
        let nrm = scale(g, 1.0 / norm(g));
        let sight = sub(eye, p);
        if dot(nrm, sight) / norm(sight) > 80f64.to_radians().cos() {
            points.push(p);
            normals.push(nrm);
        }
    }
    write_oriented(&dir.join("one_view.ply"), &points, &normals)
}

/// `points` with `normals` written as a binary PLY at `path`; returns the path.
fn write_oriented(path: &Path, points: &[Vec3], normals: &[Vec3]) -> PathBuf {
    let mut data = medial_stream::io::ply::PlyData::new(points);
    data.normals = Some(normals);
    medial_stream::io::ply::write_ply(path, &data).unwrap();
    path.to_path_buf()
}

/// The ellipsoid's mesh error: the mean over the vertices of the first-order distance
/// `|g(p)| / |∇g(p)|` to the surface `g = 0`, and the mesh's area over the true area.
fn ellipsoid_error(mesh: &Mesh, a: f64, c: f64) -> (f64, f64) {
    let distance: f64 = mesh
        .vertices
        .iter()
        .map(|p| {
            let g = (p[0] * p[0] + p[1] * p[1]) / (a * a) + p[2] * p[2] / (c * c) - 1.0;
            let grad = [
                2.0 * p[0] / (a * a),
                2.0 * p[1] / (a * a),
                2.0 * p[2] / (c * c),
            ];
            g.abs() / norm(grad)
        })
        .sum::<f64>()
        / mesh.vertices.len() as f64;
    // An oblate spheroid's area (c < a): 2πa² (1 + (1 − e²) atanh(e) / e), e² = 1 − c²/a².
    let e = (1.0 - c * c / (a * a)).sqrt();
    let area = 2.0 * std::f64::consts::PI * a * a * (1.0 + (1.0 - e * e) * e.atanh() / e);
    (distance, mesh.area() / area)
}

const ONE_VIEW: &[&str] = &[
    "eigen.count=40",
    "segment.parts=4",
    "reconstruct.parts=8",
    "reconstruct.voxel=0.01",
];

/// Runs the default job (with `ONE_VIEW`'s smaller counts) on a single view of the ellipsoid,
/// with `extra` settings; returns the mesh's error and area ratio and the Poisson report.
fn one_view_run(dir: &Path, a: f64, c: f64, extra: &[&str]) -> (f64, f64, serde_json::Value) {
    let input = write_one_view(dir, a, c, 5000);
    let mut sets: Vec<String> = ONE_VIEW.iter().map(|s| s.to_string()).collect();
    sets.push(format!("job.input=\"{}\"", input.display()));
    sets.extend(extra.iter().map(|s| s.to_string()));
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    let run = run(dir, &sets);
    let mesh = read_mesh(&run.join("09-reconstruct/mesh.ply")).unwrap();
    assert!(mesh.edge_manifold_report().is_closed_oriented_manifold());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    let (error, area) = ellipsoid_error(&mesh, a, c);
    (
        error,
        area,
        report["stages"]["reconstruct"]["poisson"].clone(),
    )
}

/// Issue 13: the default job completes the unseen half of a bulky shape from its medial balls.
/// On a single view of a round ellipsoid it estimates the view from the normals, trusts balls,
/// and comes out closer to the truth and nearer its area than the plain solve
/// (`poisson_prior = 0`), which flattens the unseen side.
#[test]
fn a_single_view_of_a_bulky_shape_is_completed_by_its_balls() {
    let (a, c) = (1.0, 0.8);
    let with = tempfile::tempdir().unwrap();
    let (error, area, poisson) = one_view_run(with.path(), a, c, &[]);
    assert_eq!(poisson["views"], "estimated", "{poisson}");
    assert!(poisson["trusted_balls"].as_u64().unwrap() > 0, "{poisson}");
    let without = tempfile::tempdir().unwrap();
    let (plain_error, plain_area, plain) =
        one_view_run(without.path(), a, c, &["reconstruct.poisson_prior=0"]);
    assert_eq!(plain["trusted_balls"], 0, "{plain}");
    assert!(
        error < 0.5 * plain_error,
        "error {error:.4} with the prior, {plain_error:.4} without"
    );
    assert!(
        (area - 1.0).abs() < (plain_area - 1.0).abs() && (0.85..=1.15).contains(&area),
        "area ratio {area:.3} with the prior, {plain_area:.3} without"
    );
}

/// Issue 13: the lines of sight keep the prior from ballooning a thin shape. Seen from above,
/// a disc's largest empty balls hang far below it; the view saw past the disc's rim, so they
/// are not trusted, and the mesh keeps about the disc's area. With the balls trusted on their
/// contacts alone (`free_space = "off"`) the same job balloons, which shows the test can fail.
#[test]
fn lines_of_sight_keep_the_prior_from_ballooning_a_thin_shape() {
    let (a, c) = (1.0, 0.12);
    let dir = tempfile::tempdir().unwrap();
    let (_, area, poisson) = one_view_run(dir.path(), a, c, &[]);
    assert_eq!(poisson["views"], "estimated", "{poisson}");
    assert!(
        poisson["balls_seen_empty"].as_u64().unwrap() > 0,
        "{poisson}"
    );
    assert!((0.8..=1.25).contains(&area), "area ratio {area:.3}");
    let off = tempfile::tempdir().unwrap();
    let (_, off_area, _) = one_view_run(off.path(), a, c, &["reconstruct.free_space=\"off\""]);
    assert!(
        off_area > area + 0.1,
        "area ratio {off_area:.3} without the lines of sight, {area:.3} with them"
    );
}

/// A complete ellipsoid `x²/a² + y²/a² + z²/c² = 1` of `n` points, each moved along its
/// normal by Gaussian noise of deviation `sigma` (seeded), with the true normals, written as a
/// binary PLY. Returns the path.
fn write_noisy_ellipsoid(dir: &Path, a: f64, c: f64, n: usize, sigma: f64) -> PathBuf {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut points, mut normals) = (vec![], vec![]);
    for u in demo::fibonacci_sphere(n) {
        let p = [a * u[0], a * u[1], c * u[2]];
        let g = [p[0] / (a * a), p[1] / (a * a), p[2] / (c * c)];
        let nrm = scale(g, 1.0 / norm(g));
        // Box–Muller.
        let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
        let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        points.push(add(p, scale(nrm, sigma * z)));
        normals.push(nrm);
    }
    write_oriented(&dir.join("noisy.ply"), &points, &normals)
}

/// Issue 13, item 5: the Poisson solve fits the whole cloud, not only the working set. A
/// noisy ellipsoid of 20 000 points is reduced to a working set of 2 000; fitted on every
/// point (merged per half cell), the surface averages the noise over ten times as many points
/// and comes out closer to the truth than fitted on the working set alone
/// (`reconstruct.poisson_points = "working"`), which shows the test can fail.
#[test]
fn the_solve_fits_the_whole_cloud_not_only_the_working_set() {
    let (a, c) = (1.0, 0.7);
    let mut errors = vec![];
    for (points, want) in [("full", "full"), ("working", "working")] {
        let dir = tempfile::tempdir().unwrap();
        let input = write_noisy_ellipsoid(dir.path(), a, c, 20_000, 0.01);
        let mut sets: Vec<String> = ONE_VIEW.iter().map(|s| s.to_string()).collect();
        sets.push(format!("job.input=\"{}\"", input.display()));
        sets.push("sample.size=2000".into());
        sets.push(format!("reconstruct.poisson_points=\"{points}\""));
        let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
        let run = run(dir.path(), &sets);
        let mesh = read_mesh(&run.join("09-reconstruct/mesh.ply")).unwrap();
        assert!(mesh.edge_manifold_report().is_closed_oriented_manifold());
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
        let poisson = &report["stages"]["reconstruct"]["poisson"];
        assert_eq!(poisson["fitted"], want, "{poisson}");
        let fitted = poisson["fitted_points"].as_u64().unwrap();
        if want == "full" {
            assert!(fitted > 10_000, "{poisson}");
        } else {
            assert_eq!(fitted, 2000, "{poisson}");
        }
        let (error, area) = ellipsoid_error(&mesh, a, c);
        // Noise roughens either surface a little (it is fitted, not smoothed away).
        assert!(
            (0.97..=1.06).contains(&area),
            "{points}: area ratio {area:.3}"
        );
        errors.push(error);
    }
    assert!(
        errors[0] < 0.75 * errors[1],
        "error {:.5} fitting the cloud, {:.5} fitting the working set",
        errors[0],
        errors[1]
    );
}

/// Issue 14: the Poisson grid solved by tiles (`reconstruct.poisson_tile`, here forced to
/// tiles of 24 nodes) gives the surface of the whole solve, lines of sight and prior included:
/// the same error against the true ellipsoid and the same area to a fraction of a cell.
#[test]
fn a_grid_solved_by_tiles_gives_the_whole_grids_surface() {
    let (a, c) = (1.0, 0.8);
    let whole = tempfile::tempdir().unwrap();
    let (we, wa, wp) = one_view_run(whole.path(), a, c, &["reconstruct.poisson_tile=\"off\""]);
    assert!(wp.get("tiles").is_none(), "{wp}");
    let tiled = tempfile::tempdir().unwrap();
    let (te, ta, tp) = one_view_run(tiled.path(), a, c, &["reconstruct.poisson_tile=24"]);
    assert!(tp["tiles"]["tiles"].as_u64().unwrap() >= 27, "{tp}");
    assert_eq!(tp["views"], "estimated", "{tp}");
    // A cell is 0.01 of the diagonal of the seen half (2 × 2 × 0.8): about 0.029.
    assert!(
        (te - we).abs() < 0.003,
        "error: tiled {te:.5}, whole {we:.5}"
    );
    assert!(
        (ta - wa).abs() < 0.01,
        "area ratio: tiled {ta:.4}, whole {wa:.4}"
    );
}

/// Issue 13: in the scan's shadow nothing is known, so the prior pulls the surface in only
/// through space a view saw empty (`poisson_shadow = "free"`, the default), and the shadow
/// off the trusted balls is left to the fit. On a single view of a round ellipsoid that frees
/// more than three times the nodes of `"outside"` (pulled in everywhere off the trusted balls)
/// and still completes the shape. Here the balls fill the ellipsoid exactly, so `"outside"` is
/// closer still (0.014 against 0.026); on real single views, whose balls miss thin parts, the
/// free shadow is the better guess (docs/reconstruction.md).
#[test]
fn the_shadow_of_a_single_view_is_left_to_the_fit() {
    let (a, c) = (1.0, 0.8);
    let free = tempfile::tempdir().unwrap();
    let (error, area, poisson) = one_view_run(free.path(), a, c, &[]);
    let outside = tempfile::tempdir().unwrap();
    let (_, _, out) = one_view_run(
        outside.path(),
        a,
        c,
        &["reconstruct.poisson_shadow=\"outside\""],
    );
    let (freed, pulled) = (
        poisson["unpulled_nodes"].as_u64().unwrap(),
        out["unpulled_nodes"].as_u64().unwrap(),
    );
    assert!(freed > 3 * pulled, "{poisson} / {out}");
    assert!(error < 0.04, "error {error:.4}");
    assert!((0.95..=1.08).contains(&area), "area ratio {area:.3}");
}
