//! Screened Poisson reconstruction on a regular grid, with the union of balls as a prior on
//! the inside: the surface step of `reconstruct.surface = "poisson"` (docs/reconstruction.md).
//!
//! # Why
//! Isosurfacing the union of balls gives a closed mesh whose seen side sits on the balls, not
//! on the points, and the least-squares refinement can only pull it part of the way. Screened
//! Poisson (Kazhdan & Hoppe 2013) fits an indicator function to the oriented points directly
//! and is what users compare against; on the unseen side it has nothing but smoothness and the
//! box's boundary to go on. The medial balls know more there: the inside of the union is
//! inside the shape. This module solves Poisson's problem with that knowledge as a soft prior,
//! so the seen side follows the points and the unseen side follows the balls.
//!
//! # The problem
//! Unknowns are the values `f_i` of an indicator (1 inside, 0 outside) at the nodes of an
//! [`IsoGrid`] of spacing `h`; the outermost node layer is held at 0 (a Dirichlet boundary,
//! which closes open scans instead of letting the surface run off the box). The solution
//! minimises, in units where a cell is 1,
//!
//! ```text
//! E(f) = Σ_edges (f_j − f_i − g_e)²  +  Σ_p α_p (f(p) − ½)²  +  Σ_nodes β_i (f_i − u_i)²
//! ```
//!
//! - `g_e = −Σ_p w_e(p) (n_p · e) a_p / h²`: the oriented normals `n_p`, each carrying the
//!   area `a_p` its point stands for, splatted trilinearly onto the midpoints of the grid
//!   edges along the edge direction `e` (the gradient of a 0/1 indicator is `−n δ_surface`);
//!   a column of edges crossing a sampled surface sums to −1.
//! - `f(p)` is the trilinear interpolant at point `p` and `α_p = α a_p / h²` the screening
//!   weight: a cell face's worth of points pulls the ½ level through them with weight `α`
//!   ([`PoissonParams::screening`], Kazhdan & Hoppe's point weight).
//! - `u_i` is 1 at nodes inside the union of balls and 0 outside; `β_i = 1/ℓ²` with `ℓ` the
//!   prior's length in cells ([`PoissonParams::prior_cells`]), except within
//!   [`PoissonParams::clear_cells`] (plus the point's spacing) of a data point, where the
//!   data alone decide. Where the data are missing the indicator relaxes to the balls' over a
//!   length of about `ℓ` cells.
//!
//! The normal equations `(DᵀD + Σ α_p w_p w_pᵀ + diag β) f = Dᵀg + ½ Σ α_p w_p + β u` are
//! symmetric positive definite and solved by conjugate gradients with a Jacobi
//! preconditioner, matrix-free: a seven-point stencil, a gather/scatter over the points, a
//! diagonal. Every reduction runs in fixed chunks in a fixed order and the scatter is
//! sequential, so the values do not depend on the thread count.
//!
//! The surface is the level of the indicator averaged over the points (weighted by `a_p`), as
//! in Kazhdan & Hoppe, extracted by [`super::isosurface`] on the same grid.

use rayon::prelude::*;

use super::isosurface::{extract_on_grid, IsoGrid, DEFAULT_TILE_CELLS};
use super::lsmesh::ordered_dot;
use super::union::BallUnion;
use crate::data::mesh::Mesh;
use crate::data::point_set::Vec3;
use crate::error::{Error, Result};

/// What holds the indicator at the edge of the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Boundary {
    /// The outermost node layer is held at 0 (PoissonRecon's Dirichlet boundary). With the
    /// box close around the data it pulls the surface in wherever the scan has a hole.
    Box,
    /// The indicator falls to 0 at infinity, not at the box: the outer layer is free and
    /// carries the energy of the space beyond it. The normal field has no net source (it is
    /// the gradient of an indicator), so far away the solution is a dipole decaying as `1/r²`
    /// from `centre`, and the layer's condition is that field's, `∂f/∂n = −2 (r̂·n) f / r`. A
    /// hole closes as it would in an unbounded domain.
    Far {
        /// Where the far field is centred: the middle of the data.
        centre: Vec3,
    },
}

/// Parameters of the solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoissonParams {
    /// Screening weight `α` of `f(p) = ½` per cell face of points (Kazhdan & Hoppe: 4).
    pub screening: f64,
    /// Length `ℓ` in cells over which the indicator relaxes to the union of balls where there
    /// are no data; 0 switches the prior off (plain screened Poisson, Dirichlet boundary).
    pub prior_cells: f64,
    /// No prior within this many cells, plus the point's own spacing, of a data point.
    pub clear_cells: f64,
    /// Balls whose [`contact_balance`] exceeds this are not trusted as inside (1 trusts
    /// every ball).
    pub max_balance: f64,
    /// Relative residual `‖b − Af‖ / ‖b‖` the solve stops at.
    pub tolerance: f64,
    /// Most conjugate-gradient iterations.
    pub max_iterations: usize,
    /// The condition at the grid's edge.
    pub boundary: Boundary,
}

impl Default for PoissonParams {
    fn default() -> Self {
        PoissonParams {
            screening: 4.0,
            prior_cells: 4.0,
            clear_cells: 2.0,
            max_balance: 1.0,
            tolerance: 1e-6,
            boundary: Boundary::Box,
            max_iterations: 4000,
        }
    }
}

/// The solved indicator on its grid.
#[derive(Debug, Clone)]
pub struct Indicator {
    /// The grid of the values; its outermost layer is the Dirichlet boundary.
    pub grid: IsoGrid,
    /// One value per node, `i + nx (j + ny k)`.
    pub values: Vec<f64>,
    /// The level the surface is extracted at (the indicator's mean over the points).
    pub iso: f64,
    /// Conjugate-gradient iterations taken.
    pub iterations: usize,
    /// True relative residual reached.
    pub residual: f64,
}

impl Indicator {
    /// The indicator whose value at every node of `grid` is `f` there, with level `iso`
    /// (no solve: for tests and for steps checked on a known field).
    pub fn from_fn(grid: IsoGrid, iso: f64, f: impl Fn(Vec3) -> f64) -> Indicator {
        let n = grid.nodes();
        let mut values = Vec::with_capacity(n.iter().product());
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    values.push(f(grid.node_position(i, j, k)));
                }
            }
        }
        Indicator {
            grid,
            values,
            iso,
            iterations: 0,
            residual: 0.0,
        }
    }
}

/// The prior: per node a weight `β_i` and a target `u_i`.
#[derive(Debug, Clone, PartialEq)]
pub struct NodePrior {
    /// `β_i` (0 where the data decide).
    pub weight: Vec<f64>,
    /// `u_i`: 1 inside the union of balls, 0 outside.
    pub target: Vec<f64>,
}

impl NodePrior {
    /// Nodes left to the fit outside the trusted balls (weight 0, target 0).
    pub fn unpulled(&self) -> usize {
        self.weight
            .iter()
            .zip(&self.target)
            .filter(|(w, t)| **w == 0.0 && **t == 0.0)
            .count()
    }
}

/// The grid of spacing `h` around `[lo, hi]`, grown on every side by `margin` (a length) and
/// at least two cells, so that the Dirichlet layer stays clear of the data.
///
/// # Errors
/// As [`IsoGrid::new`].
pub fn grid_around(lo: Vec3, hi: Vec3, h: f64, margin: f64) -> Result<IsoGrid> {
    let m = margin.max(0.0);
    let grid = IsoGrid::new(
        [lo[0] - m, lo[1] - m, lo[2] - m],
        [hi[0] + m, hi[1] + m, hi[2] + m],
        h,
    )?;
    Ok(grid)
}

