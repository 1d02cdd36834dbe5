//! Surface comparison: how far a reconstructed mesh is from a reference surface, the measure
//! issue 5 reports against the ground-truth meshes and against screened Poisson (the paper
//! compares its reconstructions with Poisson by eye, §6; we put numbers on it).
//!
//! This module owns
//! - [`sample_mesh`]: area-uniform random points on a mesh, deterministic for a seed;
//! - [`TriangleBvh`] and [`point_to_mesh_distances`]: the exact Euclidean distance from points
//!   to the nearest point of a triangle mesh (not to its vertices), through a bounding-volume
//!   hierarchy over the triangles written here (median splits on the longest axis, leaves of
//!   at most [`LEAF`] triangles, nearest-child-first traversal with box pruning). Written by
//!   hand rather than taken from a crate: `parry3d` answers the same query
//!   (`TriMesh::project_point`) but would be a new dependency with `nalgebra` behind it, for
//!   what is a hundred lines here; the `bvh` crate answers ray queries only;
//! - [`compare`] and [`SurfaceDistance`]: sampled Chamfer and Hausdorff distances;
//! - [`summarize`] and [`MeshSummary`]: the topology a report prints next to them.
//!
//! **Definitions.** With `A` and `B` the surfaces, `S_A` `n` area-uniform samples of `A`
//! and `d(p, B)` the distance from `p` to the nearest point of `B`:
//! - `mean_a_to_b = (1/n) Σ_{p ∈ S_A} d(p, B)`, likewise `mean_b_to_a`;
//! - **symmetric Chamfer distance** `chamfer = mean_a_to_b + mean_b_to_a` — distances, not
//!   squared distances, and the *sum* of the two means (some papers halve it; halve ours to
//!   compare with them);
//! - **Hausdorff distance** `hausdorff = max(max_{p ∈ S_A} d(p, B), max_{q ∈ S_B} d(q, A))`.
//!   Because only the samples are searched on each side (the distances to the other
//!   surface are exact), it is a lower bound of the true Hausdorff distance that converges
//!   as `n` grows.
//!
//! Each hierarchy works relative to its mesh's bounding-box centre, so that meshes far from
//! the origin keep their digits. Results depend only on the meshes, `n` and the seed,
//! never on the thread count: every distance is independent and the sums run in order.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::data::mesh::Mesh;
use crate::data::point_set::{add, cross, dist2, dot, norm, scale, sub};
use crate::data::{Aabb, Vec3};

/// Most triangles in a BVH leaf.
pub const LEAF: usize = 4;

/// `n` points on `mesh`, uniformly distributed by area: a face is drawn with probability
/// proportional to its area, then a point in it uniformly (`√r₁` barycentric warp). Faces of
/// zero area are never drawn. The same `(mesh, n, seed)` always gives the same points; an empty
/// `Vec` when the mesh has no area.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn sample_mesh(mesh: &Mesh, n: usize, seed: u64) -> Vec<Vec3> {
    let mut cumulative = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0;
    for f in 0..mesh.faces.len() {
        total += 0.5 * norm(mesh.face_normal_scaled(f));
        cumulative.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let u = rng.random::<f64>() * total;
            // The first face whose running area exceeds u: zero-area faces never qualify.
            let f = cumulative
                .partition_point(|&c| c <= u)
                .min(cumulative.len() - 1);
            let [a, b, c] = mesh.triangle(f);
            let s = rng.random::<f64>().sqrt();
            let t = rng.random::<f64>();
            add(
                a,
                add(scale(sub(b, a), s * (1.0 - t)), scale(sub(c, a), s * t)),
            )
        })
        .collect()
}

/// Squared distance from `p` to segment `ab` (a point when `a == b`).
fn point_segment_distance2(p: Vec3, a: Vec3, b: Vec3) -> f64 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist2(p, add(a, scale(ab, t)))
}

