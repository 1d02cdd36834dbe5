//! A mutation fuzzer over the readers (PLY clouds and meshes in every encoding, text clouds)
//! and the job file, run as a bounded, seeded test.
//!
//! Each seed of `tests/fuzz/seeds/` (and binary PLY seeds written here) is mutated a fixed
//! number of times: bit flips, interesting bytes and numbers, deleted, repeated and spliced
//! spans, truncation. Whatever comes out, a reader must either refuse it with a one-line error
//! or hand back a cloud that keeps the readers' promises (at least one point, every coordinate
//! finite and within [`super::validate::MAX_COORDINATE`], unit normals, face indices inside
//! the vertices); a job file must either be refused in one line or give a job that validates
//! and survives a round trip through `toml`. A panic is a failure. `tests/fuzz/found/` keeps
//! the inputs that once failed, replayed every run; `tests/fuzz/README.md` says how to look
//! for more.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::validate::MAX_COORDINATE;
use super::{ply, text};
use crate::config::{JobConfig, Source};
use crate::error::Result;

/// Mutations per seed in a test run, unless `MEDIAL_FUZZ_ITERATIONS` says otherwise.
const ITERATIONS: usize = 5000;

fn corpus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz")
}

/// What an input is fed to, by its extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Target {
    Ply,
    Text { pts: bool },
    Job,
}

impl Target {
    fn of(path: &Path) -> Option<Target> {
        match path.extension()?.to_str()? {
            "ply" => Some(Target::Ply),
            "xyz" | "txt" | "csv" => Some(Target::Text { pts: false }),
            "pts" => Some(Target::Text { pts: true }),
            "toml" => Some(Target::Job),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Target::Ply => "ply",
            Target::Text { .. } => "text",
            Target::Job => "job",
        }
    }
}

/// Feed `bytes` to `target`; `Err` says which promise was broken.
fn check(target: Target, bytes: &[u8]) -> std::result::Result<(), String> {
    let path = Path::new("fuzz-input");
    let outcome = catch_unwind(AssertUnwindSafe(|| match target {
        Target::Ply => {
            let cloud = cloud_promises(ply::parse(path, bytes).map(|l| (l.positions, l.normals)));
            let mesh = ply::parse_mesh(path, bytes).map(|m| {
                let n = m.vertices.len();
                if let Some(f) = m.faces.iter().find(|f| f.iter().any(|&v| v as usize >= n)) {
                    return Err(format!("face {f:?} indexes past {n} vertices"));
                }
                Ok(())
            });
            cloud.and(one_line(mesh).map(|_| ()))
        }
        Target::Text { pts } => {
            cloud_promises(text::parse(path, bytes, pts).map(|l| (l.positions, l.normals)))
        }
        Target::Job => job_promises(bytes),
    }));
    match outcome {
        Ok(r) => r,
        Err(p) => Err(format!(
            "panicked: {}",
            p.downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default()
        )),
    }
}

/// An error is fine when it is one line; a value goes on to `ok`.
fn one_line<T>(
    r: Result<std::result::Result<T, String>>,
) -> std::result::Result<Option<T>, String> {
    match r {
        Ok(v) => v.map(Some),
        Err(e) => {
            let msg = e.to_string();
            if msg.contains('\n') || msg.trim().is_empty() {
                Err(format!("error is not one line: {msg:?}"))
            } else {
                Ok(None)
            }
        }
    }
}

type Columns = (Vec<crate::data::Vec3>, Option<Vec<crate::data::Vec3>>);

fn cloud_promises(r: Result<Columns>) -> std::result::Result<(), String> {
    let checked = one_line(r.map(|(positions, normals)| {
        if positions.is_empty() {
            return Err("accepted a cloud without points".to_string());
        }
        if let Some((i, p)) = positions
            .iter()
            .enumerate()
            .find(|(_, p)| p.iter().any(|c| !c.is_finite() || c.abs() > MAX_COORDINATE))
        {
            return Err(format!("accepted point {i} at {p:?}"));
        }
        if let Some(n) = &normals {
            if n.len() != positions.len() {
                return Err(format!(
                    "{} normals for {} points",
                    n.len(),
                    positions.len()
                ));
            }
            if let Some((i, v)) = n.iter().enumerate().find(|(_, v)| {
                let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                (len - 1.0).abs() > 1e-6
            }) {
                return Err(format!("normal {i} is not unit: {v:?}"));
            }
        }
        Ok(())
    }));
    checked.map(|_| ())
}

