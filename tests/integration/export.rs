//! Stage `export`: a LAS input comes back as LAS with every record and attribute, its part as
//! classification and the run's fields as extra bytes, readable by the `las` crate and by
//! laspy.

use std::path::Path;

use las::{point::Format, Builder, Point, Transform, Vector, Writer};

use crate::cli::{python_with, run_in, run_python};

/// Extra records at the end repeating the first ones' positions (with other attributes).
const DUPLICATES: usize = 10;

/// The demo hand as a georeferenced LAS file (point format 3: GPS time and colour), with a
/// CRS record and `DUPLICATES` records repeating earlier positions.
fn hand_las(path: &Path, n: usize) -> Vec<Point> {
    let shape = medial_stream::demo::builtin("hand", n, 3).unwrap();
    let mut b = Builder::from((1, 2));
    b.point_format = Format::new(3).unwrap();
    let t = |offset| Transform {
        scale: 1e-5,
        offset,
    };
    b.transforms = Vector {
        x: t(500_000.0),
        y: t(4_000_000.0),
        z: t(0.0),
    };
    b.vlrs.push(las::Vlr {
        user_id: "LASF_Projection".into(),
        record_id: 2112,
        description: "OGC WKT".into(),
        data: b"PROJCS[\"WGS 84 / UTM zone 31N\"]\0".to_vec(),
    });
    let mut w = Writer::from_path(path, b.into_header().unwrap()).unwrap();
    let mut pts: Vec<Point> = shape
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| Point {
            x: 500_000.0 + p[0],
            y: 4_000_000.0 + p[1],
            z: p[2],
            intensity: (i * 31 % 65536) as u16,
            return_number: 1,
            number_of_returns: 1,
            classification: las::point::Classification::Ground,
            user_data: (i % 200) as u8,
            point_source_id: 7,
            gps_time: Some(1e6 + i as f64),
            color: Some(las::Color::new(i as u16, 0, 65535 - i as u16)),
            ..Default::default()
        })
        .collect();
    for i in 0..DUPLICATES {
        let mut d = pts[3 * i].clone();
        d.intensity = 1;
        pts.push(d);
    }
    for p in pts {
        w.write_point(p).unwrap();
    }
    w.close().unwrap();
    // As stored: positions on the file's grid.
    all_points(path)
}

fn all_points(path: &Path) -> Vec<Point> {
    let mut r = las::Reader::from_path(path).unwrap();
    let data = r.read_all().unwrap();
    data.points().map(|p| p.unwrap()).collect()
}

