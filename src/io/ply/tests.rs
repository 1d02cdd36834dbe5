//! Tests of the PLY reader and writer against plain reference decoders and hand-made files.

use super::*;
use crate::data::point_set::sub;
use crate::data::Aabb;
use crate::io::{read_cloud, Cloud};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

// -- a small independent encoder for test files in every encoding -------------------

#[derive(Clone, Debug)]
enum TProp {
    S(Scalar, &'static str),
    L(Scalar, Scalar, &'static str),
}

/// An element with rows of values: one `Vec<f64>` per property (a scalar has one value).
#[derive(Clone, Debug)]
struct TElem {
    name: &'static str,
    props: Vec<TProp>,
    rows: Vec<Vec<Vec<f64>>>,
}

fn type_name(s: Scalar, alias: bool) -> &'static str {
    match (s, alias) {
        (Scalar::I8, false) => "char",
        (Scalar::U8, false) => "uchar",
        (Scalar::I16, false) => "short",
        (Scalar::U16, false) => "ushort",
        (Scalar::I32, false) => "int",
        (Scalar::U32, false) => "uint",
        (Scalar::F32, false) => "float",
        (Scalar::F64, false) => "double",
        (Scalar::I8, true) => "int8",
        (Scalar::U8, true) => "uint8",
        (Scalar::I16, true) => "int16",
        (Scalar::U16, true) => "uint16",
        (Scalar::I32, true) => "int32",
        (Scalar::U32, true) => "uint32",
        (Scalar::F32, true) => "float32",
        (Scalar::F64, true) => "float64",
    }
}

fn put(out: &mut Vec<u8>, enc: Encoding, s: Scalar, v: f64) {
    macro_rules! bin {
        ($x:expr) => {
            out.extend_from_slice(&if enc == Encoding::Be {
                $x.to_be_bytes()
            } else {
                $x.to_le_bytes()
            })
        };
    }
    match enc {
        Encoding::Ascii => {
            let t = match s {
                // The f64 text of the (f32-exact) value: ascii values are read as written.
                Scalar::F32 | Scalar::F64 => format!("{v}"),
                _ => format!("{}", v as i64),
            };
            out.extend_from_slice(t.as_bytes());
            out.push(b' ');
        }
        _ => match s {
            Scalar::I8 => bin!(v as i8),
            Scalar::U8 => bin!(v as u8),
            Scalar::I16 => bin!(v as i16),
            Scalar::U16 => bin!(v as u16),
            Scalar::I32 => bin!(v as i32),
            Scalar::U32 => bin!(v as u32),
            Scalar::F32 => bin!(v as f32),
            Scalar::F64 => bin!(v),
        },
    }
}

fn encode(enc: Encoding, elems: &[TElem], alias: bool) -> Vec<u8> {
    let mut out = format!("ply\nformat {} 1.0\ncomment test file\n", enc.name()).into_bytes();
    for e in elems {
        out.extend_from_slice(format!("element {} {}\n", e.name, e.rows.len()).as_bytes());
        for p in &e.props {
            let line = match p {
                TProp::S(s, n) => format!("property {} {n}\n", type_name(*s, alias)),
                TProp::L(c, i, n) => format!(
                    "property list {} {} {n}\n",
                    type_name(*c, alias),
                    type_name(*i, !alias)
                ),
            };
            out.extend_from_slice(line.as_bytes());
        }
    }
    out.extend_from_slice(b"end_header\n");
    for e in elems {
        for row in &e.rows {
            for (p, vals) in e.props.iter().zip(row) {
                match p {
                    TProp::S(s, _) => put(&mut out, enc, *s, vals[0]),
                    TProp::L(c, i, _) => {
                        put(&mut out, enc, *c, vals.len() as f64);
                        for &v in vals {
                            put(&mut out, enc, *i, v);
                        }
                    }
                }
            }
            if enc == Encoding::Ascii {
                out.pop();
                out.push(b'\n');
            }
        }
    }
    out
}

/// A random value of type `s`, exactly representable in it.
fn value(rng: &mut ChaCha8Rng, s: Scalar) -> f64 {
    match s {
        Scalar::I8 => rng.random_range(-128..=127) as f64,
        Scalar::U8 => rng.random_range(0..=255) as f64,
        Scalar::I16 => rng.random_range(-32768..=32767) as f64,
        Scalar::U16 => rng.random_range(0..=65535) as f64,
        Scalar::I32 => rng.random_range(i32::MIN..=i32::MAX) as f64,
        Scalar::U32 => rng.random_range(0..=u32::MAX) as f64,
        Scalar::F32 => rng.random_range(-1e3f32..1e3) as f64,
        Scalar::F64 => rng.random_range(-1e6..1e6),
    }
}

fn faces(rng: &mut ChaCha8Rng, n: usize, count: Scalar) -> TElem {
    TElem {
        name: "face",
        props: vec![
            TProp::L(count, Scalar::I32, "vertex_indices"),
            TProp::S(Scalar::U8, "flags"),
        ],
        rows: (0..n)
            .map(|_| {
                let len = rng.random_range(0..6);
                vec![
                    (0..len).map(|_| rng.random_range(0..100) as f64).collect(),
                    vec![1.0],
                ]
            })
            .collect(),
    }
}

/// What a test vertex element should read back as.
struct Expect {
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    scalars: Vec<(String, Vec<f32>)>,
    properties: Vec<String>,
}

/// A random vertex element: x y z of type `xyz`, optional normals, extra scalar properties
/// of every type and (when `list`) a list property, in a random order.
fn vertices(
    rng: &mut ChaCha8Rng,
    n: usize,
    xyz: Scalar,
    normals: bool,
    list: bool,
) -> (TElem, Expect) {
    let mut props = vec![TProp::S(xyz, "x"), TProp::S(xyz, "y"), TProp::S(xyz, "z")];
    if normals {
        props.extend([
            TProp::S(Scalar::F32, "nx"),
            TProp::S(Scalar::F32, "ny"),
            TProp::S(Scalar::F32, "nz"),
        ]);
    }
    let extras = [
        (Scalar::I8, "e_char"),
        (Scalar::U8, "red"),
        (Scalar::I16, "e_short"),
        (Scalar::U16, "e_ushort"),
        (Scalar::I32, "e_int"),
        (Scalar::U32, "e_uint"),
        (Scalar::F32, "e_float"),
        (Scalar::F64, "e_double"),
    ];
    props.extend(extras.iter().map(|&(s, n)| TProp::S(s, n)));
    if list {
        props.push(TProp::L(Scalar::U16, Scalar::F64, "e_list"));
    }
    // Fisher-Yates with our seeded RNG.
    for i in (1..props.len()).rev() {
        props.swap(i, rng.random_range(0..=i));
    }
    let rows: Vec<Vec<Vec<f64>>> = (0..n)
        .map(|_| {
            props
                .iter()
                .map(|p| match p {
                    TProp::S(_, name) if name.starts_with('n') => {
                        // Normal components, never all zero: at least 0.1 in magnitude.
                        let v: f32 = rng.random_range(0.1..1.0);
                        vec![if rng.random_bool(0.5) {
                            v as f64
                        } else {
                            -v as f64
                        }]
                    }
                    TProp::S(s, _) => vec![value(rng, *s)],
                    TProp::L(_, i, _) => (0..rng.random_range(0..4))
                        .map(|_| value(rng, *i))
                        .collect(),
                })
                .collect()
        })
        .collect();
    let idx = |name: &str| {
        props
            .iter()
            .position(|p| matches!(p, TProp::S(_, n) if *n == name))
            .unwrap()
    };
    let (x, y, z) = (idx("x"), idx("y"), idx("z"));
    let positions = rows.iter().map(|r| [r[x][0], r[y][0], r[z][0]]).collect();
    let normals = normals.then(|| {
        let (a, b, c) = (idx("nx"), idx("ny"), idx("nz"));
        rows.iter()
            .map(|r| {
                let v = [r[a][0], r[b][0], r[c][0]];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                [v[0] / l, v[1] / l, v[2] / l]
            })
            .collect()
    });
    let scalars = props
        .iter()
        .enumerate()
        .filter_map(|(k, p)| match p {
            TProp::S(_, name) if !["x", "y", "z", "nx", "ny", "nz"].contains(name) => Some((
                name.to_string(),
                rows.iter().map(|r| r[k][0] as f32).collect(),
            )),
            _ => None,
        })
        .collect();
    let properties = props
        .iter()
        .map(|p| match p {
            TProp::S(_, n) | TProp::L(_, _, n) => n.to_string(),
        })
        .collect();
    let el = TElem {
        name: "vertex",
        props,
        rows,
    };
    (
        el,
        Expect {
            positions,
            normals,
            scalars,
            properties,
        },
    )
}

fn check(c: &Cloud, e: &Expect, what: &str) {
    assert_eq!(c.info.count, e.positions.len(), "{what}");
    let origin = Aabb::of(&e.positions).unwrap().centre();
    assert_eq!(c.points.origin, origin, "{what}");
    for (i, p) in e.positions.iter().enumerate() {
        assert_eq!(c.points.positions[i], sub(*p, origin), "{what}: vertex {i}");
    }
    match (&c.points.normals, &e.normals) {
        (None, None) => {}
        (Some(got), Some(want)) => {
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                for k in 0..3 {
                    assert!(
                        (g[k] - w[k]).abs() < 1e-15,
                        "{what}: normal {i}: {g:?} vs {w:?}"
                    );
                }
            }
        }
        _ => panic!("{what}: normals presence differs"),
    }
    assert_eq!(c.info.has_normals, e.normals.is_some());
    assert_eq!(c.scalars, e.scalars, "{what}");
    assert_eq!(c.info.properties, e.properties, "{what}");
    assert!(c.info.header.as_deref().unwrap().ends_with("end_header\n"));
}