/// Exact squared distance from `p` to the closed triangle `t`: the distance to its plane
/// when `p` projects inside it, otherwise (and for degenerate triangles) the distance to the
/// nearest of its three edges.
pub fn point_triangle_distance2(p: Vec3, t: &[Vec3; 3]) -> f64 {
    let [a, b, c] = *t;
    let n = cross(sub(b, a), sub(c, a));
    let nn = dot(n, n);
    if nn > 0.0 {
        // p projects inside iff it lies on the inner side of all three edges.
        let inside = [(a, b), (b, c), (c, a)]
            .iter()
            .all(|&(u, v)| dot(cross(sub(v, u), sub(p, u)), n) >= 0.0);
        if inside {
            let h = dot(sub(p, a), n);
            return h * h / nn;
        }
    }
    point_segment_distance2(p, a, b)
        .min(point_segment_distance2(p, b, c))
        .min(point_segment_distance2(p, c, a))
}

/// A BVH node: a box and either two children (`count == 0`: the left child follows the node,
/// the right one is at `index`) or a leaf of `count` triangles from `index`.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: Vec3,
    max: Vec3,
    index: u32,
    count: u32,
}

impl Node {
    /// Squared distance from `p` to the box (0 inside).
    fn distance2(&self, p: Vec3) -> f64 {
        (0..3)
            .map(|k| {
                let d = (self.min[k] - p[k]).max(p[k] - self.max[k]).max(0.0);
                d * d
            })
            .sum()
    }
}

/// A bounding-volume hierarchy over a mesh's triangles for exact nearest-surface distances.
#[derive(Debug, Clone)]
pub struct TriangleBvh {
    /// Subtracted from everything: the mesh's bounding-box centre.
    origin: Vec3,
    /// Triangles relative to `origin`, in leaf order.
    triangles: Vec<[Vec3; 3]>,
    nodes: Vec<Node>,
}

/// A triangle being sorted into the tree.
#[derive(Clone, Copy)]
struct Item {
    centroid: Vec3,
    min: Vec3,
    max: Vec3,
    face: u32,
}

/// The deepest a median-split tree over at most 2³² triangles gets, plus slack.
const MAX_DEPTH: usize = 64;

impl TriangleBvh {
    /// Build the hierarchy over every face of `mesh`.
    ///
    /// # Panics
    /// When a face indexes past the vertices (see [`Mesh::validate`]).
    pub fn new(mesh: &Mesh) -> TriangleBvh {
        let origin = Aabb::of(&mesh.vertices).map_or([0.0; 3], |b| b.centre());
        let triangles: Vec<[Vec3; 3]> = (0..mesh.faces.len())
            .map(|f| mesh.triangle(f).map(|v| sub(v, origin)))
            .collect();
        let mut items: Vec<Item> = triangles
            .iter()
            .enumerate()
            .map(|(f, t)| {
                let min = [0, 1, 2].map(|k| t[0][k].min(t[1][k]).min(t[2][k]));
                let max = [0, 1, 2].map(|k| t[0][k].max(t[1][k]).max(t[2][k]));
                Item {
                    centroid: scale(add(min, max), 0.5),
                    min,
                    max,
                    face: f as u32,
                }
            })
            .collect();
        let mut nodes = Vec::with_capacity(2 * items.len().div_ceil(LEAF));
        if !items.is_empty() {
            build(&mut nodes, &mut items, 0);
        }
        let triangles = items.iter().map(|it| triangles[it.face as usize]).collect();
        TriangleBvh {
            origin,
            triangles,
            nodes,
        }
    }

    /// Distance from `p` to the nearest point of the mesh; `+∞` for a mesh without faces,
    /// NaN when `p` has a NaN coordinate.
    pub fn distance(&self, p: Vec3) -> f64 {
        self.distance2(p).sqrt()
    }

