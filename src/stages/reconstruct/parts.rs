//! Reconstruction by parts (paper §5.3, docs/method.md §9): the `reconstruct` stage's method.
//!
//! 1. **Parts.** k-means on the diffusion map into `reconstruct.parts` parts (the segment
//!    stage's normalisation, restarts and seed).
//! 2. **Padding.** For every working point, its `reconstruct.padding` nearest working points in
//!    diffusion space; those of other parts join the point's part ("a k-nearest neighbors
//!    query with respect to the diffusion map across all of the points in a segment, adding
//!    points which belong to different segments", k = 25). A point may so belong to several
//!    padded parts.
//! 3. **DUB per part.** Inside each padded part the balls diffuse with the kernel restricted
//!    to the part and re-normalised: `c^t = (D_P⁻¹ M_P)^t c`, likewise `r` (default t = 4). The
//!    initial balls are the whole kernel's (eq. 9 from the per-row sums): the per-pair balls
//!    that a restricted initial ball would need are never stored (docs/method.md §8, "never store
//!    per-pair centres"), and the paper restricts the *diffusion*, which is where dissimilar
//!    balls contaminate each other. All parts diffuse together in one streamed pass over the
//!    chunks per step, so DUB by parts costs `t` passes, as the whole-cloud DUB does.
//! 4. **The surface**, `reconstruct.surface`:
//!    - `"poisson"` (default): screened Poisson on the oriented working points, the union of
//!      the balls whose contacts surround them as the inside's prior where the data are
//!      missing ([`super::poisson`]); each vertex owned by its nearest working point.
//!    - `"balls"` (the paper): the union of all balls of all parts isosurfaced tile by tile
//!      ([`super::isosurface`]), each vertex owned by the part of the ball that attains the
//!      union's minimum there; then **refinement** restricted to parts: each vertex projects
//!      (APSS) onto the points of its own padded part only ("restricting the projection step
//!      to the individual clusters"), interleaved with the least-squares mesh step
//!      ([`super::refine`]).
//!
//! With one part this is DUB on the whole cloud followed by projection: the paper's Figure 8
//! "mid-left" baseline, kept for comparison (`reconstruct.parts = 1`).

use rayon::prelude::*;
use serde::Serialize;

use super::apss::{project_supported, spacing, ApssParams, SupportGate};
use super::cleanup::{drop_small_components, CleanupReport};
use super::freespace::FreeSpace;
use super::handles::{open_thin_handles, HandleReport};
use super::isosurface::{extract_batched, DEFAULT_TILE_CELLS};
use super::join::{join_pieces, JoinParams, JoinReport};
use super::lsmesh::LsMeshParams;
use super::poisson::{self, Boundary, PoissonParams};
use super::stream::{stream_surface, write_mesh, MeshCollector, MeshSink, MeshStats};
use super::union::BallUnion;
use super::{refine_on, RefineParams};
use crate::cluster::{gather_owned, split_rows};
use crate::cluster::{owner, Comm};
use crate::config::{
    FreeSpaceMode, Normalize, PoissonBoundary, PoissonPoints, PoissonShadow, ReconstructConfig,
    Surface,
};
use crate::data::matrix::ChunkedMatrix;
use crate::data::mesh::Mesh;
use crate::data::{PointSet, Vec3};
use crate::error::{Error, Result};
use crate::spatial::KnnIndex;
use crate::stages::diffusion::DiffusionMap;
use crate::stages::segment;

/// How the parts are formed (the segment stage's clustering settings, reused), and what the
/// surface step knows of the scan besides its points.
#[derive(Debug, Clone)]
pub struct PartSettings<'a> {
    /// Normalisation of the diffusion coordinates before k-means.
    pub normalize: Normalize,
    /// k-means restarts.
    pub restarts: usize,
    /// The job's seed.
    pub seed: u64,
    /// Smallest part as a fraction of the mean part size ([`segment::ClusterSpec::min_part`]).
    pub min_part: f64,
    /// DUB diffusion time.
    pub dub_t: usize,
    /// Scanner positions in the points' frame (the input's poses and `normals.viewpoints`),
    /// for the lines of sight ([`super::freespace`]).
    pub viewpoints: Vec<Vec3>,
    /// The whole oriented input cloud, in the working points' frame, for the Poisson solve
    /// (`reconstruct.poisson_points = "full"`); `None` fits the working points.
    pub cloud: Option<&'a PointSet>,
    /// Bytes the Poisson grid may take ([`super::grid_share`] of the budget): beyond them
    /// `reconstruct.poisson_tile = "auto"` solves it by tiles.
    pub grid_bytes: u64,
}

/// A reconstructed mesh with each vertex's part and the working point that owns it.
#[derive(Debug, Clone)]
pub struct PartMesh {
    /// The mesh, in the point set's local frame.
    pub mesh: Mesh,
    /// Reconstruction part of every vertex.
    pub vertex_part: Vec<u32>,
    /// Working point that owns every vertex: the nearest one (Poisson surface) or the one
    /// whose diffused ball attains the union's minimum there (union of balls).
    pub vertex_owner: Vec<u32>,
}

/// What the reconstruction reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReconstructReport {
    /// Parts (k-means clusters) reconstructed.
    pub parts: usize,
    /// Working points per part before padding.
    pub part_sizes: Vec<usize>,
    /// Points per part after padding.
    pub padded_sizes: Vec<usize>,
    /// Balls in the union (a point in several padded parts has one ball in each).
    pub balls: usize,
    /// Grid spacing (absolute).
    pub h: f64,
    /// What making the balls empty did (`reconstruct.empty_balls`).
    pub ball_filter: BallFilter,
    /// What the topology clean-up of the isosurface removed.
    pub cleanup: CleanupReport,
    /// Fraction of the vertices the data supported (projected), every refinement round.
    pub refine_supported: Vec<f64>,
    /// The Poisson solve (`null` for `surface = "balls"`).
    pub poisson: Option<PoissonReport>,
    /// The final mesh: vertices, faces, components, genus, closed, volume and area (at the
    /// report's top level in JSON).
    #[serde(flatten)]
    pub mesh: MeshStats,
    /// Wall seconds per step (`*_seconds` keys are history, not results: tests that compare reports skip them).
    pub step_seconds: StepSeconds,
}

/// Wall-clock seconds of each step of [`reconstruct_by_parts`].
#[derive(Debug, Clone, Default, Serialize)]
pub struct StepSeconds {
    /// k-means into parts.
    pub parts: f64,
    /// Diffusion-space k-NN and padding.
    pub padding: f64,
    /// DUB in all parts (streamed passes over the kernel).
    pub dub: f64,
    /// The surface: the union of balls isosurfaced, or the Poisson solve, its joins and
    /// handles, and the mesh extracted and written.
    pub isosurface: f64,
    /// Of `isosurface`, the mesh extracted, cleaned up and written (the Poisson surface's
    /// two passes over the grid, [`super::stream`]; the union's mesh sent whole).
    pub write: f64,
    /// APSS projection + least-squares rounds.
    pub refine: f64,
}

/// The `k` nearest working points of every working point in diffusion space (itself
/// excluded), nearest first, ties broken by the lower index: `n × k` row-major (`k` is capped
/// at `n − 1`). Exact: see [`DiffusionKnn`].
pub fn diffusion_knn(map: &DiffusionMap, k: usize) -> Vec<u32> {
    DiffusionKnn::new(map).query_rows(0..map.rows, k)
}

/// Points per k-d tree leaf.
const LEAF: usize = 16;

/// A part's points for the projection: positions, normals, their k-d tree, their spacings.
type PartPoints = (Vec<Vec3>, Vec<Vec3>, KnnIndex, Vec<f64>);

/// Relative residual of the refinement's least-squares solves.
const REFINE_TOLERANCE: f64 = 1e-8;

/// The neighbour whose distance is a working point's sample spacing.
const SPACING_NEIGHBOURS: usize = 6;

/// Least cosine between a vertex's normal and the normal of the input point its projection
/// lands next to (60°): a vertex facing away from the data it would be pulled onto is on
/// the other side of the shape.
const SUPPORT_MIN_COS: f64 = 0.5;

/// Leading (highest-variance) columns the k-d tree splits on: the diffusion coordinates are
/// `λ_k^t ψ_k` and decay fast, so the first few hold nearly all the spread.
const TREE_COLS: usize = 12;

