//! The Poisson solve by tiles: a grid too large for the memory budget is solved coarse as a
//! whole, then fine one tile at a time (`reconstruct.poisson_tile`, docs/reconstruction.md).
//!
//! # Why
//! The whole-grid solve ([`super::poisson::solve`]) holds about 72 bytes per node (the
//! conjugate gradients' six vectors, the diagonal, the prior). At the default spacing that is
//! a few hundred MiB; at a spacing following a dense scan's own, it is tens of GiB. The values
//! themselves are 8 bytes per node, and that is all the steps after the solve (the joins, the
//! handles, the extraction) read.
//!
//! # How
//! 1. The same problem is solved on a grid `coarse` times coarser over the same box (so
//!    `1/coarse³` of the nodes), as a whole.
//! 2. The fine grid's nodes are cut into cubes of `core` nodes a side. Each is solved on its
//!    own grid, the cube grown by `halo` nodes on every side (clipped to the box): the points
//!    inside it, its own prior, its outer layer held at the coarse solution's values (or at 0
//!    where it is the box's own layer), and the conjugate gradients started from the coarse
//!    solution. Only the cube's nodes are kept.
//! 3. The surface's level is the values' mean over the points, as in the whole solve.
//!
//! The halo is what makes a tile's cube agree with the whole solve: the error the coarse
//! values carry at the tile's edge has the coarse grid's scale, and the solve damps it over a
//! few coarse cells. With the default halo of 16 fine nodes (four coarse cells at `coarse` =
//! 4) the surfaces of the two solves lie within a tenth of a cell of each other on the tests'
//! shapes. Tiles are solved one after the other, each solve parallel within, so the values do
//! not depend on the thread count.

use serde::Serialize;

use super::isosurface::IsoGrid;
use super::poisson::{self, Boundary, Indicator, NodePrior, Pinned, PoissonParams};
use crate::data::point_set::Vec3;
use crate::error::{Error, Result};

/// How the fine grid is cut.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tiling {
    /// Nodes per side of a tile's cube.
    pub core: usize,
    /// Nodes the cube grows by on every side for its solve.
    pub halo: usize,
    /// The coarse grid's spacing in fine cells.
    pub coarse: usize,
}

impl Tiling {
    /// Cubes of `core` nodes with the default halo (16) and coarse factor (4).
    pub fn with_core(core: usize) -> Tiling {
        Tiling {
            core,
            halo: 16,
            coarse: 4,
        }
    }

    /// Nodes of one tile's grid at most.
    pub fn tile_nodes(&self) -> usize {
        (self.core + 2 * self.halo + 1).pow(3)
    }
}

/// What the tiled solve did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TileReport {
    /// Tiles solved.
    pub tiles: usize,
    /// Nodes per side of a tile's cube, and the halo around it.
    pub core: usize,
    /// Halo nodes.
    pub halo: usize,
    /// Coarse cells per fine cell.
    pub coarse: usize,
    /// Conjugate-gradient iterations of the coarse solve.
    pub coarse_iterations: usize,
    /// The most iterations one tile took.
    pub max_tile_iterations: usize,
    /// Nodes of the tiles' cubes left to the fit outside the trusted balls
    /// ([`NodePrior::unpulled`]).
    pub unpulled: usize,
}

/// The coarse grid over the same box: spacing `factor·h`, enough cells to cover it.
fn coarse_grid(grid: &IsoGrid, factor: usize) -> IsoGrid {
    IsoGrid {
        origin: grid.origin,
        h: grid.h * factor as f64,
        cells: grid.cells.map(|c| c.div_ceil(factor).max(2)),
    }
}

/// The trilinear interpolant of `values` on `grid` at `x`, by the solve's own stencil.
fn interpolate(grid: &IsoGrid, values: &[f64], x: Vec3) -> f64 {
    poisson::trilinear(grid, [0.0; 3], x)
        .iter()
        .map(|&(g, w)| w * values[g])
        .sum()
}

/// The points by the cube they fall in, so that a tile looks only at its own and its
/// neighbours' points instead of every point (with the whole cloud fitted and hundreds of
/// tiles, scanning every point per tile would cost points × tiles).
struct Buckets {
    per: [usize; 3],
    /// Cubes the halo reaches past a tile's own, one more for rounding at a cube's face.
    reach: usize,
    points: Vec<Vec<u32>>,
}