    /// Squared [`TriangleBvh::distance`].
    pub fn distance2(&self, p: Vec3) -> f64 {
        if p.iter().any(|c| c.is_nan()) {
            return f64::NAN;
        }
        let Some(root) = self.nodes.first() else {
            return f64::INFINITY;
        };
        let p = sub(p, self.origin);
        let mut best = f64::INFINITY;
        let mut stack = [(0u32, 0.0f64); MAX_DEPTH + 1];
        stack[0] = (0, root.distance2(p));
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (i, d) = stack[top];
            if d >= best {
                continue;
            }
            let node = &self.nodes[i as usize];
            if node.count > 0 {
                let start = node.index as usize;
                for t in &self.triangles[start..start + node.count as usize] {
                    best = best.min(point_triangle_distance2(p, t));
                }
                continue;
            }
            let (l, r) = (i + 1, node.index);
            let dl = self.nodes[l as usize].distance2(p);
            let dr = self.nodes[r as usize].distance2(p);
            // Push the farther child first so that the nearer one is searched first.
            let (near, far) = if dl <= dr {
                ((l, dl), (r, dr))
            } else {
                ((r, dr), (l, dl))
            };
            for (c, dc) in [far, near] {
                if dc < best {
                    assert!(top < stack.len(), "BVH deeper than {MAX_DEPTH}");
                    stack[top] = (c, dc);
                    top += 1;
                }
            }
        }
        best
    }
}

/// Append the subtree over `items` (which start at triangle `offset` in leaf order) to
/// `nodes`; returns its node index.
fn build(nodes: &mut Vec<Node>, items: &mut [Item], offset: usize) -> u32 {
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    let mut cmin = [f64::INFINITY; 3];
    let mut cmax = [f64::NEG_INFINITY; 3];
    for it in items.iter() {
        for k in 0..3 {
            min[k] = min[k].min(it.min[k]);
            max[k] = max[k].max(it.max[k]);
            cmin[k] = cmin[k].min(it.centroid[k]);
            cmax[k] = cmax[k].max(it.centroid[k]);
        }
    }
    let me = nodes.len();
    nodes.push(Node {
        min,
        max,
        index: offset as u32,
        count: items.len() as u32,
    });
    if items.len() <= LEAF {
        return me as u32;
    }
    let axis = (0..3)
        .max_by(|&a, &b| (cmax[a] - cmin[a]).total_cmp(&(cmax[b] - cmin[b])))
        .expect("three axes");
    // Median split: halves the items at every level, so the depth is at most log2(n).
    let mid = items.len() / 2;
    items.select_nth_unstable_by(mid, |a, b| a.centroid[axis].total_cmp(&b.centroid[axis]));
    let (left, right) = items.split_at_mut(mid);
    let l = build(nodes, left, offset);
    debug_assert_eq!(l as usize, me + 1);
    let r = build(nodes, right, offset + mid);
    nodes[me].index = r;
    nodes[me].count = 0;
    me as u32
}

/// Distance from every point to the nearest point of `mesh` (exact point–triangle distances
/// through a [`TriangleBvh`], points queried in parallel); `+∞` when the mesh has no faces.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn point_to_mesh_distances(points: &[Vec3], mesh: &Mesh) -> Vec<f64> {
    let bvh = TriangleBvh::new(mesh);
    points.par_iter().map(|&p| bvh.distance(p)).collect()
}

/// Sampled distances between two surfaces (definitions in the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SurfaceDistance {
    /// Symmetric Chamfer distance, `mean_a_to_b + mean_b_to_a`.
    pub chamfer: f64,
    /// Hausdorff distance over the samples, `max(max_a_to_b, max_b_to_a)`.
    pub hausdorff: f64,
    /// Mean distance from the samples of `a` to `b`.
    pub mean_a_to_b: f64,
    /// Mean distance from the samples of `b` to `a`.
    pub mean_b_to_a: f64,
    /// Root mean square distance from the samples of `a` to `b`.
    pub rms_a_to_b: f64,
    /// Root mean square distance from the samples of `b` to `a`.
    pub rms_b_to_a: f64,
    /// Largest distance from a sample of `a` to `b`.
    pub max_a_to_b: f64,
    /// Largest distance from a sample of `b` to `a`.
    pub max_b_to_a: f64,
    /// Samples drawn on each surface.
    pub samples: usize,
}