/// Exact k-nearest-neighbour queries in diffusion space.
///
/// Squared distances are summed over the columns in order of decreasing variance (ties:
/// lower index first), and a candidate is dropped as soon as its partial sum exceeds the
/// current k-th best (partial sums of non-negative terms only grow, also in floating point).
/// Candidates come from a k-d tree on the leading `TREE_COLS` columns: a node is skipped
/// when the squared distance from the query to its bounding box over those columns, summed in
/// the same column order, exceeds the k-th best. That sum is term by term at most the
/// candidate's own partial sum (rounding is monotone), so it never exceeds any member's
/// distance: the tail columns are bounded by zero, and the result is exactly the brute force's
/// (sort all others by (distance, index), keep `k`), distances bit for bit included.
pub struct DiffusionKnn {
    rows: usize,
    cols: usize,
    /// Row-major copy with the columns in decreasing-variance order.
    data: Vec<f64>,
    /// Columns the tree's boxes cover (`min(cols, TREE_COLS)`).
    tree_cols: usize,
    nodes: Vec<KdNode>,
    /// Point indices, each node a contiguous range.
    perm: Vec<u32>,
}

struct KdNode {
    /// Range of `perm`.
    start: u32,
    end: u32,
    /// Children (`u32::MAX`: leaf).
    left: u32,
    right: u32,
    /// Bounding box over the tree columns: `lo`, then `hi`.
    bounds: Vec<f64>,
}

impl DiffusionKnn {
    /// Index the rows of `map`.
    pub fn new(map: &DiffusionMap) -> DiffusionKnn {
        let (rows, cols) = (map.rows, map.cols);
        let order = columns_by_variance(map);
        // Reordered copy so the early exit reads contiguous memory.
        let data: Vec<f64> = (0..rows)
            .flat_map(|i| order.iter().map(move |&c| map.data[i * cols + c]))
            .collect();
        let mut knn = DiffusionKnn {
            rows,
            cols,
            data,
            tree_cols: cols.min(TREE_COLS),
            nodes: Vec::new(),
            perm: (0..rows as u32).collect(),
        };
        if rows > 0 && cols > 0 {
            knn.build(0, rows);
        }
        knn
    }

    fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Build the node over `perm[start..end]`, return its index.
    fn build(&mut self, start: usize, end: usize) -> u32 {
        let m = self.tree_cols;
        let mut bounds = vec![f64::INFINITY; m];
        bounds.extend(std::iter::repeat_n(f64::NEG_INFINITY, m));
        for &i in &self.perm[start..end] {
            let r = &self.data[i as usize * self.cols..];
            for c in 0..m {
                bounds[c] = bounds[c].min(r[c]);
                bounds[m + c] = bounds[m + c].max(r[c]);
            }
        }
        let id = self.nodes.len() as u32;
        self.nodes.push(KdNode {
            start: start as u32,
            end: end as u32,
            left: u32::MAX,
            right: u32::MAX,
            bounds: bounds.clone(),
        });
        let widest = (0..m)
            .max_by(|&a, &b| (bounds[m + a] - bounds[a]).total_cmp(&(bounds[m + b] - bounds[b])))
            .expect("at least one column");
        if end - start <= LEAF || bounds[m + widest] <= bounds[widest] {
            return id;
        }
        let mid = start + (end - start) / 2;
        let (data, cols) = (&self.data, self.cols);
        self.perm[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
            let (x, y) = (
                data[a as usize * cols + widest],
                data[b as usize * cols + widest],
            );
            x.total_cmp(&y).then(a.cmp(&b))
        });
        let left = self.build(start, mid);
        let right = self.build(mid, end);
        let node = &mut self.nodes[id as usize];
        node.left = left;
        node.right = right;
        id
    }

    /// Squared distance from `q` to the node's box over the tree columns, in column order:
    /// a lower bound, in floating point too, of every member's distance.
    fn box_bound(&self, node: &KdNode, q: &[f64]) -> f64 {
        let m = self.tree_cols;
        let mut d = 0.0;
        for (c, &x) in q.iter().enumerate().take(m) {
            let (lo, hi) = (node.bounds[c], node.bounds[m + c]);
            let g = if x < lo {
                lo - x
            } else if x > hi {
                x - hi
            } else {
                0.0
            };
            d += g * g;
        }
        d
    }

    /// The `k` nearest rows of row `i` (itself excluded; `k < rows`), appended to `out`.
    fn query_into(&self, i: usize, k: usize, out: &mut Vec<u32>) {
        let q = self.row(i);
        let mut best: Vec<(f64, u32)> = Vec::with_capacity(k + 1);
        let bound = |best: &Vec<(f64, u32)>| {
            if best.len() == k {
                best[k - 1].0
            } else {
                f64::INFINITY
            }
        };
        let mut stack: Vec<(f64, u32)> = vec![(0.0, 0)];
        while let Some((lb, id)) = stack.pop() {
            // `>`: a member at exactly the k-th distance may still win on its index.
            if lb > bound(&best) {
                continue;
            }
            let node = &self.nodes[id as usize];
            if node.left != u32::MAX {
                let (l, r) = (
                    &self.nodes[node.left as usize],
                    &self.nodes[node.right as usize],
                );
                let (bl, br) = (self.box_bound(l, q), self.box_bound(r, q));
                // Nearer child last, so it is searched first.
                if bl <= br {
                    stack.push((br, node.right));
                    stack.push((bl, node.left));
                } else {
                    stack.push((bl, node.left));
                    stack.push((br, node.right));
                }
                continue;
            }
            for &j in &self.perm[node.start as usize..node.end as usize] {
                if j as usize == i {
                    continue;
                }
                let b = bound(&best);
                let row = self.row(j as usize);
                let mut d = 0.0;
                let mut pruned = false;
                for (a, c) in q.iter().zip(row) {
                    d += (a - c) * (a - c);
                    if d > b {
                        pruned = true;
                        break;
                    }
                }
                let key = (d, j);
                let less = |x: &(f64, u32), y: &(f64, u32)| x.0 < y.0 || (x.0 == y.0 && x.1 < y.1);
                if pruned || (best.len() == k && !less(&key, &best[k - 1])) {
                    continue;
                }
                let at = best.partition_point(|x| less(x, &key));
                best.insert(at, key);
                best.truncate(k);
            }
        }
        out.extend(best.into_iter().map(|(_, j)| j));
    }

    /// The `k` nearest rows (capped at `rows − 1`) of every row in `range`, nearest first,
    /// ties by the lower index: `range.len() × k` row-major.
    pub fn query_rows(&self, range: std::ops::Range<usize>, k: usize) -> Vec<u32> {
        let k = k.min(self.rows.saturating_sub(1));
        if k == 0 {
            return vec![];
        }
        if self.cols == 0 {
            // Every distance is zero: the lowest indices win.
            return range
                .flat_map(|i| {
                    (0..self.rows as u32)
                        .filter(move |&j| j as usize != i)
                        .take(k)
                })
                .collect();
        }
        range
            .into_par_iter()
            .flat_map_iter(|i| {
                let mut out = Vec::with_capacity(k);
                self.query_into(i, k, &mut out);
                out
            })
            .collect()
    }
}

/// Column indices sorted by decreasing variance (ties: lower index first).
fn columns_by_variance(map: &DiffusionMap) -> Vec<usize> {
    let n = map.rows.max(1) as f64;
    let var: Vec<f64> = (0..map.cols)
        .map(|c| {
            let mean = (0..map.rows)
                .map(|i| map.data[i * map.cols + c])
                .sum::<f64>()
                / n;
            (0..map.rows)
                .map(|i| (map.data[i * map.cols + c] - mean).powi(2))
                .sum::<f64>()
        })
        .collect();
    let mut order: Vec<usize> = (0..map.cols).collect();
    order.sort_by(|&a, &b| var[b].total_cmp(&var[a]).then(a.cmp(&b)));
    order
}

/// Padded parts: part `p` holds its own points and, for each of them, the neighbours
/// (`knn`, `n × k`) that belong to other parts. Members are sorted ascending.
pub fn pad_parts(labels: &[u32], parts: usize, knn: &[u32], k: usize) -> Vec<Vec<u32>> {
    let n = labels.len();
    let mut member = vec![vec![false; n]; parts];
    for (i, &l) in labels.iter().enumerate() {
        member[l as usize][i] = true;
        if k > 0 {
            for &j in &knn[i * k..(i + 1) * k] {
                member[l as usize][j as usize] = true;
            }
        }
    }
    member
        .into_iter()
        .map(|m| (0..n as u32).filter(|&i| m[i as usize]).collect())
        .collect()
}