/// The oriented points `(positions, normals)` merged per bin: bins are cubes of side `bin`
/// on the lattice through `origin`, split by the normal's dominant axis and sign (so the two
/// sides of a sheet thinner than a bin stay apart). Each bin gives the mean position of its
/// points and their mean normal, normalised; bins come in the order their first point does.
///
/// A dense cloud puts many points in one grid cell, where the solve could not tell them apart
/// anyway; merged at half a cell, the full cloud's detail and noise averaging reach the solve
/// at a cost bounded by the surface's area in cells, not by the point count.
pub fn bin_oriented(
    positions: &[Vec3],
    normals: &[Vec3],
    origin: Vec3,
    bin: f64,
) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut slot: std::collections::HashMap<[i64; 4], usize> = Default::default();
    let mut sums: Vec<(Vec3, Vec3, usize)> = vec![];
    for (p, n) in positions.iter().zip(normals) {
        let axis = (0..3)
            .max_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
            .expect("three axes");
        let side = 2 * axis as i64 + i64::from(n[axis] < 0.0);
        let key = [
            ((p[0] - origin[0]) / bin).floor() as i64,
            ((p[1] - origin[1]) / bin).floor() as i64,
            ((p[2] - origin[2]) / bin).floor() as i64,
            side,
        ];
        let at = *slot.entry(key).or_insert_with(|| {
            sums.push(([0.0; 3], [0.0; 3], 0));
            sums.len() - 1
        });
        let (sp, sn, c) = &mut sums[at];
        for a in 0..3 {
            sp[a] += p[a];
            sn[a] += n[a];
        }
        *c += 1;
    }
    // Normals sharing a dominant axis and sign sum to at least `c/√3` along it: never 0.
    sums.into_iter()
        .map(|(sp, sn, c)| {
            let len = (sn[0] * sn[0] + sn[1] * sn[1] + sn[2] * sn[2]).sqrt();
            (sp.map(|v| v / c as f64), sn.map(|v| v / len))
        })
        .unzip()
}

/// Node count of `grid`.
fn node_count(grid: &IsoGrid) -> usize {
    let n = grid.nodes();
    n[0] * n[1] * n[2]
}

pub(super) fn is_boundary(grid: &IsoGrid, i: usize, j: usize, k: usize) -> bool {
    i == 0 || j == 0 || k == 0 || i == grid.cells[0] || j == grid.cells[1] || k == grid.cells[2]
}

impl Boundary {
    /// Whether node `(i, j, k)` is held at 0 rather than solved for.
    fn fixed(&self, grid: &IsoGrid, i: usize, j: usize, k: usize) -> bool {
        matches!(self, Boundary::Box) && is_boundary(grid, i, j, k)
    }

    /// The far-field weight `c` of node `(i, j, k)` (its energy term is `c f²`, in cell
    /// units): for each face of the box the node lies on, `2 max(0, r̂·n) / r` with `r` the
    /// node's distance from the centre in cells. Outside the box a field `f ∝ 1/r²` has the
    /// energy `∫|∇f|² = −∮ f ∂f/∂n dA = ∮ 2 (r̂·n)/r f² dA`; one cell of area per node and
    /// face. 0 off the outer layer and for [`Boundary::Box`].
    fn far_weight(&self, grid: &IsoGrid, i: usize, j: usize, k: usize) -> f64 {
        let Boundary::Far { centre } = self else {
            return 0.0;
        };
        if !is_boundary(grid, i, j, k) {
            return 0.0;
        }
        let x = grid.node_position(i, j, k);
        let r: Vec3 = std::array::from_fn(|a| (x[a] - centre[a]) / grid.h);
        let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        if len == 0.0 {
            return 0.0;
        }
        let idx = [i, j, k];
        let mut c = 0.0;
        for a in 0..3 {
            if idx[a] == 0 {
                c += (-r[a] / len).max(0.0);
            }
            if idx[a] == grid.cells[a] {
                c += (r[a] / len).max(0.0);
            }
        }
        2.0 * c / len
    }
}

/// Trilinear stencil of `x` on the lattice `origin + h·(i + shift)`, `i ∈ [0, nodes)` per
/// axis: eight (node, weight) pairs, weights summing to 1 (the point is clamped into the
/// lattice's box).
pub(super) fn trilinear(grid: &IsoGrid, shift: Vec3, x: Vec3) -> [(usize, f64); 8] {
    let n = grid.nodes();
    let mut base = [0usize; 3];
    let mut t = [0.0; 3];
    for a in 0..3 {
        let u = (x[a] - grid.origin[a]) / grid.h - shift[a];
        let top = n[a].saturating_sub(2) as f64;
        let i0 = u.floor().clamp(0.0, top);
        base[a] = i0 as usize;
        t[a] = (u - i0).clamp(0.0, 1.0);
    }
    std::array::from_fn(|c| {
        let (dx, dy, dz) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
        let w = [dx, dy, dz]
            .iter()
            .enumerate()
            .map(|(a, &d)| if d == 1 { t[a] } else { 1.0 - t[a] })
            .product::<f64>();
        let (i, j, k) = (base[0] + dx, base[1] + dy, base[2] + dz);
        (i + n[0] * (j + n[1] * k), w)
    })
}

/// How one-sided each ball's contacts are: `|mean_j (x_j − c) / |x_j − c||` over the points
/// `x_j` within `r + eps` of the centre `c` (1: every contact in one direction, as for a big
/// ball tangent to one side of a scan; near 0: contacts all around, as for a ball inside a
/// sampled tube). A ball without contacts counts as 1. The contacts are summed sorted by
/// distance, so the value does not depend on the thread count.
pub fn contact_balance(
    centres: &[Vec3],
    radii: &[f64],
    eps: &[f64],
    index: &crate::spatial::KnnIndex,
) -> Vec<f64> {
    let points = index.points();
    centres
        .par_iter()
        .zip(radii)
        .zip(eps)
        .map(|((c, r), e)| {
            let reach = r + e;
            let mut sum = [0.0; 3];
            let mut count = 0usize;
            for (j, d2) in index.within(*c, reach * reach) {
                let d = d2.sqrt();
                if d > 0.0 {
                    let x = points[j as usize];
                    for a in 0..3 {
                        sum[a] += (x[a] - c[a]) / d;
                    }
                    count += 1;
                }
            }
            if count == 0 {
                1.0
            } else {
                (sum.iter().map(|v| v * v).sum::<f64>()).sqrt() / count as f64
            }
        })
        .collect()
}

