//! Stage `normals`: unit outward normals for every point.
//!
//! The medial kernel needs oriented normals (paper §4: "we compute normal directions from the
//! input point set via PCA. If P is obtained from a scanner we use the individual scans to
//! best orient N, otherwise [...] we propagate normal orientation via a minimal spanning tree
//! approach"). This module owns that step, following Hoppe et al., "Surface reconstruction
//! from unorganized points", SIGGRAPH 1992, and docs/method.md §1:
//!
//! 1. **Estimation** ([`estimate_pca`]): for each point, the covariance of the point and its
//!    `k` nearest neighbours, centred on their mean, in f64; the normal is the eigenvector of
//!    the smallest eigenvalue, found by cyclic Jacobi rotations on the 3×3 matrix (accurate
//!    to rounding: on points lying exactly on a plane it returns the plane normal to ~1e-15).
//!    The sign is arbitrary.
//! 2. **Orientation**, either
//!    * toward scanner positions ([`orient_toward`]): each normal is flipped to face its own
//!      scanner, or the nearest one when the scan of a point is unknown; or
//!    * by propagation ([`orient_mst`]): a minimum spanning tree of the symmetric k-NN graph
//!      with edge weight `1 − |n_i·n_j|` (Hoppe's weight: the tree prefers edges between
//!      nearly parallel normals, where the sign is unambiguous), traversed from a seed in
//!      each connected component — the point of largest z, whose normal is turned to +z
//!      (a surface's highest point has an upward outward normal) — flipping a child whenever
//!      it disagrees with its parent.
//!
//! Inverted regions are the method's known weakness (paper §6), so the report says how many
//! normals the orientation flipped and, when given normals were recomputed, how many of the
//! results disagree with the given ones.
//!
//! Everything is deterministic: the k-NN graph is in (distance, index) order, the spanning
//! tree comes from a sort on unique keys, parallel loops only map.
//!
//! **Out of core.** In core, the stage holds the k-d tree, the `n × k` neighbour array and
//! the spanning tree's edge keys: about `12k + 88` bytes a point. When that does not fit the
//! memory budget ([`plan`]), the module `tiled` computes the same normals, bit for bit,
//! tile by tile over a Morton-sorted copy of the cloud on disk, holding about five bytes a
//! point (a union-find with parity) and one tile:
//! * *k-NN and PCA.* A tile is loaded with the points of other tiles within a halo; a
//!   point's k nearest among those are certified when the ball of its k-th distance lies in
//!   its leaf's box, and the rest are searched again in the cube that distance gives (an
//!   upper bound on the true one), or leaf by leaf. Ties are broken by input index, as here.
//! * *The spanning forest.* By the cycle property, an edge between two points of one tile
//!   that is not in that tile's minimum spanning forest is not in the global one; the global
//!   forest is Kruskal's over the tiles' forests and the edges between tiles, merged in key
//!   order.
//! * *Orientation without the tree.* The union-find keeps, per point, the parity of sign
//!   flips to its root; a point's orientation is its seed's times that parity, which is what
//!   the traversal below computes by flipping each child to agree with its parent.

use rayon::prelude::*;
use serde::Serialize;

use crate::config::{NormalsConfig, Orientation};
use crate::data::point_set::{dist2, dot, scale, sub, Vec3};
use crate::data::PointSet;
use crate::error::{Error, Result};
use crate::pipeline::progress::{self, StageProgress};
use crate::spatial::KnnIndex;

mod tiled;

/// Unit, unoriented normals by PCA over each point and its `k` nearest neighbours.
///
/// When there are at most `k` points, every point uses all the others.
pub fn estimate_pca(points: &[Vec3], k: usize) -> Vec<Vec3> {
    if points.is_empty() {
        return Vec::new();
    }
    let k = k.min(points.len() - 1);
    let nbrs = KnnIndex::build(points).knn_all(k);
    pca_from_graph(points, &nbrs, k, &StageProgress::default())
}

/// PCA normals from a flat `n × k` neighbour array (see [`KnnIndex::knn_all`]).
fn pca_from_graph(points: &[Vec3], nbrs: &[u32], k: usize, prog: &StageProgress) -> Vec<Vec3> {
    points
        .par_iter()
        .enumerate()
        .map(|(i, &p)| {
            prog.inc(1);
            let row = &nbrs[i * k..(i + 1) * k];
            let cov = covariance(p, row.iter().map(|&j| points[j as usize]));
            smallest_eigenvector(cov)
        })
        .collect()
}

/// Covariance of `p` and `others` about their mean. Coordinates are taken relative to `p`
/// first, so that a cloud far from the origin loses no digits.
#[allow(clippy::needless_range_loop)] // index loops read like the matrix algebra
pub(super) fn covariance(p: Vec3, others: impl Iterator<Item = Vec3> + Clone) -> [[f64; 3]; 3] {
    let mut mean = [0.0; 3];
    let mut count = 1.0;
    for q in others.clone() {
        let d = sub(q, p);
        for a in 0..3 {
            mean[a] += d[a];
        }
        count += 1.0;
    }
    let mean = scale(mean, 1.0 / count);
    // The point itself, at the local origin, is the first sample.
    let mut c = [[0.0; 3]; 3];
    let mut add = |d: Vec3| {
        for a in 0..3 {
            for b in a..3 {
                c[a][b] += d[a] * d[b];
            }
        }
    };
    add(scale(mean, -1.0));
    for q in others {
        add(sub(sub(q, p), mean));
    }
    for a in 0..3 {
        for b in 0..a {
            c[a][b] = c[b][a];
        }
    }
    c
}

/// The unit eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix, by cyclic
/// Jacobi rotations (converges quadratically; a handful of sweeps reach rounding level).
pub(crate) fn smallest_eigenvector(mut a: [[f64; 3]; 3]) -> Vec3 {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..64 {
        let off = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        let diag = a[0][0] * a[0][0] + a[1][1] * a[1][1] + a[2][2] * a[2][2];
        if off == 0.0 || off <= diag * 1e-40 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            jacobi_rotate(&mut a, &mut v, p, q);
        }
    }
    let mut best = 0;
    for j in 1..3 {
        if a[j][j] < a[best][best] {
            best = j;
        }
    }
    let e = [v[0][best], v[1][best], v[2][best]];
    let len = dot(e, e).sqrt();
    scale(e, 1.0 / len)
}

/// One Jacobi rotation zeroing `a[p][q]`; `v` accumulates the rotations (its columns are the
/// eigenvector estimates).
#[allow(clippy::needless_range_loop)] // index loops read like the matrix algebra
fn jacobi_rotate(a: &mut [[f64; 3]; 3], v: &mut [[f64; 3]; 3], p: usize, q: usize) {
    let apq = a[p][q];
    if apq == 0.0 {
        return;
    }
    let theta = (a[q][q] - a[p][p]) / (2.0 * apq);
    // tan of the rotation angle, the smaller root of t² + 2tθ − 1 = 0; 1/(2θ) when θ² would
    // overflow.
    let t = if theta.abs() > 1e150 {
        0.5 / theta
    } else {
        theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt())
    };
    let c = 1.0 / (t * t + 1.0).sqrt();
    let s = t * c;
    for k in 0..3 {
        let (akp, akq) = (a[k][p], a[k][q]);
        a[k][p] = c * akp - s * akq;
        a[k][q] = s * akp + c * akq;
    }
    for k in 0..3 {
        let (apk, aqk) = (a[p][k], a[q][k]);
        a[p][k] = c * apk - s * aqk;
        a[q][k] = s * apk + c * aqk;
    }
    a[p][q] = 0.0;
    a[q][p] = 0.0;
    for row in v.iter_mut() {
        let (vp, vq) = (row[p], row[q]);
        row[p] = c * vp - s * vq;
        row[q] = s * vp + c * vq;
    }
}