/// DUB inside every padded part at once: the balls diffuse `t` times with the kernel
/// restricted to the part and re-normalised (masked as in [`crate::stages::dub::diffuse`]: a
/// product averages over the part's neighbours that have a ball; a member with none keeps its
/// own). Returns, per part, the diffused ball of every member (`None`: no ball reached it).
/// One streamed pass over the chunks per step serves all parts.
///
/// # Errors
/// Chunk read errors.
pub fn diffuse_in_parts(
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
    parts: &[Vec<u32>],
    t: usize,
) -> Result<Vec<Vec<Option<(Vec3, f64)>>>> {
    let n = matrix.n() as usize;
    assert_eq!(initial.len(), n);
    // local[p][j]: j's index within part p, or NOT_MEMBER. parts × n × 4 bytes: the price of
    // an O(1) membership test in the inner loop.
    const NOT_MEMBER: u32 = u32::MAX;
    let local: Vec<Vec<u32>> = parts
        .iter()
        .map(|m| {
            let mut l = vec![NOT_MEMBER; n];
            for (li, &j) in m.iter().enumerate() {
                l[j as usize] = li as u32;
            }
            l
        })
        .collect();
    let mut memberships: Vec<Vec<(u32, u32)>> = vec![vec![]; n];
    for (p, m) in parts.iter().enumerate() {
        for (li, &i) in m.iter().enumerate() {
            memberships[i as usize].push((p as u32, li as u32));
        }
    }
    let mut values: Vec<Vec<Option<[f64; 4]>>> = parts
        .iter()
        .map(|m| {
            m.iter()
                .map(|&i| initial[i as usize].map(|(c, r)| [c[0], c[1], c[2], r]))
                .collect()
        })
        .collect();
    for _ in 0..t {
        let mut next = values.clone();
        for blk in matrix.prefetch_blocks(2) {
            let blk = blk?;
            let updates: Vec<(u32, u32, Option<[f64; 4]>)> = (0..blk.rows())
                .into_par_iter()
                .flat_map_iter(|r| {
                    let i = blk.row_start as usize + r;
                    let (cols, vals) = blk.row(r);
                    let values = &values;
                    let local = &local;
                    memberships[i].iter().map(move |&(p, li)| {
                        let (p_local, p_values) = (&local[p as usize], &values[p as usize]);
                        let mut sum = [0.0; 4];
                        let mut w = 0.0;
                        for (&j, &m) in cols.iter().zip(vals) {
                            let lj = p_local[j as usize];
                            if lj == NOT_MEMBER {
                                continue;
                            }
                            if let Some(v) = p_values[lj as usize] {
                                let m = m as f64;
                                w += m;
                                for k in 0..4 {
                                    sum[k] += m * v[k];
                                }
                            }
                        }
                        let out = if w > 0.0 {
                            Some(sum.map(|s| s / w))
                        } else {
                            p_values[li as usize]
                        };
                        (p, li, out)
                    })
                })
                .collect();
            for (p, li, v) in updates {
                next[p as usize][li as usize] = v;
            }
        }
        values = next;
    }
    Ok(values
        .into_iter()
        .map(|part| {
            part.into_iter()
                .map(|v| v.map(|v| ([v[0], v[1], v[2]], v[3])))
                .collect()
        })
        .collect())
}

/// [`diffusion_knn`] with the query rows split over the ranks of `comm` (blocks of
/// [`crate::cluster::SPLIT_BLOCK`] rows) and gathered: the same `n × k` on every rank, for any number
/// of ranks (each row's neighbours are one rank's exact answer).
pub fn split_knn(comm: &dyn Comm, map: &DiffusionMap, k: usize) -> Vec<u32> {
    let k = k.min(map.rows.saturating_sub(1));
    if comm.size() == 1 || k == 0 {
        return diffusion_knn(map, k);
    }
    let index = DiffusionKnn::new(map);
    // Indices below 2^32 are exact in f64.
    split_rows(comm, map.rows, k, |range| {
        index
            .query_rows(range, k)
            .into_iter()
            .map(f64::from)
            .collect()
    })
    .into_iter()
    .map(|j| j as u32)
    .collect()
}

/// [`diffuse_in_parts`] with the parts split over the ranks of `comm` (part `p` diffused by
/// rank [`owner`]`(p, size)`, all of a rank's parts in one streamed pass per step) and
/// gathered to every rank. Parts do not interact, so the balls are those of one process bit
/// for bit.
///
/// # Errors
/// Chunk read errors (every rank must then fail alike: a rank whose chunk read fails returns
/// before the gather, and the job aborts).
pub fn split_diffuse_in_parts(
    comm: &dyn Comm,
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
    parts: &[Vec<u32>],
    t: usize,
) -> Result<Vec<Vec<Option<(Vec3, f64)>>>> {
    let size = comm.size();
    if size == 1 {
        return diffuse_in_parts(matrix, initial, parts, t);
    }
    let mine: Vec<Vec<u32>> = (0..parts.len())
        .filter(|&p| owner(p, size) == comm.rank())
        .map(|p| parts[p].clone())
        .collect();
    let local: Vec<f64> = diffuse_in_parts(matrix, initial, &mine, t)?
        .into_iter()
        .flatten()
        .flat_map(|b| match b {
            Some((c, r)) => [1.0, c[0], c[1], c[2], r],
            None => [0.0; 5],
        })
        .collect();
    let lens: Vec<usize> = parts.iter().map(|m| 5 * m.len()).collect();
    Ok(gather_owned(comm, &lens, local)
        .into_iter()
        .map(|part| {
            part.chunks_exact(5)
                .map(|v| (v[0] == 1.0).then(|| ([v[1], v[2], v[3]], v[4])))
                .collect()
        })
        .collect())
}

/// What [`empty_balls`] did to the union's balls.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct BallFilter {
    /// Balls dropped because their centre lies outside the data (on the outer side of the
    /// nearest point's tangent plane).
    pub outside: usize,
    /// Balls shrunk so that no point lies inside them.
    pub clipped: usize,
}

/// Make the union's balls empty balls of the inside: a ball whose centre lies on the outer
/// side of its nearest point `p_j` (`(c − p_j)·n_j > 0`) is dropped, and every other ball's
/// radius is capped at the distance from its centre to that point plus the point's sample
/// spacing `spacing[j]` (the slack keeps neighbouring balls overlapping where the union is
/// thin, so the cap opens no tunnel; the refinement takes the rest back onto the data).
/// `owners` follows the balls. The order of the kept balls is kept.
///
/// Why: a medial ball is empty and centred inside the shape, but DUB averages balls, and the
/// kernel scores a huge ball that holds a handful of points of a thin part as nearly empty
/// (γ counts points, docs/method.md §11.1): such balls hang off a camel's tail or a finger as a blob
/// that no projection can take back. Capping each ball at its nearest sample keeps the union
/// inside the data wherever there is data, and leaves it free where there is none (the
/// unseen side of a scan, where the balls are the only evidence).
pub fn empty_balls(
    centres: &mut Vec<Vec3>,
    radii: &mut Vec<f64>,
    owners: &mut Vec<(u32, u32)>,
    positions: &[Vec3],
    normals: &[Vec3],
    spacing: &[f64],
    index: &KnnIndex,
) -> BallFilter {
    let verdicts: Vec<Option<f64>> = centres
        .par_iter()
        .zip(radii.par_iter())
        .map(|(&c, &r)| {
            let (j, d2) = index.nearest(c);
            let j = j as usize;
            let out = crate::data::point_set::dot(
                crate::data::point_set::sub(c, positions[j]),
                normals[j],
            );
            let d = d2.sqrt();
            (out <= 0.0 && d > 0.0).then_some(r.min(d + spacing[j]))
        })
        .collect();
    let mut filter = BallFilter::default();
    let mut k = 0;
    for (b, v) in verdicts.iter().enumerate() {
        match *v {
            None => filter.outside += 1,
            Some(r) => {
                if r < radii[b] {
                    filter.clipped += 1;
                }
                centres[k] = centres[b];
                radii[k] = r;
                owners[k] = owners[b];
                k += 1;
            }
        }
    }
    centres.truncate(k);
    radii.truncate(k);
    owners.truncate(k);
    filter
}

/// Seconds since the previous lap.
struct Lap(std::time::Instant);

impl Lap {
    fn lap(&mut self) -> f64 {
        let now = std::time::Instant::now();
        (now - std::mem::replace(&mut self.0, now)).as_secs_f64()
    }
}

/// The parts of the working set: k-means on the (normalised) diffusion map.
pub fn cluster_parts(map: &DiffusionMap, parts: usize, settings: &PartSettings) -> Vec<u32> {
    cluster_parts_on(&crate::cluster::Local, map, parts, settings)
}

/// [`cluster_parts`] with the k-means restarts split over the ranks of `comm`
/// ([`segment::cluster_map_on`]): the same labels on every rank.
pub fn cluster_parts_on(
    comm: &dyn Comm,
    map: &DiffusionMap,
    parts: usize,
    settings: &PartSettings,
) -> Vec<u32> {
    let spec = segment::ClusterSpec {
        parts,
        normalize: settings.normalize,
        restarts: settings.restarts,
        seed: settings.seed,
        min_part: settings.min_part,
    };
    segment::cluster_map_on(comm, &map.data, map.cols, &spec).labels
}

