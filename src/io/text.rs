//! Plain-text clouds (`.xyz`, `.txt`, `.csv`, `.pts`): one point per line.
//!
//! Rules, chosen so that no file is read in a way its writer did not mean:
//!
//! - values are separated by whitespace and/or commas; `#` starts a comment that runs to the
//!   end of the line; blank and comment-only lines are skipped;
//! - the first data line may be a single integer: the point count (the Leica PTS
//!   convention, common in other text files too). It must then match the number of points;
//! - every data line must have the same number of columns, and that number must be **3**
//!   (`x y z`) or **6** (`x y z nx ny nz`). There is no agreed meaning for other counts
//!   (`x y z r g b`, `x y z i`, `x y z r g b nx ny nz` all exist), so they are rejected
//!   rather than guessed — convert such files to PLY, which names its columns;
//! - the one exception is `.pts`, whose column meaning is fixed by convention: **4** columns
//!   are `x y z intensity` and **7** are `x y z intensity r g b`; the intensity becomes the
//!   scalar `intensity`, colours are ignored.
//!
//! Errors name the line (1-based, counting every line of the file).

use std::path::Path;

use super::{validate, Loaded};
use crate::data::Vec3;
use crate::error::{Error, Result};

/// What the columns of a file mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    Xyz,
    XyzNormals,
    /// `.pts`: `x y z intensity`, possibly followed by `r g b`.
    PtsIntensity,
}

/// Read a text cloud.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let bytes = super::load(path)?;
    let pts = path
        .extension()
        .is_some_and(|e| e.to_string_lossy().eq_ignore_ascii_case("pts"));
    parse(path, &bytes, pts)
}

fn line_err(path: &Path, line: usize, reason: impl Into<String>) -> Error {
    Error::input(path, format!("line {line}"), reason)
}

/// The data part of a line: comment stripped.
fn data_part(line: &[u8]) -> &[u8] {
    match line.iter().position(|&b| b == b'#') {
        Some(k) => &line[..k],
        None => line,
    }
}

fn fields(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|&b| b.is_ascii_whitespace() || b == b',')
        .filter(|t| !t.is_empty())
}

/// Lines with their 1-based numbers.
fn numbered_lines(bytes: &[u8]) -> impl Iterator<Item = (usize, &[u8])> {
    bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l))
}

/// The line number of data record `i` (the `i`-th point): only used to name a bad point, so a
/// rescan is fine.
fn line_of_point(bytes: &[u8], skip_count_line: bool, i: usize) -> usize {
    numbered_lines(bytes)
        .filter(|(_, l)| fields(data_part(l)).next().is_some())
        .nth(i + usize::from(skip_count_line))
        .map_or(0, |(n, _)| n)
}

fn layout_for(path: &Path, line: usize, columns: usize, pts: bool) -> Result<Layout> {
    match (columns, pts) {
        (3, _) => Ok(Layout::Xyz),
        (6, _) => Ok(Layout::XyzNormals),
        (4 | 7, true) => Ok(Layout::PtsIntensity),
        _ => Err(columns_error(path, line, columns, pts)),
    }
}

fn columns_error(path: &Path, line: usize, columns: usize, pts: bool) -> Error {
    let allowed = if pts {
        "3 (x y z), 4 (x y z intensity), 6 (x y z nx ny nz) or 7 (x y z intensity r g b)"
    } else {
        "3 (x y z) or 6 (x y z nx ny nz)"
    };
    line_err(
        path,
        line,
        format!(
            "{columns} columns; expected {allowed} (convert other layouts to PLY, which names \
             its columns)"
        ),
    )
}