impl Buckets {
    fn new(grid: &IsoGrid, tiling: Tiling, points: &[Vec3]) -> Buckets {
        let n = grid.nodes();
        let per = n.map(|m| m.div_ceil(tiling.core));
        let mut b = Buckets {
            per,
            reach: tiling.halo.div_ceil(tiling.core) + 1,
            points: vec![Vec::new(); per[0] * per[1] * per[2]],
        };
        for (i, p) in points.iter().enumerate() {
            let t: [usize; 3] = std::array::from_fn(|a| {
                let node = ((p[a] - grid.origin[a]) / grid.h).floor().max(0.0) as usize;
                (node / tiling.core).min(per[a] - 1)
            });
            b.points[t[0] + per[0] * (t[1] + per[1] * t[2])].push(i as u32);
        }
        b
    }

    /// The points within `[lo, hi]` (tile `t`'s grid), in their order.
    fn in_box(&self, points: &[Vec3], t: [usize; 3], lo: Vec3, hi: Vec3) -> Vec<usize> {
        let range =
            |a: usize| t[a].saturating_sub(self.reach)..(t[a] + self.reach + 1).min(self.per[a]);
        let mut out = Vec::new();
        for z in range(2) {
            for y in range(1) {
                for x in range(0) {
                    let bucket = &self.points[x + self.per[0] * (y + self.per[1] * z)];
                    out.extend(bucket.iter().map(|&p| p as usize).filter(|&p| {
                        (0..3).all(|a| points[p][a] >= lo[a] && points[p][a] <= hi[a])
                    }));
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// Solve the problem of [`poisson::solve`] on `grid` by tiles. `prior_on` builds the prior on
/// any grid over the same space (the coarse grid, each tile's), or `None` without one.
///
/// # Errors
/// As [`poisson::solve`]; [`Error::Config`] for the far boundary (a tile's outer layer is
/// held, so the box's must be too) or a tiling without interior.
pub fn solve_tiled(
    grid: &IsoGrid,
    (points, normals, areas, splat): (&[Vec3], &[Vec3], &[f64], &[f64]),
    prior_on: &dyn Fn(&IsoGrid, &PoissonParams) -> Option<NodePrior>,
    params: &PoissonParams,
    tiling: Tiling,
) -> Result<(Indicator, TileReport)> {
    if params.boundary != Boundary::Box {
        return Err(Error::config(
            "reconstruct.poisson_tile",
            "a tiled solve needs reconstruct.poisson_boundary = \"box\"",
        ));
    }
    if tiling.core < 4 || tiling.coarse < 1 || tiling.halo < 2 {
        return Err(Error::config(
            "reconstruct.poisson_tile",
            format!(
                "tiles of {} nodes, halo {}, coarse factor {}: too small",
                tiling.core, tiling.halo, tiling.coarse
            ),
        ));
    }
    let coarse = coarse_grid(grid, tiling.coarse);
    // The same energy on the coarser grid: its terms are in cell units, so the screening
    // (per cell face of points, against a gradient term per cell) grows with the cell and the
    // prior's length and cleared radius, counted in cells, shrink with it.
    let s = tiling.coarse as f64;
    let coarse_params = PoissonParams {
        screening: params.screening * s,
        prior_cells: params.prior_cells / s,
        clear_cells: params.clear_cells / s,
        ..*params
    };
    let coarse_prior = prior_on(&coarse, &coarse_params);
    let rough = poisson::solve(
        &coarse,
        points,
        normals,
        areas,
        splat,
        coarse_prior.as_ref(),
        &coarse_params,
    )?;
    drop(coarse_prior);
    let n = grid.nodes();
    let mut values = vec![0.0; n[0] * n[1] * n[2]];
    let tiles_per: [usize; 3] = n.map(|m| m.div_ceil(tiling.core));
    let mut report = TileReport {
        core: tiling.core,
        halo: tiling.halo,
        coarse: tiling.coarse,
        coarse_iterations: rough.iterations,
        ..TileReport::default()
    };
    let mut worst_residual: f64 = 0.0;
    let buckets = Buckets::new(grid, tiling, points);
    for tz in 0..tiles_per[2] {
        for ty in 0..tiles_per[1] {
            for tx in 0..tiles_per[0] {
                let t = [tx, ty, tz];
                // The cube's nodes [c0, c1) and its grid's nodes [g0, g1].
                let c0: [usize; 3] = std::array::from_fn(|a| t[a] * tiling.core);
                let c1: [usize; 3] = std::array::from_fn(|a| ((t[a] + 1) * tiling.core).min(n[a]));
                let g0: [usize; 3] = std::array::from_fn(|a| c0[a].saturating_sub(tiling.halo));
                let g1: [usize; 3] =
                    std::array::from_fn(|a| (c1[a] - 1 + tiling.halo).min(n[a] - 1));
                // At least two cells per axis, so the tile has an interior.
                let g0: [usize; 3] = std::array::from_fn(|a| {
                    if g1[a] - g0[a] < 2 {
                        g1[a].saturating_sub(2)
                    } else {
                        g0[a]
                    }
                });
                let sub = IsoGrid {
                    origin: grid.node_position(g0[0], g0[1], g0[2]),
                    h: grid.h,
                    cells: std::array::from_fn(|a| g1[a] - g0[a]),
                };
                let sn = sub.nodes();
                // Held values on the tile's outer layer (0 on the box's own), the coarse
                // solution as the start everywhere.
                let mut pin = vec![0.0; sn[0] * sn[1] * sn[2]];
                for k in 0..sn[2] {
                    for j in 0..sn[1] {
                        for i in 0..sn[0] {
                            let (gi, gj, gk) = (g0[0] + i, g0[1] + j, g0[2] + k);
                            pin[i + sn[0] * (j + sn[1] * k)] =
                                if poisson::is_boundary(grid, gi, gj, gk) {
                                    0.0
                                } else {
                                    interpolate(
                                        &coarse,
                                        &rough.values,
                                        grid.node_position(gi, gj, gk),
                                    )
                                };
                        }
                    }
                }
                let lo = sub.origin;
                let hi = sub.node_position(sub.cells[0], sub.cells[1], sub.cells[2]);
                let inside = buckets.in_box(points, t, lo, hi);
                let pick = |v: &[Vec3]| inside.iter().map(|&p| v[p]).collect::<Vec<_>>();
                let pickf = |v: &[f64]| inside.iter().map(|&p| v[p]).collect::<Vec<_>>();
                let (tp, tn, ta, ts) = (pick(points), pick(normals), pickf(areas), pickf(splat));
                let prior = prior_on(&sub, params);
                let fine = poisson::solve_with(
                    &sub,
                    (&tp, &tn, &ta, &ts),
                    prior.as_ref(),
                    params,
                    Some(Pinned { values: &pin }),
                )?;
                report.tiles += 1;
                report.max_tile_iterations = report.max_tile_iterations.max(fine.iterations);
                worst_residual = worst_residual.max(fine.residual);
                if let Some(prior) = &prior {
                    for k in c0[2]..c1[2] {
                        for j in c0[1]..c1[1] {
                            for i in c0[0]..c1[0] {
                                let s = (i - g0[0]) + sn[0] * ((j - g0[1]) + sn[1] * (k - g0[2]));
                                if prior.weight[s] == 0.0 && prior.target[s] == 0.0 {
                                    report.unpulled += 1;
                                }
                            }
                        }
                    }
                }
                for k in c0[2]..c1[2] {
                    for j in c0[1]..c1[1] {
                        let row = n[0] * (j + n[1] * k);
                        let srow = sn[0] * ((j - g0[1]) + sn[1] * (k - g0[2]));
                        values[row + c0[0]..row + c1[0]].copy_from_slice(
                            &fine.values[srow + c0[0] - g0[0]..srow + c1[0] - g0[0]],
                        );
                    }
                }
                crate::faults::checkpoint("reconstruct: poisson tile");
            }
        }
    }
    let iso = poisson::level_of(grid, &values, points, areas);
    Ok((
        Indicator {
            grid: *grid,
            values,
            iso,
            iterations: report.coarse_iterations + report.max_tile_iterations,
            residual: worst_residual.max(rough.residual),
        },
        report,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::{norm, scale};
    use crate::spatial::KnnIndex;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn unit(v: Vec3) -> Vec3 {
        scale(v, 1.0 / norm(v))
    }

    #[test]
    fn a_tiles_points_from_the_buckets_are_those_in_its_box() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let grid = IsoGrid {
                origin: [rng.random_range(-1.0..1.0), 0.5, -2.0],
                h: rng.random_range(0.01..0.1),
                cells: [rng.random_range(20..90), rng.random_range(20..90), 33],
            };
            let n = grid.nodes();
            let tiling = Tiling {
                core: rng.random_range(16..40),
                halo: rng.random_range(1..30),
                coarse: 4,
            };
            let top = grid.node_position(grid.cells[0], grid.cells[1], grid.cells[2]);
            let points: Vec<Vec3> = (0..3000)
                .map(|_| std::array::from_fn(|a| rng.random_range(grid.origin[a]..top[a])))
                .collect();
            let buckets = Buckets::new(&grid, tiling, &points);
            let per = n.map(|m| m.div_ceil(tiling.core));
            for _ in 0..10 {
                let t: [usize; 3] = std::array::from_fn(|a| rng.random_range(0..per[a]));
                let g0: [usize; 3] =
                    std::array::from_fn(|a| (t[a] * tiling.core).saturating_sub(tiling.halo));
                let g1: [usize; 3] = std::array::from_fn(|a| {
                    (((t[a] + 1) * tiling.core).min(n[a]) - 1 + tiling.halo).min(n[a] - 1)
                });
                let lo = grid.node_position(g0[0], g0[1], g0[2]);
                let hi = grid.node_position(g1[0], g1[1], g1[2]);
                let brute: Vec<usize> = (0..points.len())
                    .filter(|&p| (0..3).all(|a| points[p][a] >= lo[a] && points[p][a] <= hi[a]))
                    .collect();
                assert_eq!(buckets.in_box(&points, t, lo, hi), brute);
            }
        }
    }

    #[test]
    fn a_tile_held_at_the_whole_solution_reproduces_it() {
        // Random oriented points inside a sub-box of the grid, some within a cell of its outer
        // layer (their screening stencils reach it) but none within half a cell (their normal
        // splats stay inside it, unclipped). Held at the whole solve's values there, the
        // sub-box's own solve must give the whole solve's values.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let h = 0.1;
        let grid = IsoGrid {
            origin: [0.0; 3],
            h,
            cells: [16, 14, 12],
        };
        let (g0, g1) = ([3usize, 2, 3], [13usize, 11, 9]);
        let lo = grid.node_position(g0[0], g0[1], g0[2]);
        let hi = grid.node_position(g1[0], g1[1], g1[2]);
        let mut p = vec![];
        let mut nrm = vec![];
        while p.len() < 300 {
            let x: Vec3 =
                std::array::from_fn(|a| rng.random_range(lo[a] + 0.6 * h..hi[a] - 0.6 * h));
            p.push(x);
            nrm.push(unit(std::array::from_fn(|_| rng.random_range(-1.0..1.0))));
        }
        let near_layer = p
            .iter()
            .filter(|x| (0..3).any(|a| x[a] - lo[a] < h || hi[a] - x[a] < h))
            .count();
        assert!(near_layer > 50, "{near_layer} points near the layer");
        let areas = vec![0.01; p.len()];
        let splat = vec![0.0; p.len()];
        let params = PoissonParams {
            tolerance: 1e-12,
            ..PoissonParams::default()
        };
        let whole = poisson::solve(&grid, &p, &nrm, &areas, &splat, None, &params).unwrap();
        let sub = IsoGrid {
            origin: lo,
            h,
            cells: std::array::from_fn(|a| g1[a] - g0[a]),
        };
        let (n, sn) = (grid.nodes(), sub.nodes());
        let at = |i: usize, j: usize, k: usize| {
            whole.values[(g0[0] + i) + n[0] * ((g0[1] + j) + n[1] * (g0[2] + k))]
        };
        let mut pin = vec![0.0; sn[0] * sn[1] * sn[2]];
        for k in 0..sn[2] {
            for j in 0..sn[1] {
                for i in 0..sn[0] {
                    let edge = i == 0
                        || j == 0
                        || k == 0
                        || i == sub.cells[0]
                        || j == sub.cells[1]
                        || k == sub.cells[2];
                    // The start is off everywhere but the layer, so the solve must find the rest.
                    pin[i + sn[0] * (j + sn[1] * k)] = if edge { at(i, j, k) } else { 0.3 };
                }
            }
        }
        let part = poisson::solve_with(
            &sub,
            (&p, &nrm, &areas, &splat),
            None,
            &params,
            Some(Pinned { values: &pin }),
        )
        .unwrap();
        let scale = whole.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for k in 0..sn[2] {
            for j in 0..sn[1] {
                for i in 0..sn[0] {
                    let (a, b) = (part.values[i + sn[0] * (j + sn[1] * k)], at(i, j, k));
                    assert!(
                        (a - b).abs() <= 1e-8 * scale,
                        "node {i},{j},{k}: tile {a}, whole {b}"
                    );
                }
            }
        }
        // The level from the values alone is the solve's own.
        let iso = poisson::level_of(&grid, &whole.values, &p, &areas);
        assert_eq!(iso, whole.iso);
    }

    /// A sphere of radius 1 sampled evenly, its normals outward, without the cap `y > cap`.
    fn open_sphere(count: usize, cap: f64) -> (Vec<Vec3>, Vec<Vec3>, Vec<f64>) {
        let area = 4.0 * std::f64::consts::PI / count as f64;
        let mut out = (vec![], vec![], vec![]);
        for u in crate::demo::fibonacci_sphere(count) {
            if u[1] <= cap {
                out.0.push(u);
                out.1.push(u);
                out.2.push(area);
            }
        }
        out
    }

    /// Mean and largest distance from the vertices of `a` to those of `b`.
    fn vertex_gap(a: &crate::data::mesh::Mesh, b: &crate::data::mesh::Mesh) -> (f64, f64) {
        let index = KnnIndex::build(&b.vertices);
        let d: Vec<f64> = a
            .vertices
            .iter()
            .map(|v| index.nearest(*v).1.sqrt())
            .collect();
        (
            d.iter().sum::<f64>() / d.len() as f64,
            d.iter().fold(0.0, |m: f64, x| m.max(*x)),
        )
    }

    #[test]
    fn tiles_give_the_whole_solves_surface() {
        // An open sphere (its top cap unseen, so the closure depends on the far field too),
        // with a ball prior filling most of it, cut into 27+ tiles.
        let (p, n, a) = open_sphere(3000, 0.5);
        let h = 0.04;
        let grid = poisson::grid_around([-1.0; 3], [1.0; 3], h, 0.1 + 2.0 * h).unwrap();
        let splat = vec![0.0; p.len()];
        let spacing = vec![0.06; p.len()];
        let params = PoissonParams::default();
        let union =
            super::super::union::BallUnion::new(&[[0.0, -0.1, 0.0]], &[0.85], 2.0 * h).unwrap();
        let prior_on = |g: &IsoGrid, q: &PoissonParams| {
            Some(poisson::ball_prior(g, &union, &p, &spacing, q, None))
        };
        let whole_prior = prior_on(&grid, &params);
        let whole =
            poisson::solve(&grid, &p, &n, &a, &splat, whole_prior.as_ref(), &params).unwrap();
        let whole_mesh = poisson::extract(&whole).unwrap();
        for tiling in [
            Tiling {
                core: 16,
                halo: 16,
                coarse: 2,
            },
            Tiling {
                core: 20,
                halo: 16,
                coarse: 4,
            },
        ] {
            let (tiled, report) =
                solve_tiled(&grid, (&p, &n, &a, &splat), &prior_on, &params, tiling).unwrap();
            assert!(report.tiles >= 27, "{report:?}");
            assert!(
                (tiled.iso - whole.iso).abs() < 0.01 * whole.iso,
                "{} {}",
                tiled.iso,
                whole.iso
            );
            let mesh = poisson::extract(&tiled).unwrap();
            assert_eq!(mesh.components().count, 1);
            assert_eq!(mesh.genus(), vec![Some(0)]);
            let (mean, max) = vertex_gap(&mesh, &whole_mesh);
            let (mean2, max2) = vertex_gap(&whole_mesh, &mesh);
            // Measured: mean 0.0003 and largest 0.02–0.05 of a cell (a halo of 8 nodes gave
            // largest gaps of 0.3–0.45 of a cell, at the tile seams next to the hole's rim).
            assert!(
                mean.max(mean2) < 0.01 * h && max.max(max2) < 0.1 * h,
                "{tiling:?}: mean {mean} {mean2}, max {max} {max2} (h {h})"
            );
        }
    }

    #[test]
    fn a_tiled_solve_refuses_the_far_boundary() {
        let (p, n, a) = open_sphere(200, 2.0);
        let grid = poisson::grid_around([-1.0; 3], [1.0; 3], 0.2, 0.3).unwrap();
        let params = PoissonParams {
            boundary: Boundary::Far { centre: [0.0; 3] },
            ..PoissonParams::default()
        };
        let err = solve_tiled(
            &grid,
            (&p, &n, &a, &vec![0.0; p.len()]),
            &|_, _| None,
            &params,
            Tiling::with_core(8),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("poisson_boundary"), "{err}");
    }
}