/// Reconstruct by parts (module docs) from the working `points` (oriented), their diffusion
/// `map`, the kernel `matrix` and the initial balls, in one process:
/// [`reconstruct_by_parts_on`] with [`crate::cluster::Local`].
///
/// # Errors
/// As [`reconstruct_by_parts_on`].
pub fn reconstruct_by_parts(
    cfg: &ReconstructConfig,
    settings: &PartSettings,
    points: &PointSet,
    map: &DiffusionMap,
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
) -> Result<(PartMesh, ReconstructReport)> {
    reconstruct_by_parts_on(
        &crate::cluster::Local,
        cfg,
        settings,
        points,
        map,
        matrix,
        initial,
    )
}

/// Reconstruct by parts on every rank of `comm` (issue 6): every rank must call it with the
/// same inputs, and every rank returns the same mesh and report (`step_seconds` aside), equal
/// byte for byte to the one-process result for any number of ranks. Split over the ranks:
/// the padding k-NN's query rows ([`split_knn`]), the DUB of the parts
/// ([`split_diffuse_in_parts`]) and the APSS projections of every refinement round
/// ([`super::refine_on`]) and the k-means restarts ([`cluster_parts_on`]); the isosurface
/// and the least-squares steps run on every rank (deterministic, so identical).
///
/// # Errors
/// [`Error::Numerical`] when no ball survives; chunk, isosurfacing and least-squares errors.
pub fn reconstruct_by_parts_on(
    comm: &dyn Comm,
    cfg: &ReconstructConfig,
    settings: &PartSettings,
    points: &PointSet,
    map: &DiffusionMap,
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
) -> Result<(PartMesh, ReconstructReport)> {
    let mut sink = MeshCollector::default();
    let report =
        reconstruct_by_parts_into(comm, cfg, settings, points, map, matrix, initial, &mut sink)?;
    Ok((
        PartMesh {
            mesh: sink.mesh,
            vertex_part: sink.parts,
            vertex_owner: sink.owners,
        },
        report,
    ))
}

/// As [`reconstruct_by_parts_on`], the mesh sent to `sink` as it is made instead of
/// returned: the Poisson surface a layer of cells at a time ([`super::stream`]), so that it is
/// never held whole; the union of balls' whole, after its refinement.
///
/// # Errors
/// As [`reconstruct_by_parts_on`], and the sink's.
#[allow(clippy::too_many_arguments)]
pub fn reconstruct_by_parts_into(
    comm: &dyn Comm,
    cfg: &ReconstructConfig,
    settings: &PartSettings,
    points: &PointSet,
    map: &DiffusionMap,
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
    sink: &mut dyn MeshSink,
) -> Result<ReconstructReport> {
    let n = points.len();
    if map.rows != n || initial.len() != n || matrix.n() as usize != n {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: format!(
                "inputs disagree: {n} working points, diffusion map of {} rows, kernel of {} \
                 rows, {} initial balls",
                map.rows,
                matrix.n(),
                initial.len()
            ),
        });
    }
    let mut seconds = StepSeconds::default();
    let mut clock = Lap(std::time::Instant::now());
    // Progress in steps: parts, padding, DUB, isosurface, then one per refinement round.
    let prog = crate::pipeline::progress::current();
    let rounds = match cfg.surface {
        Surface::Poisson => 0,
        Surface::Balls => cfg.refine_iterations as u64,
    };
    prog.set_total(4 + rounds, "steps");
    let labels = cluster_parts_on(comm, map, cfg.parts, settings);
    seconds.parts = clock.lap();
    prog.inc(1);
    let count = labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    let k = cfg.padding.min(n.saturating_sub(1));
    let knn = split_knn(comm, map, k);
    let members = pad_parts(&labels, count, &knn, k);
    drop(knn);
    seconds.padding = clock.lap();
    prog.inc(1);
    let balls = split_diffuse_in_parts(comm, matrix, initial, &members, settings.dub_t)?;
    seconds.dub = clock.lap();
    prog.inc(1);

    // The union of all balls of all parts; `owners[b]` = (part, working point) of ball b.
    let mut centres = vec![];
    let mut radii = vec![];
    let mut owners: Vec<(u32, u32)> = vec![];
    for (p, (m, bs)) in members.iter().zip(&balls).enumerate() {
        for (&i, b) in m.iter().zip(bs) {
            if let Some((c, r)) = *b {
                centres.push(c);
                radii.push(r);
                owners.push((p as u32, i));
            }
        }
    }
    if owners.is_empty() {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: "no DUB ball to reconstruct from".into(),
        });
    }
    let normals = points
        .normals
        .as_deref()
        .expect("working points are oriented");
    // Sample spacing of every working point: the distance to its sixth nearest neighbour in
    // the whole working set (a part's own points would overstate it at the part's border).
    let all_index = KnnIndex::build(&points.positions);
    let spacing_all = spacing(&points.positions, &all_index, SPACING_NEIGHBOURS);
    let filter = if cfg.empty_balls {
        empty_balls(
            &mut centres,
            &mut radii,
            &mut owners,
            &points.positions,
            normals,
            &spacing_all,
            &all_index,
        )
    } else {
        BallFilter::default()
    };
    if owners.is_empty() {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: "no DUB ball is inside the data (reconstruct.empty_balls)".into(),
        });
    }
    let diag = points.bbox().map(|b| b.diagonal()).unwrap_or(1.0);
    let h = cfg.voxel * diag;
    let union = BallUnion::new(&centres, &radii, 2.0 * h)?;
    let (cleanup, supported, refine_seconds, poisson, stats) = match cfg.surface {
        Surface::Poisson => {
            let (indicator, report) = poisson_surface(
                cfg,
                &settings.viewpoints,
                settings.cloud,
                points,
                normals,
                &spacing_all,
                &all_index,
                &union,
                (&centres, &radii, &owners),
                (diag, h),
                settings.grid_bytes,
            )?;
            // Each vertex belongs to its nearest working point (its owner) and that point's
            // part.
            let owner_of = |v: Vec3| {
                let o = all_index.nearest(v).0;
                (o, labels[o as usize])
            };
            let start = std::time::Instant::now();
            let (cleanup, stats) = stream_surface(&indicator, cfg.min_component, &owner_of, sink)?;
            seconds.write = start.elapsed().as_secs_f64();
            prog.inc(1);
            (cleanup, vec![], 0.0, Some(report), stats)
        }
        Surface::Balls => {
            let BuiltSurface {
                mesh,
                vertex_part,
                vertex_owner,
                cleanup,
                supported,
                refine_seconds,
            } = balls_surface(
                comm,
                cfg,
                points,
                normals,
                &spacing_all,
                all_index,
                &union,
                &owners,
                &members,
                diag,
                h,
                &prog,
            )?;
            let start = std::time::Instant::now();
            let stats = write_mesh(&mesh, &vertex_part, &vertex_owner, sink)?;
            seconds.write = start.elapsed().as_secs_f64();
            (cleanup, supported, refine_seconds, None, stats)
        }
    };
    seconds.isosurface = clock.lap() - refine_seconds;
    seconds.refine = refine_seconds;
    let vertices = stats.vertices.max(1) as f64;

    Ok(ReconstructReport {
        parts: count,
        part_sizes: (0..count)
            .map(|p| labels.iter().filter(|&&l| l as usize == p).count())
            .collect(),
        padded_sizes: members.iter().map(Vec::len).collect(),
        balls: owners.len(),
        h,
        ball_filter: filter,
        cleanup,
        refine_supported: supported.iter().map(|&c| c as f64 / vertices).collect(),
        poisson,
        mesh: stats,
        step_seconds: seconds,
    })
}

/// A surface with each vertex's part and owner, and what making it reported.
struct BuiltSurface {
    mesh: Mesh,
    vertex_part: Vec<u32>,
    vertex_owner: Vec<u32>,
    cleanup: CleanupReport,
    /// Supported vertices every refinement round.
    supported: Vec<usize>,
    refine_seconds: f64,
}

/// The boundary the solve uses: `"auto"` is the far domain (`far`) when the prior is wanted
/// but no view is known to rule its balls out (`no_view`), unless the grid is solved by tiles
/// (whose edges are held); the box otherwise.
fn resolve_boundary(asked: PoissonBoundary, no_view: bool, tiled: bool, far: Boundary) -> Boundary {
    match asked {
        PoissonBoundary::Far => far,
        PoissonBoundary::Box => Boundary::Box,
        PoissonBoundary::Auto if no_view && !tiled => far,
        PoissonBoundary::Auto => Boundary::Box,
    }
}

