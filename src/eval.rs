//! Surface comparison: how far a reconstructed mesh is from a reference surface, the measure
//! issue 5 reports against the ground-truth meshes and against screened Poisson (the paper
//! compares its reconstructions with Poisson by eye, §6; we put numbers on it), with the other
//! figures surface-reconstruction papers print next to it.
//!
//! This module owns
//! - [`sample_mesh`] and [`sample_surface`]: area-uniform random points on a mesh (with the
//!   face each was drawn on), deterministic for a seed;
//! - [`TriangleBvh`] and [`point_to_mesh_distances`]: the exact Euclidean distance from points
//!   to the nearest point of a triangle mesh (not to its vertices), and the face attaining it
//!   ([`TriangleBvh::nearest`]), through a bounding-volume hierarchy over the triangles
//!   written here (median splits on the longest axis, leaves of at most [`LEAF`] triangles,
//!   nearest-child-first traversal with box pruning). Written by hand rather than taken from
//!   a crate: `parry3d` answers the same query (`TriMesh::project_point`) but would be a new
//!   dependency with `nalgebra` behind it, for what is a hundred lines here; the `bvh` crate
//!   answers ray queries only;
//! - [`triangles_intersect`] and [`self_intersections`]: pairs of faces of one mesh that cut
//!   or touch each other, candidates found through the same hierarchy's boxes;
//! - [`evaluate`] and [`SurfaceQuality`]: every figure below from one set of samples;
//!   [`compare`] and [`SurfaceDistance`]: the distances alone;
//! - [`summarize`] and [`MeshSummary`]: the topology a report prints next to them.
//!
//! **Definitions.** With `A` (the mesh) and `B` (the reference) the surfaces, `S_A` `n`
//! area-uniform samples of `A` and `d(p, B)` the distance from `p` to the nearest point of
//! `B`:
//! - `mean_a_to_b = (1/n) Σ_{p ∈ S_A} d(p, B)`, likewise `mean_b_to_a`;
//! - **symmetric Chamfer distance** `chamfer = mean_a_to_b + mean_b_to_a` — distances, not
//!   squared distances, and the *sum* of the two means (some papers halve it; halve ours to
//!   compare with them);
//! - **Hausdorff distance** `hausdorff = max(max_{p ∈ S_A} d(p, B), max_{q ∈ S_B} d(q, A))`.
//!   Because only the samples are searched on each side (the distances to the other
//!   surface are exact), it is a lower bound of the true Hausdorff distance that converges
//!   as `n` grows.
//! - **F-score at `τ`**: `precision = |{p ∈ S_A : d(p, B) ≤ τ}| / n`,
//!   `recall = |{q ∈ S_B : d(q, A) ≤ τ}| / n`, and
//!   `fscore = 2·precision·recall / (precision + recall)`, 0 when both are 0. `τ` is
//!   [`QualityParams::fscore_threshold`] times the diagonal of `B`'s bounding box (default
//!   1 %), the convention of the papers that normalise by the reference's size. The samples and
//!   distances are the Chamfer ones.
//! - **Normal consistency**: for `p ∈ S_A` let `f(p)` be the face of `A` it was drawn on,
//!   `g(p)` a face of `B` at distance `d(p, B)` from `p` (the one [`TriangleBvh::nearest`]
//!   returns: among faces at exactly the same computed distance, the first its search meets —
//!   deterministic, but arbitrary where the nearest point is an edge or vertex shared by faces
//!   of different normals), and `ν(f)` the unit normal `(b−a)×(c−a)/|(b−a)×(c−a)|` of face
//!   `f = (a, b, c)`. Then `abs_a_to_b = mean_{p ∈ S_A} |ν(f(p))·ν(g(p))|` and
//!   `signed_a_to_b = mean_{p ∈ S_A} ν(f(p))·ν(g(p))`, likewise `abs_b_to_a` and
//!   `signed_b_to_a` from `S_B`; `normal_consistency = (abs_a_to_b + abs_b_to_a) / 2` and
//!   `normal_consistency_signed = (signed_a_to_b + signed_b_to_a) / 2`
//!   ([`NormalConsistency::consistency`] and [`NormalConsistency::signed`]). The absolute
//!   value is the headline because a reference need not be consistently oriented (an open
//!   scan mesh has no outside); the signed mean tells a flipped or inconsistently oriented
//!   mesh when both are oriented. A sample whose nearest face has zero area has no normal
//!   to compare and is left out of its mean (counted in
//!   [`NormalConsistency::undefined_a_to_b`] and `undefined_b_to_a`; a mean over no sample
//!   is NaN); sampled faces always have positive area.
//! - **Area ratio** `area_ratio = area(A) / area(B)`, exact sums over the faces.
//! - **Self-intersections** of `A`: the number of unordered pairs of faces of positive area
//!   that share no vertex index and whose closed triangles have a point in common (touching
//!   counts), and the number of distinct faces in those pairs. Pairs sharing a vertex or an
//!   edge are skipped because they touch by construction; the price is that a fold through a
//!   shared vertex or edge is not counted, and that a triangle soup (neighbours with
//!   duplicated rather than shared vertices) counts every neighbour: weld it first. The test
//!   is predicate-style ([`triangles_intersect`]): only signs of 3×3 orientation determinants
//!   of input points decide, never constructed intersection points, in `f64` relative to
//!   `A`'s bounding-box centre; it is exact whenever those determinants are (for instance
//!   small integer coordinates), elsewhere a nearly coplanar or grazing pair may go either
//!   way.
//!
//! Each hierarchy works relative to its mesh's bounding-box centre, so that meshes far from
//! the origin keep their digits. Results depend only on the meshes, `n`, the seed and the
//! threshold, never on the thread count: every per-sample value and every candidate pair is
//! independent, and the sums run in order.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::data::mesh::Mesh;
use crate::data::point_set::{add, cross, dist2, dot, norm, scale, sub};
use crate::data::{Aabb, Vec3};

/// Most triangles in a BVH leaf.
pub const LEAF: usize = 4;

/// Default [`QualityParams::fscore_threshold`]: 1 % of the reference's bounding-box diagonal.
pub const DEFAULT_FSCORE_THRESHOLD: f64 = 0.01;

/// Points on a mesh and the face each was drawn on.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    /// The points.
    pub points: Vec<Vec3>,
    /// Index of the face `points[i]` lies in; every such face has positive area.
    pub faces: Vec<u32>,
}

