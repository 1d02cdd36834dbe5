//! [`Mesh`]: an indexed triangle mesh, the output of reconstruction by parts (paper §5.3,
//! docs/method.md §9), with the measures its tests and the run report need: area, signed volume,
//! area-weighted vertex normals, an edge-manifold report, Euler characteristic, connected
//! components and per-component genus.
//!
//! Faces are triples of vertex indices, counter-clockwise seen from outside (the normal
//! `(b−a)×(c−a)` points out). Topological measures count only vertices that some face uses, so
//! stray unused vertices do not change χ or the genus.

use std::collections::HashMap;

use crate::data::point_set::{add, cross, dot, norm, scale, sub, Vec3};
use crate::error::{Error, Result};

/// An indexed triangle mesh.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Mesh {
    /// Vertex positions.
    pub vertices: Vec<Vec3>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside.
    pub faces: Vec<[u32; 3]>,
}

/// How far a mesh is from a closed, consistently oriented 2-manifold, edge by edge.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EdgeReport {
    /// Distinct undirected edges.
    pub edges: usize,
    /// Edges used by exactly one face (holes, open borders).
    pub boundary_edges: usize,
    /// Edges used by more than two faces.
    pub non_manifold_edges: usize,
    /// Edges used by exactly two faces that traverse it in the same direction (the two faces
    /// disagree on which side is out).
    pub inconsistent_edges: usize,
}

impl EdgeReport {
    /// True for a closed, edge-manifold, consistently oriented mesh.
    pub fn is_closed_oriented_manifold(&self) -> bool {
        self.boundary_edges == 0 && self.non_manifold_edges == 0 && self.inconsistent_edges == 0
    }
}

/// Connected components of a mesh (faces are connected when they share a vertex).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Components {
    /// Number of components.
    pub count: usize,
    /// Component of every face. Components are numbered in the order of their first face.
    pub face_label: Vec<u32>,
    /// Component of every vertex; `u32::MAX` for a vertex no face uses.
    pub vertex_label: Vec<u32>,
}