/// Cells between a flat cut's plane and the nodes pulled to 0 beyond it.
const CUT_MARGIN_CELLS: f64 = 4.0;

/// What the Poisson solve did (`surface = "poisson"`).
#[derive(Debug, Clone, Serialize)]
pub struct PoissonReport {
    /// Grid cells per axis.
    pub cells: [usize; 3],
    /// Conjugate-gradient iterations.
    pub iterations: usize,
    /// True relative residual reached.
    pub relative_residual: f64,
    /// The indicator's level the surface was extracted at.
    pub level: f64,
    /// Balls trusted as inside (of `balls`).
    pub trusted_balls: usize,
    /// Lines of sight (`reconstruct.free_space`): `"given"` (scanner positions), `"estimated"`
    /// (one view from the normals), `"none"` (no view known: the prior was not used), `"off"`
    /// (balls trusted on their contacts) or `"unused"` (no prior).
    pub views: &'static str,
    /// Scanner positions the lines of sight came from.
    pub view_count: usize,
    /// Balls the contact test trusted that a view saw empty.
    pub balls_seen_empty: usize,
    /// Oriented points the solve fitted: `"full"` (the input cloud, merged per half cell) or
    /// `"working"`.
    pub fitted: &'static str,
    /// How many (after merging).
    pub fitted_points: usize,
    /// `"far"` or `"box"` (`reconstruct.poisson_boundary`).
    pub boundary: &'static str,
    /// Grid nodes outside the trusted balls left to the fit: near the data, and with
    /// `poisson_shadow = "free"` in the scan's shadow.
    pub unpulled_nodes: usize,
    /// Flat open sides that bounded the far domain's closure (`reconstruct.poisson_cuts`).
    pub flat_cuts: usize,
    /// What joining the pieces did (`reconstruct.poisson_join`; absent when off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub join: Option<JoinReport>,
    /// What opening the thin handles did (`reconstruct.poisson_handles`; absent when off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub handles: Option<HandleReport>,
    /// How the solve was tiled (`reconstruct.poisson_tile`; absent when the grid was solved
    /// whole).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiles: Option<super::tiles::TileReport>,
}

/// `surface = "poisson"`: screened Poisson on the oriented working points with the union of
/// balls as the inside's prior ([`super::poisson`]), its pieces joined and its thin handles
/// opened: the indicator the surface is streamed from ([`super::stream`]).
#[allow(clippy::too_many_arguments)]
fn poisson_surface(
    cfg: &ReconstructConfig,
    viewpoints: &[Vec3],
    cloud: Option<&PointSet>,
    points: &PointSet,
    normals: &[Vec3],
    spacing_all: &[f64],
    all_index: &KnnIndex,
    union: &BallUnion,
    (centres, radii, owners): (&[Vec3], &[f64], &[(u32, u32)]),
    (diag, h): (f64, f64),
    grid_bytes: u64,
) -> Result<(poisson::Indicator, PoissonReport)> {
    // The points the solve fits: the whole cloud merged per half cell (its own detail, and
    // the noise averaged over all its points), or the working set.
    let full = match (cfg.poisson_points, cloud) {
        (PoissonPoints::Full, Some(c)) => {
            let cn = c.normals.as_deref().ok_or_else(|| Error::Numerical {
                stage: "reconstruct".into(),
                reason: "the input cloud has no normals".into(),
            })?;
            if c.origin != points.origin {
                return Err(Error::Numerical {
                    stage: "reconstruct".into(),
                    reason: "the cloud and the working points are in different frames".into(),
                });
            }
            let anchor = points.bbox().map_or([0.0; 3], |b| b.min);
            let (bp, bn) = poisson::bin_oriented(&c.positions, cn, anchor, 0.5 * h);
            let index = KnnIndex::build(&bp);
            let sp = spacing(&bp, &index, SPACING_NEIGHBOURS);
            Some((bp, bn, sp))
        }
        _ => None,
    };
    let (fit_points, fit_normals, fit_spacing): (&[Vec3], &[Vec3], &[f64]) = match &full {
        Some((p, n, s)) => (p, n, s),
        None => (&points.positions[..], normals, spacing_all),
    };
    let (plo, phi) = match crate::data::point_set::Aabb::of(fit_points) {
        Some(b) => (b.min, b.max),
        None => {
            return Err(Error::Numerical {
                stage: "reconstruct".into(),
                reason: "no working points".into(),
            })
        }
    };
    let mut params = PoissonParams {
        screening: cfg.poisson_screening,
        prior_cells: cfg.poisson_prior,
        max_balance: cfg.poisson_trust,
        boundary: Boundary::Box,
        ..Default::default()
    };
    let far = Boundary::Far {
        centre: std::array::from_fn(|a| 0.5 * (plo[a] + phi[a])),
    };
    // Lines of sight: a ball the scanner saw empty is not inside, whatever its contacts say;
    // without any view nothing can rule a ball out, and the prior is not used
    // (docs/reconstruction.md, "Lines of sight").
    let sight = (params.prior_cells > 0.0 && cfg.free_space == FreeSpaceMode::Auto)
        .then(|| FreeSpace::new(viewpoints, &points.positions, normals, spacing_all));
    let views = match &sight {
        None if params.prior_cells <= 0.0 => "unused",
        None => "off",
        Some(f) if f.views().is_empty() => "none",
        Some(f) if f.estimated => "estimated",
        Some(_) => "given",
    };
    // Without any view nothing could rule a ball out: no prior then (with `free_space = "off"`
    // there is no sight, and the contacts alone decide).
    let prior_on = params.prior_cells > 0.0 && sight.as_ref().is_none_or(|f| !f.views().is_empty());
    if params.prior_cells > 0.0 && !prior_on {
        tracing::info!(
            "reconstruct: no scanner position is known and the normals face more than one \
             way, so no line of sight can rule a ball out: the Poisson prior is not used \
             (set normals.viewpoints, or reconstruct.free_space = \"off\")"
        );
    }
    // Trusted balls: those whose contacts are not all on one side, and (with
    // `poisson_reach`) not bigger than the bound: nothing but the data could say how deep the
    // shape goes behind a ball that only touches one side of the scan. Of those, a view must
    // not have seen the ball empty.
    let mut balls_seen_empty = 0;
    let trusted = if prior_on {
        let eps: Vec<f64> = owners.iter().map(|o| spacing_all[o.1 as usize]).collect();
        let balance = poisson::contact_balance(centres, radii, &eps, all_index);
        let bound = cfg.poisson_reach.map_or(f64::INFINITY, |f| f * diag);
        // Per ball: (trusted on its contacts, and if so seen empty by a view).
        let verdicts: Vec<(bool, bool)> = centres
            .par_iter()
            .zip(radii)
            .zip(&balance)
            .map(|((c, r), b)| {
                let contacts = *b <= params.max_balance && *r <= bound;
                let seen = contacts && sight.as_ref().is_some_and(|f| f.ball_seen_empty(*c, *r));
                (contacts, seen)
            })
            .collect();
        balls_seen_empty = verdicts.iter().filter(|v| v.1).count();
        let (tc, tr): (Vec<Vec3>, Vec<f64>) = centres
            .iter()
            .zip(radii)
            .zip(&verdicts)
            .filter(|(_, &(contacts, seen))| contacts && !seen)
            .map(|((c, r), _)| (*c, *r))
            .unzip();
        Some(BallUnion::new(&tc, &tr, union.reach())?)
    } else {
        None
    };
    // The box holds the points and the trusted balls; the Dirichlet layer sits a twentieth
    // of the points' largest extent beyond it (PoissonRecon's 1.1 box scale).
    let (mut lo, mut hi) = (plo, phi);
    if let Some((ulo, uhi)) = trusted.as_ref().and_then(|t| t.bounds()) {
        for a in 0..3 {
            lo[a] = lo[a].min(ulo[a]);
            hi[a] = hi[a].max(uhi[a]);
        }
    }
    let extent = (0..3).map(|a| phi[a] - plo[a]).fold(0.0, f64::max);
    let grid = poisson::grid_around(lo, hi, h, 0.05 * extent + 2.0 * h)?;
    // The area a point stands for: its spacing is the radius of the disc holding its
    // SPACING_NEIGHBOURS nearest neighbours.
    let areas: Vec<f64> = fit_spacing
        .iter()
        .map(|s| std::f64::consts::PI * s * s / SPACING_NEIGHBOURS as f64)
        .collect();
    // Outside the trusted balls, only space a view saw empty is known to be outside; the
    // scan's shadow is left to the fit (`poisson_shadow`, docs/reconstruction.md).
    let seen = |x: Vec3| sight.as_ref().is_some_and(|f| f.sees_empty(x));
    let shadow_free = cfg.poisson_shadow == PoissonShadow::Free
        && sight.as_ref().is_some_and(|f| !f.views().is_empty());
    let seen_empty: Option<&(dyn Fn(Vec3) -> bool + Sync)> = shadow_free.then_some(&seen);
    let nodes = grid.nodes().iter().product::<usize>();
    let tiling = super::plan_tiling(cfg.poisson_tile, nodes, fit_points.len(), grid_bytes);
    // Where no view is known, nothing but the boundary shapes a hole: the far domain closes
    // it as the data around it curve, flat cuts bounding it; with views the prior shapes the
    // unseen side, and the box keeps the shadow it leaves free from bulging (docs).
    let no_view = params.prior_cells > 0.0 && !prior_on;
    params.boundary = resolve_boundary(cfg.poisson_boundary, no_view, tiling.is_some(), far);
    // A flat open side (a base the object stood on) bounds the far domain's closure
    // (`poisson_cuts`, docs/reconstruction.md); the box already holds such a side flat.
    let cuts = if cfg.poisson_cuts
        && params.prior_cells > 0.0
        && matches!(params.boundary, Boundary::Far { .. })
    {
        let mut sorted = fit_spacing.to_vec();
        sorted.sort_by(f64::total_cmp);
        let typical = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        super::cuts::flat_cuts(fit_points, fit_normals, typical, &Default::default())
    } else {
        Vec::new()
    };
    let prior_on = |g: &super::isosurface::IsoGrid, q: &PoissonParams| {
        let prior = trusted
            .as_ref()
            .map(|t| poisson::ball_prior(g, t, &points.positions, spacing_all, q, seen_empty));
        if cuts.is_empty() {
            return prior;
        }
        // Four cells clear of the plane: at two the pull flattened the real 4-view bunny's
        // base rim (0.21 % against 0.20), at eight the base domed again (0.33).
        let margin = CUT_MARGIN_CELLS * g.h;
        let beta = 1.0 / (q.prior_cells * q.prior_cells);
        let beyond = |x: Vec3| super::cuts::beyond(&cuts, x, margin);
        Some(poisson::pull_outside(g, prior, beta, &beyond))
    };
    if tiling.is_some() && params.boundary != Boundary::Box {
        return Err(Error::config(
            "reconstruct.poisson_tile",
            format!(
                "the grid of {nodes} nodes needs {} MiB solved whole, more than the {} MiB the \
                 memory budget gives it, and tiles need reconstruct.poisson_boundary = \"box\"",
                super::poisson_min_bytes(nodes, fit_points.len()) >> 20,
                grid_bytes >> 20
            ),
        ));
    }
    let (mut indicator, shadow_nodes, tiles) = match tiling {
        None => {
            let prior = prior_on(&grid, &params);
            // Without trusted balls a prior holds only the cuts' pull: nothing is "outside
            // the balls" to count.
            let shadow_nodes = match (&trusted, &prior) {
                (Some(_), Some(p)) => p.unpulled(),
                _ => 0,
            };
            let indicator = poisson::solve(
                &grid,
                fit_points,
                fit_normals,
                &areas,
                fit_spacing,
                prior.as_ref(),
                &params,
            )?;
            (indicator, shadow_nodes, None)
        }
        Some(tiling) => {
            let (indicator, report) = super::tiles::solve_tiled(
                &grid,
                (fit_points, fit_normals, &areas, fit_spacing),
                &prior_on,
                &params,
                tiling,
            )?;
            (indicator, report.unpulled, Some(report))
        }
    };
    // Pieces the scan saw but the fit closed on their own (a thin part seen from one side)
    // are joined to the body along the indicator's ridge (`poisson_join`, docs).
    let join = (cfg.poisson_join > 0).then(|| {
        let params = JoinParams {
            min_points: cfg.poisson_join,
            ..JoinParams::default()
        };
        join_pieces(&mut indicator, fit_points, &params)
    });
    // Bridges where two parts come closer than the grid separates are opened (docs).
    let handles = (cfg.poisson_handles > 0.0).then(|| {
        let depth = cfg.poisson_handles * indicator.iso;
        open_thin_handles(&mut indicator, depth)
    });
    let fitted = if full.is_some() { "full" } else { "working" };
    let fitted_points = fit_points.len();
    drop(full);
    let report = PoissonReport {
        cells: grid.cells,
        iterations: indicator.iterations,
        relative_residual: indicator.residual,
        level: indicator.iso,
        trusted_balls: trusted.as_ref().map_or(0, |t| t.len()),
        views,
        view_count: sight.as_ref().map_or(0, |f| f.views().len()),
        balls_seen_empty,
        fitted,
        fitted_points,
        boundary: match params.boundary {
            Boundary::Far { .. } => "far",
            Boundary::Box => "box",
        },
        unpulled_nodes: shadow_nodes,
        flat_cuts: cuts.len(),
        join,
        handles,
        tiles,
    };
    Ok((indicator, report))
}

