//! Tiled isosurfacing of an implicit function `f` (negative inside) into one closed,
//! consistently oriented, crack-free [`Mesh`] — the step that turns the union of DUB balls of
//! all parts into a surface (paper §5.3, docs/method.md §9).
//!
//! # Method: marching tetrahedra on the Kuhn split
//! Every grid cube is split into the six Kuhn (Freudenthal) tetrahedra along its main diagonal
//! `(0,0,0)–(1,1,1)`: tetrahedron `π` is the monotone path `0 → e_π1 → e_π1+e_π2 → (1,1,1)`.
//! The split is the same in every cube, so two neighbouring cubes split their shared face
//! along the same diagonal: the tetrahedra form one simplicial complex of the box. On it the
//! zero set of the piecewise-linear interpolant of `f` is a closed 2-manifold whenever no
//! node value is exactly zero, and marching tetrahedra extracts exactly that zero set (one
//! triangle or one quad per tetrahedron). Unlike marching cubes there is no ambiguous case and
//! no table to get wrong (MC33 has 730 subcases), so the output is crack-free and manifold by
//! construction; the price is about twice the triangles of marching cubes, which the
//! least-squares mesh step does not mind. Dual contouring and surface nets can produce
//! non-manifold vertices; we wanted the manifold guarantee.
//!
//! Sign convention: a node is *inside* when `f < 0`, otherwise outside. `f` should be
//! distance-like (|∇f| ≈ 1, as a signed distance or the union of balls). A node value of
//! magnitude below [`ZERO_NUDGE`]`·h` is pushed out to that magnitude, keeping its sign (zero
//! counts as outside): the vertices of the edges around such a node then lie a hair apart
//! instead of coinciding at the node, so no triangle has zero area.
//! The outermost node layer of the grid is forced outside (to at least the same value), so the
//! mesh is always closed: a surface that leaves the box is clipped to it. Each vertex lies on a grid edge (or
//! a face or body diagonal of a cube), placed by linear interpolation of `f`. Triangles face
//! increasing `f` (outward); their orientation is decided exactly, in integer coordinates,
//! from the tetrahedron's combinatorics, never from rounded positions.
//!
//! # Tiles and determinism
//! The grid is processed tile by tile (a block of `tile_cells³` cells): only one tile's node
//! values are held at a time, evaluated in parallel over the tile's node rows. A vertex is
//! keyed by the **global id of its grid edge** (lower node id × 8 + direction bits): the two
//! tiles that share an edge compute the same key and, from the same global node positions and
//! values, the same position. At the end vertices are numbered by sorted edge key and faces
//! sorted by (global cell, tetrahedron, sub-triangle), so the vertex and face arrays do not
//! depend on the tile size or the thread count. Memory is one tile of values plus the output.

use rayon::prelude::*;

use crate::data::mesh::Mesh;
use crate::data::point_set::{dist2, Vec3};
use crate::error::{Error, Result};

/// Tile edge length in cells used when the caller has no reason to choose (33³ node values,
/// 287 kB per tile).
pub const DEFAULT_TILE_CELLS: usize = 32;

/// Extra cells added around the caller's box on every side, so that a surface just inside the
/// box is not clipped by the forced-outside boundary layer.
pub const MARGIN_CELLS: usize = 2;

/// Node values closer to zero than this times `h` are pushed out to it (and the boundary layer
/// is raised to at least it):
/// small enough to move a vertex by about a millionth of a cell, large enough that the
/// coordinate differences of the tiny triangles it leaves keep ten digits.
pub const ZERO_NUDGE: f64 = 1e-6;

/// At most this many cells per axis: keeps global node ids × 8 inside `u64`.
const MAX_CELLS_PER_AXIS: usize = 1 << 20;