fn write_tmp(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> PathBuf {
    let f = dir.path().join(name);
    std::fs::write(&f, bytes).unwrap();
    f
}

#[test]
fn every_encoding_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut case = 0;
    for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
        for xyz in [Scalar::F32, Scalar::F64] {
            for normals in [false, true] {
                // 0: vertices only; 1: faces after; 2: faces and a fixed element before;
                // 3: a list property inside the vertex element, faces after.
                for layout in 0..4 {
                    case += 1;
                    let n = rng.random_range(1..60);
                    let (v, e) = vertices(&mut rng, n, xyz, normals, layout == 3);
                    let material = TElem {
                        name: "material",
                        props: vec![TProp::S(Scalar::U8, "r"), TProp::S(Scalar::F32, "shine")],
                        rows: vec![vec![vec![3.0], vec![0.5]]; 2],
                    };
                    let elems = match layout {
                        0 => vec![v],
                        1 | 3 => vec![v, faces(&mut rng, 7, Scalar::U8)],
                        _ => vec![material, faces(&mut rng, 5, Scalar::I32), v],
                    };
                    let bytes = encode(enc, &elems, case % 2 == 0);
                    let what = format!("{} {xyz:?} normals={normals} layout={layout}", enc.name());
                    let f = write_tmp(&dir, &format!("c{case}.ply"), &bytes);
                    let c = read_cloud(&f).unwrap_or_else(|err| panic!("{what}: {err}"));
                    check(&c, &e, &what);
                    assert_eq!(c.info.format, format!("PLY {}", enc.name()));
                }
            }
        }
    }
}

#[test]
fn many_blocks_decode_in_parallel_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let n = 3 * BLOCK + 17;
    for enc in [Encoding::Le, Encoding::Be] {
        let (v, e) = vertices(&mut rng, n, Scalar::F32, true, false);
        let f = write_tmp(&dir, "big.ply", &encode(enc, &[v], false));
        check(&read_cloud(&f).unwrap(), &e, enc.name());
    }
}