/// `surface = "balls"`: the union of balls isosurfaced, cleaned, then refined onto each
/// vertex's own padded part (paper §5.3 with the support gate).
#[allow(clippy::too_many_arguments)]
fn balls_surface(
    comm: &dyn Comm,
    cfg: &ReconstructConfig,
    points: &PointSet,
    normals: &[Vec3],
    spacing_all: &[f64],
    all_index: KnnIndex,
    union: &BallUnion,
    owners: &[(u32, u32)],
    members: &[Vec<u32>],
    diag: f64,
    h: f64,
    prog: &crate::pipeline::progress::StageProgress,
) -> Result<BuiltSurface> {
    let (lo, hi) = union.bounds().expect("non-empty union");
    let mesh = extract_batched(
        &|xs: &[Vec3], out: &mut [f64]| union.values(xs, out),
        lo,
        hi,
        h,
        DEFAULT_TILE_CELLS,
    )?;
    let (mesh, cleanup) = drop_small_components(&mesh, cfg.min_component);
    prog.inc(1);
    let clock = std::time::Instant::now();
    let owner_of = |v: Vec3| {
        union
            .value_and_ball(v)
            .1
            .map(|b| owners[b as usize])
            .unwrap_or(owners[0])
    };
    // Owners are decided on the isosurface, where every vertex is within reach of its ball;
    // refinement keeps the connectivity, so they carry over.
    let (vertex_part, vertex_owner): (Vec<u32>, Vec<u32>) =
        mesh.vertices.iter().map(|&v| owner_of(v)).unzip();

    drop(all_index);
    let part_points: Vec<PartPoints> = members
        .par_iter()
        .map(|m| {
            let pos: Vec<Vec3> = m.iter().map(|&i| points.positions[i as usize]).collect();
            let nor: Vec<Vec3> = m.iter().map(|&i| normals[i as usize]).collect();
            let spacing = m.iter().map(|&i| spacing_all[i as usize]).collect();
            let index = KnnIndex::build(&pos);
            (pos, nor, index, spacing)
        })
        .collect();
    let apss = ApssParams::default();
    let gate = if cfg.refine_support == 0.0 {
        SupportGate::OPEN
    } else {
        SupportGate {
            support: cfg.refine_support,
            max_move: cfg.refine_max_move * diag,
            min_cos: SUPPORT_MIN_COS,
        }
    };
    let project = |vi: usize, x: Vec3, n: Vec3| {
        let (pos, nor, index, spacing) = &part_points[vertex_part[vi] as usize];
        project_supported(pos, nor, index, spacing, x, n, &apss, &gate)
    };
    let params = RefineParams {
        ls: LsMeshParams {
            weight: cfg.refine_weight,
            // Positions to 1e-8 of their scale are plenty for a mesh, and the weak weights of
            // unsupported vertices make tighter solves slow.
            tolerance: REFINE_TOLERANCE,
            ..Default::default()
        },
        free_weight: if cfg.refine_support == 0.0 {
            cfg.refine_weight
        } else {
            cfg.refine_free_weight
        },
        free_detail: cfg.refine_free_detail,
    };
    let (mesh, refined) = refine_on(comm, &mesh, &project, cfg.refine_iterations, &params)?;
    prog.inc(cfg.refine_iterations as u64);
    Ok(BuiltSurface {
        mesh,
        vertex_part,
        vertex_owner,
        cleanup,
        supported: refined.supported,
        refine_seconds: clock.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::matrix::from_dense_for_tests;
    use crate::stages::dub;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn auto_is_far_only_without_a_view_and_untiled() {
        let far = Boundary::Far {
            centre: [1.0, 2.0, 3.0],
        };
        for no_view in [false, true] {
            for tiled in [false, true] {
                let got = |asked| resolve_boundary(asked, no_view, tiled, far);
                assert_eq!(got(PoissonBoundary::Far), far);
                assert_eq!(got(PoissonBoundary::Box), Boundary::Box);
                let want = if no_view && !tiled {
                    far
                } else {
                    Boundary::Box
                };
                assert_eq!(
                    got(PoissonBoundary::Auto),
                    want,
                    "no view {no_view}, tiled {tiled}"
                );
            }
        }
    }

    fn random_map(rng: &mut ChaCha8Rng, rows: usize, cols: usize, distinct: usize) -> DiffusionMap {
        // `distinct` prototype rows repeated: plenty of exact ties.
        let protos: Vec<Vec<f64>> = (0..distinct)
            .map(|_| {
                (0..cols)
                    .map(|c| rng.random_range(-1.0..1.0) / (1 + c) as f64)
                    .collect()
            })
            .collect();
        let data = (0..rows)
            .flat_map(|_| protos[rng.random_range(0..distinct)].clone())
            .collect();
        DiffusionMap {
            rows,
            cols,
            t: 1.0,
            data,
        }
    }

    /// Plain k-NN: every distance, sorted by (distance, index).
    fn knn_brute(map: &DiffusionMap, k: usize) -> Vec<u32> {
        let mut out = vec![];
        for i in 0..map.rows {
            let mut d: Vec<(f64, u32)> = (0..map.rows)
                .filter(|&j| j != i)
                .map(|j| {
                    let d = map
                        .row(i)
                        .iter()
                        .zip(map.row(j))
                        .map(|(a, b)| (a - b) * (a - b));
                    (d.sum::<f64>(), j as u32)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            out.extend(d.iter().take(k).map(|&(_, j)| j));
        }
        out
    }

    /// The previous implementation: every pair, columns by variance, early exit. The k-d
    /// tree must agree with it exactly (same summation order, so bit for bit).
    fn knn_early_exit(map: &DiffusionMap, k: usize) -> Vec<u32> {
        let n = map.rows;
        let k = k.min(n.saturating_sub(1));
        let order = columns_by_variance(map);
        let data: Vec<f64> = (0..n)
            .flat_map(|i| order.iter().map(move |&c| map.data[i * map.cols + c]))
            .collect();
        let cols = map.cols;
        let mut out = vec![];
        for i in 0..n {
            let q = &data[i * cols..(i + 1) * cols];
            let mut best: Vec<(f64, u32)> = vec![];
            for j in (0..n).filter(|&j| j != i) {
                let bound = if best.len() == k {
                    best[k - 1].0
                } else {
                    f64::INFINITY
                };
                let row = &data[j * cols..(j + 1) * cols];
                let d: f64 = q
                    .iter()
                    .zip(row)
                    .fold(0.0, |d, (a, b)| d + (a - b) * (a - b));
                if best.len() == k && d >= bound {
                    continue;
                }
                let at = best.partition_point(|&(bd, _)| bd <= d);
                best.insert(at, (d, j as u32));
                best.truncate(k);
            }
            out.extend(best.into_iter().map(|(_, j)| j));
        }
        out
    }

    /// A map like a real one: column c scaled by `decay^c`, clustered around a few
    /// prototypes (with exact duplicates).
    fn decaying_map(rng: &mut ChaCha8Rng, rows: usize, cols: usize, decay: f64) -> DiffusionMap {
        let protos: Vec<Vec<f64>> = (0..6)
            .map(|_| (0..cols).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let data = (0..rows)
            .flat_map(|_| {
                let p = protos[rng.random_range(0..6)].clone();
                let dup = rng.random_bool(0.2);
                let noise: Vec<f64> = (0..cols).map(|_| rng.random_range(-0.3..0.3)).collect();
                (0..cols)
                    .map(move |c| (p[c] + if dup { 0.0 } else { noise[c] }) * decay.powi(c as i32))
                    .collect::<Vec<_>>()
            })
            .collect();
        DiffusionMap {
            rows,
            cols,
            t: 1.0,
            data,
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn kd_tree_knn_equals_all_pairs_on_decaying_maps(
            seed in 0u64..1000, rows in 2usize..400, cols in 1usize..40, k in 1usize..30,
            decay in 0.3f64..1.0,
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let map = decaying_map(&mut rng, rows, cols, decay);
            let k = k.min(rows - 1);
            let got = diffusion_knn(&map, k);
            prop_assert_eq!(&got, &knn_early_exit(&map, k));
            prop_assert_eq!(&got, &knn_brute(&map, k));
        }
    }

    #[test]
    fn empty_balls_equal_a_plain_nearest_point_rule() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let pts: Vec<Vec3> = (0..300)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let nrm: Vec<Vec3> = pts
            .iter()
            .map(|p| {
                let l = crate::data::point_set::norm(*p);
                p.map(|x| x / l)
            })
            .collect();
        let sp: Vec<f64> = (0..300).map(|_| rng.random_range(0.0..0.05)).collect();
        let mut centres: Vec<Vec3> = (0..500)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.2..1.2)))
            .collect();
        let mut radii: Vec<f64> = (0..500).map(|_| rng.random_range(0.0..0.5)).collect();
        let mut owners: Vec<(u32, u32)> = (0..500).map(|b| (b % 7, b)).collect();
        let want: Vec<(Vec3, f64, (u32, u32))> = (0..500)
            .filter_map(|b| {
                let c = centres[b];
                let j = (0..300)
                    .min_by(|&x, &y| {
                        crate::data::point_set::dist2(c, pts[x])
                            .total_cmp(&crate::data::point_set::dist2(c, pts[y]))
                    })
                    .unwrap();
                let out =
                    crate::data::point_set::dot(crate::data::point_set::sub(c, pts[j]), nrm[j]);
                let d = crate::data::point_set::dist2(c, pts[j]).sqrt();
                (out <= 0.0).then(|| (c, radii[b].min(d + sp[j]), owners[b]))
            })
            .collect();
        let index = KnnIndex::build(&pts);
        let f = empty_balls(
            &mut centres,
            &mut radii,
            &mut owners,
            &pts,
            &nrm,
            &sp,
            &index,
        );
        assert_eq!(f.outside, 500 - want.len());
        assert!(f.outside > 0 && f.clipped > 0);
        assert_eq!(centres.len(), want.len());
        for (k, (c, r, o)) in want.iter().enumerate() {
            assert_eq!((centres[k], owners[k]), (*c, *o));
            assert_eq!(radii[k], *r);
        }
    }

    #[test]
    fn knn_of_a_row_range_is_that_slice_of_all_rows() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let map = decaying_map(&mut rng, 300, 20, 0.7);
        let index = DiffusionKnn::new(&map);
        let all = index.query_rows(0..300, 7);
        assert_eq!(index.query_rows(40..95, 7), all[40 * 7..95 * 7]);
        let flat = DiffusionMap {
            rows: 5,
            cols: 0,
            t: 1.0,
            data: crate::data::Column::default(),
        };
        assert_eq!(diffusion_knn(&flat, 2), [1, 2, 0, 2, 0, 1, 0, 1, 0, 1]);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]
        #[test]
        fn early_exit_knn_equals_brute_force(
            seed in 0u64..1000, rows in 2usize..60, cols in 1usize..12, k in 1usize..30,
            distinct in 1usize..40,
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let map = random_map(&mut rng, rows, cols, distinct);
            let k = k.min(rows - 1);
            prop_assert_eq!(diffusion_knn(&map, k), knn_brute(&map, k));
        }
    }

    /// Plain DUB in one part: the dense kernel restricted to `members`, masked means.
    fn diffuse_part_dense(
        dense: &[Vec<f32>],
        initial: &[Option<(Vec3, f64)>],
        members: &[u32],
        t: usize,
    ) -> Vec<Option<(Vec3, f64)>> {
        let mut v: Vec<Option<[f64; 4]>> = members
            .iter()
            .map(|&i| initial[i as usize].map(|(c, r)| [c[0], c[1], c[2], r]))
            .collect();
        for _ in 0..t {
            v = members
                .iter()
                .enumerate()
                .map(|(a, &i)| {
                    let mut s = [0.0; 4];
                    let mut w = 0.0;
                    for (b, &j) in members.iter().enumerate() {
                        let m = dense[i as usize][j as usize] as f64;
                        if let (true, Some(x)) = (m != 0.0, v[b]) {
                            w += m;
                            (0..4).for_each(|q| s[q] += m * x[q]);
                        }
                    }
                    if w > 0.0 {
                        Some(s.map(|x| x / w))
                    } else {
                        v[a]
                    }
                })
                .collect();
        }
        v.into_iter()
            .map(|x| x.map(|x| ([x[0], x[1], x[2]], x[3])))
            .collect()
    }

    fn random_symmetric(rng: &mut ChaCha8Rng, n: usize, density: f64) -> Vec<Vec<f32>> {
        let mut d = vec![vec![0.0f32; n]; n];
        for i in 0..n {
            for j in i + 1..n {
                if rng.random_bool(density) {
                    let v = rng.random_range(0.01f32..1.0);
                    d[i][j] = v;
                    d[j][i] = v;
                }
            }
        }
        d
    }

    fn random_balls(rng: &mut ChaCha8Rng, n: usize) -> Vec<Option<(Vec3, f64)>> {
        (0..n)
            .map(|_| {
                rng.random_bool(0.8).then(|| {
                    let c = [rng.random(), rng.random(), rng.random()];
                    (c, rng.random_range(0.1..1.0))
                })
            })
            .collect()
    }

    fn close(a: &[Option<(Vec3, f64)>], b: &[Option<(Vec3, f64)>]) -> bool {
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| match (x, y) {
                (None, None) => true,
                (Some((c, r)), Some((d, s))) => {
                    (r - s).abs() < 1e-12 && (0..3).all(|q| (c[q] - d[q]).abs() < 1e-12)
                }
                _ => false,
            })
    }

    #[test]
    fn streamed_dub_in_parts_equals_dense_dub_of_each_restricted_kernel() {
        for seed in 0..8u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = 37;
            let dense = random_symmetric(&mut rng, n, 0.2);
            let dir = tempfile::tempdir().unwrap();
            let m = from_dense_for_tests(dir.path(), &dense, 5);
            let initial = random_balls(&mut rng, n);
            let labels: Vec<u32> = (0..n).map(|_| rng.random_range(0..4)).collect();
            let map = random_map(&mut rng, n, 5, n);
            let knn = diffusion_knn(&map, 3);
            let parts = pad_parts(&labels, 4, &knn, 3);
            let got = diffuse_in_parts(&m, &initial, &parts, 4).unwrap();
            for (p, members) in parts.iter().enumerate() {
                let want = diffuse_part_dense(&dense, &initial, members, 4);
                assert!(close(&got[p], &want), "seed {seed} part {p}");
            }
        }
    }

    #[test]
    fn one_part_holding_everything_is_whole_cloud_dub() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 41;
        let dense = random_symmetric(&mut rng, n, 0.15);
        let dir = tempfile::tempdir().unwrap();
        let m = from_dense_for_tests(dir.path(), &dense, 8);
        let initial = random_balls(&mut rng, n);
        let all: Vec<u32> = (0..n as u32).collect();
        let got = diffuse_in_parts(&m, &initial, &[all], 4).unwrap();
        let want = dub::diffuse_balls(&m, &initial, 4).unwrap();
        assert!(close(&got[0], &want));
    }

    /// An ellipsoid's points and normals, a Gaussian kernel between them, a diffusion-like
    /// map (decaying polynomial coordinates) and balls just inside the surface.
    fn ellipsoid_job(
        n: usize,
    ) -> (
        PointSet,
        DiffusionMap,
        Vec<Vec<f32>>,
        Vec<Option<(Vec3, f64)>>,
    ) {
        let axes = [1.0, 0.6, 0.4];
        let (mut pos, mut nor) = (vec![], vec![]);
        for u in crate::demo::fibonacci_sphere(n) {
            let p: Vec3 = std::array::from_fn(|d| axes[d] * u[d]);
            let g: Vec3 = std::array::from_fn(|d| u[d] / axes[d]);
            let l = crate::data::point_set::norm(g);
            pos.push(p);
            nor.push(g.map(|x| x / l));
        }
        let dense: Vec<Vec<f32>> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| {
                        let d2 = crate::data::point_set::dist2(pos[i], pos[j]);
                        if i != j && d2 < 0.09 {
                            (-d2 / 0.02).exp() as f32
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect();
        let data = pos
            .iter()
            .flat_map(|p| {
                [
                    p[0],
                    0.5 * p[1],
                    0.25 * p[2],
                    0.1 * p[0] * p[1],
                    0.05 * p[2] * p[2],
                ]
            })
            .collect();
        let map = DiffusionMap {
            rows: n,
            cols: 5,
            t: 1.0,
            data,
        };
        let balls = pos
            .iter()
            .zip(&nor)
            .map(|(p, m)| Some((std::array::from_fn(|d| p[d] - 0.2 * m[d]), 0.2)))
            .collect();
        let points = PointSet {
            positions: pos.into(),
            normals: Some(nor.into()),
            origin: [0.0; 3],
        };
        (points, map, dense, balls)
    }

    #[test]
    fn reconstruction_is_the_same_bytes_on_one_two_and_three_ranks() {
        let (points, map, dense, balls) = ellipsoid_job(400);
        let dir = tempfile::tempdir().unwrap();
        let matrix = from_dense_for_tests(dir.path(), &dense, 50);
        let cfg = ReconstructConfig {
            parts: 5,
            padding: 6,
            voxel: 0.04,
            refine_iterations: 2,
            ..Default::default()
        };
        let settings = PartSettings {
            normalize: Normalize::None,
            restarts: 2,
            seed: 3,
            min_part: 0.15,
            dub_t: 3,
            viewpoints: vec![],
            cloud: None,
            grid_bytes: u64::MAX,
        };
        let key = |(m, r): (PartMesh, ReconstructReport)| {
            let mut report = serde_json::to_value(&r).unwrap();
            report.as_object_mut().unwrap().remove("step_seconds");
            let bits: Vec<[u64; 3]> = m
                .mesh
                .vertices
                .iter()
                .map(|v| v.map(f64::to_bits))
                .collect();
            (bits, m.mesh.faces, m.vertex_part, m.vertex_owner, report)
        };
        let one =
            key(reconstruct_by_parts(&cfg, &settings, &points, &map, &matrix, &balls).unwrap());
        // Enough vertices and rows that every rank owns blocks.
        assert!(
            one.0.len() > 3 * crate::cluster::SPLIT_BLOCK,
            "{}",
            one.0.len()
        );
        assert!(one.4["closed_manifold"].as_bool().unwrap());
        for size in 1..=3 {
            let runs = crate::cluster::threads::run_ranks(size, |comm| {
                key(reconstruct_by_parts_on(
                    comm.as_ref(),
                    &cfg,
                    &settings,
                    &points,
                    &map,
                    &matrix,
                    &balls,
                )
                .unwrap())
            });
            for (rank, got) in runs.into_iter().enumerate() {
                assert!(got == one, "{size} ranks: rank {rank} differs");
            }
        }
    }

    #[test]
    fn split_knn_and_split_dub_equal_one_process() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 150;
        let dense = random_symmetric(&mut rng, n, 0.1);
        let dir = tempfile::tempdir().unwrap();
        let m = from_dense_for_tests(dir.path(), &dense, 16);
        let initial = random_balls(&mut rng, n);
        let map = decaying_map(&mut rng, n, 9, 0.6);
        let labels: Vec<u32> = (0..n).map(|_| rng.random_range(0..5)).collect();
        let knn = diffusion_knn(&map, 4);
        let parts = pad_parts(&labels, 5, &knn, 4);
        let want = diffuse_in_parts(&m, &initial, &parts, 3).unwrap();
        for size in 1..=3 {
            let runs = crate::cluster::threads::run_ranks(size, |comm| {
                (
                    split_knn(comm.as_ref(), &map, 4),
                    split_diffuse_in_parts(comm.as_ref(), &m, &initial, &parts, 3).unwrap(),
                )
            });
            for (k, b) in runs {
                assert_eq!(k, knn);
                assert_eq!(b, want);
            }
        }
    }

    #[test]
    fn padding_adds_exactly_the_other_parts_neighbours() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 50;
        let map = random_map(&mut rng, n, 4, n);
        let labels: Vec<u32> = (0..n).map(|i| (i % 3) as u32).collect();
        let k = 5;
        let knn = diffusion_knn(&map, k);
        let parts = pad_parts(&labels, 3, &knn, k);
        for (p, members) in parts.iter().enumerate() {
            assert!(members.windows(2).all(|w| w[0] < w[1]));
            let own: Vec<usize> = (0..n).filter(|&i| labels[i] as usize == p).collect();
            let mut want: Vec<u32> = own.iter().map(|&i| i as u32).collect();
            for &i in &own {
                want.extend_from_slice(&knn[i * k..(i + 1) * k]);
            }
            want.sort_unstable();
            want.dedup();
            assert_eq!(members, &want, "part {p}");
            assert!(members.len() > own.len(), "part {p} got no padding");
        }
    }
}
