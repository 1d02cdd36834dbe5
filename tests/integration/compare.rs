//! `medial-stream compare`: topology and sampled distances of two meshes the test writes.

use std::path::Path;

use crate::cli::run_in;

/// The cube `[0.5 − s/2, 0.5 + s/2]³` as an ascii PLY of six outward quads, minus the last
/// `drop` of them.
fn cube_ply(path: &Path, s: f64, drop: usize) {
    let mut text = String::new();
    for i in 0..8usize {
        let c = [i & 1, (i >> 1) & 1, (i >> 2) & 1].map(|b| 0.5 + s * (b as f64 - 0.5));
        text += &format!("{} {} {}\n", c[0], c[1], c[2]);
    }
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let faces = 6 - drop;
    for q in &quads[..faces] {
        text += &format!("4 {} {} {} {}\n", q[0], q[1], q[2], q[3]);
    }
    let header = format!(
        "ply\nformat ascii 1.0\ncomment written by the compare test\nelement vertex 8\n\
         property double x\nproperty double y\nproperty double z\nelement face {faces}\n\
         property list uchar int vertex_indices\nend_header\n"
    );
    std::fs::write(path, header + &text).unwrap();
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
        let end = rest.find([',', ')']).unwrap();
        rest[..end].trim().parse().unwrap()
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
