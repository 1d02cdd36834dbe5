//! The Poisson surface cleaned up and written as it is extracted, a layer of cells at a
//! time, so that the mesh is never held whole: besides the grid's values, a surface holds a
//! window of two layers and a component number per vertex (issue 14).
//!
//! # The same mesh as extracting it whole
//! [`stream_surface`] gives, vertex for vertex and bit for bit, the mesh that
//! [`super::poisson::extract`] followed by [`super::cleanup::drop_small_components`] gives,
//! with the same normals ([`Mesh::vertex_normals`]) and the same report
//! ([`MeshStats::of`]); the tests hold it to that on random grids. It can, because the whole
//! extraction numbers vertices by their grid edge's key and faces by their cell's: both orders
//! run layer by layer up the z axis.
//!
//! - A vertex lies on an edge whose lower node is in node layer `k`; only the cell layers
//!   `k − 1` and `k` make it. So once cell layer `k` is marched, layer `k`'s vertices are all
//!   known: they are numbered, given their normals (the faces of cell layers `k − 1` and `k`,
//!   in face order, as [`Mesh::vertex_normals`] sums them) and written.
//! - Cell layer `k − 1`'s faces use only node layers `k − 1` and `k`, so they are written
//!   then, one layer behind the vertices. Nothing older than a layer is kept.
//!
//! # The clean-up before the first vertex
//! The clean-up drops the mesh's components that are inner cavities or small pieces by their
//! signed volume, which needs every component's faces before the first vertex is written. So
//! a first pass walks the layers the same way without keeping a face: it numbers the
//! vertices, joins each face's corners in a union-find over the vertices (faces sharing a
//! vertex are one component, as [`Mesh::components`] has it; 4 bytes a vertex, the one array
//! that grows with the mesh), and sums each component's faces, vertices, volume and bounds
//! at its root. The keep rule is then the mesh clean-up's, and the second pass writes only
//! the kept components' vertices and faces, renumbered in order. The volumes are summed in
//! another order than [`super::cleanup::component_volumes`] does, so a component within
//! rounding of the threshold (`min_fraction` of the largest, or zero) could be decided the
//! other way; a closed component's volume does not depend on the point it is summed about.
//!
//! # What is checked as it streams
//! Every edge's two faces are counted as they are written, and an edge is checked (two
//! faces, opposite directions) once no later face can use it: when the layer of its lower
//! vertex is done. So `closed_manifold` and the genus (Euler characteristic per component)
//! are measured on the mesh written, not assumed from the construction.

use std::collections::{BTreeMap, HashMap};

use rayon::prelude::*;

use super::cleanup::CleanupReport;
use super::isosurface::{corner_offset, march_cell, nudged, CellFace};
use super::poisson::Indicator;
use crate::data::mesh::Mesh;
use crate::data::point_set::{cross, dot, norm, scale, sub, Aabb, Vec3};
use crate::error::{Error, Result};

/// Where a mesh goes as it is made: the counts and bounds first, then vertices and faces in
/// order, each face only after its vertices.
pub trait MeshSink {
    /// Once, before anything else: how many vertices and faces will come, and the vertices'
    /// bounding box (`None` for an empty mesh).
    ///
    /// # Errors
    /// The sink's own (e.g. a file that cannot be created).
    fn begin(&mut self, vertices: usize, faces: usize, bounds: Option<Aabb>) -> Result<()>;

    /// The next vertices, in order.
    ///
    /// # Errors
    /// The sink's own.
    fn vertices(&mut self, chunk: &VertexChunk<'_>) -> Result<()>;

    /// The next faces, in order, as indices into all the vertices sent so far. No later face
    /// uses a vertex below `retired`, so a sink may forget those.
    ///
    /// # Errors
    /// The sink's own.
    fn faces(&mut self, faces: &[[u32; 3]], retired: u32) -> Result<()>;
}

/// A run of vertices for a [`MeshSink`]: every slice of one length.
#[derive(Debug, Clone, Copy)]
pub struct VertexChunk<'a> {
    /// Positions, in the working points' local frame.
    pub positions: &'a [Vec3],
    /// Unit normals ([`Mesh::vertex_normals`]).
    pub normals: &'a [Vec3],
    /// Each vertex's reconstruction part.
    pub parts: &'a [u32],
    /// Each vertex's owning working point.
    pub owners: &'a [u32],
}