/// `n` points on `mesh`, uniformly distributed by area: a face is drawn with probability
/// proportional to its area, then a point in it uniformly (`√r₁` barycentric warp). Faces of
/// zero area are never drawn. The same `(mesh, n, seed)` always gives the same points; an empty
/// `Vec` when the mesh has no area.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn sample_mesh(mesh: &Mesh, n: usize, seed: u64) -> Vec<Vec3> {
    sample_surface(mesh, n, seed).points
}

/// [`sample_mesh`] with the face of every point (the same points for the same arguments).
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Samples {
    let mut cumulative = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0;
    for f in 0..mesh.faces.len() {
        total += 0.5 * norm(mesh.face_normal_scaled(f));
        cumulative.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Samples::default();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut samples = Samples {
        points: Vec::with_capacity(n),
        faces: Vec::with_capacity(n),
    };
    for _ in 0..n {
        let u = rng.random::<f64>() * total;
        // The first face whose running area exceeds u: zero-area faces never qualify.
        let f = cumulative
            .partition_point(|&c| c <= u)
            .min(cumulative.len() - 1);
        let [a, b, c] = mesh.triangle(f);
        let s = rng.random::<f64>().sqrt();
        let t = rng.random::<f64>();
        samples.points.push(add(
            a,
            add(scale(sub(b, a), s * (1.0 - t)), scale(sub(c, a), s * t)),
        ));
        samples.faces.push(f as u32);
    }
    samples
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

    /// Whether the closed box meets the closed box `[min, max]` (touching counts, as touching
    /// triangles intersect).
    fn overlaps(&self, min: Vec3, max: Vec3) -> bool {
        (0..3).all(|k| self.min[k] <= max[k] && min[k] <= self.max[k])
    }
}

/// The smallest box around a triangle.
fn triangle_box(t: &[Vec3; 3]) -> (Vec3, Vec3) {
    let min = [0, 1, 2].map(|k| t[0][k].min(t[1][k]).min(t[2][k]));
    let max = [0, 1, 2].map(|k| t[0][k].max(t[1][k]).max(t[2][k]));
    (min, max)
}

/// A bounding-volume hierarchy over a mesh's triangles for exact nearest-surface distances
/// and for pairs of overlapping triangles.
#[derive(Debug, Clone)]
pub struct TriangleBvh {
    /// Subtracted from everything: the mesh's bounding-box centre.
    origin: Vec3,
    /// Triangles relative to `origin`, in leaf order.
    triangles: Vec<[Vec3; 3]>,
    /// The mesh's index of every triangle in leaf order.
    faces: Vec<u32>,
    nodes: Vec<Node>,
}

/// The nearest face to a point: see [`TriangleBvh::nearest`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nearest {
    /// Squared distance from the point to the face (the nearest point of the mesh).
    pub distance2: f64,
    /// Index of the face in the mesh.
    pub face: u32,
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
                let (min, max) = triangle_box(t);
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
        let faces: Vec<u32> = items.iter().map(|it| it.face).collect();
        let triangles = faces.iter().map(|&f| triangles[f as usize]).collect();
        TriangleBvh {
            origin,
            triangles,
            faces,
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
        self.nearest(p).map_or(f64::INFINITY, |n| n.distance2)
    }

    /// The face nearest to `p` and its squared distance (exactly
    /// [`point_triangle_distance2`] of `p` and that face, both relative to the mesh's
    /// bounding-box centre); among faces at exactly the same distance, the first the search
    /// meets, which depends only on the mesh and `p`. `None` for a mesh without faces or when
    /// `p` has a NaN coordinate.
    pub fn nearest(&self, p: Vec3) -> Option<Nearest> {
        if p.iter().any(|c| c.is_nan()) {
            return None;
        }
        let root = self.nodes.first()?;
        let p = sub(p, self.origin);
        let mut best = f64::INFINITY;
        let mut best_slot = 0;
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
                for slot in start..start + node.count as usize {
                    let d = point_triangle_distance2(p, &self.triangles[slot]);
                    if d < best {
                        best = d;
                        best_slot = slot;
                    }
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
        // Every finite p is at a finite distance from some triangle of a finite mesh; a mesh
        // with infinite coordinates may leave `best` infinite, and then no face attains it.
        (best < f64::INFINITY).then(|| Nearest {
            distance2: best,
            face: self.faces[best_slot],
        })
    }

    /// Call `visit` with the leaf slot of every triangle whose leaf box meets the closed box
    /// `[min, max]` (relative to the origin); the caller tests the triangles themselves.
    fn visit_overlapping(&self, min: Vec3, max: Vec3, mut visit: impl FnMut(usize)) {
        let Some(root) = self.nodes.first() else {
            return;
        };
        if !root.overlaps(min, max) {
            return;
        }
        let mut stack = [0u32; MAX_DEPTH + 1];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if node.count > 0 {
                let start = node.index as usize;
                (start..start + node.count as usize).for_each(&mut visit);
                continue;
            }
            let i = stack[top];
            for c in [i + 1, node.index] {
                if self.nodes[c as usize].overlaps(min, max) {
                    assert!(top < stack.len(), "BVH deeper than {MAX_DEPTH}");
                    stack[top] = c;
                    top += 1;
                }
            }
        }
    }

    /// Every unordered pair of faces of `mesh` that share no vertex index and intersect
    /// ([`triangles_intersect`], relative to the mesh's bounding-box centre), as
    /// `[smaller, larger]` face indices in increasing order. Faces are queried in parallel,
    /// each against the leaves whose boxes meet its own box; each pair is tested once, from its
    /// smaller face.
    ///
    /// # Panics
    /// When `mesh` is not the mesh the hierarchy was built from (a different face count).
    pub fn self_intersecting_pairs(&self, mesh: &Mesh) -> Vec<[u32; 2]> {
        assert_eq!(
            mesh.faces.len(),
            self.faces.len(),
            "TriangleBvh::self_intersecting_pairs: not the mesh the hierarchy was built from"
        );
        let mut pairs: Vec<[u32; 2]> = (0..self.triangles.len())
            .into_par_iter()
            .flat_map_iter(|slot| {
                let t = &self.triangles[slot];
                let f = self.faces[slot];
                let vf = mesh.faces[f as usize];
                let (min, max) = triangle_box(t);
                let mut found = Vec::new();
                self.visit_overlapping(min, max, |other| {
                    let g = self.faces[other];
                    if g <= f {
                        return;
                    }
                    let vg = mesh.faces[g as usize];
                    if vf.iter().any(|v| vg.contains(v)) {
                        return;
                    }
                    let u = &self.triangles[other];
                    let (umin, umax) = triangle_box(u);
                    let boxes_meet = (0..3).all(|k| min[k] <= umax[k] && umin[k] <= max[k]);
                    if boxes_meet && triangles_intersect(t, u) {
                        found.push([f, g]);
                    }
                });
                found
            })
            .collect();
        pairs.sort_unstable();
        pairs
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

/// `dot(cross(b − a, c − a), d − a)`: positive when `d` lies on the side of plane `abc` that
/// its normal `(b−a)×(c−a)` points to, zero on it.
fn orient3d(a: Vec3, b: Vec3, c: Vec3, d: Vec3) -> f64 {
    dot(cross(sub(b, a), sub(c, a)), sub(d, a))
}

/// `(b − a) × (c − a)` in the plane: positive when `abc` turns counter-clockwise.
fn orient2d(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Some of `s` are positive and some negative.
fn mixed(s: &[f64]) -> bool {
    s.iter().any(|&x| x > 0.0) && s.iter().any(|&x| x < 0.0)
}

/// All three strictly on one side.
fn strictly_one_side(s: [f64; 3]) -> bool {
    s.iter().all(|&x| x > 0.0) || s.iter().all(|&x| x < 0.0)
}

/// Whether the closed segments `pq` and `rs` of the plane meet (crossing, touching or
/// overlapping collinearly).
fn segments_meet_2d(p: [f64; 2], q: [f64; 2], r: [f64; 2], s: [f64; 2]) -> bool {
    let (d1, d2) = (orient2d(p, q, r), orient2d(p, q, s));
    let (d3, d4) = (orient2d(r, s, p), orient2d(r, s, q));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    // Otherwise they meet only where an endpoint of one lies on the other: collinear with it
    // and inside its bounding box.
    let within = |a: [f64; 2], b: [f64; 2], x: [f64; 2]| {
        (0..2).all(|k| a[k].min(b[k]) <= x[k] && x[k] <= a[k].max(b[k]))
    };
    (d1 == 0.0 && within(p, q, r))
        || (d2 == 0.0 && within(p, q, s))
        || (d3 == 0.0 && within(r, s, p))
        || (d4 == 0.0 && within(r, s, q))
}

/// Whether the closed segment `pq`, lying in the plane of the triangle `t` (normal `n ≠ 0`),
/// meets it: projected along the normal's largest axis, which keeps the triangle
/// non-degenerate, either an endpoint is inside or the segment meets an edge.
fn coplanar_segment_meets_triangle(p: Vec3, q: Vec3, t: &[Vec3; 3], n: Vec3) -> bool {
    let k = (0..3)
        .max_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
        .expect("three axes");
    // The cyclic successors of k: the projected triangle's orientation is the sign of n[k].
    let (i, j) = ((k + 1) % 3, (k + 2) % 3);
    let pr = |v: Vec3| [v[i], v[j]];
    let (p, q) = (pr(p), pr(q));
    let [a, b, c] = t.map(pr);
    let inside = |x| !mixed(&[orient2d(a, b, x), orient2d(b, c, x), orient2d(c, a, x)]);
    inside(p)
        || inside(q)
        || segments_meet_2d(p, q, a, b)
        || segments_meet_2d(p, q, b, c)
        || segments_meet_2d(p, q, c, a)
}

/// Whether the closed segment `pq` meets the non-degenerate closed triangle `t` of normal `n`,
/// given `sp` and `sq`, the orientations of `p` and `q` against `t`'s plane.
fn segment_meets_triangle(p: Vec3, q: Vec3, sp: f64, sq: f64, t: &[Vec3; 3], n: Vec3) -> bool {
    if (sp > 0.0 && sq > 0.0) || (sp < 0.0 && sq < 0.0) {
        return false;
    }
    if sp == 0.0 && sq == 0.0 {
        return coplanar_segment_meets_triangle(p, q, t, n);
    }
    // pq reaches the plane: the point where it does is in the triangle iff the line pq passes
    // on the same side of (or through) all three edges.
    let [a, b, c] = *t;
    !mixed(&[
        orient3d(p, q, a, b),
        orient3d(p, q, b, c),
        orient3d(p, q, c, a),
    ])
}

/// Whether the closed triangles `t` and `u` have a point in common (touching counts),
/// decided by signs of orientation determinants alone: two closed triangles meet iff an edge
/// of one meets the other (an extreme point of their convex intersection lies on an edge of
/// one of them), so six segment–triangle tests decide, after a rejection when one triangle's
/// corners lie strictly on one side of the other's plane. Exact when the determinants are
/// (see the [module docs](self)). A triangle of zero area (its computed normal is `0`) meets
/// nothing.
pub fn triangles_intersect(t: &[Vec3; 3], u: &[Vec3; 3]) -> bool {
    let nt = cross(sub(t[1], t[0]), sub(t[2], t[0]));
    let nu = cross(sub(u[1], u[0]), sub(u[2], u[0]));
    if nt == [0.0; 3] || nu == [0.0; 3] {
        return false;
    }
    // The same values orient3d(t0, t1, t2, v) computes: the rejection and the segment tests
    // below agree on every sign.
    let su = u.map(|v| dot(nt, sub(v, t[0])));
    if strictly_one_side(su) {
        return false;
    }
    let st = t.map(|v| dot(nu, sub(v, u[0])));
    if strictly_one_side(st) {
        return false;
    }
    (0..3).any(|i| {
        let j = (i + 1) % 3;
        segment_meets_triangle(t[i], t[j], st[i], st[j], u, nu)
            || segment_meets_triangle(u[i], u[j], su[i], su[j], t, nt)
    })
}

/// How much of a mesh cuts through itself: see the [module docs](self).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct SelfIntersections {
    /// Unordered pairs of faces that share no vertex and intersect.
    pub pairs: usize,
    /// Distinct faces in those pairs.
    pub faces: usize,
}

impl SelfIntersections {
    /// Count `pairs` (each once) of a mesh with `faces` faces.
    pub fn from_pairs(pairs: &[[u32; 2]], faces: usize) -> SelfIntersections {
        let mut involved = vec![false; faces];
        for p in pairs {
            involved[p[0] as usize] = true;
            involved[p[1] as usize] = true;
        }
        SelfIntersections {
            pairs: pairs.len(),
            faces: involved.iter().filter(|&&x| x).count(),
        }
    }
}

/// The self-intersections of `mesh` ([`TriangleBvh::self_intersecting_pairs`] counted).
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn self_intersections(mesh: &Mesh) -> SelfIntersections {
    let pairs = TriangleBvh::new(mesh).self_intersecting_pairs(mesh);
    SelfIntersections::from_pairs(&pairs, mesh.faces.len())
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

/// The F-score of `a` against `b` at one threshold (definitions in the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FScore {
    /// `τ`, absolute.
    pub threshold: f64,
    /// `τ` as a fraction of `b`'s bounding-box diagonal.
    pub threshold_fraction: f64,
    /// Fraction of the samples of `a` within `τ` of `b`.
    pub precision: f64,
    /// Fraction of the samples of `b` within `τ` of `a`.
    pub recall: f64,
    /// `2·precision·recall / (precision + recall)`, 0 when both are 0.
    pub fscore: f64,
}

/// Agreement of face normals at nearest points (definitions in the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct NormalConsistency {
    /// `(abs_a_to_b + abs_b_to_a) / 2`.
    pub consistency: f64,
    /// `(signed_a_to_b + signed_b_to_a) / 2`.
    pub signed: f64,
    /// Mean `|cos|` between the normal at a sample of `a` and that of the nearest face of `b`.
    pub abs_a_to_b: f64,
    /// Mean `|cos|` from the samples of `b` to `a`.
    pub abs_b_to_a: f64,
    /// Mean cosine from the samples of `a` to `b`.
    pub signed_a_to_b: f64,
    /// Mean cosine from the samples of `b` to `a`.
    pub signed_b_to_a: f64,
    /// Samples of `a` left out because their nearest face of `b` has zero area.
    pub undefined_a_to_b: usize,
    /// Samples of `b` left out because their nearest face of `a` has zero area.
    pub undefined_b_to_a: usize,
}

/// Everything [`evaluate`] measures.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SurfaceQuality {
    /// Chamfer, Hausdorff and the one-sided distances.
    pub distance: SurfaceDistance,
    /// Precision, recall and F-score.
    pub fscore: FScore,
    /// Normal consistency.
    pub normals: NormalConsistency,
    /// `area(a) / area(b)`.
    pub area_ratio: f64,
    /// Self-intersections of `a`; `None` when [`QualityParams::self_intersections`] is off.
    pub self_intersections: Option<SelfIntersections>,
}

