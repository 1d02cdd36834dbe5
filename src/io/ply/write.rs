//! The writer: binary little-endian, atomically, in the layout MeshLab and CloudCompare read.

use super::*;
use crate::data::PerPoint;

/// What [`write_ply`] writes: per-vertex arrays, all of the same length as `positions`, and
/// optional triangles.
#[derive(Debug, Clone, Default)]
pub struct PlyData<'a> {
    /// Vertex positions in absolute coordinates.
    pub positions: &'a [Vec3],
    /// Write `x y z` as `double` instead of `float`. Georeferenced coordinates need it: an
    /// `f32` at 10⁶ m resolves only ~6 cm.
    pub double: bool,
    /// Normals, written as `float nx ny nz`.
    pub normals: Option<&'a [Vec3]>,
    /// Per-vertex fields written as `property float NAME`, names verbatim (callers pass
    /// `scalar_distance` etc., the prefix CloudCompare shows as a scalar field).
    pub scalars: Vec<(&'a str, PerPoint<'a, f32>)>,
    /// Per-vertex fields written as `property int NAME` (e.g. `label`).
    pub ints: Vec<(&'a str, PerPoint<'a, i32>)>,
    /// Per-vertex colours, `uchar red green blue`.
    pub colors: Option<&'a [[u8; 3]]>,
    /// Instead of `colors`: each vertex coloured by this function of its first `ints` value
    /// (a part's colour from its label), so no array of colours is made.
    pub colors_of_first_int: Option<fn(i32) -> [u8; 3]>,
    /// Triangles as vertex indices: `element face` with `property list uchar int
    /// vertex_indices`.
    pub faces: Option<&'a [[u32; 3]]>,
    /// `comment` lines (newlines in them are replaced by spaces).
    pub comments: Vec<String>,
    /// When set, `positions` are relative to this point, which is added to each as it is
    /// written (`PointSet::absolute`, the same bits): a cloud is written from its local
    /// frame without an absolute copy of it.
    pub origin: Option<Vec3>,
    /// Called with each range of vertices once it is written, for a caller whose arrays are
    /// mapped files to hand their pages back ([`crate::data::Column::release`]).
    pub written: Option<Written<'a>>,
}

/// The callback of [`PlyData::written`].
#[derive(Clone, Copy)]
pub struct Written<'a>(pub &'a (dyn Fn(Range<usize>) + Sync));

impl std::fmt::Debug for Written<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Written(..)")
    }
}