/// Flip each normal that points away from its scanner: point `i` uses
/// `viewpoints[point_view[i]]` when `point_view` is given, else the nearest viewpoint
/// (lowest index on ties). A normal perpendicular to the line of sight is left as it is.
/// Returns the number of normals flipped; does nothing when there are no viewpoints.
///
/// # Panics
/// When `normals` or `point_view` differ in length from `points`, or `point_view` names a
/// viewpoint that does not exist.
pub fn orient_toward(
    points: &[Vec3],
    normals: &mut [Vec3],
    viewpoints: &[Vec3],
    point_view: Option<&[u32]>,
) -> usize {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    if viewpoints.is_empty() {
        return 0;
    }
    if let Some(pv) = point_view {
        assert_eq!(pv.len(), points.len(), "one viewpoint index per point");
        assert!(
            pv.iter().all(|&v| (v as usize) < viewpoints.len()),
            "point_view names a viewpoint beyond the {} given",
            viewpoints.len()
        );
    }
    // A handful of scanners is the usual case: a scan beats a tree there.
    let index =
        (point_view.is_none() && viewpoints.len() > 16).then(|| KnnIndex::build(viewpoints));
    let view_of = |i: usize| -> Vec3 {
        let p = points[i];
        let v = match (point_view, &index) {
            (Some(pv), _) => pv[i] as usize,
            (None, Some(index)) => index.nearest(p).0 as usize,
            (None, None) => nearest_by_scan(viewpoints, p),
        };
        viewpoints[v]
    };
    normals
        .par_iter_mut()
        .enumerate()
        .map(|(i, n)| {
            if dot(*n, sub(view_of(i), points[i])) < 0.0 {
                *n = scale(*n, -1.0);
                1
            } else {
                0
            }
        })
        .sum()
}

/// Index of the point of `candidates` nearest to `p`, lowest index on ties.
fn nearest_by_scan(candidates: &[Vec3], p: Vec3) -> usize {
    let mut best = (0, dist2(candidates[0], p));
    for (j, &c) in candidates.iter().enumerate().skip(1) {
        let d = dist2(c, p);
        if d < best.1 {
            best = (j, d);
        }
    }
    best.0
}

/// What [`orient_mst`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MstOrientation {
    /// Normals whose sign was changed.
    pub flipped: usize,
    /// Connected components of the k-NN graph (each was seeded separately).
    pub components: usize,
}

/// Orient normals consistently by propagation over a minimum spanning tree of the
/// symmetric k-NN graph, edge weight `1 − |n_i·n_j|` (Hoppe et al. 1992) plus a tangent-plane
/// term (see `edge_weight`). Each connected
/// component is seeded at its point of largest z (lowest index on ties), whose normal is
/// turned to +z.
///
/// # Panics
/// When `normals` and `points` differ in length.
pub fn orient_mst(points: &[Vec3], normals: &mut [Vec3], k: usize) -> MstOrientation {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    if points.is_empty() {
        return MstOrientation {
            flipped: 0,
            components: 0,
        };
    }
    let k = k.min(points.len() - 1);
    let nbrs = KnnIndex::build(points).knn_all(k);
    orient_mst_graph(points, normals, &nbrs, k)
}

/// [`orient_mst`] over a given flat `n × k` neighbour array.
fn orient_mst_graph(
    points: &[Vec3],
    normals: &mut [Vec3],
    nbrs: &[u32],
    k: usize,
) -> MstOrientation {
    let n = points.len();
    let tree = spanning_forest(points, normals, nbrs, k);
    let (adj_start, adj) = forest_adjacency(n, &tree);
    let mut uf = UnionFind::new(n);
    for &(i, j) in &tree {
        uf.union(i, j);
    }
    let seeds = component_seeds(points, &mut uf);

    let mut flipped = vec![false; n];
    let mut visited = vec![false; n];
    let mut stack = Vec::new();
    for &s in &seeds {
        let s = s as usize;
        if normals[s][2] < 0.0 {
            normals[s] = scale(normals[s], -1.0);
            flipped[s] = true;
        }
        visited[s] = true;
        stack.push(s);
        while let Some(u) = stack.pop() {
            for &w in &adj[adj_start[u] as usize..adj_start[u + 1] as usize] {
                let w = w as usize;
                if visited[w] {
                    continue;
                }
                visited[w] = true;
                // A child takes its parent's orientation times the sign of their
                // (unoriented) normals' dot product; a zero product counts as agreement, so
                // that orientation is a parity along the tree path (the tiled path keeps
                // just that parity per point).
                let d = dot(normals[u], normals[w]);
                if d < 0.0 || (d == 0.0 && flipped[u]) {
                    normals[w] = scale(normals[w], -1.0);
                    flipped[w] = true;
                }
                stack.push(w);
            }
        }
    }
    debug_assert!(visited.iter().all(|&v| v), "the forest spans every point");
    MstOrientation {
        flipped: flipped.iter().filter(|&&f| f).count(),
        components: seeds.len(),
    }
}

/// Weight of the orientation edge `(i, j)`: Hoppe's `1 − |n_i·n_j|`, plus how far each
/// point lies off the other's tangent plane, `|u·n_i| + |u·n_j|` with `u` the unit direction
/// from `p_i` to `p_j`.
///
/// Why the second term: across a thin gap (two fingers touching, the two sides of a plate)
/// the nearest neighbours of a point include points of the facing sheet, whose normals are
/// anti-parallel. Hoppe's weight alone calls such an edge ideal (|n_i·n_j| = 1) and the
/// propagation then copies the orientation across the gap — inward. Those neighbours lie
/// along the normal, not in the tangent plane, and the second term makes them the most
/// expensive edges instead (measured: the demo hand after random flips went from 44% to
/// ≥ 99% agreement with the truth).
fn edge_weight(points: &[Vec3], normals: &[Vec3], i: usize, j: usize) -> f64 {
    edge_weight_of(points[i], points[j], normals[i], normals[j])
}

/// [`edge_weight`] of the points `pi`, `pj` with normals `ni`, `nj`.
pub(super) fn edge_weight_of(pi: Vec3, pj: Vec3, ni: Vec3, nj: Vec3) -> f64 {
    let d = sub(pj, pi);
    let len = dot(d, d).sqrt();
    let off_plane = if len > 0.0 {
        (dot(d, ni).abs() + dot(d, nj).abs()) / len
    } else {
        0.0
    };
    1.0 - dot(ni, nj).abs() + off_plane
}