/// The six Kuhn tetrahedra of a cube, as corner indices (bit 0 = +x, bit 1 = +y, bit 2 = +z).
/// Each is a chain `0 ⊂ a ⊂ b ⊂ 7` of corner bit sets, so every edge joins a corner to a
/// superset corner: the lower corner and the difference bits name the edge globally.
const KUHN_TETS: [[u8; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// The regular grid an extraction runs on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IsoGrid {
    /// Position of node `(0, 0, 0)`.
    pub origin: Vec3,
    /// Node spacing.
    pub h: f64,
    /// Cells per axis (nodes per axis are one more).
    pub cells: [usize; 3],
}

impl IsoGrid {
    /// The grid of spacing `h` covering `[bbox_min, bbox_max]` plus [`MARGIN_CELLS`] on every
    /// side.
    pub fn new(bbox_min: Vec3, bbox_max: Vec3, h: f64) -> Result<IsoGrid> {
        if !(h.is_finite() && h > 0.0) {
            return Err(Error::config(
                "reconstruct.h",
                format!("grid spacing must be > 0, got {h}"),
            ));
        }
        let mut origin = [0.0; 3];
        let mut cells = [0usize; 3];
        for a in 0..3 {
            let (lo, hi) = (bbox_min[a], bbox_max[a]);
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(Error::config(
                    "reconstruct.bbox",
                    format!("axis {a}: invalid extent [{lo}, {hi}]"),
                ));
            }
            let inner = ((hi - lo) / h).ceil().max(1.0);
            if inner > MAX_CELLS_PER_AXIS as f64 {
                return Err(Error::config(
                    "reconstruct.h",
                    format!("axis {a}: {inner} cells of size {h} exceed {MAX_CELLS_PER_AXIS}"),
                ));
            }
            cells[a] = inner as usize + 2 * MARGIN_CELLS;
            origin[a] = lo - MARGIN_CELLS as f64 * h;
        }
        Ok(IsoGrid { origin, h, cells })
    }

    /// Nodes per axis.
    pub fn nodes(&self) -> [usize; 3] {
        [self.cells[0] + 1, self.cells[1] + 1, self.cells[2] + 1]
    }

    /// Position of global node `(i, j, k)`: computed the same way whichever tile asks.
    pub fn node_position(&self, i: usize, j: usize, k: usize) -> Vec3 {
        [
            self.origin[0] + i as f64 * self.h,
            self.origin[1] + j as f64 * self.h,
            self.origin[2] + k as f64 * self.h,
        ]
    }

    pub(super) fn node_id(&self, i: usize, j: usize, k: usize) -> u64 {
        let n = self.nodes();
        i as u64 + n[0] as u64 * (j as u64 + n[1] as u64 * k as u64)
    }

    fn cell_id(&self, i: usize, j: usize, k: usize) -> u64 {
        i as u64 + self.cells[0] as u64 * (j as u64 + self.cells[1] as u64 * k as u64)
    }

    pub(super) fn is_boundary_node(&self, i: usize, j: usize, k: usize) -> bool {
        i == 0 || j == 0 || k == 0 || i == self.cells[0] || j == self.cells[1] || k == self.cells[2]
    }
}

/// Isosurface `f = 0` over `[bbox_min, bbox_max]` (plus a margin) at spacing `h`, `tile_cells`
/// cells per tile edge, evaluating `f` in parallel one point at a time.
///
/// The result is the same for every `tile_cells ≥ 1` and every thread count.
pub fn extract<F: Fn(Vec3) -> f64 + Sync>(
    f: &F,
    bbox_min: Vec3,
    bbox_max: Vec3,
    h: f64,
    tile_cells: usize,
) -> Result<Mesh> {
    extract_batched(
        &|points: &[Vec3], out: &mut [f64]| {
            for (p, o) in points.iter().zip(out) {
                *o = f(*p);
            }
        },
        bbox_min,
        bbox_max,
        h,
        tile_cells,
    )
}

/// As [`extract`], with `f` evaluated a node row at a time: `f(points, values)` fills
/// `values[i]` with the function at `points[i]` (rows are evaluated in parallel), so that an
/// evaluator can reuse work between neighbouring points.
pub fn extract_batched<F: Fn(&[Vec3], &mut [f64]) + Sync>(
    f: &F,
    bbox_min: Vec3,
    bbox_max: Vec3,
    h: f64,
    tile_cells: usize,
) -> Result<Mesh> {
    let grid = IsoGrid::new(bbox_min, bbox_max, h)?;
    extract_on_grid(f, &grid, tile_cells)
}