/// Mean, root mean square and maximum of `d`, summed in order.
fn moments(d: &[f64]) -> (f64, f64, f64) {
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    let rms = (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let max = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, rms, max)
}

/// Compare surfaces `a` and `b` with `samples` area-uniform samples on each (seeds `seed` for
/// `a`, `seed + 1` for `b`). When either mesh has no area, or `samples` is 0, every distance is
/// NaN.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn compare(a: &Mesh, b: &Mesh, samples: usize, seed: u64) -> SurfaceDistance {
    let sa = sample_mesh(a, samples, seed);
    let sb = sample_mesh(b, samples, seed.wrapping_add(1));
    if sa.is_empty() || sb.is_empty() {
        let nan = f64::NAN;
        return SurfaceDistance {
            chamfer: nan,
            hausdorff: nan,
            mean_a_to_b: nan,
            mean_b_to_a: nan,
            rms_a_to_b: nan,
            rms_b_to_a: nan,
            max_a_to_b: nan,
            max_b_to_a: nan,
            samples,
        };
    }
    let (mean_ab, rms_ab, max_ab) = moments(&point_to_mesh_distances(&sa, b));
    let (mean_ba, rms_ba, max_ba) = moments(&point_to_mesh_distances(&sb, a));
    SurfaceDistance {
        chamfer: mean_ab + mean_ba,
        hausdorff: max_ab.max(max_ba),
        mean_a_to_b: mean_ab,
        mean_b_to_a: mean_ba,
        rms_a_to_b: rms_ab,
        rms_b_to_a: rms_ba,
        max_a_to_b: max_ab,
        max_b_to_a: max_ba,
        samples,
    }
}

/// What a comparison report says about one mesh.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MeshSummary {
    /// Vertices, used or not.
    pub vertices: usize,
    /// Triangles.
    pub faces: usize,
    /// Connected components (faces sharing a vertex).
    pub components: usize,
    /// Genus of every component in [`Mesh::components`] order; `None` for a component that is
    /// not a closed, edge-manifold, consistently oriented surface.
    pub genus: Vec<Option<u32>>,
    /// No boundary, non-manifold or inconsistently oriented edge.
    pub closed_manifold: bool,
    /// Edges used by one face only.
    pub boundary_edges: usize,
    /// Edges used by more than two faces.
    pub non_manifold_edges: usize,
    /// Edges whose two faces disagree on orientation.
    pub inconsistent_edges: usize,
    /// Total area.
    pub area: f64,
    /// Bounding box of the vertices (`None` without vertices).
    pub bbox: Option<Aabb>,
}

impl MeshSummary {
    /// The bounding-box diagonal, 0 without vertices.
    pub fn diagonal(&self) -> f64 {
        self.bbox.map_or(0.0, |b| b.diagonal())
    }
}