impl<'a> PlyData<'a> {
    /// Just positions, as `float`.
    pub fn new(positions: &'a [Vec3]) -> PlyData<'a> {
        PlyData {
            positions,
            ..Default::default()
        }
    }

    /// Assert the invariants of the arrays (a caller bug otherwise).
    pub(super) fn check(&self) {
        let n = self.positions.len();
        assert!(
            n <= i32::MAX as usize,
            "PLY face indices are `int`: at most 2^31-1 vertices"
        );
        if let Some(v) = self.normals {
            assert_eq!(v.len(), n, "one normal per vertex");
        }
        if let Some(v) = self.colors {
            assert_eq!(v.len(), n, "one colour per vertex");
        }
        if self.colors_of_first_int.is_some() {
            assert!(
                self.colors.is_none() && !self.ints.is_empty(),
                "colours from the first int property need one, and no colour array"
            );
        }
        let names = self.scalars.iter().map(|(s, v)| (*s, v.len()));
        for (name, len) in names.chain(self.ints.iter().map(|(s, v)| (*s, v.len()))) {
            assert_eq!(len, n, "property `{name}`: one value per vertex");
            assert!(
                !name.is_empty() && !name.chars().any(char::is_whitespace),
                "property name `{name}` must be one non-empty word"
            );
        }
        if let Some(faces) = self.faces {
            assert!(faces.len() <= u32::MAX as usize);
            for f in faces {
                assert!(
                    f.iter().all(|&i| (i as usize) < n),
                    "face {f:?} indexes past {n} vertices"
                );
            }
        }
    }

    pub(super) fn header(&self) -> String {
        self.header_with(self.positions.len(), self.faces.map(<[_]>::len))
    }

    /// The header of a file of these properties with `vertices` vertices and `faces` faces
    /// (no face element when `None`).
    fn header_with(&self, vertices: usize, faces: Option<usize>) -> String {
        let mut h = String::from("ply\nformat binary_little_endian 1.0\n");
        for c in &self.comments {
            h += &format!("comment {}\n", c.replace(['\n', '\r'], " "));
        }
        h += &format!("element vertex {vertices}\n");
        let xyz = if self.double { "double" } else { "float" };
        for c in ["x", "y", "z"] {
            h += &format!("property {xyz} {c}\n");
        }
        if self.normals.is_some() {
            h += "property float nx\nproperty float ny\nproperty float nz\n";
        }
        for (name, _) in &self.scalars {
            h += &format!("property float {name}\n");
        }
        for (name, _) in &self.ints {
            h += &format!("property int {name}\n");
        }
        if self.colors.is_some() || self.colors_of_first_int.is_some() {
            h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        }
        if let Some(f) = faces {
            h += &format!("element face {f}\nproperty list uchar int vertex_indices\n");
        }
        h += "end_header\n";
        h
    }

    /// Append the records of vertices `range` to `out`.
    pub(super) fn encode_vertices(&self, range: Range<usize>, out: &mut Vec<u8>) {
        for i in range {
            let p = match self.origin {
                Some(o) => crate::data::point_set::add(self.positions[i], o),
                None => self.positions[i],
            };
            for c in p {
                if self.double {
                    out.extend_from_slice(&c.to_le_bytes());
                } else {
                    out.extend_from_slice(&(c as f32).to_le_bytes());
                }
            }
            if let Some(n) = self.normals {
                for c in n[i] {
                    out.extend_from_slice(&(c as f32).to_le_bytes());
                }
            }
            for (_, v) in &self.scalars {
                out.extend_from_slice(&v.at(i).to_le_bytes());
            }
            for (_, v) in &self.ints {
                out.extend_from_slice(&v.at(i).to_le_bytes());
            }
            if let Some(c) = self.colors {
                out.extend_from_slice(&c[i]);
            }
            if let Some(f) = self.colors_of_first_int {
                out.extend_from_slice(&f(self.ints[0].1.at(i)));
            }
        }
    }
}

/// Write `data` as a binary little-endian PLY file, atomically (temporary file, fsync,
/// rename: see [`crate::io::atomic`]).
///
/// # Panics
/// When an array's length differs from `positions`', a face indexes past the vertices, or a
/// property name is not one word: caller bugs, not input errors.
///
/// # Errors
/// [`Error::Io`] naming the file.
pub fn write_ply(path: &Path, data: &PlyData<'_>) -> Result<()> {
    data.check();
    let header = data.header();
    let n = data.positions.len();
    crate::io::atomic::write_atomic(path, |w| {
        w.write_all(header.as_bytes()).at(path)?;
        // Blocks are encoded in parallel and written in order, a wave at a time, so memory
        // stays bounded and the bytes do not depend on the thread count.
        let blocks: Vec<usize> = (0..n).step_by(BLOCK).collect();
        let wave = 4 * rayon::current_num_threads();
        for starts in blocks.chunks(wave) {
            let encoded: Vec<Vec<u8>> = starts
                .par_iter()
                .map(|&s| {
                    let mut buf = Vec::new();
                    data.encode_vertices(s..(s + BLOCK).min(n), &mut buf);
                    buf
                })
                .collect();
            for b in &encoded {
                w.write_all(b).at(path)?;
            }
            if let Some(Written(done)) = data.written {
                let first = starts[0];
                done(first..(starts[starts.len() - 1] + BLOCK).min(n));
            }
        }
        if let Some(faces) = data.faces {
            for f in faces {
                w.write_all(&face_record(f)).at(path)?;
            }
        }
        Ok(())
    })
}

/// A triangle's record: the count 3, then its indices as `int`.
fn face_record(f: &[u32; 3]) -> [u8; 13] {
    let mut rec = [0u8; 13];
    rec[0] = 3;
    for (k, &v) in f.iter().enumerate() {
        rec[1 + 4 * k..5 + 4 * k].copy_from_slice(&(v as i32).to_le_bytes());
    }
    rec
}

/// A binary PLY mesh written as its vertices and faces arrive, for a mesh that is never held
/// whole ([`crate::stages::reconstruct::stream`]): the counts are known up front, the vertex
/// records go straight into the file's temporary ([`crate::io::atomic::temp_path`]) after the
/// header, the faces into a second temporary beside it that [`PlyMeshWriter::finish`] appends,
/// then renames the whole over the target. The bytes are those [`write_ply`] writes for the
/// same arrays; until `finish` the target is untouched, and a writer dropped unfinished
/// removes its temporaries.
pub struct PlyMeshWriter {
    path: std::path::PathBuf,
    out: Option<std::io::BufWriter<std::fs::File>>,
    faces_path: std::path::PathBuf,
    faces: Option<std::io::BufWriter<std::fs::File>>,
    header: String,
    vertices_left: usize,
    faces_left: usize,
}

impl PlyMeshWriter {
    /// Start `path` for `vertices` vertices and `faces` faces with the properties of `layout`
    /// (its arrays' contents are not used, only which are present, their names and the
    /// comments).
    ///
    /// # Errors
    /// [`Error::Io`] naming a temporary file that cannot be created; [`Error::Numerical`]
    /// for more vertices than a PLY file's `int` indices reach.
    pub fn create(
        path: &Path,
        layout: &PlyData<'_>,
        vertices: usize,
        faces: usize,
    ) -> Result<PlyMeshWriter> {
        if vertices > i32::MAX as usize || faces > u32::MAX as usize {
            return Err(Error::Numerical {
                stage: "write".into(),
                reason: format!(
                    "{}: {vertices} vertices and {faces} faces; a PLY file's `int` indices \
                     reach 2^31 - 1 vertices",
                    path.display()
                ),
            });
        }
        let tmp = crate::io::atomic::temp_path(path);
        let faces_path = crate::io::atomic::temp_path(&path.with_extension("faces"));
        let open = |p: &Path| {
            std::fs::File::create(p)
                .map(|f| std::io::BufWriter::with_capacity(1 << 20, f))
                .at(p)
        };
        let mut writer = PlyMeshWriter {
            path: path.to_path_buf(),
            out: Some(open(&tmp)?),
            faces_path: faces_path.clone(),
            faces: None,
            header: layout.header_with(0, Some(0)),
            vertices_left: vertices,
            faces_left: faces,
        };
        writer.faces = Some(open(&faces_path)?);
        let header = layout.header_with(vertices, Some(faces));
        writer.out_mut().write_all(header.as_bytes()).at(&tmp)?;
        Ok(writer)
    }