impl Mesh {
    /// Check that every face names three distinct, existing vertices and that every vertex is
    /// finite.
    pub fn validate(&self) -> Result<()> {
        let n = self.vertices.len();
        if let Some(v) = self
            .vertices
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(mesh_error(format!("vertex {v}"), "non-finite coordinate"));
        }
        for (f, t) in self.faces.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= n) {
                return Err(mesh_error(
                    format!("face {f}"),
                    format!("vertex index out of range (mesh has {n} vertices): {t:?}"),
                ));
            }
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return Err(mesh_error(
                    format!("face {f}"),
                    format!("repeated vertex: {t:?}"),
                ));
            }
        }
        Ok(())
    }

    /// The three corner positions of face `f`.
    pub fn triangle(&self, f: usize) -> [Vec3; 3] {
        let [a, b, c] = self.faces[f];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// `(b−a)×(c−a)` of face `f`: outward, with length twice the face area.
    pub fn face_normal_scaled(&self, f: usize) -> Vec3 {
        let [a, b, c] = self.triangle(f);
        cross(sub(b, a), sub(c, a))
    }

    /// Unit vertex normals: the area-weighted mean of the incident face normals (outward for
    /// consistently oriented faces); `[0, 0, 0]` for a vertex without faces of positive area.
    pub fn vertex_normals(&self) -> Vec<Vec3> {
        let mut acc = vec![[0.0; 3]; self.vertices.len()];
        for f in 0..self.faces.len() {
            let n = self.face_normal_scaled(f);
            for &v in &self.faces[f] {
                acc[v as usize] = add(acc[v as usize], n);
            }
        }
        for n in &mut acc {
            let l = norm(*n);
            *n = if l > 0.0 {
                scale(*n, 1.0 / l)
            } else {
                [0.0; 3]
            };
        }
        acc
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.faces.len())
            .map(|f| 0.5 * norm(self.face_normal_scaled(f)))
            .sum()
    }

    /// Signed enclosed volume by the divergence theorem, `Σ a·(b×c)/6`: positive for a closed
    /// mesh with outward faces. Computed about the first vertex, so that a mesh far from the
    /// origin keeps its digits.
    pub fn volume(&self) -> f64 {
        let Some(&o) = self.vertices.first() else {
            return 0.0;
        };
        let sum: f64 = (0..self.faces.len())
            .map(|f| {
                let [a, b, c] = self.triangle(f);
                dot(sub(a, o), cross(sub(b, o), sub(c, o)))
            })
            .sum();
        sum / 6.0
    }

    /// Count boundary, non-manifold and inconsistently oriented edges.
    pub fn edge_manifold_report(&self) -> EdgeReport {
        let mut report = EdgeReport {
            edges: 0,
            ..EdgeReport::default()
        };
        for (_, uses) in self.edge_uses() {
            report.edges += 1;
            match uses.faces {
                1 => report.boundary_edges += 1,
                2 => {
                    if uses.forward != 1 {
                        report.inconsistent_edges += 1;
                    }
                }
                _ => report.non_manifold_edges += 1,
            }
        }
        report
    }

    /// `V − E + F`, counting only the vertices some face uses.
    pub fn euler_characteristic(&self) -> i64 {
        let used = self.used_vertices();
        let edges = self.edge_uses().len();
        used as i64 - edges as i64 + self.faces.len() as i64
    }

    /// Connected components by shared vertices.
    pub fn components(&self) -> Components {
        let mut uf = UnionFind::new(self.vertices.len());
        for t in &self.faces {
            uf.union(t[0] as usize, t[1] as usize);
            uf.union(t[0] as usize, t[2] as usize);
        }
        let mut root_label: HashMap<usize, u32> = HashMap::new();
        let mut face_label = Vec::with_capacity(self.faces.len());
        for t in &self.faces {
            let root = uf.find(t[0] as usize);
            let next = root_label.len() as u32;
            face_label.push(*root_label.entry(root).or_insert(next));
        }
        let mut vertex_label = vec![u32::MAX; self.vertices.len()];
        for (t, &l) in self.faces.iter().zip(&face_label) {
            for &v in t {
                vertex_label[v as usize] = l;
            }
        }
        Components {
            count: root_label.len(),
            face_label,
            vertex_label,
        }
    }

    /// Genus of every component (numbered as in [`Mesh::components`]): `(2 − χ)/2` for a
    /// closed, edge-manifold, consistently oriented component, `None` for any other.
    pub fn genus(&self) -> Vec<Option<u32>> {
        let comps = self.components();
        let mut vertices = vec![0i64; comps.count];
        let mut edges = vec![0i64; comps.count];
        let mut faces = vec![0i64; comps.count];
        let mut closed = vec![true; comps.count];
        for &l in &comps.vertex_label {
            if l != u32::MAX {
                vertices[l as usize] += 1;
            }
        }
        for &l in &comps.face_label {
            faces[l as usize] += 1;
        }
        for ((a, _), uses) in self.edge_uses() {
            let l = comps.vertex_label[a as usize] as usize;
            edges[l] += 1;
            if uses.faces != 2 || uses.forward != 1 {
                closed[l] = false;
            }
        }
        (0..comps.count)
            .map(|l| {
                let chi = vertices[l] - edges[l] + faces[l];
                (closed[l] && chi <= 2 && chi % 2 == 0).then(|| ((2 - chi) / 2) as u32)
            })
            .collect()
    }

    fn used_vertices(&self) -> usize {
        let mut used = vec![false; self.vertices.len()];
        for t in &self.faces {
            for &v in t {
                used[v as usize] = true;
            }
        }
        used.iter().filter(|&&u| u).count()
    }

    /// Every undirected edge `(low, high)` with how many faces use it and how many of those
    /// traverse it as `low → high`.
    fn edge_uses(&self) -> HashMap<(u32, u32), EdgeUses> {
        let mut map: HashMap<(u32, u32), EdgeUses> =
            HashMap::with_capacity(self.faces.len() * 3 / 2);
        for t in &self.faces {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let e = map.entry((a.min(b), a.max(b))).or_default();
                e.faces += 1;
                if a < b {
                    e.forward += 1;
                }
            }
        }
        map
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct EdgeUses {
    faces: u32,
    forward: u32,
}