/// The framed fast path falls back to the plain check when a value is bad, so the error
/// names the lowest bad vertex (positions before normals) wherever it lies among blocks.
#[test]
fn bad_values_in_many_blocks_name_the_first_bad_vertex() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let n = 3 * BLOCK + 5;
    let col = |v: &TElem, name: &str| {
        v.props
            .iter()
            .position(|p| matches!(p, TProp::S(_, m) if *m == name))
            .unwrap()
    };
    // (vertex, property, value) to plant; the expected vertex and reason.
    let cases: [(&[(usize, &str, f64)], usize, &str); 5] = [
        (
            &[
                (5, "nx", 0.0),
                (5, "ny", 0.0),
                (5, "nz", 0.0),
                (2 * BLOCK + 3, "y", f64::NAN),
            ],
            2 * BLOCK + 3,
            "coordinate y is NaN",
        ),
        (
            &[
                (2 * BLOCK, "nz", f64::INFINITY),
                (BLOCK + 1, "nx", 0.0),
                (BLOCK + 1, "ny", 0.0),
                (BLOCK + 1, "nz", 0.0),
            ],
            BLOCK + 1,
            "zero-length normal",
        ),
        (
            &[(3 * BLOCK + 4, "nx", f64::NAN)],
            3 * BLOCK + 4,
            "normal nx is NaN",
        ),
        (
            &[(10, "x", f64::NEG_INFINITY), (0, "x", f64::NEG_INFINITY)],
            0,
            "coordinate x is -inf",
        ),
        (
            &[(n - 1, "z", f64::INFINITY)],
            n - 1,
            "coordinate z is +inf",
        ),
    ];
    for enc in [Encoding::Le, Encoding::Be] {
        for xyz in [Scalar::F32, Scalar::F64] {
            for (plant, at, reason) in cases {
                let (mut v, _) = vertices(&mut rng, n, xyz, true, false);
                for &(i, name, value) in plant {
                    let k = col(&v, name);
                    v.rows[i][k] = vec![value];
                }
                let bytes = encode(enc, &[v], false);
                let body = bytes
                    .windows(11)
                    .position(|w| w == b"end_header\n")
                    .unwrap()
                    + 11;
                let stride = (bytes.len() - body) / n;
                let msg = err_of(&bytes);
                let want = format!(": vertex {at} (byte {}): {reason}", body + at * stride);
                assert!(
                    msg.ends_with(&want),
                    "{} {xyz:?}: {msg} (want {want})",
                    enc.name()
                );
            }
        }
    }
}

#[test]
fn crlf_ascii_fixture_with_faces_before_vertices() {
    let c = read_cloud(&fixture("good_ascii_crlf.ply")).unwrap();
    let abs: Vec<Vec3> = (0..c.info.count).map(|i| c.points.absolute(i)).collect();
    assert_eq!(abs, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]);
    assert_eq!(
        c.scalars,
        vec![("quality".to_string(), vec![7.0, 8.0, 9.0])]
    );
    assert_eq!(c.info.properties, ["x", "y", "z", "quality"]);
}

// -- malformed input --------------------------------------------------------------

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// The error for fixture `name`, checked to name the file and `location`.
fn fixture_error(name: &str, location: &str, reason: &str) {
    let err = read_cloud(&fixture(name)).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains(name), "{msg}");
    assert!(
        msg.contains(&format!(": {location}: ")),
        "{name}: want location `{location}` in: {msg}"
    );
    assert!(msg.contains(reason), "{name}: want `{reason}` in: {msg}");
}