/// As [`extract_batched`] on an explicit grid.
pub fn extract_on_grid<F: Fn(&[Vec3], &mut [f64]) + Sync>(
    f: &F,
    grid: &IsoGrid,
    tile_cells: usize,
) -> Result<Mesh> {
    if tile_cells == 0 {
        return Err(Error::config(
            "reconstruct.tile_cells",
            "must be at least 1",
        ));
    }
    let tiles: [usize; 3] = std::array::from_fn(|a| grid.cells[a].div_ceil(tile_cells));
    let mut vertices = KeyedVertices::new();
    let mut faces = KeyedFaces::new();
    for tk in 0..tiles[2] {
        for tj in 0..tiles[1] {
            for ti in 0..tiles[0] {
                let lo = [ti * tile_cells, tj * tile_cells, tk * tile_cells];
                let hi: [usize; 3] =
                    std::array::from_fn(|a| (lo[a] + tile_cells).min(grid.cells[a]));
                let tile = Tile::evaluate(f, grid, lo, hi)?;
                tile.march(grid, &mut vertices, &mut faces);
                crate::faults::checkpoint("reconstruct: tile");
            }
        }
    }
    Ok(assemble(vertices, faces))
}

/// Number vertices by sorted edge key and faces by sorted face key.
fn assemble(mut vertices: KeyedVertices, mut faces: KeyedFaces) -> Mesh {
    vertices.par_sort_unstable_by_key(|v| v.0);
    vertices.dedup_by(|b, a| {
        debug_assert!(a.0 != b.0 || a.1 == b.1, "one grid edge, two positions");
        a.0 == b.0
    });
    faces.par_sort_unstable_by_key(|t| t.0);
    let keys: Vec<u64> = vertices.iter().map(|v| v.0).collect();
    let index = |k: u64| {
        keys.binary_search(&k)
            .expect("face vertex without a vertex") as u32
    };
    let faces = faces
        .par_iter()
        .map(|(_, t)| [index(t[0]), index(t[1]), index(t[2])])
        .collect();
    Mesh {
        vertices: vertices.into_iter().map(|v| v.1).collect(),
        faces,
    }
}

/// Vertices keyed by global edge id.
type KeyedVertices = Vec<(u64, Vec3)>;
/// Faces keyed by (cell, tetrahedron, sub-triangle), corners by global edge id.
type KeyedFaces = Vec<(u64, [u64; 3])>;

/// One tile's node values: nodes `lo..=hi` per axis, x fastest.
struct Tile {
    lo: [usize; 3],
    dims: [usize; 3],
    values: Vec<f64>,
}