/// The topology and size of `mesh`.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn summarize(mesh: &Mesh) -> MeshSummary {
    let edges = mesh.edge_manifold_report();
    MeshSummary {
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
        components: mesh.components().count,
        genus: mesh.genus(),
        closed_manifold: edges.is_closed_oriented_manifold(),
        boundary_edges: edges.boundary_edges,
        non_manifold_edges: edges.non_manifold_edges,
        inconsistent_edges: edges.inconsistent_edges,
        area: mesh.area(),
        bbox: Aabb::of(&mesh.vertices),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    // Named explicitly: proptest's prelude exports a `Rng` of its own.
    use rand::Rng;

    /// Closest point on triangle `abc` to `p`: Ericson, *Real-Time Collision Detection*,
    /// §5.1.5 (Voronoi regions), an algorithm independent of ours. Non-degenerate triangles.
    fn ericson_closest(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
        let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
        let (d1, d2) = (dot(ab, ap), dot(ac, ap));
        if d1 <= 0.0 && d2 <= 0.0 {
            return a;
        }
        let bp = sub(p, b);
        let (d3, d4) = (dot(ab, bp), dot(ac, bp));
        if d3 >= 0.0 && d4 <= d3 {
            return b;
        }
        let vc = d1 * d4 - d3 * d2;
        if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            return add(a, scale(ab, d1 / (d1 - d3)));
        }
        let cp = sub(p, c);
        let (d5, d6) = (dot(ab, cp), dot(ac, cp));
        if d6 >= 0.0 && d5 <= d6 {
            return c;
        }
        let vb = d5 * d2 - d1 * d6;
        if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            return add(a, scale(ac, d2 / (d2 - d6)));
        }
        let va = d3 * d6 - d5 * d4;
        if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
            return add(b, scale(sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6))));
        }
        let denom = 1.0 / (va + vb + vc);
        add(a, add(scale(ab, vb * denom), scale(ac, vc * denom)))
    }

    fn brute_force(p: Vec3, mesh: &Mesh) -> f64 {
        (0..mesh.faces.len())
            .map(|f| point_triangle_distance2(p, &mesh.triangle(f)))
            .fold(f64::INFINITY, f64::min)
            .sqrt()
    }

    fn vec3(r: f64) -> impl Strategy<Value = Vec3> {
        [-r..r, -r..r, -r..r]
    }

    /// A unit cube `[0, 1]³` scaled by `s` about its centre, as 12 outward triangles.
    fn cube(s: f64) -> Mesh {
        let vertices = (0..8)
            .map(|i: usize| [i & 1, (i >> 1) & 1, (i >> 2) & 1].map(|b| 0.5 + s * (b as f64 - 0.5)))
            .collect();
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let faces = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        Mesh { vertices, faces }
    }

    /// The regular icosahedron inscribed in the unit sphere: faces are the vertex triples at
    /// edge length from each other, turned outward.
    fn icosahedron() -> Mesh {
        let phi = (1.0 + 5f64.sqrt()) / 2.0;
        let mut vertices = Vec::new();
        for s in [-1.0, 1.0] {
            for t in [-1.0, 1.0] {
                vertices.extend([[0.0, s, t * phi], [s, t * phi, 0.0], [t * phi, 0.0, s]]);
            }
        }
        let edge2 = 4.0;
        let mut faces = Vec::new();
        for i in 0..12u32 {
            for j in i + 1..12 {
                for k in j + 1..12 {
                    let v = |a: u32| vertices[a as usize];
                    let near = |a, b| (dist2(v(a), v(b)) - edge2).abs() < 1e-9;
                    if near(i, j) && near(j, k) && near(i, k) {
                        let n = cross(sub(v(j), v(i)), sub(v(k), v(i)));
                        faces.push(if dot(n, v(i)) > 0.0 {
                            [i, j, k]
                        } else {
                            [i, k, j]
                        });
                    }
                }
            }
        }
        assert_eq!(faces.len(), 20);
        let vertices = vertices.iter().map(|&p| scale(p, 1.0 / norm(p))).collect();
        Mesh { vertices, faces }
    }

    /// `icosahedron` with every face split into four `levels` times, vertices pushed onto the
    /// unit sphere (faces not shared across edges: only distances are measured on it).
    fn icosphere(levels: usize) -> Mesh {
        let ico = icosahedron();
        let mut tris: Vec<[Vec3; 3]> = (0..20).map(|f| ico.triangle(f)).collect();
        for _ in 0..levels {
            let unit = |p: Vec3| scale(p, 1.0 / norm(p));
            let mid = |a: Vec3, b: Vec3| unit(scale(add(a, b), 0.5));
            tris = tris
                .iter()
                .flat_map(|&[a, b, c]| {
                    let (ab, bc, ca) = (mid(a, b), mid(b, c), mid(c, a));
                    [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
                })
                .collect();
        }
        Mesh {
            vertices: tris.iter().flatten().copied().collect(),
            faces: (0..tris.len() as u32)
                .map(|t| [3 * t, 3 * t + 1, 3 * t + 2])
                .collect(),
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn triangle_distance_matches_ericson(
            a in vec3(2.0), b in vec3(2.0), c in vec3(2.0), p in vec3(4.0),
        ) {
            let n = cross(sub(b, a), sub(c, a));
            prop_assume!(norm(n) > 1e-3);
            let want = dist2(p, ericson_closest(p, a, b, c));
            let got = point_triangle_distance2(p, &[a, b, c]);
            prop_assert!((got - want).abs() <= 1e-10 * (1.0 + want), "{got} vs {want}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn bvh_matches_brute_force(
            seed in any::<u64>(),
            faces in 1usize..300,
            verts in 3usize..120,
            offset in prop_oneof![Just(0.0), Just(1e5)],
            points in proptest::collection::vec(vec3(3.0), 1..40),
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // Clustered and flat vertex sets: thin boxes and overlapping leaves.
            let flat = rng.random_bool(0.3);
            let vertices: Vec<Vec3> = (0..verts)
                .map(|_| {
                    let z = if flat { 0.0 } else { rng.random_range(-1.0..1.0) };
                    [rng.random_range(-1.0..1.0) + offset, rng.random_range(-1.0..1.0), z]
                })
                .collect();
            let faces: Vec<[u32; 3]> = (0..faces)
                .map(|_| {
                    let mut t = [0; 3].map(|_| rng.random_range(0..verts as u32));
                    if rng.random_bool(0.05) {
                        t[2] = t[1]; // a degenerate triangle: a segment
                    }
                    t
                })
                .collect();
            let mesh = Mesh { vertices, faces };
            let bvh = TriangleBvh::new(&mesh);
            let mut queries: Vec<Vec3> =
                points.iter().map(|p| add(*p, [offset, 0.0, 0.0])).collect();
            queries.extend(mesh.vertices.iter().take(5));
            let fast = point_to_mesh_distances(&queries, &mesh);
            for (q, d) in queries.iter().zip(&fast) {
                let want = brute_force(*q, &mesh);
                let tol = 1e-12 * (1.0 + offset);
                prop_assert!((d - want).abs() <= tol, "{q:?}: bvh {d} vs brute force {want}");
                prop_assert_eq!(*d, bvh.distance(*q));
            }
        }
    }

    #[test]
    fn unit_cube_analytic_distances() {
        let m = cube(1.0);
        let s3 = 3f64.sqrt();
        let s2 = 2f64.sqrt();
        let cases = [
            ([0.5, 0.5, 0.5], 0.5),
            ([0.5, 0.5, 0.9], 0.1),
            ([0.2, 0.3, 0.25], 0.2),
            ([2.0, 0.5, 0.5], 1.0),
            ([0.5, -0.25, 0.75], 0.25),
            ([2.0, 2.0, 0.5], s2),
            ([-1.0, 0.3, -1.0], s2),
            ([2.0, 2.0, 2.0], s3),
            ([-1.0, -1.0, -1.0], s3),
            ([1.0, 0.5, 0.5], 0.0),
            ([1.0, 1.0, 1.0], 0.0),
            ([0.3, 0.0, 0.6], 0.0),
        ];
        let points: Vec<Vec3> = cases.iter().map(|c| c.0).collect();
        let d = point_to_mesh_distances(&points, &m);
        for ((p, want), got) in cases.iter().zip(d) {
            assert!((got - want).abs() < 1e-14, "{p:?}: {got} vs {want}");
        }
    }

    #[test]
    fn icosahedron_and_sphere_analytic_distances() {
        let ico = icosahedron();
        // Inradius of the regular icosahedron with circumradius 1.
        let s5 = 5f64.sqrt();
        let inradius = 3f64.sqrt() * (3.0 + s5) / (3.0 * (10.0 + 2.0 * s5).sqrt());
        let bvh = TriangleBvh::new(&ico);
        assert!((bvh.distance([0.0; 3]) - inradius).abs() < 1e-14);
        for (f, v) in ico.faces.iter().zip(&ico.vertices) {
            // Beyond a vertex the vertex is nearest; beyond a face centre, the face.
            for r in [1.0, 1.5, 7.0] {
                assert!((bvh.distance(scale(*v, r)) - (r - 1.0)).abs() < 1e-13);
            }
            let c = f
                .iter()
                .fold([0.0; 3], |s, &i| add(s, ico.vertices[i as usize]));
            let c = scale(c, 1.0 / norm(c));
            for r in [0.3, 2.0] {
                assert!((bvh.distance(scale(c, r)) - (r - inradius).abs()).abs() < 1e-13);
            }
        }
        // A fine icosphere lies between the unit sphere and the sphere of its smallest face
        // plane distance.
        let sphere = icosphere(3);
        let r_in = (0..sphere.faces.len())
            .map(|f| {
                let [a, b, c] = sphere.triangle(f);
                let n = cross(sub(b, a), sub(c, a));
                dot(a, n) / norm(n)
            })
            .fold(f64::INFINITY, f64::min);
        assert!(r_in > 0.99 && r_in < 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let dirs: Vec<Vec3> = (0..200)
            .map(|_| {
                let v: Vec3 = [0; 3].map(|_| rng.random_range(-1.0..1.0));
                scale(v, 1.0 / norm(v))
            })
            .collect();
        for r in [0.0, 0.5, 1.0, 3.0] {
            let points: Vec<Vec3> = dirs.iter().map(|d| scale(*d, r)).collect();
            for d in point_to_mesh_distances(&points, &sphere) {
                let (lo, hi) = if r >= 1.0 {
                    (r - 1.0, r - r_in)
                } else {
                    ((r_in - r).max(0.0), 1.0 - r)
                };
                assert!(
                    d >= lo - 1e-12 && d <= hi + 1e-12,
                    "r {r}: {d} not in [{lo}, {hi}]"
                );
            }
        }
        // Samples of the icosphere lie on it.
        let samples = sample_mesh(&sphere, 2000, 3);
        assert!(samples
            .iter()
            .all(|p| norm(*p) >= r_in - 1e-12 && norm(*p) <= 1.0 + 1e-12));
        assert!(point_to_mesh_distances(&samples, &sphere)
            .iter()
            .all(|&d| d < 1e-13));
    }

    #[test]
    fn sampling_is_area_uniform_and_deterministic() {
        // Two triangles of area 1 and 3 and a zero-area one between them.
        let mesh = Mesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 5.0],
                [3.0, 0.0, 5.0],
                [0.0, 2.0, 5.0],
                [9.0, 9.0, 9.0],
            ],
            faces: vec![[0, 1, 2], [6, 6, 6], [3, 4, 5]],
        };
        let n = 20_000;
        let s = sample_mesh(&mesh, n, 42);
        assert_eq!(s.len(), n);
        assert_eq!(s, sample_mesh(&mesh, n, 42));
        assert_ne!(s, sample_mesh(&mesh, n, 43));
        let first: Vec<&Vec3> = s.iter().filter(|p| p[2] == 0.0).collect();
        assert!(
            s.iter().all(|p| p[2] == 0.0 || p[2] == 5.0),
            "zero-area face drawn"
        );
        let frac = first.len() as f64 / n as f64;
        let sigma = (0.25f64 * 0.75 / n as f64).sqrt();
        assert!((frac - 0.25).abs() < 5.0 * sigma, "{frac}");
        // Uniform inside a triangle: the mean is the centroid (each coordinate's standard
        // deviation is below the triangle's extent / 4).
        let m = first.len() as f64;
        let mean = first.iter().fold([0.0; 3], |a, p| add(a, **p));
        let mean = scale(mean, 1.0 / m);
        let centroid = [2.0 / 3.0, 1.0 / 3.0, 0.0];
        for k in 0..2 {
            assert!(
                (mean[k] - centroid[k]).abs() < 5.0 * 0.5 / m.sqrt(),
                "{mean:?}"
            );
        }
        assert!(point_to_mesh_distances(&s, &mesh)
            .iter()
            .all(|&d| d < 1e-14));
    }

    #[test]
    fn nested_cubes_chamfer_and_hausdorff() {
        let inner = cube(1.0);
        let outer = cube(1.2);
        let n = 20_000;
        let r = compare(&inner, &outer, n, 5);
        // Every point of the inner cube is exactly 0.1 from the outer one.
        assert!((r.mean_a_to_b - 0.1).abs() < 1e-12, "{r:?}");
        assert!((r.max_a_to_b - 0.1).abs() < 1e-12, "{r:?}");
        assert!((r.rms_a_to_b - 0.1).abs() < 1e-12, "{r:?}");
        // Outer to inner: on a face of side 1.2 the distance is √(0.1² + u² + v²) with u, v
        // how far the point lies outside the inner face's square; its mean by quadrature.
        let h = 0.1f64;
        let k = 400;
        let mid = |i: usize| (i as f64 + 0.5) * h / k as f64;
        let strip: f64 =
            (0..k).map(|i| (h * h + mid(i).powi(2)).sqrt()).sum::<f64>() * h / k as f64;
        let corner: f64 = (0..k)
            .flat_map(|i| (0..k).map(move |j| (h * h + mid(i).powi(2) + mid(j).powi(2)).sqrt()))
            .sum::<f64>()
            * (h / k as f64).powi(2);
        let want = (h * 1.0 + 4.0 * strip + 4.0 * corner) / 1.44;
        let d = point_to_mesh_distances(&sample_mesh(&outer, n, 6), &inner);
        let (mean, _, _) = moments(&d);
        assert_eq!(mean, r.mean_b_to_a);
        let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!(
            (mean - want).abs() < 5.0 * sd / (n as f64).sqrt(),
            "{mean} vs {want}"
        );
        assert_eq!(r.chamfer, r.mean_a_to_b + r.mean_b_to_a);
        // The outer corners are √3·0.1 from the inner cube; samples get close to them.
        let corner_distance = 0.1 * 3f64.sqrt();
        assert!(
            r.hausdorff <= corner_distance + 1e-12 && r.hausdorff > 0.16,
            "{r:?}"
        );
        assert_eq!(r.hausdorff, r.max_b_to_a);
        assert_eq!(r, compare(&inner, &outer, n, 5));
    }

    #[test]
    fn identical_and_empty_meshes() {
        let m = icosphere(1);
        let r = compare(&m, &m, 3000, 1);
        assert!(r.chamfer < 1e-13 && r.hausdorff < 1e-13, "{r:?}");
        let empty = Mesh::default();
        assert_eq!(
            point_to_mesh_distances(&[[0.0; 3]], &empty),
            vec![f64::INFINITY]
        );
        assert!(sample_mesh(&empty, 10, 0).is_empty());
        let r = compare(&m, &empty, 100, 0);
        assert!(r.chamfer.is_nan() && r.hausdorff.is_nan());
        assert!(TriangleBvh::new(&m).distance([f64::NAN, 0.0, 0.0]).is_nan());
    }

    #[test]
    fn summary_of_a_cube_and_an_open_cube() {
        let s = summarize(&cube(2.0));
        assert_eq!((s.vertices, s.faces, s.components), (8, 12, 1));
        assert_eq!(s.genus, vec![Some(0)]);
        assert!(s.closed_manifold);
        assert!((s.area - 24.0).abs() < 1e-12);
        assert!((s.diagonal() - 2.0 * 3f64.sqrt()).abs() < 1e-12);
        let mut open = cube(1.0);
        open.faces.truncate(10);
        let s = summarize(&open);
        assert!(!s.closed_manifold);
        assert_eq!(s.boundary_edges, 4);
        assert_eq!(s.genus, vec![None]);
    }
}