fn run(dir: &Path, run_dir: &str, extra: &[&str]) {
    let mut a = vec![
        "--set",
        "job.input=hand.las",
        "--set",
        "ingest.duplicates=\"drop\"",
        "--set",
        "eigen.count=24",
        "--set",
        "diffusion.sources=[0]",
        "--set",
        "reconstruct.enabled=false",
        "--quiet",
    ];
    let rd = format!("job.run_dir={run_dir}");
    a.extend(["--set", &rd]);
    a.extend_from_slice(extra);
    let o = run_in(dir, &a);
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn a_las_input_comes_back_with_its_attributes_and_parts() {
    let dir = tempfile::tempdir().unwrap();
    let n = 1500;
    let pts = hand_las(&dir.path().join("hand.las"), n);
    run(dir.path(), "run", &[]);
    let out = dir.path().join("run/11-export/cloud.las");
    let labels = medial_stream::io::npy::read::<i32>(&dir.path().join("run/07-segment/labels.npy"))
        .unwrap()
        .data;
    assert_eq!(labels.len(), n, "the duplicates were dropped from the run");

    let h = las::Reader::from_path(&out).unwrap().header().clone();
    assert_eq!(h.transforms().x.scale, 1e-5);
    assert_eq!(h.transforms().y.offset, 4_000_000.0);
    assert_eq!(h.version(), las::Version::new(1, 2));
    assert!(h.vlrs().iter().any(|v| v.data.starts_with(b"PROJCS")));
    let fields = medial_stream::io::las::extra_byte_fields(&h);
    let names: Vec<&str> = fields.iter().map(|f| f.0.as_str()).collect();
    assert_eq!(
        names,
        [
            "segment",
            "input_classification",
            "distance_0",
            "nx",
            "ny",
            "nz"
        ]
    );
    let back = all_points(&out);
    assert_eq!(back.len(), n + DUPLICATES, "every record, duplicates too");
    let at = |name: &str| fields.iter().find(|f| f.0 == name).unwrap().2;
    for (i, (a, b)) in pts.iter().zip(&back).enumerate() {
        // A duplicate has the part of the point it repeats.
        let part = if i < n {
            labels[i]
        } else {
            labels[3 * (i - n)]
        };
        assert_eq!(u8::from(b.classification) as i32, part, "point {i}");
        let seg = &b.extra_bytes[at("segment")..][..4];
        assert_eq!(u32::from_le_bytes(seg.try_into().unwrap()) as i32, part);
        assert_eq!(b.extra_bytes[at("input_classification")], 2);
        let normal: Vec<f32> = ["nx", "ny", "nz"]
            .iter()
            .map(|k| f32::from_le_bytes(b.extra_bytes[at(k)..][..4].try_into().unwrap()))
            .collect();
        let len = normal.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((len - 1.0).abs() < 1e-4, "normal of {i}: {normal:?}");
        let mut same = b.clone();
        same.classification = a.classification;
        same.extra_bytes.clear();
        assert_eq!(&same, a, "point {i}");
    }

    // The same job on one thread writes the same bytes.
    run(dir.path(), "run1", &["--set", "job.threads=1"]);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(dir.path().join("run1/11-export/cloud.las")).unwrap()
    );

    // laspy (PDAL's and QGIS's Python neighbour) reads the parts by name.
    let Some(python) = python_with("laspy, numpy") else {
        return;
    };
    let script = r#"
import laspy, numpy as np
las = laspy.read("run/11-export/cloud.las")
labels = np.load("run/07-segment/labels.npy")
n = len(labels)
assert len(las.points) == n + 10, len(las.points)
assert (np.asarray(las.classification)[:n] == labels).all()
assert (np.asarray(las["segment"])[:n] == labels).all()
assert (np.asarray(las["input_classification"]) == 2).all()
assert np.isfinite(np.asarray(las["distance_0"])).all()
print("laspy ok", las.header.point_format.id, list(las.point_format.extra_dimension_names))
"#;
    let stdout = run_python(&python, dir.path(), script);
    assert!(stdout.contains("laspy ok 3"), "{stdout}");
}

#[test]
fn export_las_always_writes_a_new_file_for_other_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(
        dir.path(),
        &[
            "--set",
            "job.input=builtin:hand",
            "--set",
            "ingest.builtin_points=800",
            "--set",
            "eigen.count=16",
            "--set",
            "reconstruct.enabled=false",
            "--set",
            "export.las=\"always\"",
            "--set",
            "job.run_dir=run",
            "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let labels = medial_stream::io::npy::read::<i32>(&dir.path().join("run/07-segment/labels.npy"))
        .unwrap()
        .data;
    let out = dir.path().join("run/11-export/cloud.las");
    let r = las::Reader::from_path(&out).unwrap();
    assert_eq!(r.header().point_format().to_u8().unwrap(), 6);
    let back = all_points(&out);
    assert_eq!(back.len(), labels.len());
    for (b, &l) in back.iter().zip(&labels) {
        assert_eq!(u8::from(b.classification) as i32, l);
    }
}

#[test]
fn the_kernel_exports_as_a_scipy_csr_archive_equal_to_the_matrix_market_file() {
    let dir = tempfile::tempdir().unwrap();
    let o = run_in(
        dir.path(),
        &[
            "--set",
            "job.input=builtin:hand",
            "--set",
            "ingest.builtin_points=600",
            "--set",
            "eigen.count=12",
            "--set",
            "reconstruct.enabled=false",
            "--set",
            "job.run_dir=run",
            "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for out in ["k.npz", "k.mtx"] {
        let o = run_in(dir.path(), &["export", "kernel", "--run", "run", "-o", out]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let Some(python) = python_with("scipy.sparse") else {
        return;
    };
    let script = r#"
import numpy as np, scipy.io, scipy.sparse
k = scipy.sparse.load_npz("k.npz")
m = scipy.io.mmread("k.mtx").tocsr()
assert k.format == "csr" and k.shape == m.shape, (k.format, k.shape, m.shape)
assert k.nnz == m.nnz, (k.nnz, m.nnz)
assert abs(k - m).max() <= 1e-7 * abs(m).max()
print("scipy ok", k.shape[0], k.nnz)
"#;
    let stdout = run_python(&python, dir.path(), script);
    assert!(stdout.contains("scipy ok 600"), "{stdout}");
}