#[test]
fn malformed_fixtures_are_reported_where_they_are() {
    fixture_error("bad_magic.ply", "line 1", "not a PLY file");
    fixture_error(
        "bad_no_end_header.ply",
        "line 7",
        "end of file inside the header",
    );
    fixture_error("bad_type.ply", "line 4", "unknown property type `flaot`");
    fixture_error(
        "bad_missing_y.ply",
        "line 4",
        "element `vertex` has no property `y`",
    );
    fixture_error(
        "bad_partial_normals.ply",
        "line 3",
        "normal component(s) nx ny but not all",
    );
    fixture_error("bad_nan.ply", "vertex 2 (line 10)", "coordinate y is NaN");
    fixture_error(
        "bad_zero_normal.ply",
        "vertex 1 (line 14)",
        "zero-length normal",
    );
    fixture_error("bad_empty.ply", "header", "the cloud has no points");
    fixture_error(
        "bad_ascii_short.ply",
        "line 11",
        "unexpected end of file: header declares 4 `vertex` elements but the file ends after 3",
    );
    fixture_error(
        "bad_ascii_long.ply",
        "line 10",
        "extra data after the last element",
    );
    fixture_error(
        "bad_ascii_token.ply",
        "line 9",
        "`vertex` 1: `abc` is not a number (property `y`)",
    );
    fixture_error(
        "bad_ascii_few_values.ply",
        "line 9",
        "too few values (property `z` is missing)",
    );
    let err = read_cloud(&fixture("bad_format.ply")).unwrap_err();
    assert!(matches!(err, Error::UnsupportedFormat { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("bad_format.ply") && msg.contains("line 2: PLY encoding"),
        "{msg}"
    );
}

fn xyz_elem(n: usize) -> TElem {
    TElem {
        name: "vertex",
        props: vec![
            TProp::S(Scalar::F32, "x"),
            TProp::S(Scalar::F32, "y"),
            TProp::S(Scalar::F32, "z"),
        ],
        rows: (0..n)
            .map(|i| vec![vec![i as f64], vec![1.0], vec![2.0]])
            .collect(),
    }
}

fn err_of(bytes: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let f = write_tmp(&dir, "gen.ply", bytes);
    let msg = read_cloud(&f).unwrap_err().to_string();
    assert!(msg.contains("gen.ply"), "{msg}");
    msg
}

#[test]
fn truncated_binary_vertex_body() {
    for enc in [Encoding::Le, Encoding::Be] {
        let bytes = encode(enc, &[xyz_elem(1000)], false);
        let msg = err_of(&bytes[..bytes.len() - 10]);
        assert!(
            msg.contains(": vertex 999: truncated: header declares 1000 vertices (12000 bytes of body) but the file holds 11990"),
            "{msg}"
        );
    }
}

#[test]
fn truncated_face_list_after_vertices() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let bytes = encode(
        Encoding::Le,
        &[xyz_elem(10), faces(&mut rng, 20, Scalar::U8)],
        false,
    );
    let msg = err_of(&bytes[..bytes.len() - 2]);
    assert!(
        msg.contains(": face 19 (byte ")
            && msg.contains("truncated: header declares 20 `face` elements"),
        "{msg}"
    );
}

#[test]
fn trailing_bytes_are_rejected() {
    let mut bytes = encode(Encoding::Le, &[xyz_elem(10)], false);
    let end = bytes.len();
    bytes.extend_from_slice(&[0; 5]);
    let msg = err_of(&bytes);
    assert!(
        msg.contains(&format!(
            ": byte {end}: 5 unexpected bytes after the last element `vertex`"
        )),
        "{msg}"
    );
}

#[test]
fn negative_list_count_is_rejected() {
    let f = TElem {
        name: "face",
        props: vec![TProp::L(Scalar::I8, Scalar::I32, "vertex_indices")],
        rows: vec![vec![vec![]]],
    };
    let mut bytes = encode(Encoding::Le, &[xyz_elem(2), f], false);
    *bytes.last_mut().unwrap() = 0xff; // count -1
    let msg = err_of(&bytes);
    assert!(
        msg.contains(": face 0 (byte ") && msg.contains("negative length -1"),
        "{msg}"
    );
}

#[test]
fn nan_in_binary_names_vertex_and_byte() {
    let mut v = xyz_elem(5);
    v.rows[3][2] = vec![f64::NAN];
    let bytes = encode(Encoding::Be, &[v], false);
    let start = bytes.len() - 60;
    let msg = err_of(&bytes);
    assert!(
        msg.contains(&format!(
            ": vertex 3 (byte {}): coordinate z is NaN",
            start + 36
        )),
        "{msg}"
    );
}

#[test]
fn huge_declared_counts_fail_cleanly() {
    for enc in [Encoding::Ascii, Encoding::Le] {
        let bytes = encode(enc, &[xyz_elem(3)], false);
        let text =
            String::from_utf8_lossy(&bytes).replace("vertex 3", "vertex 18446744073709551615");
        let msg = err_of(text.as_bytes());
        assert!(
            msg.contains("truncated") || msg.contains("unexpected end of file"),
            "{msg}"
        );
    }
}

#[test]
fn header_errors() {
    let base = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
    let cases = [
        (
            base.replace("format ascii 1.0\n", ""),
            "header: no `format` line",
        ),
        (base.replace("1.0", "2.0"), "line 2: PLY version `2.0`"),
        (
            base.replace("vertex 1", "vertex -1"),
            "line 3: element count `-1` is not a number",
        ),
        (
            base.replace("property float z", "property float z\nproperty float z"),
            "line 7: element `vertex` declares property `z` twice",
        ),
        (
            base.replace("element vertex 1\n", "property float w\nelement vertex 1\n"),
            "line 3: `property` before any `element`",
        ),
        (
            base.replace("property float z", "property list uchar float z"),
            "line 3: vertex property `z` is a list",
        ),
        (
            base.replace("property float z", "property list float int z"),
            "line 6: list count type must be an integer",
        ),
        (
            base.replace("property float z", "property list uchar z"),
            "line 6: malformed `property` line",
        ),
        (
            base.replace("comment", "")
                .replace("end_header", "elem x 1\nend_header"),
            "line 7: unexpected header line `elem ...`",
        ),
        (
            base.replace("element vertex 1", "element point 1"),
            "header: no `vertex` element",
        ),
        (
            base.replace(
                "end_header",
                "element vertex 1\nproperty float x\nend_header",
            ),
            "line 7: second `vertex` element",
        ),
        (
            base.replace("end_header", "element nothing 4\nend_header"),
            "line 7: element `nothing` has 4 records but no properties",
        ),
    ];
    for (text, want) in cases {
        let msg = err_of(text.as_bytes());
        assert!(msg.contains(want), "want `{want}` in: {msg}");
    }
}

// -- writer -------------------------------------------------------------------------

#[test]
fn writer_header_is_standard() {
    let p = [[0.0; 3]; 2];
    let n = [[0.0, 0.0, 1.0]; 2];
    let d = [1.5f32, 2.0];
    let l = [1, 2];
    let c = [[1, 2, 3], [4, 5, 6]];
    let f = [[0, 1, 1]];
    let data = PlyData {
        positions: &p,
        double: true,
        normals: Some(&n),
        scalars: vec![("scalar_distance", crate::data::PerPoint::Each(&d))],
        ints: vec![("label", crate::data::PerPoint::Each(&l))],
        colors: Some(&c),
        faces: Some(&f),
        comments: vec!["made by\nmedial-stream".into()],
        colors_of_first_int: None,
        origin: None,
        written: None,
    };
    assert_eq!(
        data.header(),
        "ply\nformat binary_little_endian 1.0\ncomment made by medial-stream\n\
         element vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property float scalar_distance\nproperty int label\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    );
}

#[test]
fn writer_output_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for (n, double) in [(5, false), (2 * BLOCK + 3, true), (300, true)] {
        let pos: Vec<Vec3> = (0..n)
            .map(|_| {
                [
                    rng.random_range(-1e6..1e6),
                    rng.random_range(0.0..1.0),
                    rng.random_range(4e6..4.1e6),
                ]
            })
            .collect();
        let nor: Vec<Vec3> = (0..n)
            .map(|_| {
                let v = [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    0.5f64,
                ];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                [v[0] / l, v[1] / l, v[2] / l]
            })
            .collect();
        let dist: Vec<f32> = (0..n).map(|_| rng.random()).collect();
        let label: Vec<i32> = (0..n).map(|_| rng.random_range(-5..1000)).collect();
        let col: Vec<[u8; 3]> = (0..n).map(|_| rng.random()).collect();
        let tri: Vec<[u32; 3]> = (0..n / 2).map(|_| [0, 1, (n - 1) as u32]).collect();
        let data = PlyData {
            positions: &pos,
            double,
            normals: Some(&nor),
            scalars: vec![("scalar_distance", crate::data::PerPoint::Each(&dist))],
            ints: vec![("label", crate::data::PerPoint::Each(&label))],
            colors: Some(&col),
            faces: Some(&tri),
            comments: vec!["test".into()],
            colors_of_first_int: None,
            origin: None,
            written: None,
        };
        let f = dir.path().join("out.ply");
        write_ply(&f, &data).unwrap();
        assert!(!crate::io::atomic::temp_path(&f).exists());
        let c = read_cloud(&f).unwrap();
        assert_eq!(c.info.count, n);
        for i in 0..n {
            let want = if double {
                pos[i]
            } else {
                pos[i].map(|v| v as f32 as f64)
            };
            let got = c.points.absolute(i);
            for k in 0..3 {
                // absolute() re-adds the origin: one rounding of the sum at most.
                assert!(
                    (got[k] - want[k]).abs() <= 1e-9 * want[k].abs().max(1.0),
                    "vertex {i}"
                );
            }
            let g = c.points.normals.as_ref().unwrap()[i];
            for k in 0..3 {
                assert!((g[k] - nor[i][k]).abs() < 1e-6, "normal {i}");
            }
        }
        let names: Vec<&str> = c.scalars.iter().map(|(s, _)| s.as_str()).collect();
        assert_eq!(names, ["scalar_distance", "label", "red", "green", "blue"]);
        assert_eq!(c.scalars[0].1, dist);
        assert_eq!(
            c.scalars[1].1,
            label.iter().map(|&v| v as f32).collect::<Vec<_>>()
        );
        for k in 0..3 {
            assert_eq!(
                c.scalars[2 + k].1,
                col.iter().map(|c| c[k] as f32).collect::<Vec<_>>()
            );
        }
    }
}

#[test]
fn writer_positions_only() {
    let dir = tempfile::tempdir().unwrap();
    let p = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]];
    let f = dir.path().join("p.ply");
    write_ply(&f, &PlyData::new(&p)).unwrap();
    let c = read_cloud(&f).unwrap();
    assert_eq!(c.info.properties, ["x", "y", "z"]);
    assert_eq!((0..2).map(|i| c.points.absolute(i)).collect::<Vec<_>>(), p);
    assert_eq!(
        std::fs::metadata(&f).unwrap().len(),
        c.info.header.unwrap().len() as u64 + 24
    );
}