fn job_promises(bytes: &[u8]) -> std::result::Result<(), String> {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return Ok(()); // `load` reads text; invalid UTF-8 fails there, with the path
    };
    let source = Source {
        path: Some(PathBuf::from("job.toml")),
        text: text.to_string(),
        ..Source::default()
    };
    let parsed = one_line(JobConfig::parse(source, &[]).map(|(cfg, _)| {
        cfg.validate()
            .map_err(|e| format!("loaded but does not validate: {e}"))?;
        let again = toml::to_string(&cfg).map_err(|e| format!("does not serialise: {e}"))?;
        let back = JobConfig::parse(
            Source {
                text: again.clone(),
                ..Source::default()
            },
            &[],
        )
        .map_err(|e| format!("its own serialisation does not load: {e}\n{again}"))?
        .0;
        if back != cfg {
            return Err(format!("round trip changed the job:\n{again}"));
        }
        Ok(())
    }))?;
    let _ = parsed;
    Ok(())
}

/// Byte strings worth inserting: number edge cases, PLY keywords, TOML syntax.
const TOKENS: &[&str] = &[
    "0",
    "-0",
    "1e39",
    "-1e39",
    "1e300",
    "1e-320",
    "nan",
    "inf",
    "-inf",
    "255",
    "256",
    "-1",
    "4294967296",
    "2147483648",
    "1.5",
    "0x10",
    "1e",
    ".",
    "-",
    " ",
    "\n",
    "\r\n",
    "\t",
    ",",
    "#",
    "\0",
    "\u{feff}",
    "é",
    "element vertex 0\n",
    "element vertex 4294967295\n",
    "element face 1\n",
    "property float x\n",
    "property list uchar int vertex_indices\n",
    "property list uint uint vertex_indices\n",
    "format binary_little_endian 1.0\n",
    "format binary_big_endian 1.0\n",
    "format ascii 1.0\n",
    "end_header\n",
    "comment \n",
    "ply\n",
    "[job]\n",
    "[kernel]\n",
    "[eigen]\n",
    "= ",
    "\"",
    "'",
    "[",
    "]",
    "{",
    "}",
    "= \"none\"",
    "= \"auto\"",
    "= 1e400",
    "= -5",
    "= 99999999999999999999",
    "= \"99999999999999999999\"",
    "= true",
    "= []",
    "= [[1,2,3]]",
    "count",
    "parts",
    "threads",
    "memory_budget",
    "\"1.5GB\"",
    "\"0B\"",
    "\"16EiB\"",
];

/// One random edit of `buf`.
fn mutate(buf: &mut Vec<u8>, rng: &mut ChaCha8Rng) {
    let len = buf.len();
    let at = |rng: &mut ChaCha8Rng| {
        if len == 0 {
            0
        } else {
            rng.random_range(0..len)
        }
    };
    match rng.random_range(0..8) {
        0 if len > 0 => {
            let i = at(rng);
            buf[i] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let i = at(rng);
            buf[i] = *[
                b'0', b'9', b'-', b'.', b'e', b' ', b'\n', 0xff, 0, b'#', b'"',
            ]
            .get(rng.random_range(0..11))
            .unwrap();
        }
        2 if len > 0 => {
            let i = at(rng);
            let n = rng.random_range(1..=16).min(len - i);
            buf.drain(i..i + n);
        }
        3 if len > 0 => {
            let i = at(rng);
            let n = rng.random_range(1..=32).min(len - i);
            let span = buf[i..i + n].to_vec();
            let j = rng.random_range(0..=buf.len());
            buf.splice(j..j, span);
        }
        4 | 5 => {
            let t = TOKENS[rng.random_range(0..TOKENS.len())].as_bytes();
            let j = rng.random_range(0..=buf.len());
            buf.splice(j..j, t.iter().copied());
        }
        6 if len > 0 => {
            buf.truncate(at(rng));
        }
        _ => {
            // Replace a run of digits (a number) with an interesting one.
            if let Some(i) = (0..len.max(1))
                .map(|_| at(rng))
                .take(8)
                .find(|&i| buf.get(i).is_some_and(u8::is_ascii_digit))
            {
                let end = (i..len).find(|&k| !buf[k].is_ascii_digit()).unwrap_or(len);
                let t = TOKENS[rng.random_range(0..20)].as_bytes();
                buf.splice(i..end, t.iter().copied());
            }
        }
    }
}

