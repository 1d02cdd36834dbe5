//! PLY: the reader for every encoding and the binary writer all run outputs use.
//!
//! **Reader.** Encodings `ascii`, `binary_little_endian`, `binary_big_endian`, version 1.0.
//! The element `vertex` must have scalar properties `x y z`, and optionally `nx ny nz` (all
//! three or none); any scalar type is accepted for them (`char uchar short ushort int uint
//! float double` and the aliases `int8 uint8 int16 uint16 int32 uint32 float32 float64`). The
//! other scalar vertex properties become [`Cloud::scalars`](super::Cloud::scalars) (as `f32`);
//! list properties and other elements (faces, edges, materials), before or after the
//! vertices, are skipped — by arithmetic when their records are fixed-size, by walking their
//! list counts otherwise, so a face list after the vertices is parsed, not guessed.
//!
//! Binary bodies are memory-mapped (see [`super`] for the contract of the map); when the
//! vertex element is fixed-size its records are decoded in parallel (rayon over blocks of records, each writing its own
//! slice of the output: the result does not depend on the thread count).
//!
//! The body must hold exactly what the header declares: a short body, trailing bytes, or in
//! ascii too few or too many lines are errors. ascii records are one per line (what every
//! writer produces); blank lines are tolerated only after the last element. ascii values are
//! taken at the precision they are written (parsed as `f64`), whatever type the header
//! declares: a `float` column written with nine digits keeps them.
//!
//! **Meshes.** [`read_mesh`] reads the same encodings through the same header parser and
//! record walkers, and keeps the `face` element's index lists instead of skipping them
//! (polygons fan-triangulated): the ground-truth meshes of issue 5 and any tool's output.
//!
//! **Writer.** [`write_ply`] always writes `binary_little_endian`, atomically, with the
//! property order `x y z nx ny nz <scalars> <ints> red green blue` and an optional triangle
//! `face` element: the layout MeshLab and CloudCompare read (their `scalar_*` convention for
//! per-point fields is the caller's choice of names).
//!
//! **Layout.** `header` parses the header every reader shares. `binary` and `ascii` decode
//! the bodies. `mesh` keeps faces and `write` writes. This file holds the entry points and
//! the plan of which vertex fields go where.

use std::io::Write;
use std::ops::Range;
use std::path::Path;

use rayon::prelude::*;

use super::{validate, Loaded};
use crate::data::mesh::Mesh;
use crate::data::point_set::sub;
use crate::data::{Aabb, Vec3};
use crate::error::{Error, IoContext, Result};

mod ascii;
mod binary;
mod header;
mod mesh;
mod stream;
mod write;

// Every piece sees every other's items: they are one reader split by encoding.
use ascii::*;
use binary::*;
use header::*;
use mesh::*;

#[cfg(test)]
pub(crate) use mesh::parse_mesh;
pub use mesh::read_mesh;
pub(crate) use stream::VertexStream;
pub use write::{write_ply, PlyData, PlyMeshWriter, Written};

/// Where the fields the reader needs sit among the vertex properties.
#[derive(Debug)]
struct Plan {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    /// The other scalar properties, in file order.
    extras: Vec<usize>,
    /// Decode fixed-size binary vertices already validated and recentred (the cloud reader,
    /// see [`decode_fixed_framed`]); the mesh reader keeps absolute positions.
    framed: bool,
}

impl Plan {
    fn new(path: &Path, el: &Element) -> Result<Plan> {
        let scalar = |name: &str| -> Result<Option<usize>> {
            match el.prop(name) {
                None => Ok(None),
                Some(k) => match el.props[k].kind {
                    Kind::Scalar(_) => Ok(Some(k)),
                    Kind::List(..) => Err(line_err(
                        path,
                        el.line,
                        format!("vertex property `{name}` is a list, expected a scalar"),
                    )),
                },
            }
        };
        let mut xyz = [0; 3];
        for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
            *slot = scalar(name)?.ok_or_else(|| {
                line_err(
                    path,
                    el.line,
                    format!("element `vertex` has no property `{name}`"),
                )
            })?;
        }
        let n = [scalar("nx")?, scalar("ny")?, scalar("nz")?];
        let normals = match n {
            [Some(a), Some(b), Some(c)] => Some([a, b, c]),
            [None, None, None] => None,
            _ => {
                let has: Vec<&str> = ["nx", "ny", "nz"]
                    .iter()
                    .zip(n)
                    .filter_map(|(name, k)| k.map(|_| *name))
                    .collect();
                return Err(line_err(
                    path,
                    el.line,
                    format!(
                        "element `vertex` has normal component(s) {} but not all of nx ny nz",
                        has.join(" ")
                    ),
                ));
            }
        };
        let used: Vec<usize> = xyz
            .iter()
            .chain(normals.iter().flatten())
            .copied()
            .collect();
        let extras = (0..el.props.len())
            .filter(|k| !used.contains(k) && matches!(el.props[*k].kind, Kind::Scalar(_)))
            .collect();
        Ok(Plan {
            xyz,
            normals,
            extras,
            framed: false,
        })
    }
}