#[test]
#[should_panic(expected = "one value per vertex")]
fn writer_asserts_lengths() {
    let p = [[0.0; 3]; 2];
    let d = [1.0f32];
    let data = PlyData {
        scalars: vec![("s", crate::data::PerPoint::Each(&d))],
        ..PlyData::new(&p)
    };
    let _ = write_ply(Path::new("/nonexistent/never.ply"), &data);
}

// -- meshes -------------------------------------------------------------------------

/// Polygons and the triangles `read_mesh` must make of them (fans from the first index).
fn polygons(rng: &mut ChaCha8Rng, n: usize, vertices: usize) -> (Vec<Vec<f64>>, Vec<[u32; 3]>) {
    let mut polys = Vec::new();
    let mut tris = Vec::new();
    for _ in 0..n {
        let len = rng.random_range(3..7);
        let p: Vec<u32> = (0..len)
            .map(|_| rng.random_range(0..vertices as u32))
            .collect();
        for k in 1..len - 1 {
            tris.push([p[0], p[k], p[k + 1]]);
        }
        polys.push(p.iter().map(|&i| i as f64).collect());
    }
    (polys, tris)
}

fn mesh_file(
    enc: Encoding,
    before: bool,
    count: Scalar,
    item: Scalar,
    name: &'static str,
) -> (Vec<u8>, Mesh) {
    let mut rng = ChaCha8Rng::seed_from_u64(count as u64 * 31 + item as u64);
    let (v, e) = vertices(&mut rng, 40, Scalar::F64, true, false);
    let (polys, tris) = polygons(&mut rng, 25, 40);
    let f = TElem {
        name: "face",
        props: vec![
            TProp::S(Scalar::U8, "flags"),
            TProp::L(count, item, name),
            TProp::L(Scalar::U8, Scalar::F32, "texcoord"),
        ],
        rows: polys
            .into_iter()
            .map(|p| vec![vec![2.0], p, vec![0.25, 0.5]])
            .collect(),
    };
    let edges = TElem {
        name: "edge",
        props: vec![
            TProp::S(Scalar::I32, "vertex1"),
            TProp::S(Scalar::I32, "vertex2"),
        ],
        rows: vec![vec![vec![0.0], vec![1.0]]; 3],
    };
    let elems = if before {
        vec![f, edges, v]
    } else {
        vec![v, edges, f]
    };
    let want = Mesh {
        vertices: e.positions,
        faces: tris,
    };
    (encode(enc, &elems, false), want)
}

fn mesh_err(bytes: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let f = write_tmp(&dir, "mesh.ply", bytes);
    let msg = read_mesh(&f).unwrap_err().to_string();
    assert!(msg.contains("mesh.ply") && !msg.contains('\n'), "{msg}");
    msg
}

#[test]
fn mesh_round_trips_with_write_ply() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let pos: Vec<Vec3> = (0..500)
        .map(|_| {
            [
                rng.random_range(-5.0..5.0),
                rng.random(),
                rng.random_range(1e3..1e4),
            ]
        })
        .collect();
    let faces: Vec<[u32; 3]> = (0..900)
        .map(|_| [0, 1, 2].map(|_| rng.random_range(0..500)))
        .collect();
    let nor = vec![[0.0, 0.0, 1.0]; pos.len()];
    let f = dir.path().join("m.ply");
    write_ply(
        &f,
        &PlyData {
            double: true,
            normals: Some(&nor),
            faces: Some(&faces),
            ..PlyData::new(&pos)
        },
    )
    .unwrap();
    let m = read_mesh(&f).unwrap();
    assert_eq!(
        m,
        Mesh {
            vertices: pos,
            faces
        }
    );
}

#[test]
fn mesh_every_encoding_and_index_type_with_polygons() {
    let dir = tempfile::tempdir().unwrap();
    let types = [
        (Scalar::U8, Scalar::I32, "vertex_indices"),
        (Scalar::I8, Scalar::U16, "vertex_index"),
        (Scalar::U16, Scalar::U32, "vertex_indices"),
        (Scalar::I32, Scalar::U8, "vertex_index"),
        (Scalar::U32, Scalar::I16, "vertex_indices"),
    ];
    for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
        for (case, &(count, item, name)) in types.iter().enumerate() {
            let (bytes, want) = mesh_file(enc, case % 2 == 1, count, item, name);
            let f = write_tmp(&dir, "m.ply", &bytes);
            let what = format!("{} {count:?} {item:?} {name}", enc.name());
            let m = read_mesh(&f).unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_eq!(m, want, "{what}");
            // The same file still reads as a cloud.
            assert_eq!(read_cloud(&f).unwrap().info.count, 40, "{what}");
        }
    }
}

#[test]
fn mesh_quads_become_two_triangles_each() {
    let text = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n\
                property float z\nelement face 2\nproperty list uchar uint vertex_indices\n\
                end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 4 1\n";
    let dir = tempfile::tempdir().unwrap();
    let m = read_mesh(&write_tmp(&dir, "q.ply", text.as_bytes())).unwrap();
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 4, 1]]);
    assert_eq!(m.vertices[2], [1.0, 1.0, 0.0]);
    assert!((m.area() - 1.5).abs() < 1e-12);
}