/// Kruskal's minimum spanning forest of the symmetric k-NN graph, as `(i, j)` edges.
///
/// An edge is keyed by its weight as f32 bits (non-negative floats order like their bits)
/// above its position `i·k + slot` in the neighbour array: keys are unique, so the sort, and
/// hence the forest, is deterministic. An edge listed by both ends is kept once.
fn spanning_forest(points: &[Vec3], normals: &[Vec3], nbrs: &[u32], k: usize) -> Vec<(u32, u32)> {
    let n = normals.len();
    assert!(
        n * k <= u32::MAX as usize,
        "the k-NN graph has more than u32::MAX edges"
    );
    let row = |i: usize| &nbrs[i * k..(i + 1) * k];
    let mut keys: Vec<u64> = (0..n)
        .into_par_iter()
        .flat_map_iter(|i| {
            row(i).iter().enumerate().filter_map(move |(slot, &j)| {
                let j = j as usize;
                if j < i && row(j).contains(&(i as u32)) {
                    return None;
                }
                let w = edge_weight(points, normals, i, j);
                let w = if w > 0.0 { w as f32 } else { 0.0 };
                Some((u64::from(w.to_bits()) << 32) | (i * k + slot) as u64)
            })
        })
        .collect();
    keys.par_sort_unstable();

    let mut uf = UnionFind::new(n);
    let mut tree = Vec::with_capacity(n.saturating_sub(1));
    for key in keys {
        let e = (key & 0xffff_ffff) as usize;
        let (i, j) = ((e / k) as u32, nbrs[e]);
        if uf.union(i, j) {
            tree.push((i, j));
            if tree.len() + 1 == n {
                break;
            }
        }
    }
    tree
}

/// CSR adjacency (`start`, `targets`) of an undirected edge list over `n` vertices.
fn forest_adjacency(n: usize, edges: &[(u32, u32)]) -> (Vec<u32>, Vec<u32>) {
    let mut start = vec![0u32; n + 1];
    for &(i, j) in edges {
        start[i as usize + 1] += 1;
        start[j as usize + 1] += 1;
    }
    for v in 0..n {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut targets = vec![0u32; 2 * edges.len()];
    for &(i, j) in edges {
        targets[fill[i as usize] as usize] = j;
        fill[i as usize] += 1;
        targets[fill[j as usize] as usize] = i;
        fill[j as usize] += 1;
    }
    (start, targets)
}

/// One seed per component: its point of largest z, lowest index on ties; in increasing
/// order of the seed index.
fn component_seeds(points: &[Vec3], uf: &mut UnionFind) -> Vec<u32> {
    let n = points.len();
    let mut best: Vec<u32> = vec![u32::MAX; n];
    for i in 0..n {
        let r = uf.find(i as u32) as usize;
        let b = best[r];
        if b == u32::MAX || points[i][2] > points[b as usize][2] {
            best[r] = i as u32;
        }
    }
    let mut seeds: Vec<u32> = best.into_iter().filter(|&b| b != u32::MAX).collect();
    seeds.sort_unstable();
    seeds
}

/// Disjoint sets with path halving and union by size.
pub(super) struct UnionFind {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl UnionFind {
    pub(super) fn new(n: usize) -> Self {
        UnionFind {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }

    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let grand = self.parent[self.parent[x as usize] as usize];
            self.parent[x as usize] = grand;
            x = grand;
        }
        x
    }

    /// Merge the sets of `a` and `b`; false when they were already one.
    pub(super) fn union(&mut self, a: u32, b: u32) -> bool {
        let (mut ra, mut rb) = (self.find(a), self.find(b));
        if ra == rb {
            return false;
        }
        if self.size[ra as usize] < self.size[rb as usize] {
            std::mem::swap(&mut ra, &mut rb);
        }
        self.parent[rb as usize] = ra;
        self.size[ra as usize] += self.size[rb as usize];
        true
    }
}

/// Bytes per point of a [`KnnIndex`]: its own copy of the points (24) plus kiddo's leaf
/// coordinates (24), item indices (8) and construction scratch, rounded up.
pub(crate) const KNN_INDEX_BYTES_PER_POINT: u64 = 64;

/// How the stage estimates normals for a cloud under a memory budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    /// The whole k-NN graph in memory (the cloud's size, times about `12k + 88` bytes).
    InCore,
    /// Tile by tile (module `tiled`): about five bytes a point and one tile of this many
    /// points. The same normals, bit for bit.
    Tiled {
        /// Points per tile.
        tile_points: usize,
    },
}

/// The smallest tile the tiled path uses, whatever the budget.
const MIN_TILE: usize = 1 << 16;

/// The largest tile: larger ones fit a large budget but not the caches (measured on a
/// 20M-point cloud: tiles of 2.5M points took twice the time per point of tiles of 65k),
/// and the halo a tile loads is a thin shell at this size already.
const MAX_TILE: usize = 1 << 18;

/// Above this many points the tiled path runs even when the in-core one fits: its
/// Morton-ordered tiles keep the k-d trees in cache (measured on 2M points: 7.5 s against
/// 12.2 s in core), and its bytes are the same.
const IN_CORE_UP_TO: usize = 1 << 20;