/// The decoded vertex columns.
#[derive(Debug, Default)]
struct Columns {
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    extras: Vec<Vec<f32>>,
    /// `Some(b)` when the positions are already recentred on the centre of `b`, the bounding
    /// box of the absolute positions, and have been validated (finite coordinates; finite,
    /// non-zero normals, normalised): [`decode_fixed_framed`].
    frame: Option<Aabb>,
}

impl Columns {
    fn with_capacity(plan: &Plan, cap: usize) -> Columns {
        Columns {
            positions: Vec::with_capacity(cap),
            normals: plan.normals.map(|_| Vec::with_capacity(cap)),
            extras: plan
                .extras
                .iter()
                .map(|_| Vec::with_capacity(cap))
                .collect(),
            frame: None,
        }
    }

    /// Append `other`'s vertices (decoded with the same plan).
    fn append(&mut self, other: Columns) {
        self.positions.extend(other.positions);
        if let (Some(all), Some(n)) = (self.normals.as_mut(), other.normals) {
            all.extend(n);
        }
        for (all, e) in self.extras.iter_mut().zip(other.extras) {
            all.extend(e);
        }
    }

    /// Append one vertex given the values of all its scalar properties (by property index).
    fn push_row(&mut self, plan: &Plan, row: &[f64]) {
        let [x, y, z] = plan.xyz;
        self.positions.push([row[x], row[y], row[z]]);
        if let (Some(n), Some([a, b, c])) = (&mut self.normals, plan.normals) {
            n.push([row[a], row[b], row[c]]);
        }
        for (col, &k) in self.extras.iter_mut().zip(&plan.extras) {
            col.push(row[k] as f32);
        }
    }
}

/// How to name vertex `i` in validation errors.
#[derive(Clone, Copy)]
enum VertexLoc {
    /// ascii: vertex `i` is on line `first + i`.
    Line { first: usize },
    /// fixed-size binary: vertex `i` starts at byte `start + i·stride`.
    Byte { start: usize, stride: usize },
    /// variable-size binary records.
    Index,
}

impl VertexLoc {
    fn name(self, i: usize) -> String {
        match self {
            VertexLoc::Line { first } => format!("vertex {i} (line {})", first + i),
            VertexLoc::Byte { start, stride } => {
                format!("vertex {i} (byte {})", start + i * stride)
            }
            VertexLoc::Index => format!("vertex {i}"),
        }
    }
}

/// Read a PLY file.
pub(crate) fn read(path: &Path) -> Result<Loaded> {
    let bytes = super::load(path)?;
    parse(path, &bytes)
}

/// The vertex count a PLY file's header declares, whether the vertices have normals, the
/// fewest bytes one vertex record can take (its scalars' sizes in binary, `0 0 0\n` in
/// ascii); from the first 1 MiB of the file, `None` when the header does not parse there.
pub(crate) fn declared_vertices(path: &Path) -> Option<(u64, bool, usize)> {
    use std::io::Read;
    let mut head = Vec::new();
    std::fs::File::open(path)
        .ok()?
        .take(1 << 20)
        .read_to_end(&mut head)
        .ok()?;
    let header = parse_header(path, &head).ok()?;
    let vertex = &header.elements[header.vertex];
    let has = |n: &str| vertex.props.iter().any(|p| p.name == n);
    let normals = has("nx") && has("ny") && has("nz");
    let min_record = match header.encoding {
        Encoding::Ascii => 2 * vertex.props.len().max(3),
        Encoding::Le | Encoding::Be => vertex
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List(c, _) => c.size(),
            })
            .sum(),
    };
    Some((vertex.count, normals, min_record))
}

/// Decode a PLY file held in `bytes`; `path` names it in errors.
pub(crate) fn parse(path: &Path, bytes: &[u8]) -> Result<Loaded> {
    let header = parse_header(path, bytes)?;
    let vertex = &header.elements[header.vertex];
    let mut plan = Plan::new(path, vertex)?;
    plan.framed = true;
    let (mut cols, loc) = match header.encoding {
        Encoding::Ascii => decode_ascii(path, bytes, &header, &plan, None)?,
        Encoding::Le => decode_binary::<false>(path, bytes, &header, &plan, None)?,
        Encoding::Be => decode_binary::<true>(path, bytes, &header, &plan, None)?,
    };
    validate::non_empty(path, cols.positions.len(), "header", "element vertex 0")?;
    if cols.frame.is_none() {
        validate::check_points(path, &cols.positions, cols.normals.as_deref_mut(), |i| {
            loc.name(i)
        })?;
    }
    let scalars = plan
        .extras
        .iter()
        .map(|&k| vertex.props[k].name.clone())
        .zip(cols.extras)
        .collect();
    Ok(Loaded {
        positions: cols.positions,
        normals: cols.normals,
        scalars,
        format: format!("PLY {}", header.encoding.name()),
        properties: vertex.props.iter().map(|p| p.name.clone()).collect(),
        header: Some(header.text),
        frame: cols.frame,
        ..Default::default()
    })
}

#[cfg(test)]
mod tests;
