//! Meshes: the `face` element kept (polygons fan-triangulated) instead of skipped.

use super::*;

/// Read a triangle mesh from a PLY file in any encoding the cloud reader supports.
///
/// Vertices are the `x y z` of element `vertex` in the file's (absolute) coordinates; faces are
/// the list property `vertex_indices` (or `vertex_index`) of element `face`, with any integer
/// count and index types; polygons are fan-triangulated (`v0 v1 v2`, `v0 v2 v3`, ...), keeping
/// their orientation. Every other element and property is walked over and dropped. Vertices
/// no face uses are kept, so indices stay those of the file.
///
/// # Errors
/// [`Error::Input`] naming the file and where: no `face` element or no index list (header),
/// a non-finite coordinate (vertex), a face with fewer than 3 vertices or an index outside
/// the vertex element (face index, and byte offset or line), a truncated body; plus every
/// error of [`read_cloud`](crate::io::read_cloud)'s PLY reader.
pub fn read_mesh(path: &Path) -> Result<Mesh> {
    let bytes = crate::io::load(path)?;
    parse_mesh(path, &bytes)
}

/// [`read_mesh`] of a file held in `bytes`; `path` names it in errors.
pub(crate) fn parse_mesh(path: &Path, bytes: &[u8]) -> Result<Mesh> {
    let header = parse_header(path, bytes)?;
    let mut plan = Plan::new(path, &header.elements[header.vertex])?;
    // A mesh keeps only positions: no normals to validate, no extra columns to decode.
    plan.normals = None;
    plan.extras.clear();
    let mut sink = FaceSink::new(path, &header, bytes.len())?;
    let (cols, loc) = match header.encoding {
        Encoding::Ascii => decode_ascii(path, bytes, &header, &plan, Some(&mut sink))?,
        Encoding::Le => decode_binary::<false>(path, bytes, &header, &plan, Some(&mut sink))?,
        Encoding::Be => decode_binary::<true>(path, bytes, &header, &plan, Some(&mut sink))?,
    };
    validate::check_points(path, &cols.positions, None, |i| loc.name(i))?;
    Ok(Mesh {
        vertices: cols.positions,
        faces: sink.triangles,
    })
}

/// Collects the triangles of the `face` element while [`decode_binary`] or [`decode_ascii`]
/// walks the body: the walkers hand it each record's index list, it checks and triangulates.
#[derive(Debug)]
pub(super) struct FaceSink {
    /// Index of the `face` element in the header.
    pub(super) element: usize,
    /// Index of the index-list property within it.
    pub(super) list: usize,
    /// Vertices the header declares (the body must hold exactly these).
    pub(super) vertices: u64,
    /// The current record's indices.
    pub(super) items: Vec<f64>,
    pub(super) triangles: Vec<[u32; 3]>,
}

impl FaceSink {
    pub(super) fn new(path: &Path, h: &Header, file_len: usize) -> Result<FaceSink> {
        let mut faces = h
            .elements
            .iter()
            .enumerate()
            .filter(|(_, e)| e.name == "face");
        let Some((element, el)) = faces.next() else {
            return Err(Error::input(
                path,
                "header",
                "no `face` element (a point cloud, not a mesh)",
            ));
        };
        if let Some((_, second)) = faces.next() {
            return Err(line_err(path, second.line, "second `face` element"));
        }
        let Some(list) = el
            .prop("vertex_indices")
            .or_else(|| el.prop("vertex_index"))
        else {
            return Err(line_err(
                path,
                el.line,
                "element `face` has no property `vertex_indices` or `vertex_index`",
            ));
        };
        let name = &el.props[list].name;
        match el.props[list].kind {
            Kind::List(_, item) if item.is_integer() => {}
            Kind::List(..) => {
                return Err(line_err(
                    path,
                    el.line,
                    format!("face property `{name}` holds non-integer items"),
                ))
            }
            Kind::Scalar(_) => {
                return Err(line_err(
                    path,
                    el.line,
                    format!("face property `{name}` is a scalar, expected a list"),
                ))
            }
        }
        let vertices = h.elements[h.vertex].count;
        if vertices > 1 << 32 {
            return Err(line_err(
                path,
                h.elements[h.vertex].line,
                format!("{vertices} vertices: meshes index at most 2^32"),
            ));
        }
        // A record takes at least `min_size` bytes: bounds the allocation when the declared
        // count is a lie.
        let cap = (el.count as usize).min(file_len / el.min_size().max(1));
        Ok(FaceSink {
            element,
            list,
            vertices,
            items: Vec::new(),
            triangles: Vec::with_capacity(cap),
        })
    }

    /// Check the face whose indices are in `items` and append its fan of triangles; the error
    /// is the reason, for the caller to locate.
    pub(super) fn push_polygon(&mut self) -> std::result::Result<(), String> {
        let n = self.items.len();
        if n < 3 {
            return Err(format!("{n} vertex indices (a face needs at least 3)"));
        }
        for &v in &self.items {
            if v.fract() != 0.0 {
                return Err(format!("vertex index `{v}` is not an integer"));
            }
            if v < 0.0 || v >= self.vertices as f64 {
                return Err(format!(
                    "vertex index {v} out of range (the file has {} vertices)",
                    self.vertices
                ));
            }
        }
        let first = self.items[0] as u32;
        for w in self.items[1..].windows(2) {
            self.triangles.push([first, w[0] as u32, w[1] as u32]);
        }
        Ok(())
    }

    /// Walk the binary `face` element at `pos`; returns the offset after it.
    pub(super) fn read_binary<const BE: bool>(
        &mut self,
        path: &Path,
        bytes: &[u8],
        mut pos: usize,
        el: &Element,
    ) -> Result<usize> {
        // Every record holds at least one byte (a list count), so this loop ends with the file.
        for r in 0..el.count {
            let start = pos;
            pos = walk_record::<BE>(bytes, pos, el, None, Some((self.list, &mut self.items)))
                .map_err(|e| walk_error(path, el, r, start, bytes, e))?;
            self.push_polygon()
                .map_err(|reason| Error::input(path, format!("face {r} (byte {start})"), reason))?;
        }
        Ok(pos)
    }
}
