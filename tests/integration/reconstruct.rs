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

/// The same with the trusted balls as the Poisson solve's prior (`reconstruct.poisson_prior`):
/// the demo hand's balls sit inside its fingers, so the prior must complete the undersides as
/// well as the plain solve does, and the report must say it trusted balls.
#[test]
fn the_ball_prior_also_gives_a_watertight_hand_close_to_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut sets = HAND.to_vec();
    sets.push("reconstruct.poisson_prior=4");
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