/// The prior on `grid` of the trusted balls `trusted`: target 1 at nodes inside one, 0
/// elsewhere, weight `1/ℓ²` except near the data (`params.clear_cells·h` plus the point's
/// `spacing`), where the fit alone decides. An untrusted ball counts as outside: where the
/// data do not say otherwise the indicator falls to 0 there, as it would without a prior.
///
/// With `seen_empty` (the lines of sight), the pull to 0 is kept only at nodes a view saw
/// empty: outside the trusted balls and in the shadow of the scan nothing is known, and the
/// fit decides there too (weight 0).
pub fn ball_prior(
    grid: &IsoGrid,
    trusted: &BallUnion,
    points: &[Vec3],
    spacing: &[f64],
    params: &PoissonParams,
    seen_empty: Option<&(dyn Fn(Vec3) -> bool + Sync)>,
) -> NodePrior {
    let n = grid.nodes();
    let count = node_count(grid);
    let beta = if params.prior_cells > 0.0 {
        1.0 / (params.prior_cells * params.prior_cells)
    } else {
        0.0
    };
    let mut target = vec![0.0; count];
    let mut weight = vec![beta; count];
    target
        .par_chunks_mut(n[0])
        .zip(weight.par_chunks_mut(n[0]))
        .enumerate()
        .for_each(|(row, (target, weight))| {
            let (j, k) = (row % n[1], row / n[1]);
            let xs: Vec<Vec3> = (0..n[0]).map(|i| grid.node_position(i, j, k)).collect();
            let mut v = vec![0.0; n[0]];
            trusted.values(&xs, &mut v);
            for (((t, w), v), x) in target.iter_mut().zip(weight).zip(v).zip(&xs) {
                *t = if v < 0.0 { 1.0 } else { 0.0 };
                if *t == 0.0 && seen_empty.is_some_and(|seen| !seen(*x)) {
                    *w = 0.0;
                }
            }
        });
    if beta > 0.0 {
        // Clear the nodes near each point (a box walk per point; sequential and cheap).
        for (p, s) in points.iter().zip(spacing) {
            let r = params.clear_cells * grid.h + s;
            let mut lo = [0usize; 3];
            let mut hi = [0usize; 3];
            for a in 0..3 {
                let u0 = ((p[a] - r - grid.origin[a]) / grid.h).ceil().max(0.0);
                let u1 = ((p[a] + r - grid.origin[a]) / grid.h).floor();
                lo[a] = u0 as usize;
                hi[a] = (u1.max(0.0) as usize).min(n[a] - 1);
            }
            for k in lo[2]..=hi[2] {
                for j in lo[1]..=hi[1] {
                    for i in lo[0]..=hi[0] {
                        let x = grid.node_position(i, j, k);
                        let d2: f64 = (0..3).map(|a| (x[a] - p[a]) * (x[a] - p[a])).sum();
                        if d2 <= r * r {
                            weight[i + n[0] * (j + n[1] * k)] = 0.0;
                        }
                    }
                }
            }
        }
    } else {
        weight.iter_mut().for_each(|w| *w = 0.0);
    }
    NodePrior { weight, target }
}

/// `prior` (or no prior) with the indicator also pulled to 0, at weight `beta` or the prior's
/// own if that is larger, at every node where `outside` holds, unless the prior holds that
/// node inside (target 1).
pub fn pull_outside(
    grid: &IsoGrid,
    prior: Option<NodePrior>,
    beta: f64,
    outside: &(dyn Fn(Vec3) -> bool + Sync),
) -> NodePrior {
    let n = grid.nodes();
    let count = node_count(grid);
    let mut prior = prior.unwrap_or_else(|| NodePrior {
        weight: vec![0.0; count],
        target: vec![0.0; count],
    });
    prior
        .weight
        .par_chunks_mut(n[0])
        .zip(prior.target.par_chunks(n[0]))
        .enumerate()
        .for_each(|(row, (weight, target))| {
            let (j, k) = (row % n[1], row / n[1]);
            for (i, (w, t)) in weight.iter_mut().zip(target).enumerate() {
                if *t == 0.0 && outside(grid.node_position(i, j, k)) {
                    *w = w.max(beta);
                }
            }
        });
    prior
}

/// The assembled (matrix-free) system.
struct System<'a> {
    grid: &'a IsoGrid,
    /// Per point: its interior nodes' stencil, and its screening weight.
    stencils: Vec<[(usize, f64); 8]>,
    alpha: Vec<f64>,
    prior: Option<&'a NodePrior>,
    diag: Vec<f64>,
    boundary: Boundary,
}

impl System<'_> {
    /// `y = A x`.
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let grid = self.grid;
        let n = grid.nodes();
        let layer = n[0] * n[1];
        let far = matches!(self.boundary, Boundary::Far { .. });
        y.par_chunks_mut(layer).enumerate().for_each(|(k, out)| {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let at = i + n[0] * j;
                    let g = at + layer * k;
                    if far {
                        // Every node is free: its edges to the neighbours it has, and the
                        // outer layer's far-field term.
                        let mut s = self.boundary.far_weight(grid, i, j, k) * x[g];
                        for (d, stride) in [(0, 1), (1, n[0]), (2, layer)] {
                            let idx = [i, j, k][d];
                            if idx > 0 {
                                s += x[g] - x[g - stride];
                            }
                            if idx < grid.cells[d] {
                                s += x[g] - x[g + stride];
                            }
                        }
                        out[at] = s;
                        continue;
                    }
                    if is_boundary(grid, i, j, k) {
                        out[at] = x[g];
                        continue;
                    }
                    // Neighbours on the boundary hold 0: they add nothing but their edge.
                    let mut s = 6.0 * x[g];
                    for (d, stride) in [(0, 1), (1, n[0]), (2, layer)] {
                        let idx = [i, j, k][d];
                        if idx > 1 {
                            s -= x[g - stride];
                        }
                        if idx + 1 < grid.cells[d] {
                            s -= x[g + stride];
                        }
                    }
                    out[at] = s;
                }
            }
        });
        let values: Vec<f64> = self
            .stencils
            .par_iter()
            .zip(&self.alpha)
            .map(|(st, a)| a * st.iter().map(|&(i, w)| w * x[i]).sum::<f64>())
            .collect();
        for (st, v) in self.stencils.iter().zip(values) {
            for &(i, w) in st {
                y[i] += w * v;
            }
        }
        if let Some(prior) = self.prior {
            y.par_iter_mut()
                .zip(x)
                .zip(&prior.weight)
                .for_each(|((y, x), b)| *y += b * x);
        }
    }
}

/// Drop the fixed nodes from a stencil (their weight goes nowhere: they hold 0).
fn free_only(grid: &IsoGrid, boundary: Boundary, st: [(usize, f64); 8]) -> [(usize, f64); 8] {
    let n = grid.nodes();
    st.map(|(g, w)| {
        let (i, j, k) = (g % n[0], (g / n[0]) % n[1], g / (n[0] * n[1]));
        if boundary.fixed(grid, i, j, k) {
            (g, 0.0)
        } else {
            (g, w)
        }
    })
}

/// The right-hand side `Dᵀg + ½ Σ α_p w_p + β u` (free rows; fixed rows 0).
#[allow(clippy::too_many_arguments)]
fn right_side(
    grid: &IsoGrid,
    points: &[Vec3],
    normals: &[Vec3],
    areas: &[f64],
    splat: &[f64],
    stencils: &[[(usize, f64); 8]],
    alpha: &[f64],
    prior: Option<&NodePrior>,
    boundary: Boundary,
) -> Vec<f64> {
    let n = grid.nodes();
    let stride = [1, n[0], n[0] * n[1]];
    let count = node_count(grid);
    let mut b = vec![0.0; count];
    let h2 = grid.h * grid.h;
    // The normal field on the edges along each axis; edge (node g, axis a) joins g and
    // g + stride[a] and its midpoint lattice is the node lattice shifted by ½ along a.
    for a in 0..3 {
        for (((p, nor), area), r) in points.iter().zip(normals).zip(areas).zip(splat) {
            let g_total = -nor[a] * area / h2;
            for (g, w) in splat_edges(grid, a, *p, r.max(grid.h)) {
                let ge = w * g_total;
                let (i, j, k) = (g % n[0], (g / n[0]) % n[1], g / (n[0] * n[1]));
                if !boundary.fixed(grid, i, j, k) {
                    b[g] -= ge;
                }
                let h = g + stride[a];
                let (i, j, k) = (h % n[0], (h / n[0]) % n[1], h / (n[0] * n[1]));
                if !boundary.fixed(grid, i, j, k) {
                    b[h] += ge;
                }
            }
        }
    }
    for (st, a) in stencils.iter().zip(alpha) {
        for &(g, w) in st {
            b[g] += 0.5 * a * w;
        }
    }
    if let Some(prior) = prior {
        b.par_iter_mut()
            .zip(&prior.weight)
            .zip(&prior.target)
            .for_each(|((b, w), u)| *b += w * u);
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    if boundary.fixed(grid, i, j, k) {
                        b[i + n[0] * (j + n[1] * k)] = 0.0;
                    }
                }
            }
        }
    }
    b
}