/// The plan for `n` points under a memory budget of `budget` bytes: in core up to
/// `IN_CORE_UP_TO` (1M) points when that fits what the budget leaves for plans
/// ([`crate::pipeline::plan_share`]), else tiles as large as it allows, up to `MAX_TILE`.
pub fn plan(n: usize, cfg: &NormalsConfig, budget: u64) -> Plan {
    let share = crate::pipeline::plan_share(budget);
    if n <= IN_CORE_UP_TO && in_core_bytes(n, cfg) <= share {
        return Plan::InCore;
    }
    let k = cfg.knn.min(n.saturating_sub(1));
    let mst = mst_possible(cfg);
    // The largest tile that fits (the bytes grow with the tile).
    let (mut lo, mut hi) = (MIN_TILE, n.clamp(MIN_TILE, MAX_TILE));
    while lo < hi {
        let mid = lo + (hi - lo).div_ceil(2);
        if tiled::bytes(n, k, mst, mid) <= share {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    Plan::Tiled { tile_points: lo }
}

/// Whether the orientation may be by spanning tree: `auto` falls back to it when no
/// viewpoint is known.
fn mst_possible(cfg: &NormalsConfig) -> bool {
    !matches!(cfg.orient, Orientation::Viewpoints)
}

/// A lower bound on the peak memory of [`run`] when it estimates normals for `n` points
/// under a budget of `budget` bytes, for the runner to refuse a job whose budget is
/// smaller: [`in_core_bytes`] or, on the tiled [`plan`], its union-find (`5.125n` under MST
/// orientation), one tile with its halo, and the fixed buffers.
///
/// When the stage keeps the input's normals (`recompute = false` and the input has them)
/// it allocates nothing and this bound does not apply.
pub fn min_bytes(n: usize, cfg: &NormalsConfig, budget: u64) -> u64 {
    match plan(n, cfg, budget) {
        Plan::InCore => in_core_bytes(n, cfg),
        Plan::Tiled { tile_points } => tiled::bytes(
            n,
            cfg.knn.min(n.saturating_sub(1)),
            mst_possible(cfg),
            tile_points,
        ),
    }
}

/// The peak memory of the in-core path for `n` points (bytes), input included.
///
/// With `k = min(cfg.knn, n − 1)`, every term the size of an array the stage holds:
///
/// * the input cloud: positions and the given normals, `48·n` (kept for the disagreement
///   count);
/// * then the largest of its phases:
///   * neighbours: the k-d tree (`64·n`: the points' copy, kiddo's leaves and items, build
///     scratch) and the `n × k` u32 neighbour array, `(64 + 4k)·n`;
///   * MST orientation (`orient = "mst"`, or `"auto"` without viewpoints): the neighbour
///     array, the estimated normals (24n), the sort keys of the k-NN edges (at most `n·k`
///     u64), a union-find (8n) and the forest's edges (8n): `(12k + 40)·n`;
///   * viewpoint orientation: the neighbour array and the normals, `(4k + 24)·n`, below the
///     neighbour phase.
pub fn in_core_bytes(n: usize, cfg: &NormalsConfig) -> u64 {
    let n = n as u64;
    let k = (cfg.knn as u64).min(n.saturating_sub(1));
    let input = 48 * n;
    let neighbours = (KNN_INDEX_BYTES_PER_POINT + 4 * k) * n;
    let mst = if mst_possible(cfg) {
        (12 * k + 40) * n
    } else {
        0
    };
    input + neighbours.max(mst)
}

/// What the `normals` stage did, for the run report.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct NormalsReport {
    /// True when the normals were estimated here, false when the input's were kept.
    pub estimated: bool,
    /// `"input"`, `"pca+viewpoints"` or `"pca+mst"`.
    pub method: String,
    /// Estimated normals whose sign the orientation changed (relative to the PCA output).
    pub flipped: usize,
    /// Connected components of the k-NN graph under MST orientation (0 otherwise).
    pub components: usize,
    /// When the input had normals and they were recomputed: how many final normals point
    /// against the input's (negative dot product).
    pub disagree_with_input: Option<usize>,
}

/// Run the stage on `points` (positions in the local frame): keep the input's normals
/// unless `cfg.recompute` is set or there are none, otherwise estimate and orient them and
/// store them in `points.normals`. `viewpoints_local` are the scanner positions in the local
/// frame (from `normals.viewpoints` and the input's poses); `point_view`, when known, gives
/// each point's own scanner.
///
/// # Errors
/// [`Error::Config`] naming `normals.knn` when the cloud has no more than `knn` points or
/// `knn` is 0, and naming `normals.orient` when `"viewpoints"` is asked for but none are
/// known.
///
/// # Panics
/// When `point_view` does not match the points or the viewpoints (see [`orient_toward`]).
pub fn estimate(
    cfg: &NormalsConfig,
    points: &mut PointSet,
    viewpoints_local: &[Vec3],
    point_view: Option<&[u32]>,
) -> Result<NormalsReport> {
    match check(cfg, points, viewpoints_local)? {
        None => Ok(kept_report()),
        Some(use_viewpoints) => estimate_planned(
            cfg,
            points,
            viewpoints_local,
            point_view,
            use_viewpoints,
            None,
        ),
    }
}

/// The report when the input's normals are kept.
fn kept_report() -> NormalsReport {
    NormalsReport {
        estimated: false,
        method: "input".into(),
        flipped: 0,
        components: 0,
        disagree_with_input: None,
    }
}

/// [`estimate`]'s checks: `None` when the input's normals are kept, else whether the
/// orientation is toward the viewpoints.
fn check(
    cfg: &NormalsConfig,
    points: &PointSet,
    viewpoints_local: &[Vec3],
) -> Result<Option<bool>> {
    if points.normals.is_some() && !cfg.recompute {
        return Ok(None);
    }
    let n = points.len();
    let k = cfg.knn;
    if k == 0 {
        return Err(Error::config("normals.knn", "must be at least 1"));
    }
    if n <= k {
        return Err(Error::config(
            "normals.knn",
            format!("estimating normals from {k} neighbours needs at least {} points, the cloud has {n}", k + 1),
        ));
    }
    let use_viewpoints = match cfg.orient {
        Orientation::Auto => !viewpoints_local.is_empty(),
        Orientation::Mst => false,
        Orientation::Viewpoints if viewpoints_local.is_empty() => {
            return Err(Error::config(
                "normals.orient",
                "\"viewpoints\" needs scanner positions (normals.viewpoints or scan poses in \
                 the input), and none are known",
            ))
        }
        Orientation::Viewpoints => true,
    };
    // The spanning tree's edge keys hold `index·k + slot` in 32 bits.
    if !use_viewpoints && (n as u64) * (k as u64) > u64::from(u32::MAX) {
        return Err(Error::config(
            "normals.knn",
            format!("{n} points × {k} neighbours is more edges than the spanning-tree orientation counts (2³²); lower it or orient toward viewpoints"),
        ));
    }
    Ok(Some(use_viewpoints))
}

/// [`estimate`] past its checks, in core or, given `tiled = (tile_points, plan share,
/// dir)`, tile by
/// tile with its output in `dir/normals.npy` (then mapped) and its scratch files in
/// `dir/tiles.tmp`.
fn estimate_planned(
    cfg: &NormalsConfig,
    points: &mut PointSet,
    viewpoints_local: &[Vec3],
    point_view: Option<&[u32]>,
    use_viewpoints: bool,
    tiled: Option<(usize, u64, &std::path::Path)>,
) -> Result<NormalsReport> {
    let n = points.len();
    let k = cfg.knn;
    // Progress counts each point three times: neighbours, PCA, orientation; in tiles
    // a fourth, for the tiles' spanning forests.
    let prog = progress::current();
    let passes = if tiled.is_some() && !use_viewpoints {
        4
    } else {
        3
    };
    prog.set_total(passes * n as u64, "points");
    let method = if use_viewpoints {
        "pca+viewpoints"
    } else {
        "pca+mst"
    };
    let (flipped, components, disagree_with_input) = if let Some((tile_points, share, dir)) = tiled
    {
        let out = dir.join(NORMALS_FILE);
        let orient = if use_viewpoints {
            tiled::Orient::Viewpoints {
                viewpoints: viewpoints_local,
                point_view,
            }
        } else {
            tiled::Orient::Mst
        };
        let found = tiled::estimate(
            &out,
            &dir.join("tiles.tmp"),
            &points.positions,
            points.normals.as_ref(),
            k,
            &orient,
            tile_points,
            share,
            &prog,
        )?;
        points.normals = Some(crate::data::Column::map_npy(&out)?);
        (found.flipped, found.components, found.disagree_with_input)
    } else {
        let positions = &points.positions;
        let nbrs = KnnIndex::build(positions).knn_all(k);
        prog.inc(n as u64);
        let mut normals = pca_from_graph(positions, &nbrs, k, &prog);
        let (flipped, components) = if use_viewpoints {
            drop(nbrs);
            let flipped = orient_toward(positions, &mut normals, viewpoints_local, point_view);
            (flipped, 0)
        } else {
            let o = orient_mst_graph(positions, &mut normals, &nbrs, k);
            (o.flipped, o.components)
        };
        prog.inc(n as u64);
        let disagree_with_input = points.normals.as_ref().map(|given| {
            given
                .par_iter()
                .zip(&normals)
                .filter(|(g, n)| dot(**g, **n) < 0.0)
                .count()
        });
        points.normals = Some(normals.into());
        (flipped, components, disagree_with_input)
    };
    tracing::info!(
        method,
        flipped,
        components,
        ?disagree_with_input,
        tiled = tiled.is_some(),
        "normals estimated"
    );
    Ok(NormalsReport {
        estimated: true,
        method: method.into(),
        flipped,
        components,
        disagree_with_input,
    })
}

/// The estimated normals, `normals.npy` (`n × 3` doubles, [`crate::data::Column`]).
const NORMALS_FILE: &str = "normals.npy";

/// Whether the stage keeps the input's normals rather than estimating its own.
pub fn keeps_input(cfg: &NormalsConfig, ing: &crate::stages::ingest::Ingested) -> bool {
    ing.points.normals.is_some() && !cfg.recompute
}

/// What the stage reads.
pub struct Inputs<'a> {
    /// The ingested cloud (its normals, poses and per-point scanners, if any).
    pub ing: &'a crate::stages::ingest::Ingested,
    /// `[normals]`.
    pub cfg: &'a NormalsConfig,
    /// `job.memory_budget`, bytes: above what it allows in core, the stage runs in tiles.
    pub budget: u64,
}