/// Parse a text cloud from `bytes`; `pts` enables the `.pts` column conventions.
pub(crate) fn parse(path: &Path, bytes: &[u8], pts: bool) -> Result<Loaded> {
    let mut positions: Vec<Vec3> = Vec::new();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut intensity: Vec<f32> = Vec::new();
    let mut declared: Option<(usize, u64)> = None;
    let mut shape: Option<(usize, usize, Layout)> = None; // (first line, columns, layout)
    let mut values = [0.0f64; 7];
    for (line, raw) in numbered_lines(bytes) {
        let data = data_part(raw);
        let mut count = 0;
        let mut n = 0;
        for t in fields(data) {
            if n < values.len() {
                values[n] = std::str::from_utf8(t)
                    .ok()
                    .and_then(|s| s.parse::<f64>().ok())
                    .ok_or_else(|| {
                        line_err(
                            path,
                            line,
                            format!(
                                "column {}: `{}` is not a number",
                                n + 1,
                                String::from_utf8_lossy(&t[..t.len().min(24)])
                            ),
                        )
                    })?;
            }
            n += 1;
            count = n;
        }
        if count == 0 {
            continue;
        }
        if count == 1 && shape.is_none() && declared.is_none() {
            let t = fields(data).next().unwrap_or_default();
            let c = std::str::from_utf8(t)
                .ok()
                .and_then(|s| s.parse::<u64>().ok());
            match c {
                Some(c) => {
                    declared = Some((line, c));
                    continue;
                }
                None => return Err(columns_error(path, line, 1, pts)),
            }
        }
        let (first, columns, layout) = match shape {
            Some(s) => s,
            None => {
                let s = (line, count, layout_for(path, line, count, pts)?);
                shape = Some(s);
                s
            }
        };
        if count != columns {
            return Err(line_err(
                path,
                line,
                format!(
                    "{count} columns, but line {first} (the first data line) has {columns}; \
                     every line must have the same columns"
                ),
            ));
        }
        positions.push([values[0], values[1], values[2]]);
        match layout {
            Layout::Xyz => {}
            Layout::XyzNormals => normals.push([values[3], values[4], values[5]]),
            Layout::PtsIntensity => intensity.push(values[3] as f32),
        }
    }
    let newlines = bytes.iter().filter(|&&b| b == b'\n').count();
    let last_line = (newlines + usize::from(!bytes.ends_with(b"\n"))).max(1);
    if let Some((line, c)) = declared {
        if c != positions.len() as u64 {
            return Err(line_err(
                path,
                line,
                format!(
                    "the first line declares {c} points but the file holds {}",
                    positions.len()
                ),
            ));
        }
    }
    validate::non_empty(
        path,
        positions.len(),
        &format!("line {last_line}"),
        "no data lines, only blank lines or comments",
    )?;
    let layout = shape.map(|s| s.2).unwrap_or(Layout::Xyz);
    let mut normals = (layout == Layout::XyzNormals).then_some(normals);
    validate::check_points(path, &positions, normals.as_deref_mut(), |i| {
        format!("line {}", line_of_point(bytes, declared.is_some(), i))
    })?;
    let mut properties: Vec<String> = ["x", "y", "z"].map(String::from).to_vec();
    let mut scalars = Vec::new();
    match layout {
        Layout::Xyz => {}
        Layout::XyzNormals => properties.extend(["nx", "ny", "nz"].map(String::from)),
        Layout::PtsIntensity => {
            properties.push("intensity".into());
            if shape.is_some_and(|s| s.1 == 7) {
                properties.extend(["red", "green", "blue"].map(String::from));
            }
            scalars.push(("intensity".to_string(), intensity));
        }
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    Ok(Loaded {
        positions,
        normals,
        scalars,
        format: format!("text ({ext})"),
        properties,
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn p(name: &str) -> PathBuf {
        PathBuf::from(name)
    }

    fn ok(text: &str) -> Loaded {
        parse(&p("t.xyz"), text.as_bytes(), false).unwrap()
    }

    fn err(name: &str, text: &str) -> String {
        let pts = name.ends_with(".pts");
        parse(&p(name), text.as_bytes(), pts)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn reads_xyz_with_comments_blank_lines_and_commas() {
        let l = ok("# header comment\n\n1 2 3\n4,5,6 # trailing\r\n  7 ,\t8, 9\n\n");
        assert_eq!(
            l.positions,
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
        );
        assert!(l.normals.is_none());
        assert_eq!(l.properties, ["x", "y", "z"]);
    }

    #[test]
    fn reads_normals_and_normalises_them() {
        let l = ok("0 0 0 0 0 2\n1 1 1 3 0 4\n");
        assert_eq!(l.normals.unwrap(), vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]);
        assert_eq!(l.properties.len(), 6);
    }

    #[test]
    fn count_line_is_checked() {
        let l = ok("2\n1 2 3\n4 5 6\n");
        assert_eq!(l.positions.len(), 2);
        assert_eq!(
            err("c.xyz", "3\n1 2 3\n4 5 6\n"),
            "c.xyz: line 1: the first line declares 3 points but the file holds 2"
        );
    }

    #[test]
    fn pts_intensity_columns() {
        let l = parse(&p("a.pts"), b"2\n1 2 3 -5 10 20 30\n4 5 6 7 1 2 3\n", true).unwrap();
        assert_eq!(l.positions, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(l.scalars, vec![("intensity".to_string(), vec![-5.0, 7.0])]);
        assert!(l.normals.is_none());
        let l = parse(&p("a.pts"), b"1 2 3 9\n", true).unwrap();
        assert_eq!(l.scalars[0].1, vec![9.0]);
    }

    #[test]
    fn rejects_ambiguous_column_counts() {
        let e = err("a.xyz", "1 2 3 4\n");
        assert!(e.starts_with("a.xyz: line 1: 4 columns; expected 3"), "{e}");
        let e = err("a.xyz", "# c\n1 2 3 4 5 6 7\n");
        assert!(e.starts_with("a.xyz: line 2: 7 columns"), "{e}");
        let e = err("a.pts", "1 2 3 4 5\n");
        assert!(e.starts_with("a.pts: line 1: 5 columns"), "{e}");
        let e = err("a.xyz", "1 2\n");
        assert!(e.starts_with("a.xyz: line 1: 2 columns"), "{e}");
        let e = err("a.xyz", "1.5\n1 2 3\n");
        assert!(e.starts_with("a.xyz: line 1: 1 columns"), "{e}");
    }

    #[test]
    fn rejects_inconsistent_columns_naming_the_line() {
        let e = err("a.xyz", "1 2 3\n\n4 5 6 0 0 1\n");
        assert_eq!(
            e,
            "a.xyz: line 3: 6 columns, but line 1 (the first data line) has 3; every line must \
             have the same columns"
        );
        let e = err("a.xyz", "1 2 3\n4 5\n");
        assert!(e.starts_with("a.xyz: line 2: 2 columns"), "{e}");
        let e = err("a.xyz", "1 2 3\n2\n");
        assert!(e.starts_with("a.xyz: line 2: 1 columns, but line 1"), "{e}");
    }

    #[test]
    fn rejects_non_numbers_naming_line_and_column() {
        assert_eq!(
            err("a.xyz", "1 2 3\n1 x 3\n"),
            "a.xyz: line 2: column 2: `x` is not a number"
        );
        assert_eq!(
            err("a.xyz", "1 2 3 4 5 6 7 8 9 z\n"),
            "a.xyz: line 1: 10 columns; expected 3 (x y z) or 6 (x y z nx ny nz) (convert \
             other layouts to PLY, which names its columns)"
        );
    }

    #[test]
    fn rejects_nan_and_zero_normals_naming_the_line() {
        assert_eq!(
            err("a.xyz", "# c\n1 2 3\n\n4 nan 6\n"),
            "a.xyz: line 4: coordinate y is NaN"
        );
        assert_eq!(
            err("a.xyz", "2\n1 2 3\n4 5 inf\n"),
            "a.xyz: line 3: coordinate z is +inf"
        );
        assert_eq!(
            err("a.xyz", "1 2 3 0 0 1\n1 2 3 0 0 0\n"),
            "a.xyz: line 2: zero-length normal"
        );
    }

    #[test]
    fn rejects_empty_files() {
        assert_eq!(
            err("a.xyz", "# only\n\n"),
            "a.xyz: line 2: the cloud has no points (no data lines, only blank lines or comments)"
        );
        assert!(err("a.xyz", "").contains("no points"));
        assert!(err("a.xyz", "0\n").contains("no points"));
    }

    #[test]
    fn never_panics_on_arbitrary_bytes() {
        use proptest::prelude::*;
        proptest!(|(bytes in proptest::collection::vec(
            prop_oneof![Just(b' '), Just(b'\n'), Just(b','), Just(b'#'), Just(b'1'), Just(b'.'),
                        Just(b'-'), Just(b'e'), any::<u8>()], 0..200), pts in any::<bool>())| {
            let _ = parse(&p("f.pts"), &bytes, pts);
        });
    }

    #[test]
    fn reads_through_read_cloud() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("a.XYZ");
        std::fs::write(&f, "1e6 0 0\n1000002 4 0\n").unwrap();
        let c = crate::io::read_cloud(&f).unwrap();
        assert_eq!(c.points.origin, [1e6 + 1.0, 2.0, 0.0]);
        assert_eq!(c.info.count, 2);
        assert_eq!(c.info.format, "text (xyz)");
    }
}