/// The normal splat of a point at `x` onto the midpoints of the grid edges along axis `a` (the
/// node lattice shifted by ½ along `a`): the tent `Π_b max(0, 1 − |x_b − m_b| / radius)`
/// normalised to sum 1, as (lower node of the edge, weight). With `radius = h` it is the
/// trilinear stencil; a point sampled more sparsely than the grid spreads its normal over its
/// own spacing, so that the field has no holes between points (which would terrace the
/// surface along the grid planes).
fn splat_edges(grid: &IsoGrid, a: usize, x: Vec3, radius: f64) -> Vec<(usize, f64)> {
    let n = grid.nodes();
    let h = grid.h;
    let mut lo = [0usize; 3];
    let mut hi = [0usize; 3];
    for b in 0..3 {
        let shift = if b == a { 0.5 } else { 0.0 };
        let top = if b == a {
            grid.cells[b] - 1
        } else {
            grid.cells[b]
        };
        let u0 = ((x[b] - radius - grid.origin[b]) / h - shift)
            .ceil()
            .max(0.0);
        let u1 = ((x[b] + radius - grid.origin[b]) / h - shift).floor();
        lo[b] = (u0 as usize).min(top);
        hi[b] = (u1.max(0.0) as usize).min(top);
    }
    let mut out = Vec::with_capacity((0..3).map(|b| hi[b] + 1 - lo[b]).product());
    let mut total = 0.0;
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let idx = [i, j, k];
                let w: f64 = (0..3)
                    .map(|b| {
                        let shift = if b == a { 0.5 } else { 0.0 };
                        let m = grid.origin[b] + (idx[b] as f64 + shift) * h;
                        (1.0 - (x[b] - m).abs() / radius).max(0.0)
                    })
                    .product();
                if w > 0.0 {
                    total += w;
                    out.push((i + n[0] * (j + n[1] * k), w));
                }
            }
        }
    }
    out.iter_mut().for_each(|(_, w)| *w /= total);
    out
}

/// Solve for the indicator of the oriented `points` (`normals` outward, unit) carrying
/// `areas`, their normals splatted over `splat` (a radius, at least one cell: see
/// `splat_edges`), on `grid`, with an optional `prior`.
///
/// # Errors
/// [`Error::Config`] on mismatched lengths or bad parameters; [`Error::Numerical`] when the
/// solve does not reach its tolerance or meets a non-finite value.
pub fn solve(
    grid: &IsoGrid,
    points: &[Vec3],
    normals: &[Vec3],
    areas: &[f64],
    splat: &[f64],
    prior: Option<&NodePrior>,
    params: &PoissonParams,
) -> Result<Indicator> {
    solve_with(grid, (points, normals, areas, splat), prior, params, None)
}

/// Values a solve starts from and holds its outer layer at: a tile's grid, whose outer layer
/// is not the box but the coarse solution's values there ([`super::tiles`]).
pub(super) struct Pinned<'a> {
    /// Per node of the grid: the value the outer layer is held at (read there only) and the
    /// conjugate gradients' starting point (read everywhere else).
    pub values: &'a [f64],
}

/// [`solve`], optionally with the outer layer held at given values instead of 0
/// ([`Boundary::Box`] only) and started from them.
pub(super) fn solve_with(
    grid: &IsoGrid,
    (points, normals, areas, splat): (&[Vec3], &[Vec3], &[f64], &[f64]),
    prior: Option<&NodePrior>,
    params: &PoissonParams,
    pinned: Option<Pinned<'_>>,
) -> Result<Indicator> {
    let count = node_count(grid);
    if pinned.as_ref().is_some_and(|p| p.values.len() != count)
        || (pinned.is_some() && params.boundary != Boundary::Box)
    {
        return Err(Error::config(
            "reconstruct.poisson",
            "pinned values need the box boundary and one value per node".to_string(),
        ));
    }
    if normals.len() != points.len() || areas.len() != points.len() || splat.len() != points.len() {
        return Err(Error::config(
            "reconstruct.poisson",
            format!(
                "{} points, {} normals, {} areas, {} splat radii",
                points.len(),
                normals.len(),
                areas.len(),
                splat.len()
            ),
        ));
    }
    if let Some(r) = splat.iter().find(|r| !r.is_finite()) {
        return Err(Error::config(
            "reconstruct.poisson",
            format!("splat radius {r} is not finite"),
        ));
    }
    if prior.is_some_and(|p| p.weight.len() != count || p.target.len() != count) {
        return Err(Error::config(
            "reconstruct.poisson",
            format!("prior does not match the grid's {count} nodes"),
        ));
    }
    if grid.cells.iter().any(|&c| c < 2) {
        return Err(Error::config(
            "reconstruct.poisson",
            format!("grid of {:?} cells has no interior", grid.cells),
        ));
    }
    if !(params.screening.is_finite() && params.screening >= 0.0) {
        return Err(Error::config(
            "reconstruct.poisson_screening",
            format!("must be ≥ 0, got {}", params.screening),
        ));
    }
    let h2 = grid.h * grid.h;
    let stencils: Vec<[(usize, f64); 8]> = points
        .par_iter()
        .map(|&p| free_only(grid, params.boundary, trilinear(grid, [0.0; 3], p)))
        .collect();
    let alpha: Vec<f64> = areas.iter().map(|a| params.screening * a / h2).collect();
    let mut b = right_side(
        grid,
        points,
        normals,
        areas,
        splat,
        &stencils,
        &alpha,
        prior,
        params.boundary,
    );
    let n = grid.nodes();
    if let Some(pin) = &pinned {
        pin_boundary(grid, points, &alpha, pin.values, &mut b);
    }
    let mut diag = vec![0.0; count];
    diag.par_chunks_mut(n[0])
        .enumerate()
        .for_each(|(row, out)| {
            let (j, k) = (row % n[1], row / n[1]);
            for (i, d) in out.iter_mut().enumerate() {
                *d = match params.boundary {
                    Boundary::Box if is_boundary(grid, i, j, k) => 1.0,
                    Boundary::Box => 6.0,
                    Boundary::Far { .. } => {
                        let idx = [i, j, k];
                        let edges = (0..3)
                            .map(|a| usize::from(idx[a] > 0) + usize::from(idx[a] < grid.cells[a]))
                            .sum::<usize>();
                        edges as f64 + params.boundary.far_weight(grid, i, j, k)
                    }
                };
            }
        });
    for (st, a) in stencils.iter().zip(&alpha) {
        for &(g, w) in st {
            diag[g] += a * w * w;
        }
    }
    if let Some(prior) = prior {
        diag.iter_mut()
            .zip(&prior.weight)
            .for_each(|(d, w)| *d += w);
    }
    let system = System {
        grid,
        stencils,
        alpha,
        prior,
        diag,
        boundary: params.boundary,
    };
    // Start from the prior's target where it has one (free nodes), else from 0.
    let mut x = vec![0.0; count];
    if let Some(pin) = &pinned {
        x.copy_from_slice(pin.values);
    } else if let Some(prior) = prior {
        x.par_chunks_mut(n[0]).enumerate().for_each(|(row, out)| {
            let (j, k) = (row % n[1], row / n[1]);
            for (i, x) in out.iter_mut().enumerate() {
                if !params.boundary.fixed(grid, i, j, k) {
                    *x = prior.target[i + n[0] * row];
                }
            }
        });
    }
    let (iterations, residual) = pcg(&system, &b, &mut x, params);
    if !(residual.is_finite() && residual <= params.tolerance) {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: format!(
                "Poisson solve: relative residual {residual:e} after {iterations} iterations \
                 (tolerance {:e})",
                params.tolerance
            ),
        });
    }
    let iso = level(&system, &x, areas);
    Ok(Indicator {
        grid: *grid,
        values: x,
        iso,
        iterations,
        residual,
    })
}