#[test]
fn mesh_errors_name_the_face() {
    let bad = |enc: Encoding, face: usize, indices: Vec<f64>, item: Scalar| {
        let f = TElem {
            name: "face",
            props: vec![TProp::L(Scalar::U8, item, "vertex_indices")],
            rows: (0..6)
                .map(|r| {
                    vec![if r == face {
                        indices.clone()
                    } else {
                        vec![0.0, 1.0, 2.0]
                    }]
                })
                .collect(),
        };
        mesh_err(&encode(enc, &[xyz_elem(10), f], false))
    };
    for enc in [Encoding::Ascii, Encoding::Le, Encoding::Be] {
        let at = |face: usize| match enc {
            // Header: 10 lines, then 10 vertex lines.
            Encoding::Ascii => format!(": line {}: `face` {face}: ", 21 + face),
            _ => format!(": face {face} (byte "),
        };
        let msg = bad(enc, 3, vec![0.0, 10.0, 2.0], Scalar::I32);
        assert!(
            msg.contains(&at(3))
                && msg.contains("vertex index 10 out of range (the file has 10 vertices)"),
            "{msg}"
        );
        let msg = bad(enc, 4, vec![0.0, -1.0, 2.0, 3.0], Scalar::I16);
        assert!(
            msg.contains(&at(4)) && msg.contains("vertex index -1 out of range"),
            "{msg}"
        );
        let msg = bad(enc, 2, vec![5.0, 6.0], Scalar::U32);
        assert!(
            msg.contains(&at(2)) && msg.contains("2 vertex indices (a face needs at least 3)"),
            "{msg}"
        );
        let msg = bad(enc, 0, vec![], Scalar::U8);
        assert!(
            msg.contains(&at(0)) && msg.contains("0 vertex indices"),
            "{msg}"
        );
    }
    // Truncated binary face body.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (polys, _) = polygons(&mut rng, 8, 10);
    let f = TElem {
        name: "face",
        props: vec![TProp::L(Scalar::U8, Scalar::I32, "vertex_indices")],
        rows: polys.into_iter().map(|p| vec![p]).collect(),
    };
    let bytes = encode(Encoding::Be, &[xyz_elem(10), f.clone()], false);
    let msg = mesh_err(&bytes[..bytes.len() - 3]);
    assert!(
        msg.contains(": face 7 (byte ")
            && msg.contains("truncated: header declares 8 `face` elements"),
        "{msg}"
    );
    let bytes = encode(Encoding::Ascii, &[xyz_elem(10), f], false);
    let last_line = bytes[..bytes.len() - 1]
        .iter()
        .rposition(|&b| b == b'\n')
        .unwrap();
    let msg = mesh_err(&bytes[..last_line + 1]);
    assert!(
        msg.contains("unexpected end of file: header declares 8 `face` elements"),
        "{msg}"
    );
    // Header problems.
    let msg = mesh_err(&encode(Encoding::Le, &[xyz_elem(3)], false));
    assert!(msg.contains(": header: no `face` element"), "{msg}");
    let f = |props| TElem {
        name: "face",
        props,
        rows: vec![],
    };
    let msg = mesh_err(&encode(
        Encoding::Le,
        &[
            xyz_elem(3),
            f(vec![TProp::L(Scalar::U8, Scalar::I32, "corners")]),
        ],
        false,
    ));
    assert!(
        msg.contains(": line 8: element `face` has no property `vertex_indices`"),
        "{msg}"
    );
    let msg = mesh_err(&encode(
        Encoding::Le,
        &[
            xyz_elem(3),
            f(vec![TProp::L(Scalar::U8, Scalar::F32, "vertex_indices")]),
        ],
        false,
    ));
    assert!(msg.contains("holds non-integer items"), "{msg}");
    let msg = mesh_err(&encode(
        Encoding::Le,
        &[xyz_elem(3), f(vec![TProp::S(Scalar::I32, "vertex_index")])],
        false,
    ));
    assert!(msg.contains("is a scalar, expected a list"), "{msg}");
    // An ascii index written as a fraction.
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                property float z\nelement face 1\nproperty list uchar int vertex_indices\n\
                end_header\n0 0 0\n1 0 0\n1 1 0\n3 0 1.5 2\n";
    let msg = mesh_err(text.as_bytes());
    assert!(
        msg.contains(": line 13: `face` 0: `1.5` is not a whole number, as `int` needs"),
        "{msg}"
    );
}

#[test]
fn mesh_reader_on_the_cloud_fixtures() {
    // The CRLF fixture's second face is empty: a cloud (faces skipped) but not a mesh.
    let msg = read_mesh(&fixture("good_ascii_crlf.ply"))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("good_ascii_crlf.ply: line 13: `face` 1: 0 vertex indices"),
        "{msg}"
    );
    assert_eq!(
        read_cloud(&fixture("good_ascii_crlf.ply"))
            .unwrap()
            .info
            .count,
        3
    );
}

/// The developer set's ground-truth meshes (`../shared/data` or `/work/shared/data`; the
/// test passes with a notice when neither exists).
#[test]
fn shared_ground_truth_meshes_read() {
    let roots = [
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
        PathBuf::from("/work/shared/data"),
    ];
    let Some(root) = roots.iter().find(|r| r.join("hand_mesh.ply").exists()) else {
        eprintln!("shared data set not found: skipped");
        return;
    };
    for (name, v, f) in [
        ("hand_mesh.ply", 7_993, 15_982),
        ("camel_mesh.ply", 9_770, 19_536),
        ("bunny_zipper_mesh.ply", 34_834, 69_451),
    ] {
        let m = read_mesh(&root.join(name)).unwrap();
        assert_eq!((m.vertices.len(), m.faces.len()), (v, f), "{name}");
        m.validate().unwrap();
    }
    let m = read_mesh(&root.join("hand_mesh.ply")).unwrap();
    assert!(m.edge_manifold_report().is_closed_oriented_manifold());
    assert_eq!(m.genus(), vec![Some(0)]);
    assert!(m.volume() > 0.0);
}

// -- robustness ---------------------------------------------------------------------