/// What a mesh measures as a whole, as [`super::ReconstructReport`] reports it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MeshStats {
    /// Vertices.
    pub vertices: usize,
    /// Faces.
    pub faces: usize,
    /// Connected components (faces sharing a vertex).
    pub components: usize,
    /// Genus per component, numbered by first face ([`Mesh::genus`]; `null` where not a
    /// closed oriented manifold).
    pub genus: Vec<Option<u32>>,
    /// Every edge has two faces that use it in opposite directions.
    pub closed_manifold: bool,
    /// Signed enclosed volume ([`Mesh::volume`]).
    pub volume: f64,
    /// Surface area ([`Mesh::area`]).
    pub area: f64,
}

impl MeshStats {
    /// The statistics of a whole mesh.
    pub fn of(mesh: &Mesh) -> MeshStats {
        MeshStats {
            vertices: mesh.vertices.len(),
            faces: mesh.faces.len(),
            components: mesh.components().count,
            genus: mesh.genus(),
            closed_manifold: mesh.edge_manifold_report().is_closed_oriented_manifold(),
            volume: mesh.volume(),
            area: mesh.area(),
        }
    }
}

/// Send a whole mesh (each vertex's part and owner beside it) to `sink`, and measure it.
///
/// # Errors
/// The sink's.
pub fn write_mesh(
    mesh: &Mesh,
    parts: &[u32],
    owners: &[u32],
    sink: &mut dyn MeshSink,
) -> Result<MeshStats> {
    // The finite vertices' box, as the picture of a whole mesh frames it.
    let finite: Vec<Vec3> = mesh
        .vertices
        .iter()
        .copied()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    sink.begin(mesh.vertices.len(), mesh.faces.len(), Aabb::of(&finite))?;
    let normals = mesh.vertex_normals();
    sink.vertices(&VertexChunk {
        positions: &mesh.vertices,
        normals: &normals,
        parts,
        owners,
    })?;
    sink.faces(&mesh.faces, 0)?;
    Ok(MeshStats::of(mesh))
}

/// A sink that keeps the mesh, for callers that want it whole (tests, the library API).
#[derive(Debug, Clone, Default)]
pub struct MeshCollector {
    /// The mesh.
    pub mesh: Mesh,
    /// Normals as sent.
    pub normals: Vec<Vec3>,
    /// Each vertex's part.
    pub parts: Vec<u32>,
    /// Each vertex's owner.
    pub owners: Vec<u32>,
}

impl MeshSink for MeshCollector {
    fn begin(&mut self, vertices: usize, faces: usize, _: Option<Aabb>) -> Result<()> {
        self.mesh.vertices.reserve(vertices);
        self.mesh.faces.reserve(faces);
        Ok(())
    }

    fn vertices(&mut self, c: &VertexChunk<'_>) -> Result<()> {
        self.mesh.vertices.extend_from_slice(c.positions);
        self.normals.extend_from_slice(c.normals);
        self.parts.extend_from_slice(c.parts);
        self.owners.extend_from_slice(c.owners);
        Ok(())
    }

    fn faces(&mut self, faces: &[[u32; 3]], _: u32) -> Result<()> {
        self.mesh.faces.extend_from_slice(faces);
        Ok(())
    }
}

/// A sink that keeps nothing (ranks other than the root).
#[derive(Debug, Clone, Copy, Default)]
pub struct NullSink;

impl MeshSink for NullSink {
    fn begin(&mut self, _: usize, _: usize, _: Option<Aabb>) -> Result<()> {
        Ok(())
    }
    fn vertices(&mut self, _: &VertexChunk<'_>) -> Result<()> {
        Ok(())
    }
    fn faces(&mut self, _: &[[u32; 3]], _: u32) -> Result<()> {
        Ok(())
    }
}