/// The seeds: the corpus files and binary PLY clouds and meshes written with our writer.
fn seeds() -> Vec<(String, Target, Vec<u8>)> {
    let mut out = vec![];
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus().join("seeds"))
        .expect("tests/fuzz/seeds exists")
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    for f in files {
        if let Some(t) = Target::of(&f) {
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            out.push((name, t, std::fs::read(&f).unwrap()));
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let positions = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
    ];
    let normals = [[0.0, 0.0, 1.0]; 4];
    let faces = [[0u32, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
    let scalar = [0.5f32, 1.0, 1.5, 2.0];
    for (name, double) in [("cloud-binary.ply", false), ("mesh-binary.ply", true)] {
        let mut data = ply::PlyData::new(&positions);
        data.double = double;
        if double {
            data.faces = Some(&faces);
        } else {
            data.normals = Some(&normals);
            data.scalars
                .push(("scalar_s", crate::data::PerPoint::Each(&scalar)));
        }
        let p = dir.path().join(name);
        ply::write_ply(&p, &data).unwrap();
        out.push((name.into(), Target::Ply, std::fs::read(&p).unwrap()));
    }
    out
}

/// Save a failing input under `found/` when `MEDIAL_FUZZ_SAVE` is set; its name either way.
fn record(target: Target, seed: &str, bytes: &[u8]) -> String {
    let hash = blake3::hash(bytes).to_hex()[..12].to_string();
    let ext = Path::new(seed)
        .extension()
        .map_or("bin".into(), |e| e.to_string_lossy().into_owned());
    let name = format!("{}-{hash}.{ext}", target.name());
    if std::env::var_os("MEDIAL_FUZZ_SAVE").is_some() {
        std::fs::write(corpus().join("found").join(&name), bytes).unwrap();
    }
    name
}

#[test]
fn every_seed_is_a_valid_input() {
    for (name, target, bytes) in seeds() {
        // A seed the readers refuse would only ever test their first check.
        let ok = match target {
            Target::Ply => ply::parse(Path::new(&name), &bytes).is_ok(),
            Target::Text { pts } => text::parse(Path::new(&name), &bytes, pts).is_ok(),
            Target::Job => {
                let source = Source {
                    text: String::from_utf8(bytes.clone()).unwrap(),
                    ..Source::default()
                };
                JobConfig::parse(source, &[]).is_ok()
            }
        };
        assert!(ok, "seed {name} is refused");
        assert_eq!(check(target, &bytes), Ok(()), "seed {name}");
    }
}

#[test]
fn the_inputs_found_earlier_keep_every_promise() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus().join("found"))
        .expect("tests/fuzz/found exists")
        .map(|e| e.unwrap().path())
        .filter(|p| Target::of(p).is_some())
        .collect();
    files.sort();
    for f in files {
        let target = Target::of(&f).unwrap();
        let bytes = std::fs::read(&f).unwrap();
        assert_eq!(check(target, &bytes), Ok(()), "{}", f.display());
    }
}

#[test]
fn mutated_inputs_are_refused_in_one_line_or_keep_every_promise() {
    let iterations = std::env::var("MEDIAL_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(ITERATIONS);
    let mut failures = vec![];
    for (k, (name, target, seed)) in seeds().into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_0000 + k as u64);
        for _ in 0..iterations {
            let mut buf = seed.clone();
            for _ in 0..rng.random_range(1..=4) {
                mutate(&mut buf, &mut rng);
            }
            if let Err(why) = check(target, &buf) {
                let saved = record(target, &name, &buf);
                failures.push(format!("{name} -> {saved}: {why}"));
            }
        }
    }
    failures.sort();
    failures.dedup();
    assert!(
        failures.is_empty(),
        "{} failing inputs (MEDIAL_FUZZ_SAVE=1 keeps them in tests/fuzz/found):\n{}",
        failures.len(),
        failures
            .iter()
            .take(20)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
}