#[test]
fn never_panics_on_mutated_or_truncated_files() {
    use proptest::prelude::*;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let bases: Vec<Vec<u8>> = [Encoding::Ascii, Encoding::Le, Encoding::Be]
        .into_iter()
        .map(|enc| {
            let (v, _) = vertices(&mut rng, 6, Scalar::F32, true, enc == Encoding::Be);
            let before = faces(&mut rng, 2, Scalar::U16);
            let after = faces(&mut rng, 3, Scalar::U8);
            encode(enc, &[before, v, after], false)
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("fuzz.ply");
    let edit = (
        any::<prop::sample::Index>(),
        prop_oneof![
            any::<u8>(),
            Just(b'\n'),
            Just(b' '),
            Just(b'0'),
            Just(b'9'),
            Just(0xff),
            Just(0),
        ],
    );
    proptest!(ProptestConfig::with_cases(300), |(
        which in 0..3usize,
        edits in proptest::collection::vec(edit, 0..6),
        cut in any::<prop::sample::Index>(),
        truncate in any::<bool>(),
    )| {
        let mut bytes = bases[which].clone();
        for (at, b) in &edits {
            let i = at.index(bytes.len());
            bytes[i] = *b;
        }
        if truncate {
            bytes.truncate(cut.index(bytes.len() + 1));
        }
        std::fs::write(&f, &bytes).unwrap();
        let _ = read_cloud(&f);
    });
}

/// Decoding block by block ([`VertexStream`], 1000-record blocks in tests) gives the bits of
/// the whole-file reader once recentred the same way, on random files of all three encodings
/// and both coordinate types, with normals, extra properties, a list in the vertex records
/// (walked record by record) and other elements around the vertices.
#[test]
fn vertex_blocks_equal_the_whole_file_reader() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for case in 0..36 {
        let enc = [Encoding::Le, Encoding::Be, Encoding::Ascii][case % 3];
        let xyz = [Scalar::F32, Scalar::F64][(case / 2) % 2];
        let normals = case % 3 != 0;
        let n = [1, 999, 1000, 1001, 3456][case % 5];
        let list = case >= 24;
        let (v, _) = vertices(&mut rng, n, xyz, normals, list);
        let elems = if case % 4 == 1 {
            vec![
                faces(&mut rng, 5, Scalar::I32),
                v,
                faces(&mut rng, 3, Scalar::U8),
            ]
        } else {
            vec![v]
        };
        let f = write_tmp(&dir, &format!("s{case}.ply"), &encode(enc, &elems, false));
        let whole = read_cloud(&f).unwrap();
        let s = VertexStream::open(&f).unwrap();
        assert_eq!(s.is_binary(), enc != Encoding::Ascii && !list);
        assert_eq!((s.len(), s.has_normals()), (n, normals));
        assert_eq!(s.format(), whole.info.format);
        let (mut pos, mut nrm) = (vec![], vec![]);
        let mut extras = vec![vec![]; s.extra_names().len()];
        s.for_each_block(|first, b| {
            assert_eq!(first, pos.len());
            pos.extend(b.positions);
            nrm.extend(b.normals.unwrap_or_default());
            for (e, v) in extras.iter_mut().zip(b.extras) {
                e.extend(v);
            }
            Ok(())
        })
        .unwrap();
        let origin = whole.points.origin;
        let local: Vec<Vec3> = pos.iter().map(|p| sub(*p, origin)).collect();
        assert_eq!(&local[..], &whole.points.positions[..], "case {case}");
        assert_eq!(
            &nrm[..],
            whole.points.normals.as_deref().unwrap_or(&[]),
            "case {case}"
        );
        let names: Vec<String> = whole.scalars.iter().map(|(n, _)| n.clone()).collect();
        assert_eq!(s.extra_names(), names);
        for ((_, w), e) in whole.scalars.iter().zip(&extras) {
            assert_eq!(w, e, "case {case}");
        }
    }
    for enc in [Encoding::Ascii, Encoding::Le] {
        let (v, _) = vertices(&mut rng, 10, Scalar::F32, true, true);
        let f = write_tmp(&dir, "other.ply", &encode(enc, &[v], false));
        let s = VertexStream::open(&f).unwrap();
        assert!(declared_vertices(&f).is_some());
        let mut n = 0;
        s.for_each_block(|_, b| {
            n += b.positions.len();
            Ok(())
        })
        .unwrap();
        assert_eq!(n, read_cloud(&f).unwrap().points.len());
    }
}

/// Ascii streams name errors as the whole-file reader does: a bad value in a later block, a
/// bad record of another element, too few lines, data after the last element.
#[test]
fn ascii_stream_errors_name_what_the_whole_file_reader_names() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let (v, _) = vertices(&mut rng, 2500, Scalar::F32, true, false);
    let x = v
        .props
        .iter()
        .position(|p| matches!(p, TProp::S(_, "x")))
        .unwrap();
    let elems = vec![v, faces(&mut rng, 4, Scalar::U8)];
    let bytes = encode(Encoding::Ascii, &elems, false);
    let text = String::from_utf8(bytes.clone()).unwrap();
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let head = lines
        .iter()
        .position(|l| l.starts_with("end_header"))
        .unwrap()
        + 1;
    let with_line = |k: usize, new: &str| {
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[k] = new.to_string();
        l.concat()
    };
    let with_x = |k: usize, value: &str| {
        let mut t: Vec<&str> = lines[k].split_whitespace().collect();
        t[x] = value;
        with_line(k, &format!("{}\n", t.join(" ")))
    };
    let nan = with_x(head + 1700, "nan");
    let word = with_x(head + 2200, "three");
    let face = with_line(head + 2500 + 2, "3 0 1 x\n");
    let short = lines[..lines.len() - 1].concat();
    let extra = format!("{text}1 2 3\n");
    for (name, body, at_open) in [
        ("nan", nan, false),
        ("word", word, false),
        ("face", face, true),
        ("short", short, true),
        ("extra", extra, true),
    ] {
        let f = write_tmp(&dir, &format!("{name}.ply"), body.as_bytes());
        let whole = read_cloud(&f).unwrap_err().to_string();
        let streamed = match VertexStream::open(&f) {
            Err(e) => {
                assert!(at_open, "{name}: {e}");
                e.to_string()
            }
            Ok(s) => {
                assert!(!at_open, "{name} opened");
                s.for_each_block(|_, _| Ok(())).unwrap_err().to_string()
            }
        };
        assert_eq!(streamed, whole, "{name}");
    }
}

/// A bad value in a later block is named as the whole-file reader names it, and the layout
/// errors (truncation, trailing bytes) come from opening the stream, before any block.
#[test]
fn vertex_stream_errors_name_what_the_whole_file_reader_names() {
    for list in [false, true] {
        vertex_stream_errors_match(list);
    }
}