/// Bytes [`stream_surface`] holds besides the grid's values, for a surface of about
/// `vertices` vertices over `layers` node layers: each vertex's component (4 bytes, the one
/// array that grows with the mesh, counted at 12 for the moment its growing buffer is
/// copied), and 1250 bytes per vertex of the densest layer (measured: the two layers' faces
/// with their corners' keys and positions, the layer's corners before deduplication, the
/// edges being checked, the first pass's per-vertex sums, the renumbering, and the sink's
/// window). The densest layer is taken as four times a mean one, or a quarter of the surface
/// for a flat face lying in one layer (a table top, a floor; a cube's top face holds about a
/// fifth of its vertices), whichever is more.
pub fn min_bytes(vertices: usize, layers: usize) -> u64 {
    let densest = (4 * vertices.div_ceil(layers.max(1)))
        .max(vertices.div_ceil(4))
        .min(vertices);
    12 * vertices as u64 + 1250 * densest as u64
}

/// The extractor's function at node `(i, j, k)` of `ind`, as [`super::poisson::extract`]
/// hands it to the isosurface (`(level − value)·h`) and the isosurface nudges it
/// ([`super::isosurface::nudged`]).
fn node_value(ind: &Indicator, i: usize, j: usize, k: usize) -> f64 {
    let n = ind.grid.nodes();
    let v = (ind.iso - ind.values[i + n[0] * (j + n[1] * k)]) * ind.grid.h;
    nudged(&ind.grid, [i, j, k], v)
}

/// An error naming the first node inside the grid's outer layer whose value is NaN, as the
/// whole extraction refuses one (the outer layer is forced outside whatever its value).
fn check_finite(ind: &Indicator) -> Result<()> {
    let n = ind.grid.nodes();
    let at = (0..ind.values.len()).into_par_iter().find_first(|&idx| {
        let (i, j, k) = (idx % n[0], (idx / n[0]) % n[1], idx / (n[0] * n[1]));
        node_value(ind, i, j, k).is_nan()
    });
    match at {
        None => Ok(()),
        Some(idx) => {
            let (i, j, k) = (idx % n[0], (idx / n[0]) % n[1], idx / (n[0] * n[1]));
            Err(Error::Numerical {
                stage: "reconstruct".into(),
                reason: format!(
                    "implicit function is NaN at {:?}",
                    ind.grid.node_position(i, j, k)
                ),
            })
        }
    }
}

/// The cells of layer `k` marched: their faces in face order, corners as (edge key,
/// position).
fn march_layer(ind: &Indicator, k: usize) -> Vec<Corners> {
    let grid = &ind.grid;
    let rows: Vec<Vec<Corners>> = (0..grid.cells[1])
        .into_par_iter()
        .map(|j| {
            let mut out = Vec::new();
            for i in 0..grid.cells[0] {
                let g = [i, j, k];
                let values: [f64; 8] = std::array::from_fn(|c| {
                    let (a, b, d) = corner_offset(c as u8);
                    node_value(ind, g[0] + a, g[1] + b, g[2] + d)
                });
                march_cell(grid, g, &values, &mut |f: CellFace| out.push(f.corners));
            }
            out
        })
        .collect();
    rows.concat()
}

/// A face's corners: (edge key, position).
type Corners = [(u64, Vec3); 3];

/// One step of [`walk`]: node layer `k`'s vertices, numbered from `base` in edge-key order
/// (the whole extraction's numbering), and the faces of cell layer `k − 1` (whose corners are
/// all numbered now) with their corners' numbers.
struct Layer<'a> {
    base: u32,
    vertices: &'a [(u64, Vec3)],
    /// Each of `vertices`' unit normal: the faces of cell layers `k − 1` and `k` that use it,
    /// summed in face order ([`Mesh::vertex_normals`]).
    normals: Vec<Vec3>,
    faces: &'a [Corners],
    indices: Vec<[u32; 3]>,
}