/// What [`evaluate`] does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QualityParams {
    /// Area-uniform samples on each surface.
    pub samples: usize,
    /// Seed of the samples of `a`; those of `b` use `seed + 1`.
    pub seed: u64,
    /// The F-score's `τ` as a fraction of `b`'s bounding-box diagonal.
    pub fscore_threshold: f64,
    /// Count the self-intersections of `a` (a query per face; skip it for huge meshes).
    pub self_intersections: bool,
}

impl Default for QualityParams {
    fn default() -> QualityParams {
        QualityParams {
            samples: 100_000,
            seed: 0,
            fscore_threshold: DEFAULT_FSCORE_THRESHOLD,
            self_intersections: true,
        }
    }
}

/// Mean, root mean square and maximum of `d`, summed in order.
fn moments(d: &[f64]) -> (f64, f64, f64) {
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    let rms = (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let max = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, rms, max)
}

/// The unit normal of face `f`, `None` for a face of zero area.
fn unit_normal(mesh: &Mesh, f: u32) -> Option<Vec3> {
    let n = mesh.face_normal_scaled(f as usize);
    let l = norm(n);
    (l > 0.0 && l.is_finite()).then(|| scale(n, 1.0 / l))
}

/// One direction of the comparison: the samples of `from` against the hierarchy of `to`.
struct OneSide {
    /// `d(p, to)` of every sample.
    distances: Vec<f64>,
    /// Mean `|cos|` and mean cosine over the samples whose nearest face has a normal (NaN
    /// when none has).
    abs_cos: f64,
    signed_cos: f64,
    /// Samples whose nearest face has no normal.
    undefined: usize,
}