/// [`vertex_stream_errors_name_what_the_whole_file_reader_names`], with fixed-size vertex
/// records or with a list in each.
fn vertex_stream_errors_match(list: bool) {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let (mut v, _) = vertices(&mut rng, 2500, Scalar::F32, false, list);
    let x = match &v.props.iter().position(|p| matches!(p, TProp::S(_, "x"))) {
        Some(k) => *k,
        None => unreachable!(),
    };
    v.rows[1700][x] = vec![f64::NAN];
    let bytes = encode(Encoding::Le, &[v], false);
    let f = write_tmp(&dir, "nan.ply", &bytes);
    let whole = read_cloud(&f).unwrap_err().to_string();
    let s = VertexStream::open(&f).unwrap();
    let streamed = s.for_each_block(|_, _| Ok(())).unwrap_err().to_string();
    assert_eq!(streamed, whole);
    assert!(streamed.contains("vertex 1700"), "{streamed}");
    for bad in [
        &bytes[..bytes.len() - 3],
        &[&bytes[..], &[0u8; 5][..]].concat()[..],
    ] {
        let f = write_tmp(&dir, "bad.ply", bad);
        let whole = read_cloud(&f).unwrap_err().to_string();
        let opened = VertexStream::open(&f)
            .err()
            .expect("a layout error")
            .to_string();
        assert_eq!(opened, whole);
    }
}

/// Positions written from a local frame with `origin` are the bytes of the absolute ones,
/// and the `written` callback sees every vertex once, in order.
#[test]
fn writer_adds_the_origin_and_reports_what_it_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 5 * BLOCK + 3;
    let local: Vec<Vec3> = (0..n)
        .map(|_| {
            [
                rng.random::<f64>() - 0.5,
                rng.random(),
                -rng.random::<f64>(),
            ]
        })
        .collect();
    let origin = [4.5e5, -1.25e6, 30.0];
    let abs: Vec<Vec3> = local
        .iter()
        .map(|&p| crate::data::point_set::add(p, origin))
        .collect();
    let (a, b) = (dir.path().join("a.ply"), dir.path().join("b.ply"));
    write_ply(
        &a,
        &PlyData {
            double: true,
            ..PlyData::new(&abs)
        },
    )
    .unwrap();
    let seen = std::sync::Mutex::new(vec![]);
    let note = |r: Range<usize>| seen.lock().unwrap().push(r);
    let data = PlyData {
        double: true,
        origin: Some(origin),
        written: Some(Written(&note)),
        ..PlyData::new(&local)
    };
    write_ply(&b, &data).unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let seen = seen.into_inner().unwrap();
    assert_eq!(seen.first().map(|r| r.start), Some(0));
    assert_eq!(seen.last().map(|r| r.end), Some(n));
    assert!(seen.windows(2).all(|w| w[0].end == w[1].start));
}

/// Colours computed from the first int property are the bytes of the same colours given as
/// an array.
#[test]
fn writer_colours_from_the_first_int_equal_a_colour_array() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let n = 2 * BLOCK + 9;
    let pos: Vec<Vec3> = (0..n)
        .map(|_| [rng.random(), rng.random(), rng.random()])
        .collect();
    let labels: Vec<i32> = (0..n).map(|_| rng.random_range(0..7)).collect();
    fn colour(l: i32) -> [u8; 3] {
        [l as u8 * 30, 255 - l as u8, 7]
    }
    let array: Vec<[u8; 3]> = labels.iter().map(|&l| colour(l)).collect();
    let (a, b) = (dir.path().join("a.ply"), dir.path().join("b.ply"));
    let base = PlyData {
        ints: vec![("label", crate::data::PerPoint::Each(&labels))],
        ..PlyData::new(&pos)
    };
    write_ply(
        &a,
        &PlyData {
            colors: Some(&array),
            ..base.clone()
        },
    )
    .unwrap();
    write_ply(
        &b,
        &PlyData {
            colors_of_first_int: Some(colour),
            ..base
        },
    )
    .unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn a_mesh_written_in_pieces_is_the_bytes_write_ply_writes() {
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let n = 3 * BLOCK + 17;
    let pos: Vec<Vec3> = (0..n)
        .map(|_| [rng.random(), rng.random(), rng.random()])
        .collect();
    let nor: Vec<Vec3> = (0..n).map(|_| [0.0, 0.0, 1.0]).collect();
    let part: Vec<i32> = (0..n as i32).map(|i| i % 5).collect();
    let col: Vec<[u8; 3]> = (0..n).map(|i| [i as u8, 7, 9]).collect();
    let faces: Vec<[u32; 3]> = (0..2 * n as u32)
        .map(|i| [i % n as u32, (i + 1) % n as u32, (i * 7) % n as u32])
        .collect();
    let origin = [1e6, -2.0, 3.5];
    let data = |r: std::ops::Range<usize>, with_faces: bool| {
        let mut d = PlyData::new(&pos[r.clone()]);
        d.origin = Some(origin);
        d.double = true;
        d.normals = Some(&nor[r.clone()]);
        d.ints
            .push(("part", crate::data::PerPoint::Each(&part[r.clone()])));
        d.colors = Some(&col[r]);
        d.faces = Some(if with_faces { &faces[..] } else { &[] });
        d.comments.push("pieces".into());
        d
    };
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole.ply");
    write_ply(&whole, &data(0..n, true)).unwrap();
    let streamed = dir.path().join("streamed.ply");
    let mut w = PlyMeshWriter::create(&streamed, &data(0..0, false), n, faces.len()).unwrap();
    // Vertices and faces interleaved, in uneven pieces.
    let cuts = [0, 5, BLOCK + 3, 2 * BLOCK, n];
    for (c, win) in cuts.windows(2).enumerate() {
        w.vertices(&data(win[0]..win[1], false)).unwrap();
        let f = (faces.len() * c / 4)..(faces.len() * (c + 1) / 4);
        w.faces(&faces[f]).unwrap();
    }
    assert!(!streamed.exists(), "nothing at the target before finish");
    w.finish().unwrap();
    assert_eq!(
        std::fs::read(&streamed).unwrap(),
        std::fs::read(&whole).unwrap()
    );
    // Only the two files: no temporary left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);

    // A writer that falls short, or is dropped, leaves no file and no temporary.
    let short = dir.path().join("short.ply");
    let mut w = PlyMeshWriter::create(&short, &data(0..0, false), n, 1).unwrap();
    w.vertices(&data(0..5, false)).unwrap();
    let err = w.finish().unwrap_err().to_string();
    assert!(
        err.contains("short.ply") && err.contains("never written"),
        "{err}"
    );
    drop(PlyMeshWriter::create(&short, &data(0..0, false), 1, 1).unwrap());
    assert!(!short.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}