/// The cloud with its normals [`estimate`]d, written as `normals.npy` and handed on mapped;
/// or the input's normals kept, which the ingest stage has written already (nothing is
/// written twice).
///
/// # Errors
/// As [`estimate`]; I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> Result<(PointSet, crate::pipeline::StageOutput)> {
    let mut points = x.ing.points.clone();
    let viewpoints = x.ing.scanner_positions(&x.cfg.viewpoints);
    let point_view = x.ing.point_view.as_deref();
    let mut files = vec![];
    let report = match check(x.cfg, &points, &viewpoints)? {
        None => kept_report(),
        Some(use_viewpoints) => {
            let f = ctx.dir.join(NORMALS_FILE);
            let tiled = match plan(points.len(), x.cfg, x.budget) {
                Plan::InCore => None,
                Plan::Tiled { tile_points } => Some((
                    tile_points,
                    crate::pipeline::plan_share(x.budget),
                    ctx.dir.as_path(),
                )),
            };
            let report = estimate_planned(
                x.cfg,
                &mut points,
                &viewpoints,
                point_view,
                use_viewpoints,
                tiled,
            )?;
            let n = points.normals.as_ref().expect("normals stage sets normals");
            if !n.is_mapped() {
                crate::data::Column::write_npy(&f, n)?;
                points.normals = Some(crate::data::Column::map_npy(&f)?);
            }
            files.push(f);
            report
        }
    };
    let report = serde_json::to_value(&report).expect("reports serialise");
    Ok((points, crate::stages::files::outputs(files, report)))
}