/// March the whole surface of `ind` a layer at a time, handing `visit` each node layer's
/// vertices (with their normals when `normals`) and the faces one cell layer below them.
fn walk(
    ind: &Indicator,
    normals: bool,
    mut visit: impl FnMut(Layer<'_>) -> Result<()>,
) -> Result<()> {
    let grid = &ind.grid;
    let n = grid.nodes();
    let layer_of = |key: u64| key / 8 / (n[0] as u64 * n[1] as u64);
    let mut below: Vec<Corners> = Vec::new();
    let mut below_keys: Vec<u64> = Vec::new();
    let mut below_base = 0u32;
    let mut next = 0u64;
    for k in 0..n[2] {
        let above = if k < grid.cells[2] {
            march_layer(ind, k)
        } else {
            Vec::new()
        };
        let mut vertices: Vec<(u64, Vec3)> = below
            .iter()
            .chain(&above)
            .flat_map(|c| c.iter().copied())
            .filter(|v| layer_of(v.0) == k as u64)
            .collect();
        vertices.sort_unstable_by_key(|v| v.0);
        vertices.dedup_by_key(|v| v.0);
        if next + vertices.len() as u64 > u32::MAX as u64 {
            return Err(Error::Numerical {
                stage: "reconstruct".into(),
                reason: "the surface has more than 2^32 vertices".into(),
            });
        }
        let base = next as u32;
        next += vertices.len() as u64;
        let keys: Vec<u64> = vertices.iter().map(|v| v.0).collect();
        let normals = if normals {
            let mut acc = vec![[0.0; 3]; keys.len()];
            for c in below.iter().chain(&above) {
                let nrm = cross(sub(c[1].1, c[0].1), sub(c[2].1, c[0].1));
                for &(key, _) in c {
                    if let Ok(at) = keys.binary_search(&key) {
                        acc[at] = crate::data::point_set::add(acc[at], nrm);
                    }
                }
            }
            acc.into_iter()
                .map(|a| {
                    let l = norm(a);
                    if l > 0.0 {
                        scale(a, 1.0 / l)
                    } else {
                        [0.0; 3]
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        let index = |key: u64| -> u32 {
            let (keys, base) = if layer_of(key) == k as u64 {
                (&keys, base)
            } else {
                (&below_keys, below_base)
            };
            base + keys
                .binary_search(&key)
                .expect("a face's corner is numbered") as u32
        };
        let indices = below.iter().map(|c| c.map(|(key, _)| index(key))).collect();
        visit(Layer {
            base,
            vertices: &vertices,
            normals,
            faces: &below,
            indices,
        })?;
        below = above;
        below_keys = keys;
        below_base = base;
        crate::faults::checkpoint("reconstruct: surface layer");
    }
    Ok(())
}

/// Disjoint sets of vertices with per-set sums, path halving, the smaller index the root.
struct Components {
    up: Vec<u32>,
    /// Per root: what its set has summed so far.
    sums: HashMap<u32, ComponentSums>,
}

/// A component's sums in the first pass.
#[derive(Debug, Clone, Copy)]
struct ComponentSums {
    vertices: usize,
    faces: usize,
    /// Six times the signed volume about the first vertex.
    volume6: f64,
    first_face: usize,
    bounds: Aabb,
}

impl Components {
    fn find(&mut self, mut i: u32) -> u32 {
        while self.up[i as usize] != i {
            let next = self.up[self.up[i as usize] as usize];
            self.up[i as usize] = next;
            i = next;
        }
        i
    }

    fn union(&mut self, a: u32, b: u32) -> u32 {
        let (a, b) = (self.find(a), self.find(b));
        if a == b {
            return a;
        }
        let (root, child) = (a.min(b), a.max(b));
        self.up[child as usize] = root;
        if let Some(c) = self.sums.remove(&child) {
            let r = self.sums.get_mut(&root).expect("every root has its sums");
            r.vertices += c.vertices;
            r.faces += c.faces;
            r.volume6 += c.volume6;
            r.first_face = r.first_face.min(c.first_face);
            r.bounds = r.bounds.union(c.bounds);
        }
        root
    }
}

/// Extract the surface of `ind` at its level, drop its inner cavities and its pieces of less
/// than `min_fraction` of the largest piece's volume (as
/// [`super::cleanup::drop_small_components`] does), and send it to `sink` a layer at a time,
/// each vertex with the owner and part `owner_of(position)` gives. Returns what the clean-up
/// removed and the written mesh's statistics.
///
/// # Errors
/// The sink's; [`Error::Numerical`] for a surface of more than 2^32 vertices, or if the
/// second pass finds other counts than the first (a bug, never a silent short file).
pub fn stream_surface(
    ind: &Indicator,
    min_fraction: f64,
    owner_of: &(dyn Fn(Vec3) -> (u32, u32) + Sync),
    sink: &mut dyn MeshSink,
) -> Result<(CleanupReport, MeshStats)> {
    check_finite(ind)?;
    // First pass: the components (faces sharing a vertex, as `Mesh::components` has them)
    // and each one's size, volume and bounds, without keeping a face.
    let mut comps = Components {
        up: Vec::new(),
        sums: HashMap::new(),
    };
    let mut origin: Option<Vec3> = None;
    let mut face_number = 0usize;
    walk(ind, false, |layer| {
        for (i, &(_, p)) in layer.vertices.iter().enumerate() {
            let v = layer.base + i as u32;
            comps.up.push(v);
            comps.sums.insert(
                v,
                ComponentSums {
                    vertices: 1,
                    faces: 0,
                    volume6: 0.0,
                    first_face: usize::MAX,
                    bounds: Aabb { min: p, max: p },
                },
            );
        }
        origin = origin.or(layer.vertices.first().map(|v| v.1));
        for (c, t) in layer.faces.iter().zip(&layer.indices) {
            comps.union(t[0], t[1]);
            let root = comps.union(t[0], t[2]);
            let o = origin.expect("faces come after their vertices");
            let [a, b, cc] = c.map(|c| c.1);
            let s = comps.sums.get_mut(&root).expect("every root has its sums");
            s.faces += 1;
            s.volume6 += dot(sub(a, o), cross(sub(b, o), sub(cc, o)));
            s.first_face = s.first_face.min(face_number);
            face_number += 1;
        }
        Ok(())
    })?;
    for i in 0..comps.up.len() as u32 {
        let r = comps.find(i);
        comps.up[i as usize] = r;
    }
    let Components { up: root, sums } = comps;

    // The clean-up's rule, per component.
    let mut report = CleanupReport {
        components_before: sums.len(),
        ..CleanupReport::default()
    };
    let largest = sums.values().map(|s| s.volume6 / 6.0).fold(0.0, f64::max);
    let mut kept: HashMap<u32, ComponentSums> = HashMap::new();
    for (r, s) in &sums {
        let v = s.volume6 / 6.0;
        if largest <= 0.0 || (v > 0.0 && v >= min_fraction * largest) {
            kept.insert(*r, *s);
        } else {
            if v < 0.0 {
                report.cavities_removed += 1;
            } else {
                report.pieces_removed += 1;
            }
            report.faces_removed += s.faces;
        }
    }
    drop(sums);
    let total_vertices: usize = kept.values().map(|s| s.vertices).sum();
    let total_faces: usize = kept.values().map(|s| s.faces).sum();
    if total_vertices > i32::MAX as usize {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: format!(
                "the surface has {total_vertices} vertices, more than a PLY file's `int` \
                 indices reach (2^31 - 1): set a coarser reconstruct.voxel"
            ),
        });
    }
    let bounds = kept.values().map(|s| s.bounds).reduce(Aabb::union);
    sink.begin(total_vertices, total_faces, bounds)?;

    // Second pass: the kept vertices of a layer, then the kept faces one layer below them,
    // renumbered in order (a dropped component's faces use only its own vertices).
    let mut written = Writer::default();
    let mut new_index: HashMap<u32, u32> = HashMap::new();
    walk(ind, true, |layer| {
        let keep: Vec<bool> = (0..layer.vertices.len())
            .map(|i| kept.contains_key(&root[layer.base as usize + i]))
            .collect();
        let base = written.vertices as u32;
        let mut positions = Vec::new();
        let mut normals = Vec::new();
        let mut comp = Vec::new();
        for (i, &(_, p)) in layer.vertices.iter().enumerate() {
            if keep[i] {
                new_index.insert(layer.base + i as u32, base + positions.len() as u32);
                positions.push(p);
                normals.push(layer.normals[i]);
                comp.push(root[layer.base as usize + i]);
            }
        }
        if !positions.is_empty() {
            let (owners, parts): (Vec<u32>, Vec<u32>) =
                positions.par_iter().map(|&p| owner_of(p)).unzip();
            sink.vertices(&VertexChunk {
                positions: &positions,
                normals: &normals,
                parts: &parts,
                owners: &owners,
            })?;
            written.add_vertices(&positions, comp.into_iter());
        }
        let mut faces = Vec::new();
        let mut out = Vec::new();
        for (c, t) in layer.faces.iter().zip(&layer.indices) {
            let r = root[t[0] as usize];
            if kept.contains_key(&r) {
                faces.push((r, *c));
                out.push(t.map(|v| new_index[&v]));
            }
        }
        if !out.is_empty() {
            written.add_faces(&faces, &out);
            sink.faces(&out, base)?;
        }
        written.retire(base);
        // Only this layer's vertices are used by the faces still to come.
        new_index.retain(|&old, _| old >= layer.base);
        Ok(())
    })?;
    written.retire(u32::MAX);
    if written.vertices != total_vertices || written.faces != total_faces {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: format!(
                "the streamed surface has {} vertices and {} faces, its first pass {} and {}",
                written.vertices, written.faces, total_vertices, total_faces
            ),
        });
    }
    let mut order: Vec<(usize, u32)> = kept.iter().map(|(r, s)| (s.first_face, *r)).collect();
    order.sort_unstable();
    let genus = order
        .iter()
        .map(|(_, r)| {
            let c = written.per_component.get(r).copied().unwrap_or_default();
            let chi = c.vertices - c.edges + c.faces;
            (c.closed && chi <= 2 && chi % 2 == 0).then(|| ((2 - chi) / 2) as u32)
        })
        .collect();
    let stats = MeshStats {
        vertices: written.vertices,
        faces: written.faces,
        components: order.len(),
        genus,
        closed_manifold: written.bad_edges == 0,
        volume: written.volume6 / 6.0,
        area: written.area,
    };
    Ok((report, stats))
}

/// One component's counts for its Euler characteristic.
#[derive(Debug, Clone, Copy)]
struct EulerCounts {
    vertices: i64,
    edges: i64,
    faces: i64,
    closed: bool,
}

impl Default for EulerCounts {
    fn default() -> Self {
        EulerCounts {
            vertices: 0,
            edges: 0,
            faces: 0,
            closed: true,
        }
    }
}

/// What the second pass has written, summed in the mesh's order.
#[derive(Debug, Default)]
struct Writer {
    vertices: usize,
    faces: usize,
    /// The first vertex, which [`Mesh::volume`] sums about.
    origin: Option<Vec3>,
    volume6: f64,
    area: f64,
    /// Edges `(lower, upper vertex)` not yet checked: (faces, faces using it lower → upper,
    /// its component).
    edges: BTreeMap<(u32, u32), (u32, u32, u32)>,
    bad_edges: usize,
    per_component: HashMap<u32, EulerCounts>,
}

impl Writer {
    fn add_vertices(&mut self, positions: &[Vec3], comps: impl Iterator<Item = u32>) {
        self.origin = self.origin.or(positions.first().copied());
        self.vertices += positions.len();
        for c in comps {
            self.per_component.entry(c).or_default().vertices += 1;
        }
    }

    fn add_faces(&mut self, faces: &[(u32, Corners)], indices: &[[u32; 3]]) {
        let o = self.origin.expect("faces come after their vertices");
        if self.faces == 0 {
            // As `Iterator::sum` starts, so that the sums are the whole mesh's bits.
            self.volume6 = -0.0;
            self.area = -0.0;
        }
        for ((comp, c), t) in faces.iter().zip(indices) {
            let [a, b, cc] = c.map(|c| c.1);
            self.volume6 += dot(sub(a, o), cross(sub(b, o), sub(cc, o)));
            self.area += 0.5 * norm(cross(sub(b, a), sub(cc, a)));
            self.per_component.entry(*comp).or_default().faces += 1;
            for s in 0..3 {
                let (u, v) = (t[s], t[(s + 1) % 3]);
                let e = self
                    .edges
                    .entry((u.min(v), u.max(v)))
                    .or_insert((0, 0, *comp));
                e.0 += 1;
                if u < v {
                    e.1 += 1;
                }
            }
        }
        self.faces += faces.len();
    }

    /// Check the edges whose lower vertex is below `below`: no face still to come uses them.
    fn retire(&mut self, below: u32) {
        let rest = self.edges.split_off(&(below, 0));
        for (_, (faces, forward, comp)) in std::mem::replace(&mut self.edges, rest) {
            let c = self.per_component.entry(comp).or_default();
            c.edges += 1;
            if faces != 2 || forward != 1 {
                c.closed = false;
                self.bad_edges += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::reconstruct::isosurface::IsoGrid;
    use crate::stages::reconstruct::{cleanup, poisson};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An indicator on a `cells` grid of unit spacing: `f(x)` at every node, level 0.5.
    fn indicator(cells: [usize; 3], f: impl Fn(Vec3) -> f64) -> Indicator {
        let grid = IsoGrid {
            origin: [0.0; 3],
            h: 1.0,
            cells,
        };
        Indicator::from_fn(grid, 0.5, f)
    }

    /// The whole path: extract, clean up, normals, owners.
    fn whole(ind: &Indicator, frac: f64) -> (Mesh, CleanupReport, Vec<Vec3>) {
        let mesh = poisson::extract(ind).unwrap();
        let (mesh, report) = cleanup::drop_small_components(&mesh, frac);
        let normals = mesh.vertex_normals();
        (mesh, report, normals)
    }

    fn owner(p: Vec3) -> (u32, u32) {
        (
            (p[0] * 7.0 + p[1] * 3.0 + p[2]).abs() as u32 % 97,
            (p[2] > 3.0) as u32,
        )
    }

    fn streamed(ind: &Indicator, frac: f64) -> (MeshCollector, CleanupReport, MeshStats) {
        let mut sink = MeshCollector::default();
        let (report, stats) = stream_surface(ind, frac, &owner, &mut sink).unwrap();
        (sink, report, stats)
    }

    fn assert_same(ind: &Indicator, frac: f64) -> (CleanupReport, MeshStats) {
        let (mesh, report, normals) = whole(ind, frac);
        let (got, got_report, stats) = streamed(ind, frac);
        assert_eq!(got.parts.len(), got.mesh.vertices.len());
        assert_eq!(got.mesh.vertices, mesh.vertices, "vertices, bit for bit");
        assert_eq!(got.mesh.faces, mesh.faces);
        assert_eq!(got.normals, normals);
        let owners: Vec<u32> = mesh.vertices.iter().map(|&p| owner(p).0).collect();
        assert_eq!(got.owners, owners);
        assert_eq!(got_report, report);
        let want = MeshStats::of(&mesh);
        assert_eq!(stats.vertices, want.vertices);
        assert_eq!(stats.faces, want.faces);
        assert_eq!(stats.components, want.components);
        assert_eq!(stats.genus, want.genus);
        assert_eq!(stats.closed_manifold, want.closed_manifold);
        // Bit for bit (an empty sum may be either zero).
        let bits = |x: f64| if x == 0.0 { 0 } else { x.to_bits() };
        assert_eq!(bits(stats.area), bits(want.area));
        assert_eq!(bits(stats.volume), bits(want.volume));
        (got_report, stats)
    }

    #[test]
    fn random_insides_stream_to_the_whole_extraction_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut cavities, mut pieces, mut several) = (0, 0, 0);
        for trial in 0..40 {
            let cells = [
                rng.random_range(3..12),
                rng.random_range(3..12),
                rng.random_range(3..12),
            ];
            let p_inside = rng.random_range(0.2..0.9);
            let grid_nodes = (cells[0] + 1) * (cells[1] + 1) * (cells[2] + 1);
            let noise: Vec<f64> = (0..grid_nodes)
                .map(|_| {
                    if rng.random_bool(p_inside) {
                        rng.random_range(0.5..1.5)
                    } else {
                        rng.random_range(-0.5..0.5)
                    }
                })
                .collect();
            let mut ind = indicator(cells, |_| 0.0);
            ind.values = noise;
            // Some exactly at the level: the nudge's side.
            if trial % 3 == 0 {
                for v in ind.values.iter_mut().step_by(7) {
                    *v = 0.5;
                }
            }
            let frac = [0.0, 0.01, 0.3, 1.0][trial % 4];
            let (report, stats) = assert_same(&ind, frac);
            cavities += report.cavities_removed;
            pieces += report.pieces_removed;
            several += usize::from(stats.components > 1);
        }
        // The trials drop cavities and pieces and keep several components.
        assert!(
            cavities > 0 && pieces > 0 && several > 0,
            "{cavities} {pieces} {several}"
        );
    }

    #[test]
    fn a_body_with_a_cavity_a_stray_piece_and_a_separate_object() {
        use crate::data::point_set::dist2;
        // A ball of radius 6 with a cavity of radius 2.5, a speck beside it, a ball of radius
        // 3 farther off, and a small ball inside the cavity.
        let f = |x: Vec3| {
            let d = |c: Vec3| dist2(x, c).sqrt();
            let body = d([9.0, 9.0, 9.0]);
            let inside_body = body < 6.0 && body > 2.5;
            let nested = d([9.0, 9.0, 9.0]) < 1.2;
            let speck = d([17.0, 4.0, 4.0]) < 0.9;
            let other = d([20.0, 15.0, 12.0]) < 3.0;
            if inside_body || nested || speck || other {
                1.0 + 0.1 * (x[0] * 0.37).sin()
            } else {
                0.1 * (x[1] * 0.5).cos()
            }
        };
        let ind = indicator([26, 20, 18], f);
        for frac in [0.0, 0.001, 0.05, 0.5] {
            let _ = assert_same(&ind, frac);
        }
        let (_, report, stats) = streamed(&ind, 0.05);
        assert!(report.cavities_removed >= 1, "{report:?}");
        assert!(report.pieces_removed >= 1, "{report:?}");
        assert!(stats.components >= 2, "{stats:?}");
        assert!(stats.closed_manifold);
    }

    #[test]
    fn a_nan_inside_the_grid_is_an_error_as_whole_and_one_on_its_outer_layer_is_not() {
        let ball = |x: Vec3| 1.0 - crate::data::point_set::dist2(x, [4.0; 3]).sqrt() / 3.0;
        let mut ind = indicator([8, 8, 8], ball);
        ind.values[0] = f64::NAN;
        let _ = assert_same(&ind, 0.01);
        ind.values[4 + 9 * (4 + 9 * 4)] = f64::NAN;
        assert!(poisson::extract(&ind).is_err());
        let err = stream_surface(&ind, 0.01, &owner, &mut MeshCollector::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("NaN at [4.0, 4.0, 4.0]"), "{err}");
    }

    #[test]
    fn an_empty_surface_streams_nothing() {
        let ind = indicator([4, 4, 4], |_| 0.0);
        let (got, report, stats) = streamed(&ind, 0.01);
        assert!(got.mesh.vertices.is_empty() && got.mesh.faces.is_empty());
        assert_eq!(report.components_before, 0);
        assert_eq!(stats.components, 0);
        assert_eq!(stats, MeshStats::of(&Mesh::default()));
    }

    #[test]
    fn whole_meshes_go_to_the_sink_as_they_are() {
        let ind = indicator([10, 10, 10], |x| {
            1.0 - crate::data::point_set::dist2(x, [5.0; 3]).sqrt() / 4.0
        });
        let mesh = poisson::extract(&ind).unwrap();
        let parts = vec![1; mesh.vertices.len()];
        let owners: Vec<u32> = (0..mesh.vertices.len() as u32).collect();
        let mut sink = MeshCollector::default();
        let stats = write_mesh(&mesh, &parts, &owners, &mut sink).unwrap();
        assert_eq!(sink.mesh.vertices, mesh.vertices);
        assert_eq!(sink.mesh.faces, mesh.faces);
        assert_eq!(sink.owners, owners);
        assert_eq!(stats, MeshStats::of(&mesh));
        assert_eq!(stats.genus, vec![Some(0)]);
    }
}