fn mesh_error(location: String, reason: impl Into<String>) -> Error {
    Error::input("<mesh>", location, reason)
}

/// Disjoint sets with path halving and union by size.
struct UnionFind {
    parent: Vec<usize>,
    size: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind {
            parent: (0..n).collect(),
            size: vec![1; n],
        }
    }

    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] != x {
            self.parent[x] = self.parent[self.parent[x]];
            x = self.parent[x];
        }
        x
    }

    fn union(&mut self, a: usize, b: usize) {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        if self.size[a] < self.size[b] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b] = a;
        self.size[a] += self.size[b];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit cube as 12 outward triangles.
    fn cube() -> Mesh {
        let mut vertices = Vec::new();
        for i in 0..8 {
            vertices.push([(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64]);
        }
        let quads = [
            [0, 2, 3, 1], // z = 0, normal -z
            [4, 5, 7, 6], // z = 1, normal +z
            [0, 1, 5, 4], // y = 0, normal -y
            [2, 6, 7, 3], // y = 1, normal +y
            [0, 4, 6, 2], // x = 0, normal -x
            [1, 3, 7, 5], // x = 1, normal +x
        ];
        let mut faces = Vec::new();
        for q in quads {
            faces.push([q[0], q[1], q[2]]);
            faces.push([q[0], q[2], q[3]]);
        }
        Mesh { vertices, faces }
    }

    #[test]
    fn cube_measures() {
        let m = cube();
        m.validate().unwrap();
        assert!((m.area() - 6.0).abs() < 1e-12);
        assert!((m.volume() - 1.0).abs() < 1e-12);
        let r = m.edge_manifold_report();
        assert_eq!(r.edges, 18);
        assert!(r.is_closed_oriented_manifold(), "{r:?}");
        assert_eq!(m.euler_characteristic(), 2);
        assert_eq!(m.components().count, 1);
        assert_eq!(m.genus(), vec![Some(0)]);
        // Corner normals point away from the centre along the diagonal.
        for (v, n) in m.vertices.iter().zip(m.vertex_normals()) {
            let out = sub(*v, [0.5; 3]);
            assert!(dot(out, n) > 0.0);
            assert!((norm(n) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn flipped_face_and_hole_are_reported() {
        let mut m = cube();
        m.faces[0].swap(1, 2);
        let r = m.edge_manifold_report();
        assert_eq!(r.inconsistent_edges, 3);
        assert_eq!(r.boundary_edges, 0);
        assert_eq!(m.genus(), vec![None]);
        let mut m = cube();
        m.faces.pop();
        let r = m.edge_manifold_report();
        assert_eq!(r.boundary_edges, 3);
        assert_eq!(m.genus(), vec![None]);
        assert_eq!(m.euler_characteristic(), 1);
    }

    #[test]
    fn two_cubes_two_components_and_volume_far_from_origin() {
        let far = [1e6, -2e6, 5e5];
        let a = cube();
        let mut m = a.clone();
        let off = 8u32;
        m.vertices
            .extend(a.vertices.iter().map(|p| add(*p, [3.0, 0.0, 0.0])));
        for p in &mut m.vertices {
            *p = add(*p, far);
        }
        m.faces
            .extend(a.faces.iter().map(|t| [t[0] + off, t[1] + off, t[2] + off]));
        let c = m.components();
        assert_eq!(c.count, 2);
        assert!(c.face_label[..12].iter().all(|&l| l == 0));
        assert!(c.face_label[12..].iter().all(|&l| l == 1));
        assert_eq!(m.euler_characteristic(), 4);
        assert_eq!(m.genus(), vec![Some(0), Some(0)]);
        assert!((m.volume() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn validate_rejects_bad_faces() {
        let mut m = cube();
        m.faces.push([0, 0, 1]);
        assert!(m.validate().unwrap_err().to_string().contains("face 12"));
        let mut m = cube();
        m.faces.push([0, 1, 99]);
        assert!(m
            .validate()
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        let mut m = cube();
        m.vertices[3][1] = f64::NAN;
        assert!(m.validate().unwrap_err().to_string().contains("vertex 3"));
    }
}