/// The stage's value in a finished run: the ingested cloud `ing` with the run's normals
/// (mapped), or with its own when the stage kept them (`keep_input`, see [`keeps_input`]).
///
/// # Errors
/// `.npy` errors naming the file; [`Error::Corrupt`] when it holds a normal count other than
/// the cloud's.
pub fn load(
    run: &std::path::Path,
    keep_input: bool,
    ing: &crate::stages::ingest::Ingested,
) -> Result<PointSet> {
    if keep_input {
        return Ok(ing.points.clone());
    }
    let f = crate::pipeline::graph::Stage::Normals.path(run, NORMALS_FILE);
    let normals: crate::data::Column<Vec3> = crate::data::Column::map_npy(&f)?;
    if normals.len() != ing.points.len() {
        return Err(Error::corrupt(
            &f,
            format!("{} normals for {} points", normals.len(), ing.points.len()),
        ));
    }
    Ok(PointSet {
        normals: Some(normals),
        ..ing.points.clone()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bound covers the arrays the stage actually builds on a small cloud: the k-NN
    /// array, the normals, the MST's edge keys (at most one per neighbour slot), its
    /// union-find and forest, and the input.
    #[test]
    fn min_bytes_covers_the_main_allocations() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts = sphere(&mut rng, 2000, [0.0; 3], 1.0);
        for orient in [Orientation::Mst, Orientation::Auto, Orientation::Viewpoints] {
            for knn in [4, 16] {
                let cfg = NormalsConfig {
                    knn,
                    orient,
                    ..NormalsConfig::default()
                };
                let n = pts.len();
                let nbrs = KnnIndex::build(&pts).knn_all(knn);
                let normals = estimate_pca(&pts, knn);
                let size = |bytes: usize| bytes as u64;
                let input = size(std::mem::size_of_val(&pts[..])) * 2;
                let index = size(std::mem::size_of_val(&pts[..])) * 2 + 8 * n as u64;
                let nb = size(std::mem::size_of_val(&nbrs[..]));
                let nor = size(std::mem::size_of_val(&normals[..]));
                let mut need = input + index + nb;
                if orient != Orientation::Viewpoints {
                    let keys = 8 * nbrs.len() as u64;
                    let forest = 8 * (n as u64 - 1) + 8 * n as u64;
                    need = need.max(input + nb + nor + keys + forest);
                }
                let got = in_core_bytes(n, &cfg);
                assert!(got >= need, "{orient:?} k={knn}: {got} < {need}");
                // and not wildly above: within 2× of the arrays counted
                assert!(got <= 2 * need, "{orient:?} k={knn}: {got} > 2 × {need}");
            }
        }
    }
    use crate::data::point_set::{cross, norm};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn unit(v: Vec3) -> Vec3 {
        scale(v, 1.0 / norm(v))
    }

    /// Angle between two lines (sign ignored).
    fn line_angle(a: Vec3, b: Vec3) -> f64 {
        norm(cross(a, b)).atan2(dot(a, b).abs())
    }

    fn gaussian3(rng: &mut ChaCha8Rng) -> Vec3 {
        // Box–Muller; good enough for directions.
        let mut g = || {
            let u: f64 = rng.random_range(1e-12..1.0);
            let v: f64 = rng.random();
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        [g(), g(), g()]
    }

    fn sphere(rng: &mut ChaCha8Rng, n: usize, centre: Vec3, r: f64) -> Vec<Vec3> {
        (0..n)
            .map(|_| {
                let d = unit(gaussian3(rng));
                [
                    centre[0] + r * d[0],
                    centre[1] + r * d[1],
                    centre[2] + r * d[2],
                ]
            })
            .collect()
    }

    fn flip_randomly(rng: &mut ChaCha8Rng, normals: &mut [Vec3]) -> usize {
        let mut count = 0;
        for n in normals.iter_mut() {
            if rng.random_bool(0.5) {
                *n = scale(*n, -1.0);
                count += 1;
            }
        }
        count
    }

    #[test]
    fn pca_is_exact_on_planes() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let flat: Vec<Vec3> = (0..800)
            .map(|_| [rng.random(), rng.random(), 0.0])
            .collect();
        for n in estimate_pca(&flat, 16) {
            assert!(line_angle(n, [0.0, 0.0, 1.0]) < 1e-9, "{n:?}");
            assert!((norm(n) - 1.0).abs() < 1e-12);
        }
        // A tilted plane away from the origin.
        let normal = unit([1.0, -2.0, 3.0]);
        let u = unit(cross(normal, [1.0, 0.0, 0.0]));
        let v = cross(normal, u);
        let offset = [10.0, -20.0, 5.0];
        let tilted: Vec<Vec3> = (0..800)
            .map(|_| {
                let (a, b): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                [
                    offset[0] + a * u[0] + b * v[0],
                    offset[1] + a * u[1] + b * v[1],
                    offset[2] + a * u[2] + b * v[2],
                ]
            })
            .collect();
        for n in estimate_pca(&tilted, 12) {
            assert!(line_angle(n, normal) < 1e-9, "{n:?}");
        }
    }

    /// Residual `|C e − λ e|` and Rayleigh quotient `λ = eᵀ C e` of a unit vector `e`.
    fn eigen_residual(c: [[f64; 3]; 3], e: Vec3) -> (f64, f64) {
        let ce = [dot(c[0], e), dot(c[1], e), dot(c[2], e)];
        let lambda = dot(e, ce);
        let r = sub(ce, scale(e, lambda));
        (norm(r), lambda)
    }

    #[test]
    fn pca_on_sphere_is_the_smallest_eigenvector_and_near_radial() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let pts = sphere(&mut rng, 3000, [0.0; 3], 1.0);
        let k = 16;
        let normals = estimate_pca(&pts, k);
        let index = KnnIndex::build(&pts);
        for (i, (&p, &n)) in pts.iter().zip(&normals).enumerate() {
            // Reference neighbourhood by linear scan, same covariance.
            let mut all: Vec<(f64, usize)> = pts
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(j, q)| (dist2(p, *q), j))
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let c = covariance(p, all[..k].iter().map(|&(_, j)| pts[j]));
            let (res, lambda) = eigen_residual(c, n);
            let scale_c = c[0][0] + c[1][1] + c[2][2];
            assert!(res < 1e-12 * scale_c, "residual {res} at {i}");
            // Smallest: the Rayleigh quotient of n is below that of any probe direction.
            for probe in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], unit(p)] {
                let (_, l) = eigen_residual(c, probe);
                assert!(lambda <= l + 1e-15 * scale_c, "{lambda} > {l}");
            }
            // Points of a cap of chord ρ deviate from the tangent plane by ≤ ρ²/2: the fitted
            // plane tilts by well under ρ (radius 1).
            let rho = index.knn(p, k + 1)[k].1.sqrt();
            assert!(
                line_angle(n, p) < rho,
                "angle {} rho {rho}",
                line_angle(n, p)
            );
        }
    }

    /// On a sphere, a neighbourhood that is symmetric about the radius (rings of equally
    /// spaced points around a pole) makes the radius an exact principal axis: PCA then gives
    /// the radial normal to rounding, far below 1e-6. (With random sampling the fitted plane
    /// tilts with the neighbourhood's asymmetry — a property of PCA, bounded in the test
    /// above.) Random radii, centres, poles, ring counts and cap sizes.
    #[test]
    fn pca_is_radial_on_a_sphere_around_a_symmetric_neighbourhood() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let r: f64 = rng.random_range(0.5..5.0);
            let centre = scale(gaussian3(&mut rng), 10.0);
            let d = unit(gaussian3(&mut rng));
            let u = unit(cross(d, unit(gaussian3(&mut rng))));
            let v = cross(d, u);
            let rings = rng.random_range(1..4usize);
            let per_ring = rng.random_range(3..9usize);
            let cap: f64 = rng.random_range(0.01..0.3);
            let on_sphere = |theta: f64, phi: f64| {
                let (st, ct) = theta.sin_cos();
                let (sp, cp) = phi.sin_cos();
                let dir = [
                    ct * d[0] + st * (cp * u[0] + sp * v[0]),
                    ct * d[1] + st * (cp * u[1] + sp * v[1]),
                    ct * d[2] + st * (cp * u[2] + sp * v[2]),
                ];
                [
                    centre[0] + r * dir[0],
                    centre[1] + r * dir[1],
                    centre[2] + r * dir[2],
                ]
            };
            let mut pts = vec![on_sphere(0.0, 0.0)];
            for j in 1..=rings {
                let offset: f64 = rng.random_range(0.0..1.0);
                for i in 0..per_ring {
                    let phi = std::f64::consts::TAU * (i as f64 + offset) / per_ring as f64;
                    pts.push(on_sphere(cap * j as f64 / rings as f64, phi));
                }
            }
            let n = estimate_pca(&pts, pts.len() - 1)[0];
            assert!(line_angle(n, d) < 1e-6, "angle {}", line_angle(n, d));
        }
    }

    fn outward_fraction(normals: &[Vec3], outward: impl Fn(usize) -> Vec3) -> f64 {
        let good = normals
            .iter()
            .enumerate()
            .filter(|(i, n)| dot(**n, outward(*i)) > 0.0)
            .count();
        good as f64 / normals.len() as f64
    }

    #[test]
    fn mst_orients_a_sphere_outward() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts = sphere(&mut rng, 2000, [0.5, -1.0, 2.0], 1.5);
        let mut normals = estimate_pca(&pts, 16);
        flip_randomly(&mut rng, &mut normals);
        let o = orient_mst(&pts, &mut normals, 16);
        assert_eq!(o.components, 1);
        assert_eq!(
            outward_fraction(&normals, |i| sub(pts[i], [0.5, -1.0, 2.0])),
            1.0
        );
    }

    /// A torus (R = 1, r = 0.35) sampled uniformly by area, with exact outward directions.
    fn torus(rng: &mut ChaCha8Rng, n: usize) -> (Vec<Vec3>, Vec<Vec3>) {
        let (big, small) = (1.0, 0.35);
        let mut pts = Vec::new();
        let mut out = Vec::new();
        while pts.len() < n {
            let u: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let v: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            // Area element ∝ R + r cos v: rejection sampling.
            if rng.random::<f64>() * (big + small) > big + small * v.cos() {
                continue;
            }
            let d = [v.cos() * u.cos(), v.cos() * u.sin(), v.sin()];
            let c = [big * u.cos(), big * u.sin(), 0.0];
            pts.push([
                c[0] + small * d[0],
                c[1] + small * d[1],
                c[2] + small * d[2],
            ]);
            out.push(d);
        }
        // Tilt it so that no symmetry of the axes helps.
        let rot = |p: Vec3| {
            let (c, s) = (0.6f64.cos(), 0.6f64.sin());
            [p[0], c * p[1] - s * p[2], s * p[1] + c * p[2]]
        };
        (
            pts.into_iter().map(rot).collect(),
            out.into_iter().map(rot).collect(),
        )
    }

    #[test]
    fn mst_orients_non_convex_shapes() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (pts, outward) = torus(&mut rng, 6000);
        let mut normals = estimate_pca(&pts, 16);
        flip_randomly(&mut rng, &mut normals);
        orient_mst(&pts, &mut normals, 16);
        let frac = outward_fraction(&normals, |i| outward[i]);
        assert!(frac >= 0.99, "torus: {frac}");

        // Union of two overlapping spheres: a crease circle where they meet.
        let (a, b) = ([-0.6, 0.0, 0.0], [0.6, 0.0, 0.2]);
        let mut pts = Vec::new();
        let mut outward = Vec::new();
        for (c, other) in [(a, b), (b, a)] {
            for p in sphere(&mut rng, 3000, c, 1.0) {
                if dist2(p, other) > 1.0 {
                    pts.push(p);
                    outward.push(sub(p, c));
                }
            }
        }
        let mut normals = estimate_pca(&pts, 16);
        flip_randomly(&mut rng, &mut normals);
        let o = orient_mst(&pts, &mut normals, 16);
        assert_eq!(o.components, 1);
        let frac = outward_fraction(&normals, |i| outward[i]);
        assert!(frac >= 0.99, "two spheres: {frac}");
    }

    /// The demo hand (fingers close together, undersides missing) with its exact normals
    /// flipped at random: MST propagation restores the outward orientation almost everywhere.
    #[test]
    fn mst_orients_the_demo_hand_after_random_flips() {
        for shape in ["hand", "hand-missing"] {
            let demo = crate::demo::builtin(shape, 4000, 3).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(17);
            let mut normals = demo.normals.clone();
            flip_randomly(&mut rng, &mut normals);
            orient_mst(&demo.points, &mut normals, 16);
            let agree = (0..normals.len())
                .filter(|&i| dot(normals[i], demo.normals[i]) > 0.0)
                .count();
            let frac = agree as f64 / normals.len() as f64;
            assert!(
                frac >= 0.99,
                "{shape}: only {:.2}% oriented like the truth",
                100.0 * frac
            );
        }
    }

    #[test]
    fn mst_counts_flips_and_components() {
        // Two horizontal grids far apart; every normal starts as ±z.
        let mut pts = Vec::new();
        for z in [0.0, 50.0] {
            for x in 0..20 {
                for y in 0..20 {
                    pts.push([x as f64, y as f64 + 0.01 * x as f64, z]);
                }
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut normals = vec![[0.0, 0.0, 1.0]; pts.len()];
        let mut expected = 0;
        for n in normals.iter_mut() {
            if rng.random_bool(0.3) {
                *n = [0.0, 0.0, -1.0];
                expected += 1;
            }
        }
        let o = orient_mst(&pts, &mut normals, 8);
        assert_eq!(o.components, 2);
        assert_eq!(o.flipped, expected);
        assert!(normals.iter().all(|n| *n == [0.0, 0.0, 1.0]));
    }

    #[test]
    fn orient_toward_faces_the_scanners() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        // Two caps of a unit sphere, each seen by the scanner in front of it.
        let pts: Vec<Vec3> = sphere(&mut rng, 2000, [0.0; 3], 1.0)
            .into_iter()
            .filter(|p| p[0].abs() > 0.3)
            .collect();
        let views = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]];
        let mut normals = pts.clone();
        let expected = flip_randomly(&mut rng, &mut normals);
        assert_eq!(orient_toward(&pts, &mut normals, &views, None), expected);
        assert_eq!(normals, pts);

        // With a scan index per point: the points of the +x cap seen from +z instead.
        let views = [[0.0, 0.0, 10.0], [0.0, 0.0, -10.0]];
        let pv: Vec<u32> = pts.iter().map(|p| u32::from(p[2] < 0.0)).collect();
        let mut normals = pts.clone();
        let mut expected = 0;
        for (n, p) in normals.iter_mut().zip(&pts) {
            let v = views[usize::from(p[2] < 0.0)];
            if dot(*n, sub(v, *p)) < 0.0 {
                expected += 1;
            }
        }
        let flipped = orient_toward(&pts, &mut normals, &views, Some(&pv));
        assert_eq!(flipped, expected);
        for ((n, p), &v) in normals.iter().zip(&pts).zip(&pv) {
            assert!(dot(*n, sub(views[v as usize], *p)) >= 0.0);
        }
        // Many viewpoints go through the tree; same answers as a scan.
        let many: Vec<Vec3> = sphere(&mut rng, 40, [0.0; 3], 3.0);
        let mut a = pts.clone();
        flip_randomly(&mut rng, &mut a);
        let mut b = a.clone();
        let fa = orient_toward(&pts, &mut a, &many, None);
        let mut fb = 0;
        for (n, p) in b.iter_mut().zip(&pts) {
            let v = many[nearest_by_scan(&many, *p)];
            if dot(*n, sub(v, *p)) < 0.0 {
                *n = scale(*n, -1.0);
                fb += 1;
            }
        }
        assert_eq!((fa, a), (fb, b));
    }

    /// The tiled path gives the in-core normals and report, bit for bit, on clouds built
    /// to stress it: tiles of a few hundred points (most neighbourhoods cross tiles, leaves
    /// are refined), two separate shapes (two components), far outliers (searched alone),
    /// exact duplicates and distance ties on a grid, given normals to disagree with, and
    /// viewpoint orientation; the points in random order.
    #[test]
    fn tiled_matches_in_core_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for case in 0..8 {
            let mut pts = sphere(&mut rng, 1500, [0.0; 3], 1.0);
            pts.extend(sphere(&mut rng, 600, [3.0, 0.5, 0.0], 0.4));
            match case % 4 {
                1 => pts.extend((0..25).map(|_| {
                    let c = gaussian3(&mut rng);
                    [40.0 * c[0], 40.0 * c[1], 40.0 * c[2]]
                })),
                2 => pts.extend((0..400).map(|_| {
                    let g = |r: &mut ChaCha8Rng| f64::from(r.random_range(0..6)) * 0.1;
                    [g(&mut rng), g(&mut rng) - 3.0, g(&mut rng)]
                })),
                3 => pts.extend((0..300).map(|_| {
                    [
                        rng.random_range(-1.0..1.0),
                        1.5,
                        rng.random_range(-1.0..1.0),
                    ]
                })),
                _ => {}
            }
            // a random order, so that input order says nothing about space
            for i in (1..pts.len()).rev() {
                pts.swap(i, rng.random_range(0..=i));
            }
            let given = (case >= 4).then(|| {
                let g: Vec<Vec3> = (0..pts.len()).map(|_| unit(gaussian3(&mut rng))).collect();
                crate::data::Column::from(g)
            });
            let (orient, vps) = if case == 6 {
                (
                    Orientation::Viewpoints,
                    vec![[0.0, 0.0, 5.0], [3.0, 0.5, -5.0]],
                )
            } else {
                (Orientation::Auto, vec![])
            };
            let cfg = NormalsConfig {
                recompute: true,
                knn: [16, 8, 5, 12][case % 4],
                orient,
                ..NormalsConfig::default()
            };
            let tile = [300, 700, 90, 5000][case % 4];
            let mut a = PointSet {
                positions: pts.clone().into(),
                normals: given.clone(),
                origin: [0.0; 3],
            };
            let mut b = a.clone();
            let ra = estimate(&cfg, &mut a, &vps, None).unwrap();
            let use_vp = check(&cfg, &b, &vps).unwrap().unwrap();
            let rb = estimate_planned(
                &cfg,
                &mut b,
                &vps,
                None,
                use_vp,
                Some((tile, u64::MAX, dir.path())),
            )
            .unwrap();
            assert_eq!(ra, rb, "case {case}");
            let (na, nb) = (a.normals.unwrap(), b.normals.unwrap());
            assert!(nb.is_mapped());
            assert_eq!(na.len(), nb.len());
            for (i, (x, y)) in na.iter().zip(nb.iter()).enumerate() {
                assert_eq!(
                    x.map(f64::to_bits),
                    y.map(f64::to_bits),
                    "case {case} point {i}"
                );
            }
            assert!(!dir.path().join("tiles.tmp").exists(), "scratch removed");
        }
    }

    /// Tiled and in-core normals of `pts` (MST, `knn`), compared bit for bit; the tiled
    /// run's largest load of one solve.
    fn tiled_against_in_core(pts: Vec<Vec3>, knn: usize, tile: usize, share: u64) -> Result<usize> {
        let dir = tempfile::tempdir().unwrap();
        let cfg = NormalsConfig {
            recompute: true,
            knn,
            orient: Orientation::Mst,
            ..NormalsConfig::default()
        };
        let mut a = PointSet {
            positions: pts.into(),
            normals: None,
            origin: [0.0; 3],
        };
        let mut b = a.clone();
        let ra = estimate(&cfg, &mut a, &[], None).unwrap();
        tiled::LARGEST_SOLVE.with(|c| c.set(0));
        let rb = estimate_planned(
            &cfg,
            &mut b,
            &[],
            None,
            false,
            Some((tile, share, dir.path())),
        )?;
        assert_eq!(ra, rb);
        let (na, nb) = (a.normals.unwrap(), b.normals.unwrap());
        for (x, y) in na.iter().zip(nb.iter()) {
            assert_eq!(x.map(f64::to_bits), y.map(f64::to_bits));
        }
        Ok(tiled::LARGEST_SOLVE.with(|c| c.get()))
    }

    /// A sparse grid beside a dense blob: the sparse tiles' halo would take in the whole
    /// blob; batches keep each load near two tiles, with the same normals.
    #[test]
    fn a_sparse_tile_beside_a_dense_one_loads_a_bounded_halo() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut pts: Vec<Vec3> = (0..4096)
            .map(|i| {
                [
                    f64::from(i % 16),
                    f64::from(i / 16 % 16),
                    f64::from(i / 256),
                ]
            })
            .collect();
        pts.extend((0..20000).map(|_| {
            [
                16.2 + 0.3 * rng.random::<f64>(),
                8.0 + 0.3 * rng.random::<f64>(),
                8.0 + 0.3 * rng.random::<f64>(),
            ]
        }));
        let largest = tiled_against_in_core(pts, 16, 1000, u64::MAX).unwrap();
        assert!(
            largest <= 4000,
            "one solve loaded {largest} points for tiles of 1000"
        );
    }

    /// One far point squeezes the cloud into a few finest cells, each a tile larger than
    /// planned: the stage says so through the budget when that does not fit, and is exact
    /// when it does.
    #[test]
    fn a_far_outlier_that_packs_the_cloud_into_one_cell_is_a_budget_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut pts = sphere(&mut rng, 6000, [0.0; 3], 1.0);
        pts.push([2.0e7, 0.0, 0.0]);
        match tiled_against_in_core(pts.clone(), 8, 400, 1 << 20) {
            Err(Error::Budget {
                stage, requested, ..
            }) => {
                assert_eq!(stage, "normals");
                assert!(requested > 1 << 20);
            }
            other => panic!("expected a budget error, got {other:?}"),
        }
        tiled_against_in_core(pts, 8, 400, u64::MAX).unwrap();
    }

    #[test]
    fn the_plan_tiles_what_does_not_fit_and_the_tiles_fit() {
        let cfg = NormalsConfig::default();
        assert_eq!(plan(100_000, &cfg, 2 << 30), Plan::InCore);
        let n = 100_000_000;
        let budget = 2u64 << 30;
        let Plan::Tiled { tile_points } = plan(n, &cfg, budget) else {
            panic!("100M points do not fit 2 GiB in core");
        };
        assert_eq!(tile_points, MAX_TILE);
        let need = min_bytes(n, &cfg, budget);
        assert!(need <= crate::pipeline::plan_share(budget), "{need}");
        assert!(need > 5 * n as u64, "the union-find is counted: {need}");
        // A budget too small for even the smallest tile asks for more than it has.
        let tiny = 64u64 << 20;
        assert!(min_bytes(n, &cfg, tiny) > crate::pipeline::plan_share(tiny));
    }

    fn sphere_set(seed: u64, n: usize, with_normals: bool) -> PointSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pts = sphere(&mut rng, n, [0.0; 3], 1.0);
        PointSet {
            normals: with_normals.then(|| pts.clone().into()),
            positions: pts.into(),
            origin: [0.0; 3],
        }
    }

    #[test]
    fn run_keeps_estimates_and_reports() {
        let cfg = NormalsConfig::default();
        // Given normals are kept.
        let mut ps = sphere_set(7, 500, true);
        let before = ps.clone();
        let r = estimate(&cfg, &mut ps, &[], None).unwrap();
        assert!(!r.estimated);
        assert_eq!(ps, before);

        // Recompute with MST: 37 given normals point inward; the result is outward, so
        // exactly those disagree.
        let mut ps = sphere_set(7, 1500, true);
        let given = ps.normals.as_mut().unwrap().make_mut();
        for n in given.iter_mut().step_by(40) {
            *n = scale(*n, -1.0);
        }
        let wrong = given
            .iter()
            .zip(ps.positions.iter())
            .filter(|(n, p)| dot(**n, **p) < 0.0)
            .count();
        let cfg = NormalsConfig {
            recompute: true,
            ..NormalsConfig::default()
        };
        let r = estimate(&cfg, &mut ps, &[], None).unwrap();
        assert_eq!(r.method, "pca+mst");
        assert_eq!(r.components, 1);
        assert_eq!(r.disagree_with_input, Some(wrong));
        let normals = ps.normals.as_ref().unwrap();
        assert!(normals
            .iter()
            .zip(ps.positions.iter())
            .all(|(n, p)| dot(*n, *p) > 0.0));

        // Auto with a viewpoint inside the sphere: every normal faces the centre, and the
        // flip count is measured against plain PCA.
        let mut ps = sphere_set(8, 800, false);
        let pca = estimate_pca(&ps.positions, cfg.knn);
        let r = estimate(&cfg, &mut ps, &[[0.0; 3]], None).unwrap();
        assert_eq!(r.method, "pca+viewpoints");
        assert_eq!(r.disagree_with_input, None);
        let inward = pca
            .iter()
            .zip(ps.positions.iter())
            .filter(|(n, p)| dot(**n, **p) > 0.0)
            .count();
        assert_eq!(r.flipped, inward);
        let normals = ps.normals.as_ref().unwrap();
        assert!(normals
            .iter()
            .zip(ps.positions.iter())
            .all(|(n, p)| dot(*n, *p) < 0.0));
    }

    #[test]
    fn run_rejects_bad_settings() {
        let mut ps = sphere_set(9, 10, false);
        let err = estimate(&NormalsConfig::default(), &mut ps, &[], None).unwrap_err();
        assert!(err.to_string().contains("normals.knn"), "{err}");
        let mut ps = sphere_set(9, 100, false);
        let cfg = NormalsConfig {
            orient: Orientation::Viewpoints,
            ..NormalsConfig::default()
        };
        let err = estimate(&cfg, &mut ps, &[], None).unwrap_err();
        assert!(err.to_string().contains("normals.orient"), "{err}");
    }

    #[test]
    fn independent_of_thread_count() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let (pts, _) = torus(&mut rng, 3000);
        let go = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut n = estimate_pca(&pts, 16);
                let o = orient_mst(&pts, &mut n, 16);
                (n, o)
            })
        };
        assert_eq!(go(1), go(3));
    }
}