/// Distances and normal agreement from the samples of `from` to `to` (whose hierarchy is
/// `bvh`).
fn measure_side(from: &Mesh, samples: &Samples, to: &Mesh, bvh: &TriangleBvh) -> OneSide {
    // (distance, cosine or None): per sample in parallel, then summed in order.
    let per_sample: Vec<(f64, Option<f64>)> = samples
        .points
        .par_iter()
        .zip(samples.faces.par_iter())
        .map(|(&p, &f)| match bvh.nearest(p) {
            Some(near) => {
                let cos = unit_normal(from, f)
                    .zip(unit_normal(to, near.face))
                    .map(|(a, b)| dot(a, b));
                (near.distance2.sqrt(), cos)
            }
            None => (f64::NAN, None),
        })
        .collect();
    let distances = per_sample.iter().map(|s| s.0).collect();
    let cosines: Vec<f64> = per_sample.iter().filter_map(|s| s.1).collect();
    let m = cosines.len() as f64;
    OneSide {
        distances,
        abs_cos: cosines.iter().map(|c| c.abs()).sum::<f64>() / m,
        signed_cos: cosines.iter().sum::<f64>() / m,
        undefined: per_sample.len() - cosines.len(),
    }
}

/// Compare surface `a` (the mesh) with `b` (the reference): distances, F-score, normal
/// consistency and area ratio from `params.samples` area-uniform samples on each, and
/// optionally the self-intersections of `a` (definitions in the [module docs](self)). When
/// either mesh has no area, or `samples` is 0, every sampled figure is NaN.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn evaluate(a: &Mesh, b: &Mesh, params: &QualityParams) -> SurfaceQuality {
    let n = params.samples;
    let bvh_a = TriangleBvh::new(a);
    let self_intersections = params
        .self_intersections
        .then(|| SelfIntersections::from_pairs(&bvh_a.self_intersecting_pairs(a), a.faces.len()));
    let area_ratio = a.area() / b.area();
    let diagonal = Aabb::of(&b.vertices).map_or(0.0, |bb| bb.diagonal());
    let threshold = params.fscore_threshold * diagonal;
    let sa = sample_surface(a, n, params.seed);
    let sb = sample_surface(b, n, params.seed.wrapping_add(1));
    let nan = f64::NAN;
    if sa.points.is_empty() || sb.points.is_empty() {
        return SurfaceQuality {
            distance: SurfaceDistance {
                chamfer: nan,
                hausdorff: nan,
                mean_a_to_b: nan,
                mean_b_to_a: nan,
                rms_a_to_b: nan,
                rms_b_to_a: nan,
                max_a_to_b: nan,
                max_b_to_a: nan,
                samples: n,
            },
            fscore: FScore {
                threshold,
                threshold_fraction: params.fscore_threshold,
                precision: nan,
                recall: nan,
                fscore: nan,
            },
            normals: NormalConsistency {
                consistency: nan,
                signed: nan,
                abs_a_to_b: nan,
                abs_b_to_a: nan,
                signed_a_to_b: nan,
                signed_b_to_a: nan,
                undefined_a_to_b: 0,
                undefined_b_to_a: 0,
            },
            area_ratio,
            self_intersections,
        };
    }
    let ab = measure_side(a, &sa, b, &TriangleBvh::new(b));
    let ba = measure_side(b, &sb, a, &bvh_a);
    let (mean_ab, rms_ab, max_ab) = moments(&ab.distances);
    let (mean_ba, rms_ba, max_ba) = moments(&ba.distances);
    let within = |d: &[f64]| d.iter().filter(|&&x| x <= threshold).count() as f64 / n as f64;
    let (precision, recall) = (within(&ab.distances), within(&ba.distances));
    let fscore = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    SurfaceQuality {
        distance: SurfaceDistance {
            chamfer: mean_ab + mean_ba,
            hausdorff: max_ab.max(max_ba),
            mean_a_to_b: mean_ab,
            mean_b_to_a: mean_ba,
            rms_a_to_b: rms_ab,
            rms_b_to_a: rms_ba,
            max_a_to_b: max_ab,
            max_b_to_a: max_ba,
            samples: n,
        },
        fscore: FScore {
            threshold,
            threshold_fraction: params.fscore_threshold,
            precision,
            recall,
            fscore,
        },
        normals: NormalConsistency {
            consistency: 0.5 * (ab.abs_cos + ba.abs_cos),
            signed: 0.5 * (ab.signed_cos + ba.signed_cos),
            abs_a_to_b: ab.abs_cos,
            abs_b_to_a: ba.abs_cos,
            signed_a_to_b: ab.signed_cos,
            signed_b_to_a: ba.signed_cos,
            undefined_a_to_b: ab.undefined,
            undefined_b_to_a: ba.undefined,
        },
        area_ratio,
        self_intersections,
    }
}