impl Tile {
    fn evaluate<F: Fn(&[Vec3], &mut [f64]) + Sync>(
        f: &F,
        grid: &IsoGrid,
        lo: [usize; 3],
        hi: [usize; 3],
    ) -> Result<Tile> {
        let dims: [usize; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
        let mut values = vec![0.0; dims[0] * dims[1] * dims[2]];
        values
            .par_chunks_mut(dims[0])
            .enumerate()
            .for_each(|(row, out)| {
                let (j, k) = (lo[1] + row % dims[1], lo[2] + row / dims[1]);
                let points: Vec<Vec3> = (0..dims[0])
                    .map(|i| grid.node_position(lo[0] + i, j, k))
                    .collect();
                f(&points, out);
                for (i, v) in out.iter_mut().enumerate() {
                    *v = nudged(grid, [lo[0] + i, j, k], *v);
                }
            });
        if let Some(at) = values.iter().position(|v| v.is_nan()) {
            let (i, j, k) = (
                at % dims[0],
                (at / dims[0]) % dims[1],
                at / (dims[0] * dims[1]),
            );
            let p = grid.node_position(lo[0] + i, lo[1] + j, lo[2] + k);
            return Err(Error::Numerical {
                stage: "reconstruct".into(),
                reason: format!("implicit function is NaN at {p:?}"),
            });
        }
        Ok(Tile { lo, dims, values })
    }

    fn value(&self, i: usize, j: usize, k: usize) -> f64 {
        self.values[i + self.dims[0] * (j + self.dims[1] * k)]
    }

    /// Triangulate every cell of the tile; cells are independent, layers run in parallel.
    fn march(&self, grid: &IsoGrid, vertices: &mut KeyedVertices, faces: &mut KeyedFaces) {
        let layers: Vec<(KeyedVertices, KeyedFaces)> = (0..self.dims[2] - 1)
            .into_par_iter()
            .map(|k| {
                let mut out = (Vec::new(), Vec::new());
                for j in 0..self.dims[1] - 1 {
                    for i in 0..self.dims[0] - 1 {
                        self.march_cell(grid, [i, j, k], &mut out.0, &mut out.1);
                    }
                }
                out.0.sort_unstable_by_key(|v| v.0);
                out.0.dedup_by_key(|v| v.0);
                out
            })
            .collect();
        for (v, f) in layers {
            vertices.extend(v);
            faces.extend(f);
        }
    }

    fn march_cell(
        &self,
        grid: &IsoGrid,
        local: [usize; 3],
        vertices: &mut KeyedVertices,
        faces: &mut KeyedFaces,
    ) {
        let values: [f64; 8] = std::array::from_fn(|c| {
            let (i, j, k) = corner_offset(c as u8);
            self.value(local[0] + i, local[1] + j, local[2] + k)
        });
        let g = [
            self.lo[0] + local[0],
            self.lo[1] + local[1],
            self.lo[2] + local[2],
        ];
        march_cell(grid, g, &values, &mut |face: CellFace| {
            faces.push((face.key, face.corners.map(|c| c.0)));
            vertices.extend(face.corners);
        });
    }
}

/// The value the extraction uses at node `g` for the function's value `v`: pushed off zero
/// to [`ZERO_NUDGE`]`·h` (keeping its sign, zero counting as outside), and at least that on
/// the grid's outer layer, which is forced outside.
pub(super) fn nudged(grid: &IsoGrid, g: [usize; 3], v: f64) -> f64 {
    let nudge = ZERO_NUDGE * grid.h;
    if grid.is_boundary_node(g[0], g[1], g[2]) {
        v.max(nudge)
    } else if v.abs() < nudge {
        if v < 0.0 {
            -nudge
        } else {
            nudge
        }
    } else {
        v
    }
}

/// One triangle of a cell: its key (cell, tetrahedron, sub-triangle; the mesh's face order)
/// and its corners as (global edge id, position).
#[derive(Debug, Clone, Copy)]
pub(super) struct CellFace {
    pub key: u64,
    pub corners: [(u64, Vec3); 3],
}

/// The triangles of the cell whose lowest node is `g`, from its eight corner values (bit 0 =
/// +x, bit 1 = +y, bit 2 = +z; already nudged off zero), in face-key order. The one place the
/// extraction's arithmetic lives, so that every caller places every vertex the same.
pub(super) fn march_cell(
    grid: &IsoGrid,
    g: [usize; 3],
    values: &[f64; 8],
    emit: &mut impl FnMut(CellFace),
) {
    let inside = values.iter().filter(|v| **v < 0.0).count();
    if inside == 0 || inside == 8 {
        return;
    }
    let table = case_table();
    let cell = grid.cell_id(g[0], g[1], g[2]);
    let edge = |p: u8, q: u8| -> (u64, Vec3) {
        let (i, j, k) = corner_offset(p);
        let key = grid.node_id(g[0] + i, g[1] + j, g[2] + k) * 8 + u64::from(p ^ q);
        let (a, b) = (values[p as usize], values[q as usize]);
        let pa = grid.node_position(g[0] + i, g[1] + j, g[2] + k);
        let (i2, j2, k2) = corner_offset(q);
        let pb = grid.node_position(g[0] + i2, g[1] + j2, g[2] + k2);
        let t = a / (a - b);
        let pos = std::array::from_fn(|d| pa[d] + t * (pb[d] - pa[d]));
        (key, pos)
    };
    for (tet, corners) in KUHN_TETS.iter().enumerate() {
        let mask = corners.iter().enumerate().fold(0usize, |m, (s, &c)| {
            m | (usize::from(values[c as usize] < 0.0) << s)
        });
        let case = &table[tet][mask];
        if case.is_empty() {
            continue;
        }
        let v: Vec<(u64, Vec3)> = case.iter().map(|&(p, q)| edge(p, q)).collect();
        let base = (cell * 6 + tet as u64) * 2;
        let face = |key: u64, s: [usize; 3]| CellFace {
            key,
            corners: s.map(|s| v[s]),
        };
        if v.len() == 3 {
            emit(face(base, [0, 1, 2]));
        } else {
            // A quad (cyclic, oriented): split along its shorter diagonal.
            let (a, b) = if dist2(v[1].1, v[3].1) < dist2(v[0].1, v[2].1) {
                ([1, 2, 3], [1, 3, 0])
            } else {
                ([0, 1, 2], [0, 2, 3])
            };
            emit(face(base, a));
            emit(face(base + 1, b));
        }
    }
}

pub(super) fn corner_offset(c: u8) -> (usize, usize, usize) {
    (
        usize::from(c & 1),
        usize::from((c >> 1) & 1),
        usize::from((c >> 2) & 1),
    )
}

/// For each Kuhn tetrahedron and each inside-mask of its four corners, the crossed edges as
/// `(lower corner, upper corner)`: three for a triangle, four in cyclic order for a quad,
/// oriented so that the normal points from the inside corners to the outside ones.
type CaseTable = [[Vec<(u8, u8)>; 16]; 6];

fn case_table() -> &'static CaseTable {
    static TABLE: std::sync::OnceLock<CaseTable> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(|t| std::array::from_fn(|m| case(KUHN_TETS[t], m))))
}