/// The right-hand side's share of an outer layer held at `u` instead of 0: the layer's rows
/// read `x = u`, each free neighbour of a layer node gains `u` (its edge term `−x_nb` moved
/// across), and each point's screening term loses what its stencil's layer corners carry.
fn pin_boundary(grid: &IsoGrid, points: &[Vec3], alpha: &[f64], u: &[f64], b: &mut [f64]) {
    let n = grid.nodes();
    let layer = n[0] * n[1];
    b.par_chunks_mut(layer).enumerate().for_each(|(k, out)| {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let at = i + n[0] * j;
                let g = at + layer * k;
                if is_boundary(grid, i, j, k) {
                    out[at] = u[g];
                    continue;
                }
                for (d, stride) in [(0, 1), (1, n[0]), (2, layer)] {
                    let idx = [i, j, k][d];
                    if idx == 1 {
                        out[at] += u[g - stride];
                    }
                    if idx + 1 == grid.cells[d] {
                        out[at] += u[g + stride];
                    }
                }
            }
        }
    });
    for (p, a) in points.iter().zip(alpha) {
        let st = trilinear(grid, [0.0; 3], *p);
        let mut held = 0.0;
        for &(g, w) in &st {
            let (i, j, k) = (g % n[0], (g / n[0]) % n[1], g / layer);
            if is_boundary(grid, i, j, k) {
                held += w * u[g];
            }
        }
        if held != 0.0 {
            for &(g, w) in &st {
                let (i, j, k) = (g % n[0], (g / n[0]) % n[1], g / layer);
                if !is_boundary(grid, i, j, k) {
                    b[g] -= a * w * held;
                }
            }
        }
    }
}

/// The indicator's level from its values alone, as [`solve`] computes it with the box
/// boundary: the mean over the points, weighted by area (½ without points).
pub(super) fn level_of(grid: &IsoGrid, values: &[f64], points: &[Vec3], areas: &[f64]) -> f64 {
    let total: f64 = areas.iter().sum();
    if points.is_empty() || total <= 0.0 {
        return 0.5;
    }
    let sum: f64 = points
        .iter()
        .zip(areas)
        .map(|(p, a)| {
            let st = free_only(grid, Boundary::Box, trilinear(grid, [0.0; 3], *p));
            a * st.iter().map(|&(g, w)| w * values[g]).sum::<f64>()
        })
        .sum();
    sum / total
}

/// The indicator's mean over the points, weighted by area (½ without points).
fn level(system: &System, x: &[f64], areas: &[f64]) -> f64 {
    let total: f64 = areas.iter().sum();
    if system.stencils.is_empty() || total <= 0.0 {
        return 0.5;
    }
    // Boundary nodes were zeroed out of the stencils; they hold 0 anyway.
    let sum: f64 = system
        .stencils
        .iter()
        .zip(areas)
        .map(|(st, a)| a * st.iter().map(|&(g, w)| w * x[g]).sum::<f64>())
        .sum();
    sum / total
}

/// Jacobi-preconditioned CG from `x`; returns (iterations, true relative residual).
fn pcg(system: &System, b: &[f64], x: &mut [f64], params: &PoissonParams) -> (usize, f64) {
    let count = b.len();
    let b_norm = ordered_dot(b, b).sqrt();
    if b_norm == 0.0 {
        x.iter_mut().for_each(|x| *x = 0.0);
        return (0, 0.0);
    }
    let mut ap = vec![0.0; count];
    system.apply(x, &mut ap);
    let mut r: Vec<f64> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    let mut z: Vec<f64> = r.iter().zip(&system.diag).map(|(r, d)| r / d).collect();
    let mut p = z.clone();
    let mut rz = ordered_dot(&r, &z);
    let goal = params.tolerance * b_norm;
    let mut iterations = 0;
    while ordered_dot(&r, &r).sqrt() > goal && iterations < params.max_iterations {
        system.apply(&p, &mut ap);
        let pap = ordered_dot(&p, &ap);
        if !(pap.is_finite() && pap > 0.0) {
            break;
        }
        let alpha = rz / pap;
        x.par_iter_mut().zip(&p).for_each(|(x, p)| *x += alpha * p);
        r.par_iter_mut().zip(&ap).for_each(|(r, a)| *r -= alpha * a);
        z.par_iter_mut()
            .zip(&r)
            .zip(&system.diag)
            .for_each(|((z, r), d)| *z = r / d);
        let rz_next = ordered_dot(&r, &z);
        let beta = rz_next / rz;
        p.par_iter_mut()
            .zip(&z)
            .for_each(|(p, z)| *p = z + beta * *p);
        rz = rz_next;
        iterations += 1;
        if iterations % 25 == 0 {
            crate::faults::checkpoint("reconstruct: poisson");
        }
    }
    system.apply(x, &mut ap);
    let true_r: Vec<f64> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    (iterations, ordered_dot(&true_r, &true_r).sqrt() / b_norm)
}