/// Compare surfaces `a` and `b` with `samples` area-uniform samples on each (seeds `seed` for
/// `a`, `seed + 1` for `b`): the distances of [`evaluate`] alone. When either mesh has no
/// area, or `samples` is 0, every distance is NaN.
///
/// # Panics
/// When a face indexes past the vertices (see [`Mesh::validate`]).
pub fn compare(a: &Mesh, b: &Mesh, samples: usize, seed: u64) -> SurfaceDistance {
    let params = QualityParams {
        samples,
        seed,
        self_intersections: false,
        ..QualityParams::default()
    };
    evaluate(a, b, &params).distance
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

    /// The mesh's triangles relative to its bounding-box centre, as [`TriangleBvh`] holds
    /// them: brute forces over these see bit-identical inputs.
    fn relative_triangles(mesh: &Mesh) -> Vec<[Vec3; 3]> {
        let o = Aabb::of(&mesh.vertices).map_or([0.0; 3], |b| b.centre());
        (0..mesh.faces.len())
            .map(|f| mesh.triangle(f).map(|v| sub(v, o)))
            .collect()
    }

    /// Random faces over `verts` vertices drawn by `vertex`, 5 % of them degenerate.
    fn random_mesh(
        rng: &mut ChaCha8Rng,
        verts: usize,
        faces: usize,
        mut vertex: impl FnMut(&mut ChaCha8Rng) -> Vec3,
    ) -> Mesh {
        let vertices: Vec<Vec3> = (0..verts).map(|_| vertex(rng)).collect();
        let faces = (0..faces)
            .map(|_| {
                let mut t = [0; 3].map(|_| rng.random_range(0..verts as u32));
                if rng.random_bool(0.05) {
                    t[2] = t[1]; // a degenerate triangle: a segment
                }
                t
            })
            .collect();
        Mesh { vertices, faces }
    }

    /// `faces` disjoint triangles (no shared vertices) of positive area in `[-1, 1]³`.
    fn random_soup(rng: &mut ChaCha8Rng, faces: usize) -> Mesh {
        let mut vertices = Vec::new();
        while vertices.len() < 3 * faces {
            let t: [Vec3; 3] = [0; 3].map(|_| [0; 3].map(|_| rng.random_range(-1.0..1.0)));
            if norm(cross(sub(t[1], t[0]), sub(t[2], t[0]))) > 1e-3 {
                vertices.extend(t);
            }
        }
        let faces = (0..faces as u32)
            .map(|t| [3 * t, 3 * t + 1, 3 * t + 2])
            .collect();
        Mesh { vertices, faces }
    }

    #[test]
    fn nearest_face_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut unique, mut queries_done) = (0, 0);
        for case in 0..120 {
            let offset = if case % 2 == 0 { 0.0 } else { 1e5 };
            let flat = case % 3 == 0;
            let verts = rng.random_range(3..120);
            let faces = rng.random_range(1..300);
            let mut mesh = if case % 3 == 1 {
                // Disjoint triangles: nearest points are rarely shared by two faces.
                random_soup(&mut rng, faces)
            } else {
                // Shared vertices, flat sets and degenerate faces: ties and thin boxes.
                random_mesh(&mut rng, verts, faces, |r| {
                    let z = if flat { 0.0 } else { r.random_range(-1.0..1.0) };
                    [r.random_range(-1.0..1.0), r.random_range(-1.0..1.0), z]
                })
            };
            mesh.vertices.iter_mut().for_each(|v| v[0] += offset);
            let bvh = TriangleBvh::new(&mesh);
            let rel = relative_triangles(&mesh);
            let mut queries: Vec<Vec3> = (0..30)
                .map(|_| [0; 3].map(|_| rng.random_range(-3.0..3.0)))
                .map(|p: Vec3| add(p, [offset, 0.0, 0.0]))
                .collect();
            queries.extend(mesh.vertices.iter().take(5));
            queries.extend(sample_mesh(&mesh, 10, case));
            for q in queries {
                let near = bvh.nearest(q).expect("a mesh with faces");
                let qr = sub(q, bvh.origin);
                let d: Vec<f64> = rel
                    .iter()
                    .map(|t| point_triangle_distance2(qr, t))
                    .collect();
                // The returned distance is the returned face's own, exactly.
                assert_eq!(near.distance2, d[near.face as usize], "{q:?}");
                let (best, min) = d
                    .iter()
                    .enumerate()
                    .min_by(|x, y| x.1.total_cmp(y.1))
                    .map(|(f, &m)| (f, m))
                    .unwrap();
                assert!(
                    near.distance2 <= min + 1e-12 * min,
                    "{q:?}: bvh {} vs brute force {min}",
                    near.distance2
                );
                // Where the nearest face is unique by a margin, it is the brute force's.
                let second = d
                    .iter()
                    .enumerate()
                    .filter(|&(f, _)| f != best)
                    .map(|(_, &x)| x)
                    .fold(f64::INFINITY, f64::min);
                if second > min * (1.0 + 1e-9) + 1e-30 {
                    assert_eq!(near.face as usize, best, "{q:?}");
                    unique += 1;
                }
                assert_eq!(near.distance2, bvh.distance2(q));
                queries_done += 1;
            }
        }
        // Many queries have a unique nearest face (elsewhere the nearest point is a shared
        // vertex or edge): the index comparison above did run.
        assert!(unique > queries_done / 3, "{unique} of {queries_done}");
        let empty = TriangleBvh::new(&Mesh::default());
        assert_eq!(empty.nearest([0.0; 3]), None);
        assert_eq!(
            TriangleBvh::new(&cube(1.0)).nearest([f64::NAN, 0.0, 0.0]),
            None
        );
    }

    #[test]
    fn samples_lie_in_their_faces() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mesh = random_mesh(&mut rng, 40, 200, |r| {
            [0; 3].map(|_| r.random_range(-1.0..1.0))
        });
        let s = sample_surface(&mesh, 5000, 9);
        assert_eq!(s.points, sample_mesh(&mesh, 5000, 9));
        assert_eq!(s.faces.len(), s.points.len());
        for (p, &f) in s.points.iter().zip(&s.faces) {
            assert!(norm(mesh.face_normal_scaled(f as usize)) > 0.0);
            let d = point_triangle_distance2(*p, &mesh.triangle(f as usize));
            assert!(d < 1e-28, "sample {p:?} is {} from its face {f}", d.sqrt());
        }
    }

    /// Whether the closed triangles meet, by the separating axis theorem: they are disjoint
    /// iff their projections on one of the two normals, the nine edge×edge cross products or
    /// the six normal×edge cross products (the in-plane axes of coplanar triangles) are
    /// disjoint. Also says whether they only touch (some axis's intervals share just an
    /// endpoint). Exact for small integer coordinates.
    fn sat_intersect(t: &[Vec3; 3], u: &[Vec3; 3]) -> (bool, bool) {
        let edges = |t: &[Vec3; 3]| [sub(t[1], t[0]), sub(t[2], t[1]), sub(t[0], t[2])];
        let (et, eu) = (edges(t), edges(u));
        let (nt, nu) = (cross(et[0], et[1]), cross(eu[0], eu[1]));
        let mut axes = vec![nt, nu];
        for a in et {
            axes.extend(eu.map(|b| cross(a, b)));
        }
        axes.extend(et.map(|e| cross(nt, e)));
        axes.extend(eu.map(|e| cross(nu, e)));
        let mut touching = false;
        for ax in axes {
            let span = |t: &[Vec3; 3]| {
                let p = t.map(|v| dot(ax, v));
                (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]))
            };
            let ((t0, t1), (u0, u1)) = (span(t), span(u));
            if t1 < u0 || u1 < t0 {
                return (false, false);
            }
            touching |= ax != [0.0; 3] && (t1 == u0 || u1 == t0);
        }
        (true, touching)
    }

    #[test]
    fn triangle_intersection_matches_separating_axes() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut hits, mut misses, mut touching, mut coplanar_hits) = (0, 0, 0, 0);
        for case in 0..200_000 {
            // Small integers: every determinant on both sides is exact, and touching,
            // collinear and coplanar configurations are common.
            let mode = case % 4;
            let mut point = || -> Vec3 {
                let mut p = [0; 3].map(|_| rng.random_range(-2..=2) as f64);
                if mode == 1 {
                    p[2] = 0.0; // both triangles in one plane
                }
                p
            };
            let t = [point(), point(), point()];
            let mut u = [point(), point(), point()];
            if mode == 2 {
                // A corner of u on t's edge (or beyond it on the edge's line).
                let s = [0.0, 0.5, 1.0, 2.0][case / 4 % 4];
                u[0] = add(t[0], scale(sub(t[1], t[0]), s));
            }
            if mode == 3 {
                u[0] = t[0]; // a shared corner
            }
            let degenerate = |t: &[Vec3; 3]| cross(sub(t[1], t[0]), sub(t[2], t[0])) == [0.0; 3];
            let got = triangles_intersect(&t, &u);
            if degenerate(&t) || degenerate(&u) {
                assert!(!got);
                continue;
            }
            let (want, touch) = sat_intersect(&t, &u);
            assert_eq!(got, want, "{t:?} {u:?}");
            // The answer depends on the sets, not on the order of the corners or triangles.
            let r = |t: &[Vec3; 3]| [t[1], t[2], t[0]];
            let flip = |t: &[Vec3; 3]| [t[0], t[2], t[1]];
            assert_eq!(triangles_intersect(&u, &t), want, "{t:?} {u:?}");
            assert_eq!(triangles_intersect(&r(&t), &flip(&u)), want, "{t:?} {u:?}");
            assert_eq!(triangles_intersect(&flip(&r(&u)), &r(&r(&t))), want);
            if want {
                hits += 1;
                touching += touch as usize;
                coplanar_hits += (mode == 1) as usize;
            } else {
                misses += 1;
            }
        }
        // Every kind of case occurred often.
        assert!(hits > 20_000 && misses > 20_000, "{hits} {misses}");
        assert!(
            touching > 5_000 && coplanar_hits > 5_000,
            "{touching} {coplanar_hits}"
        );
    }

    /// Every pair of faces sharing no vertex that intersect, by testing all pairs.
    fn brute_force_pairs(mesh: &Mesh) -> Vec<[u32; 2]> {
        let rel = relative_triangles(mesh);
        let mut pairs = Vec::new();
        for i in 0..mesh.faces.len() {
            for j in i + 1..mesh.faces.len() {
                let shared = mesh.faces[i].iter().any(|v| mesh.faces[j].contains(v));
                if !shared && triangles_intersect(&rel[i], &rel[j]) {
                    pairs.push([i as u32, j as u32]);
                }
            }
        }
        pairs
    }

    #[test]
    fn self_intersections_match_all_pairs() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut total = 0;
        for case in 0..240 {
            let verts = rng.random_range(4..40);
            let faces = rng.random_range(1..90);
            let mode = case % 3;
            let mesh = random_mesh(&mut rng, verts, faces, |r| match mode {
                // Integers: touching, collinear and coplanar pairs.
                0 => [0; 3].map(|_| r.random_range(-2..=2) as f64),
                1 => [0; 3].map(|_| r.random_range(-1.0..1.0)),
                // Nearly flat: coplanar-ish pairs, some exactly coplanar.
                _ => {
                    let z = if r.random_bool(0.5) {
                        0.0
                    } else {
                        1e-9 * r.random_range(-1.0..1.0)
                    };
                    [r.random_range(-1.0..1.0), r.random_range(-1.0..1.0), z]
                }
            });
            let want = brute_force_pairs(&mesh);
            let got = TriangleBvh::new(&mesh).self_intersecting_pairs(&mesh);
            assert_eq!(got, want, "case {case}");
            let s = self_intersections(&mesh);
            assert_eq!(s, SelfIntersections::from_pairs(&want, mesh.faces.len()));
            let mut involved: Vec<u32> = want.iter().flatten().copied().collect();
            involved.sort_unstable();
            involved.dedup();
            assert_eq!(s.faces, involved.len());
            if mode == 0 {
                // Far from the origin the centred integer coordinates are the same.
                let mut far = mesh.clone();
                far.vertices
                    .iter_mut()
                    .for_each(|v| *v = add(*v, [1e5, -3e5, 7e4]));
                assert_eq!(TriangleBvh::new(&far).self_intersecting_pairs(&far), want);
            }
            total += want.len();
        }
        assert!(total > 2000, "{total}");
    }

    /// `cube(1.0)` plus one big triangle of its own vertices at height `z`, covering the
    /// square `[0, 1]²`.
    fn cube_and_sheet(z: f64) -> Mesh {
        let mut m = cube(1.0);
        m.vertices
            .extend([[-1.0, -1.0, z], [4.0, -1.0, z], [-1.0, 4.0, z]]);
        m.faces.push([8, 9, 10]);
        m
    }

    #[test]
    fn self_intersections_of_known_meshes() {
        for m in [cube(1.0), icosahedron()] {
            assert_eq!(
                self_intersections(&m),
                SelfIntersections { pairs: 0, faces: 0 }
            );
        }
        // A sheet through the middle cuts the eight side triangles.
        assert_eq!(
            self_intersections(&cube_and_sheet(0.5)),
            SelfIntersections { pairs: 8, faces: 9 }
        );
        // A sheet in the top face's plane overlaps its two triangles and touches the eight
        // side triangles along their top edges or corners.
        assert_eq!(
            self_intersections(&cube_and_sheet(1.0)),
            SelfIntersections {
                pairs: 10,
                faces: 11
            }
        );
        // Just above it, nothing.
        assert_eq!(
            self_intersections(&cube_and_sheet(1.0 + 1e-12)),
            SelfIntersections { pairs: 0, faces: 0 }
        );
    }

    /// `[0, s]² × {0}` centred at `(s/2, s/2, 0)`, rotated by `angle` about the line
    /// `y = 1/2, z = 0`, as two triangles (normal `(0, −sin, cos)` of the angle).
    fn tilted_square(s: f64, angle: f64) -> Mesh {
        let (sin, cos) = angle.sin_cos();
        let h = s / 2.0;
        let vertices = [[-h, -h], [h, -h], [h, h], [-h, h]]
            .map(|[x, y]| [0.5 + x, 0.5 + y * cos, y * sin])
            .to_vec();
        Mesh {
            vertices,
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    fn flipped(m: &Mesh) -> Mesh {
        Mesh {
            vertices: m.vertices.clone(),
            faces: m.faces.iter().map(|&[a, b, c]| [a, c, b]).collect(),
        }
    }

    #[test]
    fn normal_consistency_of_planes_at_an_angle() {
        let a = tilted_square(1.0, 0.0);
        for degrees in [0.0, 30.0, 60.0, 90.0, 135.0] {
            let angle = f64::to_radians(degrees);
            let b = tilted_square(3.0, angle);
            let params = QualityParams {
                samples: 2000,
                seed: 3,
                ..QualityParams::default()
            };
            let q = evaluate(&a, &b, &params);
            let n = q.normals;
            let cos = angle.cos();
            for (got, want) in [
                (n.abs_a_to_b, cos.abs()),
                (n.abs_b_to_a, cos.abs()),
                (n.consistency, cos.abs()),
                (n.signed_a_to_b, cos),
                (n.signed_b_to_a, cos),
                (n.signed, cos),
            ] {
                // Means of 2000 equal terms summed in order: n·ε of rounding.
                assert!((got - want).abs() < 1e-12, "{degrees}°: {got} vs {want}");
            }
            assert_eq!((n.undefined_a_to_b, n.undefined_b_to_a), (0, 0));
            // The reference flipped: the same absolute consistency, the signed one negated.
            let r = evaluate(&a, &flipped(&b), &params).normals;
            assert!((r.consistency - cos.abs()).abs() < 1e-12, "{degrees}°");
            assert!((r.signed + cos).abs() < 1e-12, "{degrees}°");
            assert!((q.area_ratio - 1.0 / 9.0).abs() < 1e-15);
        }
    }

    #[test]
    fn a_mesh_against_itself() {
        for m in [cube(1.0), icosahedron(), tilted_square(1.0, 0.3)] {
            let params = QualityParams {
                samples: 3000,
                seed: 2,
                ..QualityParams::default()
            };
            let q = evaluate(&m, &m, &params);
            assert!((q.normals.consistency - 1.0).abs() < 1e-12, "{q:?}");
            assert!((q.normals.signed - 1.0).abs() < 1e-12, "{q:?}");
            assert_eq!(
                (q.fscore.precision, q.fscore.recall, q.fscore.fscore),
                (1.0, 1.0, 1.0)
            );
            assert_eq!(q.area_ratio, 1.0);
            assert!(q.distance.hausdorff < 1e-14, "{q:?}");
            let r = evaluate(&m, &flipped(&m), &params);
            assert!((r.normals.consistency - 1.0).abs() < 1e-12, "{r:?}");
            assert!((r.normals.signed + 1.0).abs() < 1e-12, "{r:?}");
        }
    }

    #[test]
    fn samples_nearest_to_a_zero_area_face_have_no_normal() {
        // The reference: a square at height 0.4 and, below it, a segment (a face of zero
        // area) above the line y = 1/2 of the mesh, a unit square.
        let a = tilted_square(1.0, 0.0);
        let mut b = tilted_square(1.0, 0.0);
        b.vertices.iter_mut().for_each(|v| v[2] = 0.4);
        b.vertices
            .extend([[0.0, 0.5, 0.25], [1.0, 0.5, 0.25], [0.5, 0.5, 0.25]]);
        b.faces.push([4, 5, 6]);
        let params = QualityParams {
            samples: 4000,
            seed: 6,
            ..QualityParams::default()
        };
        let q = evaluate(&a, &b, &params);
        let segment = [[0.0, 0.5, 0.25], [1.0, 0.5, 0.25], [0.5, 0.5, 0.25]];
        let below: usize = sample_mesh(&a, 4000, 6)
            .iter()
            .filter(|&&p| point_triangle_distance2(p, &segment) < 0.16)
            .count();
        assert!(below > 1000 && below < 3000, "{below}");
        assert_eq!(q.normals.undefined_a_to_b, below);
        assert_eq!(q.normals.undefined_b_to_a, 0);
        // Everything else meets parallel faces.
        assert!((q.normals.consistency - 1.0).abs() < 1e-14, "{q:?}");
    }

    #[test]
    fn fscore_and_normals_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut narrow = 0;
        for case in 0..40 {
            let (fa, fb) = (rng.random_range(1..40), rng.random_range(1..40));
            let (a, b) = (random_soup(&mut rng, fa), random_soup(&mut rng, fb));
            let params = QualityParams {
                samples: 300,
                seed: case,
                fscore_threshold: rng.random_range(0.01..0.3),
                self_intersections: false,
            };
            let q = evaluate(&a, &b, &params);
            let diag = Aabb::of(&b.vertices).unwrap().diagonal();
            let tau = params.fscore_threshold * diag;
            assert_eq!(q.fscore.threshold, tau);
            let check = |from: &Mesh, to: &Mesh, seed: u64, frac: f64, abs: f64, signed: f64| {
                let s = sample_surface(from, 300, seed);
                let (mut within, mut ambiguous) = (0usize, 0usize);
                let (mut lo, mut hi, mut slo, mut shi) = (0.0, 0.0, 0.0, 0.0);
                for (p, &f) in s.points.iter().zip(&s.faces) {
                    let d: Vec<f64> = (0..to.faces.len())
                        .map(|g| point_triangle_distance2(*p, &to.triangle(g)).sqrt())
                        .collect();
                    let min = d.iter().copied().fold(f64::INFINITY, f64::min);
                    within += (min <= tau) as usize;
                    ambiguous += ((min - tau).abs() <= 1e-12) as usize;
                    // Every face nearest up to rounding is a fair answer.
                    let nf = unit_normal(from, f).unwrap();
                    let cos: Vec<f64> = (0..to.faces.len())
                        .filter(|&g| d[g] <= min + 1e-12)
                        .map(|g| dot(nf, unit_normal(to, g as u32).unwrap()))
                        .collect();
                    let fold = |v: &mut dyn Iterator<Item = f64>, max: bool| {
                        v.fold(if max { -2.0 } else { 2.0 }, |m: f64, c| {
                            if max {
                                m.max(c)
                            } else {
                                m.min(c)
                            }
                        })
                    };
                    lo += fold(&mut cos.iter().map(|c| c.abs()), false);
                    hi += fold(&mut cos.iter().map(|c| c.abs()), true);
                    slo += fold(&mut cos.iter().copied(), false);
                    shi += fold(&mut cos.iter().copied(), true);
                }
                let n = 300.0;
                assert!(((frac * n).round() - within as f64).abs() <= ambiguous as f64);
                assert!(
                    abs >= lo / n - 1e-12 && abs <= hi / n + 1e-12,
                    "{abs} {lo} {hi}"
                );
                assert!(signed >= slo / n - 1e-12 && signed <= shi / n + 1e-12);
                (hi - lo < 1e-9) as usize
            };
            let n = q.normals;
            narrow += check(
                &a,
                &b,
                case,
                q.fscore.precision,
                n.abs_a_to_b,
                n.signed_a_to_b,
            );
            narrow += check(
                &b,
                &a,
                case + 1,
                q.fscore.recall,
                n.abs_b_to_a,
                n.signed_b_to_a,
            );
            let (p, r) = (q.fscore.precision, q.fscore.recall);
            let f = if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            };
            assert_eq!(q.fscore.fscore, f);
            assert_eq!(q.normals.consistency, 0.5 * (n.abs_a_to_b + n.abs_b_to_a));
            assert_eq!(q.normals.signed, 0.5 * (n.signed_a_to_b + n.signed_b_to_a));
            assert_eq!(q.area_ratio, a.area() / b.area());
        }
        // Soups of disjoint triangles rarely tie: most comparisons pin the value exactly.
        assert!(narrow > 60, "{narrow}");
    }

    #[test]
    fn nested_cubes_fscore() {
        let (inner, outer) = (cube(1.0), cube(1.2));
        let diag = 1.2 * 3f64.sqrt();
        let n = 20_000;
        let at = |tau: f64| {
            let params = QualityParams {
                samples: n,
                seed: 5,
                fscore_threshold: tau / diag,
                self_intersections: false,
            };
            evaluate(&inner, &outer, &params).fscore
        };
        // Everything is at least 0.1 apart.
        let f = at(0.05);
        assert_eq!((f.precision, f.recall, f.fscore), (0.0, 0.0, 0.0));
        // At τ = 0.12 the inner cube is all within; of each outer face (side 1.2), the unit
        // square over the inner face, four strips 1 × r and four quarter discs of radius r
        // with r² = τ² − 0.1².
        let tau = 0.12f64;
        let f = at(tau);
        assert_eq!(f.precision, 1.0);
        let r = (tau * tau - 0.01).sqrt();
        let want = (1.0 + 4.0 * r + std::f64::consts::PI * r * r) / 1.44;
        let sigma = (want * (1.0 - want) / n as f64).sqrt();
        assert!(
            (f.recall - want).abs() < 5.0 * sigma,
            "{} vs {want}",
            f.recall
        );
        assert!((f.fscore - 2.0 * f.recall / (1.0 + f.recall)).abs() < 1e-15);
    }

    #[test]
    fn evaluation_does_not_depend_on_the_thread_count() {
        let a = icosphere(3);
        let mut b = cube_and_sheet(0.5);
        b.vertices
            .iter_mut()
            .for_each(|v| *v = scale(sub(*v, [0.5; 3]), 1.5));
        let params = QualityParams {
            samples: 20_000,
            seed: 1,
            ..QualityParams::default()
        };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| (evaluate(&a, &b, &params), evaluate(&b, &a, &params)))
        };
        let one = run(1);
        // The icosphere is a soup: its neighbours share points, not vertex indices.
        assert!(one.0.self_intersections.unwrap().pairs > 1000, "{one:?}");
        assert_eq!(one.1.self_intersections.unwrap().pairs, 8);
        assert_eq!(one, run(3));
        assert_eq!(one.0.distance, compare(&a, &b, 20_000, 1));
    }
}