fn case(corners: [u8; 4], mask: usize) -> Vec<(u8, u8)> {
    let inside: Vec<u8> = (0..4)
        .filter(|s| mask & (1 << s) != 0)
        .map(|s| corners[s])
        .collect();
    let outside: Vec<u8> = (0..4)
        .filter(|s| mask & (1 << s) == 0)
        .map(|s| corners[s])
        .collect();
    let e = |a: u8, b: u8| (a.min(b), a.max(b));
    let mut edges = match (inside.len(), outside.len()) {
        (1, 3) => outside.iter().map(|&o| e(inside[0], o)).collect::<Vec<_>>(),
        (3, 1) => inside.iter().map(|&i| e(i, outside[0])).collect(),
        (2, 2) => {
            let (a, b, c, d) = (inside[0], inside[1], outside[0], outside[1]);
            vec![e(a, c), e(a, d), e(b, d), e(b, c)]
        }
        _ => return Vec::new(),
    };
    // Doubled integer coordinates: the midpoint of edge (p, q) is p + q, exactly.
    let pos = |c: u8| -> [i64; 3] {
        let (i, j, k) = corner_offset(c);
        [i as i64, j as i64, k as i64]
    };
    let mid = |(p, q): (u8, u8)| -> [i64; 3] {
        let (a, b) = (pos(p), pos(q));
        [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
    };
    let (m0, m1, m2) = (mid(edges[0]), mid(edges[1]), mid(edges[2]));
    let u = [m1[0] - m0[0], m1[1] - m0[1], m1[2] - m0[2]];
    let v = [m2[0] - m0[0], m2[1] - m0[1], m2[2] - m0[2]];
    let n = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    // Direction from the inside centroid to the outside centroid, scaled to integers.
    let sum = |cs: &[u8]| {
        cs.iter().fold([0i64; 3], |s, &c| {
            let p = pos(c);
            [s[0] + p[0], s[1] + p[1], s[2] + p[2]]
        })
    };
    let (si, so) = (sum(&inside), sum(&outside));
    let (ni, no) = (inside.len() as i64, outside.len() as i64);
    let dir: [i64; 3] = std::array::from_fn(|d| so[d] * ni - si[d] * no);
    let s = n[0] * dir[0] + n[1] * dir[1] + n[2] * dir[2];
    assert!(s != 0, "degenerate marching-tetrahedra case");
    if s < 0 {
        edges.reverse();
    }
    edges
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::norm;
    use std::f64::consts::PI;

    fn sphere(x: Vec3) -> f64 {
        norm(x) - 1.0
    }

    const TORUS_R: f64 = 1.0;
    const TORUS_S: f64 = 0.4;

    fn torus(x: Vec3) -> f64 {
        let q = (x[0] * x[0] + x[1] * x[1]).sqrt() - TORUS_R;
        (q * q + x[2] * x[2]).sqrt() - TORUS_S
    }

    fn assert_closed_single(m: &Mesh, chi: i64) {
        m.validate().unwrap();
        let r = m.edge_manifold_report();
        assert!(r.is_closed_oriented_manifold(), "{r:?}");
        assert_eq!(m.euler_characteristic(), chi);
        assert_eq!(m.components().count, 1);
        assert_eq!(m.genus(), vec![Some(((2 - chi) / 2) as u32)]);
        assert!((0..m.faces.len()).all(|f| norm(m.face_normal_scaled(f)) > 0.0));
    }

    #[test]
    fn every_case_has_one_triangle_or_one_quad() {
        for cases in case_table() {
            assert!(cases[0].is_empty() && cases[15].is_empty());
            for (m, case) in cases.iter().enumerate().take(15).skip(1) {
                let n = case.len();
                let inside = (m as u32).count_ones();
                assert_eq!(n, if inside == 2 { 4 } else { 3 }, "mask {m}");
            }
        }
    }

    #[test]
    fn sphere_is_accurate_closed_genus_zero() {
        let m = extract(&sphere, [-1.0; 3], [1.0; 3], 0.025, DEFAULT_TILE_CELLS).unwrap();
        assert_closed_single(&m, 2);
        let (a, v) = (4.0 * PI, 4.0 / 3.0 * PI);
        assert!((m.area() - a).abs() < 0.01 * a, "area {} vs {a}", m.area());
        assert!(
            (m.volume() - v).abs() < 0.01 * v,
            "volume {} vs {v}",
            m.volume()
        );
        // Outward: vertex normals agree with the radial direction.
        let normals = m.vertex_normals();
        let worst = m
            .vertices
            .iter()
            .zip(&normals)
            .map(|(p, n)| crate::data::point_set::dot(*p, *n) / norm(*p))
            .fold(f64::INFINITY, f64::min);
        assert!(worst > 0.9, "worst normal cosine {worst}");
    }

    #[test]
    fn torus_is_accurate_closed_genus_one() {
        let e = TORUS_R + TORUS_S;
        let m = extract(&torus, [-e, -e, -TORUS_S], [e, e, TORUS_S], 0.025, 20).unwrap();
        assert_closed_single(&m, 0);
        let a = 4.0 * PI * PI * TORUS_R * TORUS_S;
        let v = 2.0 * PI * PI * TORUS_R * TORUS_S * TORUS_S;
        assert!((m.area() - a).abs() < 0.01 * a, "area {} vs {a}", m.area());
        assert!(
            (m.volume() - v).abs() < 0.01 * v,
            "volume {} vs {v}",
            m.volume()
        );
    }

    #[test]
    fn tiling_does_not_change_the_mesh() {
        let f = |x: Vec3| torus([x[0] + 0.013, x[1] - 0.021, x[2] * 1.3]);
        let (lo, hi) = ([-1.5, -1.5, -0.4], [1.5, 1.5, 0.4]);
        let one = extract(&f, lo, hi, 0.1, 1000).unwrap();
        assert_closed_single(&one, 0);
        for (tile, threads) in [(1, 2), (3, 1), (7, 3), (16, 2)] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let m = pool.install(|| extract(&f, lo, hi, 0.1, tile)).unwrap();
            assert_eq!(m.vertices, one.vertices, "tile {tile}");
            assert_eq!(m.faces, one.faces, "tile {tile}");
        }
    }

    #[test]
    fn surface_leaving_the_box_is_clipped_closed() {
        // A half-space through the box: the mesh is the clipped box, still closed.
        let m = extract(&|x: Vec3| x[2] - 0.3, [0.0; 3], [1.0; 3], 0.1, 5).unwrap();
        assert_closed_single(&m, 2);
    }

    #[test]
    fn zero_node_values_stay_manifold() {
        // A half ball cut by the node layer z = 0 (exact in binary at h = 1/8): many node
        // values are exactly zero and count as outside.
        let f = |x: Vec3| (norm(x) - 0.5).max(x[2]).max(x[0] - 0.25);
        assert_eq!(
            IsoGrid::new([-1.0; 3], [1.0; 3], 0.125)
                .unwrap()
                .node_position(0, 0, 10)[2],
            0.0
        );
        let m = extract(&f, [-1.0; 3], [1.0; 3], 0.125, 8).unwrap();
        assert_closed_single(&m, 2);
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert!(extract(&sphere, [-1.0; 3], [1.0; 3], 0.0, 8).is_err());
        assert!(extract(&sphere, [-1.0; 3], [1.0; 3], 0.1, 0).is_err());
        assert!(extract(&sphere, [1.0; 3], [-1.0; 3], 0.1, 8).is_err());
        let e = extract(&|_: Vec3| f64::NAN, [-1.0; 3], [1.0; 3], 0.5, 8).unwrap_err();
        assert!(e.to_string().contains("NaN"), "{e}");
    }

    #[test]
    fn empty_when_all_outside() {
        let m = extract(&|_: Vec3| 1.0, [-1.0; 3], [1.0; 3], 0.5, 8).unwrap();
        assert!(m.vertices.is_empty() && m.faces.is_empty());
    }
}