    fn out_mut(&mut self) -> &mut std::io::BufWriter<std::fs::File> {
        self.out
            .as_mut()
            .expect("an unfinished writer has its file")
    }

    /// Append the vertices of `data` (the same properties as the layout's, every array of
    /// one length).
    ///
    /// # Panics
    /// When the properties differ from the layout's or more vertices come than announced:
    /// caller bugs.
    ///
    /// # Errors
    /// [`Error::Io`] naming the file.
    pub fn vertices(&mut self, data: &PlyData<'_>) -> Result<()> {
        let n = data.positions.len();
        assert_eq!(
            data.header_with(0, Some(0)),
            self.header,
            "the vertices' properties are the layout's"
        );
        assert!(n <= self.vertices_left, "more vertices than announced");
        data.check();
        self.vertices_left -= n;
        let tmp = crate::io::atomic::temp_path(&self.path);
        let mut buf = Vec::with_capacity(64 * BLOCK.min(n));
        for s in (0..n).step_by(BLOCK) {
            buf.clear();
            data.encode_vertices(s..(s + BLOCK).min(n), &mut buf);
            self.out_mut().write_all(&buf).at(&tmp)?;
        }
        Ok(())
    }

    /// Append triangles (indices into all the vertices, announced or written).
    ///
    /// # Panics
    /// When more faces come than announced, or one indexes past the announced vertices.
    ///
    /// # Errors
    /// [`Error::Io`] naming the faces' temporary file.
    pub fn faces(&mut self, faces: &[[u32; 3]]) -> Result<()> {
        assert!(faces.len() <= self.faces_left, "more faces than announced");
        self.faces_left -= faces.len();
        let path = self.faces_path.clone();
        let w = self
            .faces
            .as_mut()
            .expect("an unfinished writer has its faces");
        for f in faces {
            w.write_all(&face_record(f)).at(&path)?;
        }
        Ok(())
    }

    /// Append the faces to the vertices and make the file `path`, atomically.
    ///
    /// # Errors
    /// When fewer vertices or faces came than announced ([`Error::Numerical`], a caller bug
    /// the file must not hide), or [`Error::Io`] naming the file.
    pub fn finish(mut self) -> Result<()> {
        if self.vertices_left != 0 || self.faces_left != 0 {
            return Err(Error::Numerical {
                stage: "write".into(),
                reason: format!(
                    "{}: {} vertices and {} faces announced were never written",
                    self.path.display(),
                    self.vertices_left,
                    self.faces_left
                ),
            });
        }
        let tmp = crate::io::atomic::temp_path(&self.path);
        let faces = self
            .faces
            .take()
            .expect("an unfinished writer has its faces");
        let mut out = self.out.take().expect("an unfinished writer has its file");
        let result = (|| {
            faces
                .into_inner()
                .map_err(|e| Error::io(&self.faces_path, e.into_error()))?;
            let mut from = std::fs::File::open(&self.faces_path).at(&self.faces_path)?;
            std::io::copy(&mut from, &mut out).at(&tmp)?;
            let file = out
                .into_inner()
                .map_err(|e| Error::io(&tmp, e.into_error()))?;
            let _ = std::fs::remove_file(&self.faces_path);
            crate::io::atomic::commit(&self.path, file, crate::io::atomic::Durability::Synced)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result
    }
}

impl Drop for PlyMeshWriter {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.faces_path);
        if self.out.take().is_some() {
            let _ = std::fs::remove_file(crate::io::atomic::temp_path(&self.path));
        }
    }
}
