//! `medial-stream compare`: topology, sampled distances, F-score, normal consistency, area
//! ratio and self-intersections of meshes the test writes.

use std::path::Path;

use crate::cli::run_in;

/// The cube `[0.5 − s/2, 0.5 + s/2]³` as an ascii PLY of six outward quads, minus the last
/// `drop` of them.
fn cube_ply(path: &Path, s: f64, drop: usize) {
    cube_and_sheet_ply(path, s, drop, None);
}

/// [`cube_ply`], plus (with `sheet = Some(z)`) a triangle of three vertices of its own in the
/// plane of height `z` that covers the cube's cross-section.
fn cube_and_sheet_ply(path: &Path, s: f64, drop: usize, sheet: Option<f64>) {
    let mut vertices = String::new();
    for i in 0..8usize {
        let c = [i & 1, (i >> 1) & 1, (i >> 2) & 1].map(|b| 0.5 + s * (b as f64 - 0.5));
        vertices += &format!("{} {} {}\n", c[0], c[1], c[2]);
    }
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut faces = String::new();
    for q in &quads[..6 - drop] {
        faces += &format!("4 {} {} {} {}\n", q[0], q[1], q[2], q[3]);
    }
    let (mut nv, mut nf) = (8, 6 - drop);
    if let Some(z) = sheet {
        vertices += &format!("-10 -10 {z}\n10 -10 {z}\n0 10 {z}\n");
        faces += "3 8 9 10\n";
        nv += 3;
        nf += 1;
    }
    let header = format!(
        "ply\nformat ascii 1.0\ncomment written by the compare test\nelement vertex {nv}\n\
         property double x\nproperty double y\nproperty double z\nelement face {nf}\n\
         property list uchar int vertex_indices\nend_header\n"
    );
    std::fs::write(path, header + &vertices + &faces).unwrap();
}