/// The closed surface `f = iso` of `indicator`, oriented outward (the indicator falls
/// outward), on the indicator's own grid.
///
/// # Errors
/// As [`extract_on_grid`].
pub fn extract(indicator: &Indicator) -> Result<Mesh> {
    let grid = indicator.grid;
    let n = grid.nodes();
    let (iso, h) = (indicator.iso, grid.h);
    let values = &indicator.values;
    // The extractor wants a distance-like function, negative inside: the indicator drops by
    // about 1 over a cell or two at the surface, so `(iso − f)·h` is one.
    let f = |xs: &[Vec3], out: &mut [f64]| {
        for (x, o) in xs.iter().zip(out) {
            let idx: [usize; 3] = std::array::from_fn(|a| {
                (((x[a] - grid.origin[a]) / h).round().max(0.0) as usize).min(n[a] - 1)
            });
            *o = (iso - values[idx[0] + n[0] * (idx[1] + n[1] * idx[2])]) * h;
        }
    };
    extract_on_grid(&f, &grid, DEFAULT_TILE_CELLS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::{dist2, norm, scale, sub};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// `Π_a max(0, 1 − |x_a − m_a| / h)`: the tent of half-width `h`, written out.
    fn hat(x: Vec3, m: Vec3, h: f64) -> f64 {
        (0..3)
            .map(|a| (1.0 - (x[a] - m[a]).abs() / h).max(0.0))
            .product()
    }

    /// The energy's normal equations assembled densely from their definition, solved by
    /// Gaussian elimination over the free nodes (the interior ones for [`Boundary::Box`],
    /// all for [`Boundary::Far`], whose outer layer also carries `c f²` with `c` written out
    /// from its definition here).
    fn dense_solve(
        grid: &IsoGrid,
        points: &[Vec3],
        normals: &[Vec3],
        areas: &[f64],
        splat: &[f64],
        prior: Option<&NodePrior>,
        alpha0: f64,
        boundary: Boundary,
    ) -> Vec<f64> {
        let nn = grid.nodes();
        let count = nn[0] * nn[1] * nn[2];
        let ijk = |g: usize| (g % nn[0], (g / nn[0]) % nn[1], g / (nn[0] * nn[1]));
        let pos = |g: usize| {
            let (i, j, k) = ijk(g);
            grid.node_position(i, j, k)
        };
        let on_box = |g: usize| {
            let (i, j, k) = ijk(g);
            is_boundary(grid, i, j, k)
        };
        let far = match boundary {
            Boundary::Far { centre } => Some(centre),
            Boundary::Box => None,
        };
        let interior: Vec<usize> = (0..count)
            .filter(|&g| far.is_some() || !on_box(g))
            .collect();
        let col = |g: usize| interior.iter().position(|&x| x == g);
        let m = interior.len();
        let mut a = vec![vec![0.0; m]; m];
        let mut b = vec![0.0; m];
        // One squared term c·(Σ_k coef_k f_k − rhs)²: add c·coef coefᵀ and c·rhs·coef.
        let mut add = |terms: &[(usize, f64)], rhs: f64, c: f64| {
            for &(g1, c1) in terms {
                if let Some(i1) = col(g1) {
                    b[i1] += c * rhs * c1;
                    for &(g2, c2) in terms {
                        if let Some(i2) = col(g2) {
                            a[i1][i2] += c * c1 * c2;
                        }
                    }
                }
            }
        };
        let h = grid.h;
        let stride = [1, nn[0], nn[0] * nn[1]];
        for ax in 0..3 {
            // Each point's tent over every edge along `ax`, normalised over them all.
            let edges: Vec<(usize, Vec3)> = (0..count)
                .filter(|&g| (g / stride[ax]) % nn[ax] != grid.cells[ax])
                .map(|g| {
                    let mut mid = pos(g);
                    mid[ax] += 0.5 * h;
                    (g, mid)
                })
                .collect();
            let mut ge = vec![0.0; count];
            for (((p, n), ar), r) in points.iter().zip(normals).zip(areas).zip(splat) {
                let r = r.max(h);
                let total: f64 = edges.iter().map(|(_, m)| hat(*p, *m, r)).sum();
                for (g, m) in &edges {
                    ge[*g] += -hat(*p, *m, r) / total * n[ax] * ar / (h * h);
                }
            }
            for (g, _) in &edges {
                add(&[(g + stride[ax], 1.0), (*g, -1.0)], ge[*g], 1.0);
            }
        }
        for (p, ar) in points.iter().zip(areas) {
            let terms: Vec<(usize, f64)> = (0..count)
                .map(|g| (g, hat(*p, pos(g), h)))
                .filter(|t| t.1 > 0.0)
                .collect();
            add(&terms, 0.5, alpha0 * ar / (h * h));
        }
        if let Some(prior) = prior {
            for g in 0..count {
                add(&[(g, 1.0)], prior.target[g], prior.weight[g]);
            }
        }
        if let Some(centre) = far {
            // Per face of the box: twice the outward face normal's cosine with the direction
            // from the centre, over the distance in cells.
            for g in (0..count).filter(|&g| on_box(g)) {
                let (i, j, k) = ijk(g);
                let d = sub(pos(g), centre);
                let r = norm(d);
                let mut c = 0.0;
                for (a, idx) in [i, j, k].into_iter().enumerate() {
                    if idx == 0 {
                        c += 2.0 * (-d[a] / r).max(0.0) / (r / h);
                    }
                    if idx == grid.cells[a] {
                        c += 2.0 * (d[a] / r).max(0.0) / (r / h);
                    }
                }
                add(&[(g, 1.0)], 0.0, c);
            }
        }
        // Gaussian elimination with partial pivoting.
        for c in 0..m {
            let piv = (c..m)
                .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
                .unwrap();
            a.swap(c, piv);
            b.swap(c, piv);
            for r in c + 1..m {
                let f = a[r][c] / a[c][c];
                for k in c..m {
                    a[r][k] -= f * a[c][k];
                }
                b[r] -= f * b[c];
            }
        }
        let mut x = vec![0.0; m];
        for r in (0..m).rev() {
            let s: f64 = (r + 1..m).map(|k| a[r][k] * x[k]).sum();
            x[r] = (b[r] - s) / a[r][r];
        }
        let mut out = vec![0.0; count];
        for (i, &g) in interior.iter().enumerate() {
            out[g] = x[i];
        }
        out
    }

    fn random_unit(rng: &mut ChaCha8Rng) -> Vec3 {
        loop {
            let v: Vec3 = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let l = norm(v);
            if l > 0.1 && l < 1.0 {
                return scale(v, 1.0 / l);
            }
        }
    }

    #[test]
    fn the_solve_matches_a_dense_solve_of_the_energy() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..9 {
            let h = rng.random_range(0.2..0.5);
            let grid = IsoGrid {
                origin: [rng.random_range(-1.0..0.0), -0.3, 0.1],
                h,
                cells: [
                    rng.random_range(3..7),
                    rng.random_range(3..6),
                    rng.random_range(3..6),
                ],
            };
            let n = grid.nodes();
            let hi: Vec3 = std::array::from_fn(|a| grid.origin[a] + grid.cells[a] as f64 * h);
            let count = 5 + trial * 7;
            // Points anywhere a cell inside the box (in the outer cell the splat is clamped
            // into the lattice, which the plain hat functions do not do).
            let points: Vec<Vec3> = (0..count)
                .map(|_| std::array::from_fn(|a| rng.random_range(grid.origin[a] + h..hi[a] - h)))
                .collect();
            let normals: Vec<Vec3> = (0..count).map(|_| random_unit(&mut rng)).collect();
            let areas: Vec<f64> = (0..count).map(|_| rng.random_range(0.01..0.1)).collect();
            // Half the points splat over one cell, the others wider.
            let splat: Vec<f64> = (0..count)
                .map(|i| {
                    if i % 2 == 0 {
                        0.0
                    } else {
                        rng.random_range(h..3.0 * h)
                    }
                })
                .collect();
            let nodes = n[0] * n[1] * n[2];
            let prior = (trial % 2 == 1).then(|| NodePrior {
                weight: (0..nodes)
                    .map(|_| {
                        if rng.random_bool(0.3) {
                            0.0
                        } else {
                            rng.random_range(0.0..0.5)
                        }
                    })
                    .collect(),
                target: (0..nodes).map(|_| rng.random_range(0..2) as f64).collect(),
            });
            // Two trials in three with the far-field boundary, centred anywhere near the box.
            let boundary = if trial % 3 == 0 {
                Boundary::Box
            } else {
                Boundary::Far {
                    centre: std::array::from_fn(|a| {
                        rng.random_range(grid.origin[a]..hi[a] + 0.5 * h)
                    }),
                }
            };
            let params = PoissonParams {
                screening: rng.random_range(0.5..8.0),
                tolerance: 1e-12,
                boundary,
                ..Default::default()
            };
            let got = solve(
                &grid,
                &points,
                &normals,
                &areas,
                &splat,
                prior.as_ref(),
                &params,
            )
            .unwrap();
            let want = dense_solve(
                &grid,
                &points,
                &normals,
                &areas,
                &splat,
                prior.as_ref(),
                params.screening,
                params.boundary,
            );
            let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
            for (g, (a, b)) in got.values.iter().zip(&want).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-9 * scale,
                    "trial {trial}, node {g}: CG {a}, dense {b}"
                );
            }
        }
    }

    /// Points and outward normals on the sphere of radius `r` about the origin, with the area
    /// each stands for; only those with `keep(point)`.
    fn sphere_samples(
        count: usize,
        r: f64,
        keep: impl Fn(Vec3) -> bool,
    ) -> (Vec<Vec3>, Vec<Vec3>, Vec<f64>) {
        // A Fibonacci sphere (even spacing), its poles on the y axis.
        let area = 4.0 * std::f64::consts::PI * r * r / count as f64;
        let mut out = (vec![], vec![], vec![]);
        for u in crate::demo::fibonacci_sphere(count) {
            let n = [u[0], u[2], u[1]];
            if keep(n) {
                out.0.push(scale(n, r));
                out.1.push(n);
                out.2.push(area);
            }
        }
        out
    }

    #[test]
    fn contact_balance_tells_one_sided_balls_from_enclosed_ones() {
        // A ball tangent to a sampled plane from one side, and one inside a sampled sphere.
        let mut pts = vec![];
        for i in -20..=20 {
            for j in -20..=20 {
                pts.push([i as f64 * 0.05, j as f64 * 0.05, 0.0]);
            }
        }
        let (sphere, _, _) = sphere_samples(2000, 1.0, |_| true);
        let sphere: Vec<Vec3> = sphere.iter().map(|p| [p[0] + 5.0, p[1], p[2]]).collect();
        pts.extend(sphere);
        let index = crate::spatial::KnnIndex::build(&pts);
        let b = contact_balance(
            &[[0.0, 0.0, 0.5], [5.0, 0.0, 0.0], [0.0, 0.0, -30.0]],
            &[0.5, 0.99, 1.0],
            &[0.05, 0.05, 0.05],
            &index,
        );
        assert!(b[0] > 0.95, "one-sided {}", b[0]);
        assert!(b[1] < 0.05, "enclosed {}", b[1]);
        assert_eq!(b[2], 1.0, "no contact");
    }

    fn radii(mesh: &Mesh) -> (f64, f64) {
        mesh.vertices
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
                (lo.min(norm(*v)), hi.max(norm(*v)))
            })
    }

    #[test]
    fn a_sampled_sphere_comes_back_as_a_closed_sphere() {
        let (p, n, a) = sphere_samples(4000, 1.0, |_| true);
        let h = 0.05;
        let grid = grid_around([-1.0; 3], [1.0; 3], h, 0.2).unwrap();
        let ind = solve(
            &grid,
            &p,
            &n,
            &a,
            &vec![0.0; p.len()],
            None,
            &PoissonParams::default(),
        )
        .unwrap();
        assert!(ind.iso > 0.3 && ind.iso < 0.7, "iso {}", ind.iso);
        let mesh = extract(&ind).unwrap();
        assert_eq!(mesh.components().count, 1);
        assert_eq!(mesh.genus(), vec![Some(0)]);
        let (lo, hi) = radii(&mesh);
        assert!(lo > 1.0 - h && hi < 1.0 + h, "radii {lo}..{hi}");
        assert!(mesh.volume() > 0.0, "outward orientation");
    }

    #[test]
    fn the_ball_prior_completes_the_unseen_half() {
        // Only the upper half of the sphere is seen; one ball fills the whole sphere.
        let (p, n, a) = sphere_samples(4000, 1.0, |x| x[1] > 0.0);
        let h = 0.05;
        let grid = grid_around([-1.0; 3], [1.0; 3], h, 0.3).unwrap();
        let union = BallUnion::new(&[[0.0; 3]], &[1.0], 2.0 * h).unwrap();
        let spacing = vec![0.05; p.len()];
        let params = PoissonParams::default();
        let bottom_error = |prior: Option<&NodePrior>| {
            let splat = vec![0.0; p.len()];
            let mesh = extract(&solve(&grid, &p, &n, &a, &splat, prior, &params).unwrap()).unwrap();
            assert_eq!(mesh.components().count, 1);
            // Mean distance from the unseen lower half of the true sphere to the mesh.
            sphere_error(&mesh, |x| x[1] < -0.2)
        };
        let without = bottom_error(None);
        let prior = ball_prior(&grid, &union, &p, &spacing, &params, None);
        let with = bottom_error(Some(&prior));
        assert!(
            with < 2.0 * h,
            "with the prior the unseen half is off by {with}"
        );
        assert!(with < 0.5 * without, "prior {with} vs none {without}");
    }

    /// Mean distance from the true unit sphere's samples with `keep` to the mesh's vertices.
    fn sphere_error(mesh: &Mesh, keep: impl Fn(Vec3) -> bool) -> f64 {
        let (truth, _, _) = sphere_samples(600, 1.0, keep);
        let d: f64 = truth
            .iter()
            .map(|t| {
                mesh.vertices
                    .iter()
                    .map(|v| dist2(*v, *t))
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            })
            .sum();
        d / truth.len() as f64
    }

    #[test]
    fn the_far_boundary_closes_a_hole_rounder_than_a_tight_box() {
        // A unit sphere with its top cap (y > 0.4) unseen, in a box a tenth beyond it, as the
        // stage builds it. Held at 0 on the box, the indicator is pulled down across the hole
        // and the cap comes out flattened; falling to 0 at infinity, it is rounder.
        let (p, n, a) = sphere_samples(4000, 1.0, |x| x[1] < 0.4);
        let h = 0.05;
        let grid = grid_around([-1.0; 3], [1.0; 3], h, 0.1 + 2.0 * h).unwrap();
        let cap = |boundary| {
            let params = PoissonParams {
                boundary,
                ..Default::default()
            };
            let splat = vec![0.0; p.len()];
            let ind = solve(&grid, &p, &n, &a, &splat, None, &params).unwrap();
            let mesh = extract(&ind).unwrap();
            assert_eq!(mesh.components().count, 1);
            assert!(mesh.edge_manifold_report().is_closed_oriented_manifold());
            // The seen part stays where it is either way.
            let seen = sphere_error(&mesh, |x| x[1] < 0.2);
            assert!(seen < 0.5 * h, "seen part off by {seen}");
            sphere_error(&mesh, |x| x[1] > 0.6)
        };
        let boxed = cap(Boundary::Box);
        let far = cap(Boundary::Far { centre: [0.0; 3] });
        assert!(far < 0.85 * boxed, "cap off by {far} (far), {boxed} (box)");
        // The far condition is the box taken away to infinity: a box twenty times as far
        // away comes out the same, to a tenth of what moving the box gains.
        let distant = {
            let grid = grid_around([-1.0; 3], [1.0; 3], h, 2.0).unwrap();
            let splat = vec![0.0; p.len()];
            let params = PoissonParams::default();
            let ind = solve(&grid, &p, &n, &a, &splat, None, &params).unwrap();
            sphere_error(&extract(&ind).unwrap(), |x| x[1] > 0.6)
        };
        assert!(
            (far - distant).abs() < 0.1 * (boxed - distant),
            "cap off by {far} (far), {distant} (distant box), {boxed} (box)"
        );
    }

    #[test]
    fn a_flat_cut_keeps_the_far_closure_of_an_open_base_flat() {
        use super::super::cuts::{beyond, flat_cuts, CutParams};
        // A unit sphere standing on the plane y = -0.3, its base unseen (a turntable scan).
        // The far domain closes the base as the sphere curves, well below the plane; the base's
        // rim is found as a flat cut, and pulled to 0 beyond it the closure stays at the plane.
        let base = -0.3;
        let (p, n, a) = sphere_samples(4000, 1.0, |x| x[1] > base);
        // The spacing as the stage takes it: the median distance to the sixth neighbour.
        let mut six = super::super::apss::spacing(&p, &crate::spatial::KnnIndex::build(&p), 6);
        six.sort_by(f64::total_cmp);
        let cuts = flat_cuts(&p, &n, six[six.len() / 2], &CutParams::default());
        assert_eq!(cuts.len(), 1, "{cuts:?}");
        assert!(cuts[0].normal[1] < -0.999, "{cuts:?}");
        let h = 0.05;
        let grid = grid_around([-1.0; 3], [1.0; 3], h, 0.1 + 2.0 * h).unwrap();
        let params = PoissonParams {
            boundary: Boundary::Far { centre: [0.0; 3] },
            ..Default::default()
        };
        let lowest = |prior: Option<&NodePrior>| {
            let splat = vec![0.0; p.len()];
            let ind = solve(&grid, &p, &n, &a, &splat, prior, &params).unwrap();
            let mesh = extract(&ind).unwrap();
            assert_eq!(mesh.components().count, 1);
            assert!(mesh.edge_manifold_report().is_closed_oriented_manifold());
            // The seen part stays where it is either way.
            let seen = sphere_error(&mesh, |x| x[1] > 0.0);
            assert!(seen < 0.5 * h, "seen part off by {seen}");
            mesh.vertices
                .iter()
                .map(|v| v[1])
                .fold(f64::INFINITY, f64::min)
        };
        let free = lowest(None);
        let margin = 2.0 * h;
        let prior = pull_outside(&grid, None, 1.0 / 64.0, &|x| beyond(&cuts, x, margin));
        let held = lowest(Some(&prior));
        assert!(free < base - 0.15, "the far closure reaches {free}");
        assert!(held > base - margin, "the cut holds it at {held}");
    }

    #[test]
    fn pulling_outside_keeps_the_inside_and_adds_to_the_prior() {
        let grid = grid_around([0.0; 3], [1.0; 3], 0.25, 0.0).unwrap();
        let count = node_count(&grid);
        let n = grid.nodes();
        let position =
            |g: usize| grid.node_position(g % n[0], (g / n[0]) % n[1], g / (n[0] * n[1]));
        // A prior with a node held inside on each side of x = 0.5, and one pulled at 0.3.
        let mut prior = NodePrior {
            weight: vec![0.0; count],
            target: vec![0.0; count],
        };
        let inside: Vec<usize> = (0..count).filter(|g| g % 7 == 0).collect();
        for &g in &inside {
            prior.weight[g] = 0.5;
            prior.target[g] = 1.0;
        }
        // Outside: one pulled harder than β (kept), one more weakly (raised to β).
        let outer: Vec<usize> = (0..count)
            .filter(|&g| position(g)[0] > 0.5 && prior.target[g] == 0.0)
            .take(2)
            .collect();
        prior.weight[outer[0]] = 0.3;
        prior.weight[outer[1]] = 0.1;
        prior.weight[3] = 0.3;
        let out = pull_outside(&grid, Some(prior.clone()), 0.2, &|x| x[0] > 0.5);
        for g in 0..count {
            let want = if prior.target[g] == 1.0 {
                prior.weight[g]
            } else if position(g)[0] > 0.5 {
                prior.weight[g].max(0.2)
            } else {
                prior.weight[g]
            };
            assert_eq!(out.weight[g], want, "node {g}");
            assert_eq!(out.target[g], prior.target[g], "node {g}");
        }
        // Without a prior: only the nodes outside, at 0.
        let bare = pull_outside(&grid, None, 0.2, &|x| x[0] > 0.5);
        for g in 0..count {
            let want = if position(g)[0] > 0.5 { 0.2 } else { 0.0 };
            assert_eq!((bare.weight[g], bare.target[g]), (want, 0.0), "node {g}");
        }
    }

    #[test]
    fn binning_matches_a_plain_group_by() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 3000;
        let positions: Vec<Vec3> = (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let normals: Vec<Vec3> = (0..n).map(|_| random_unit(&mut rng)).collect();
        let (origin, bin) = ([-1.1, -0.9, -1.3], 0.3);
        let (bp, bn) = bin_oriented(&positions, &normals, origin, bin);
        // The plain version: every point's bin and side written out, grouped by first sight.
        let mut groups: Vec<(Vec<i64>, Vec<usize>)> = vec![];
        for (i, (p, nor)) in positions.iter().zip(&normals).enumerate() {
            let mut key: Vec<i64> = (0..3)
                .map(|a| ((p[a] - origin[a]) / bin).floor() as i64)
                .collect();
            let (mut axis, mut best) = (0, -1.0);
            for a in 0..3 {
                if nor[a].abs() > best {
                    (axis, best) = (a, nor[a].abs());
                }
            }
            key.push(2 * axis as i64 + i64::from(nor[axis] < 0.0));
            match groups.iter_mut().find(|g| g.0 == key) {
                Some(g) => g.1.push(i),
                None => groups.push((key, vec![i])),
            }
        }
        assert_eq!(bp.len(), groups.len());
        assert!(groups.len() < n, "some bins hold several points");
        for (g, (members, (p, nor))) in groups
            .iter()
            .map(|g| &g.1)
            .zip(bp.iter().zip(&bn))
            .enumerate()
        {
            let c = members.len() as f64;
            let mut mean = [0.0; 3];
            let mut sum = [0.0; 3];
            for &i in members {
                for a in 0..3 {
                    mean[a] += positions[i][a] / c;
                    sum[a] += normals[i][a];
                }
            }
            let unit = scale(sum, 1.0 / norm(sum));
            for a in 0..3 {
                assert!((p[a] - mean[a]).abs() < 1e-12, "bin {g} position");
                assert!((nor[a] - unit[a]).abs() < 1e-12, "bin {g} normal");
            }
        }
    }

    #[test]
    fn with_lines_of_sight_only_seen_space_is_pulled_outside() {
        let grid = grid_around([-1.0; 3], [1.0; 3], 0.1, 0.2).unwrap();
        let union = BallUnion::new(&[[0.0; 3]], &[0.5], 0.2).unwrap();
        let points = vec![[0.9, 0.0, 0.0]];
        let params = PoissonParams::default();
        // A view that saw the half-space x < -0.3 empty.
        let seen = |x: Vec3| x[0] < -0.3;
        let prior = ball_prior(&grid, &union, &points, &[0.05], &params, Some(&seen));
        let plain = ball_prior(&grid, &union, &points, &[0.05], &params, None);
        assert_eq!(prior.target, plain.target);
        let n = grid.nodes();
        let (mut freed, mut kept) = (0, 0);
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let g = i + n[0] * (j + n[1] * k);
                    let x = grid.node_position(i, j, k);
                    let want = if plain.target[g] == 0.0 && !seen(x) {
                        0.0
                    } else {
                        plain.weight[g]
                    };
                    assert_eq!(prior.weight[g], want, "node {x:?}");
                    if want == 0.0 && plain.weight[g] > 0.0 {
                        freed += 1;
                    } else if plain.target[g] == 0.0 && want > 0.0 {
                        kept += 1;
                    }
                }
            }
        }
        assert!(freed > 0 && kept > 0, "freed {freed}, kept {kept}");
    }

    #[test]
    fn the_prior_is_cleared_near_the_data_only() {
        let grid = grid_around([-1.0; 3], [1.0; 3], 0.1, 0.2).unwrap();
        let union = BallUnion::new(&[[0.0; 3]], &[0.5], 0.2).unwrap();
        let points = vec![[0.9, 0.0, 0.0]];
        let params = PoissonParams::default();
        let prior = ball_prior(&grid, &union, &points, &[0.05], &params, None);
        let n = grid.nodes();
        let r = params.clear_cells * grid.h + 0.05;
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let g = i + n[0] * (j + n[1] * k);
                    let x = grid.node_position(i, j, k);
                    let d = norm([x[0] - 0.9, x[1], x[2]]);
                    let want_w = if d <= r { 0.0 } else { 1.0 / 16.0 };
                    assert!((prior.weight[g] - want_w).abs() < 1e-15 || (d - r).abs() < 1e-9);
                    assert_eq!(prior.target[g], if norm(x) < 0.5 { 1.0 } else { 0.0 });
                }
            }
        }
    }
}