#[test]
fn nested_cubes_as_json() {
    let dir = tempfile::tempdir().unwrap();
    cube_ply(&dir.path().join("inner.ply"), 1.0, 0);
    cube_ply(&dir.path().join("outer.ply"), 1.2, 0);
    let o = run_in(
        dir.path(),
        &[
            "compare",
            "inner.ply",
            "outer.ply",
            "--samples",
            "5000",
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for side in ["mesh", "reference"] {
        let s = &v[side]["summary"];
        assert_eq!(s["vertices"], 8, "{v}");
        assert_eq!(s["faces"], 12, "{v}");
        assert_eq!(s["components"], 1, "{v}");
        assert_eq!(s["genus"], serde_json::json!([0]), "{v}");
        assert_eq!(s["closed_manifold"], true, "{v}");
    }
    let f = |x: &serde_json::Value| x.as_f64().unwrap();
    let d = &v["distance"];
    // Every point of the inner cube is 0.1 from the outer one; the outer corners are 0.1·√3
    // from the inner cube.
    assert!((f(&d["mean_a_to_b"]) - 0.1).abs() < 1e-9, "{v}");
    assert!((f(&d["max_a_to_b"]) - 0.1).abs() < 1e-9, "{v}");
    let mean_ba = f(&d["mean_b_to_a"]);
    assert!(mean_ba > 0.1 && mean_ba < 0.1 * 3f64.sqrt(), "{v}");
    assert!((f(&d["chamfer"]) - (0.1 + mean_ba)).abs() < 1e-12, "{v}");
    let hausdorff = f(&d["hausdorff"]);
    assert!(
        hausdorff > 0.15 && hausdorff <= 0.1 * 3f64.sqrt() + 1e-12,
        "{v}"
    );
    let diag = 1.2 * 3f64.sqrt();
    assert!((f(&v["reference_diagonal"]) - diag).abs() < 1e-12, "{v}");
    assert!(
        (f(&v["hausdorff_percent"]) - 100.0 * hausdorff / diag).abs() < 1e-9,
        "{v}"
    );
    assert!(
        (f(&v["chamfer_percent"]) - 100.0 * f(&d["chamfer"]) / diag).abs() < 1e-9,
        "{v}"
    );
    // τ defaults to 1 % of the reference diagonal, less than the 0.1 between the cubes.
    let tau = f(&v["fscore_threshold"]);
    assert!((tau - 0.01 * diag).abs() < 1e-15, "{v}");
    assert_eq!(f(&v["fscore_threshold_fraction"]), 0.01, "{v}");
    for key in ["precision", "recall", "fscore"] {
        assert_eq!(f(&v[key]), 0.0, "{key}: {v}");
    }
    // Every inner face is parallel to the nearest outer one; from the outer cube's corner
    // regions the nearest inner point is an edge or vertex, and the face attaining it may
    // be a perpendicular one.
    let n = &v["normals"];
    assert!((f(&n["abs_a_to_b"]) - 1.0).abs() < 1e-12, "{v}");
    assert!((f(&n["signed_a_to_b"]) - 1.0).abs() < 1e-12, "{v}");
    let nc = f(&v["normal_consistency"]);
    assert!(
        (nc - 0.5 * (1.0 + f(&n["abs_b_to_a"]))).abs() < 1e-15,
        "{v}"
    );
    assert!(nc > 0.5 && nc <= 1.0, "{v}");
    assert!(f(&v["normal_consistency_signed"]) <= nc + 1e-15, "{v}");
    assert!((f(&v["area_ratio"]) - 1.0 / 1.44).abs() < 1e-12, "{v}");
    assert_eq!(v["self_intersections"], 0, "{v}");
    assert_eq!(v["self_intersecting_faces"], 0, "{v}");
}

#[test]
fn fscore_threshold_option() {
    let dir = tempfile::tempdir().unwrap();
    cube_ply(&dir.path().join("inner.ply"), 1.0, 0);
    cube_ply(&dir.path().join("outer.ply"), 1.2, 0);
    // τ = 0.12: every inner point is within; of each outer face (side 1.2), the unit square
    // over the inner face, four strips 1 × r and four quarter discs of radius r, with
    // r² = τ² − 0.1².
    let diag = 1.2 * 3f64.sqrt();
    let tau = 0.12f64;
    let fraction = format!("{}", tau / diag);
    let n = 5000;
    let o = run_in(
        dir.path(),
        &[
            "compare",
            "inner.ply",
            "outer.ply",
            "--samples",
            &n.to_string(),
            "--fscore-threshold",
            &fraction,
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let f = |k: &str| v[k].as_f64().unwrap();
    assert!((f("fscore_threshold") - tau).abs() < 1e-15, "{v}");
    assert_eq!(f("precision"), 1.0, "{v}");
    let r = (tau * tau - 0.01).sqrt();
    let want = (1.0 + 4.0 * r + std::f64::consts::PI * r * r) / 1.44;
    let sigma = (want * (1.0 - want) / n as f64).sqrt();
    assert!((f("recall") - want).abs() < 5.0 * sigma, "{v}");
    let recall = f("recall");
    assert!(
        (f("fscore") - 2.0 * recall / (1.0 + recall)).abs() < 1e-15,
        "{v}"
    );
    for bad in ["0", "-0.1", "nan"] {
        let o = run_in(
            dir.path(),
            &[
                "compare",
                "inner.ply",
                "outer.ply",
                &format!("--fscore-threshold={bad}"),
            ],
        );
        assert_eq!(o.status.code(), Some(2), "{bad}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--fscore-threshold"), "{bad}: {err}");
    }
}

#[test]
fn self_intersections_of_a_cube_cut_by_a_sheet() {
    let dir = tempfile::tempdir().unwrap();
    cube_ply(&dir.path().join("cube.ply"), 1.0, 0);
    // Through the middle the sheet cuts the eight side triangles; in the top face's plane it
    // also overlaps the top face's two triangles (the side ones touch it along their top
    // edges or corners).
    for (z, pairs, faces) in [("0.5", 8, 9), ("1", 10, 11)] {
        cube_and_sheet_ply(
            &dir.path().join("cut.ply"),
            1.0,
            0,
            Some(z.parse().unwrap()),
        );
        let o = run_in(
            dir.path(),
            &[
                "compare",
                "cut.ply",
                "cube.ply",
                "--samples",
                "1000",
                "--json",
            ],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["self_intersections"], pairs, "z {z}: {v}");
        assert_eq!(v["self_intersecting_faces"], faces, "z {z}: {v}");
        let o = run_in(
            dir.path(),
            &["compare", "cut.ply", "cube.ply", "--samples", "1000"],
        );
        let s = String::from_utf8_lossy(&o.stdout);
        assert!(
            s.contains(&format!(
                "self-intersections: {pairs} pairs of faces sharing no vertex ({faces} faces)"
            )),
            "{s}"
        );
    }
    let args = ["compare", "cut.ply", "cube.ply", "--samples", "1000"];
    let o = run_in(
        dir.path(),
        &[&args[..], &["--self-intersections", "never", "--json"]].concat(),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["self_intersections"].is_null(), "{v}");
    assert!(v["self_intersecting_faces"].is_null(), "{v}");
    let o = run_in(
        dir.path(),
        &[&args[..], &["--self-intersections", "never"]].concat(),
    );
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("self-intersections: not checked (--self-intersections never)"),
        "{s}"
    );
}

#[test]
fn text_report_shows_an_open_mesh() {
    let dir = tempfile::tempdir().unwrap();
    cube_ply(&dir.path().join("open.ply"), 1.0, 1);
    cube_ply(&dir.path().join("ref.ply"), 1.0, 0);
    let o = run_in(
        dir.path(),
        &["compare", "open.ply", "ref.ply", "--samples", "2000"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("vertices 8, faces 10, components 1, genus per component: open"),
        "{s}"
    );
    assert!(s.contains("closed manifold: no (boundary edges 4,"), "{s}");
    assert!(
        s.contains("vertices 8, faces 12, components 1, genus per component: 0"),
        "{s}"
    );
    assert!(s.contains("closed manifold: yes"), "{s}");
    // The open cube lies on the closed one: mesh->reference is 0 up to rounding. A point
    // (1, y, z) of the missing face is min(y, 1−y, z, 1−z) from the open cube, 1/6 on
    // average and 1/2 at most; a sixth of the samples fall there.
    let value = |line: &str, key: &str| -> f64 {
        let l = s.lines().find(|l| l.starts_with(line)).unwrap();
        let rest = &l[l.find(key).unwrap_or_else(|| panic!("{key} in {l}")) + key.len()..];
        let rest = rest.trim_start();
        let end = rest.find([',', ')', ';', ' ']).unwrap_or(rest.len());
        rest[..end].parse().unwrap()
    };
    assert!(value("chamfer:", "mean mesh->reference ") < 1e-12, "{s}");
    assert!(value("hausdorff:", "max mesh->reference ") < 1e-12, "{s}");
    // One sample's distance has a standard deviation below 0.1: five of them over √2000.
    let mean_back = value("chamfer:", "reference->mesh ");
    assert!(
        (mean_back - 1.0 / 36.0).abs() < 5.0 * 0.1 / 2000f64.sqrt(),
        "{s}"
    );
    let max_back = value("hausdorff:", "reference->mesh ");
    assert!(max_back > 0.4 && max_back <= 0.5 + 1e-12, "{s}");
    // τ = 1 % of √3. Precision 1; a point (1, y, z) of the missing face is within τ where
    // min(y, 1−y, z, 1−z) ≤ τ, a fraction 1 − (1 − 2τ)² of that face.
    let tau = 0.01 * 3f64.sqrt();
    assert!(s.contains("precision 1.000000,"), "{s}");
    let recall = value("fscore:", "recall ");
    let want = 5.0 / 6.0 + (1.0 - (1.0 - 2.0 * tau).powi(2)) / 6.0;
    let sigma = (want * (1.0 - want) / 2000.0).sqrt();
    assert!((recall - want).abs() < 5.0 * sigma, "{s}");
    // Each sample of the open cube lies on the same face of the closed one; the nearest
    // point of the open cube to one of the missing face is on a perpendicular face.
    assert!(value("normals:", "mesh->reference ") == 1.0, "{s}");
    let back = value("normals:", "reference->mesh ");
    let sigma = (5.0f64 / 36.0 / 2000.0).sqrt();
    assert!((back - 5.0 / 6.0).abs() < 5.0 * sigma, "{s}");
    let both = value("normals:", "normals:");
    assert!((both - 0.5 * (1.0 + back)).abs() < 2e-6, "{s}");
    assert_eq!(value("normals:", "signed "), both, "{s}");
    assert!(
        s.contains("area:      ratio 0.833333 (mesh 5.000000, reference 6.000000)"),
        "{s}"
    );
    assert!(
        s.contains("self-intersections: 0 pairs of faces sharing no vertex (0 faces)"),
        "{s}"
    );
}

#[test]
fn bad_face_index_is_one_error_line() {
    let dir = tempfile::tempdir().unwrap();
    cube_ply(&dir.path().join("ref.ply"), 1.0, 0);
    let bad = std::fs::read_to_string(dir.path().join("ref.ply"))
        .unwrap()
        .replace("4 0 4 6 2", "4 0 4 66 2");
    std::fs::write(dir.path().join("bad.ply"), bad).unwrap();
    let o = run_in(dir.path(), &["compare", "bad.ply", "ref.ply"]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(
        lines[0].contains("bad.ply: line 23: `face` 4: vertex index 66 out of range"),
        "{err}"
    );
}
