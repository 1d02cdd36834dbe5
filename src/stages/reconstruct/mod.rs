//! Reconstruction by parts (paper §5.3, docs/method.md §9): the geometric core. The parts' DUB
//! balls form one union ([`union::BallUnion`]). The default surface (`reconstruct.surface =
//! "poisson"`) is a screened Poisson fit to the oriented working points with the union's
//! trusted balls as a prior on the inside ([`poisson`]), in an unbounded domain bounded by the
//! scan's flat open sides where no view is known ([`cuts`]), whose separate pieces that hold scan
//! points are joined to the body along the indicator's ridge ([`join`]) and whose bridges
//! between parts closer than a cell are opened ([`handles`]); the paper's surface (`"balls"`) is
//! the union isosurfaced into a closed mesh ([`isosurface`]), then refined by interleaving
//! an APSS projection onto the input points of each vertex's own part ([`apss`]) with a
//! least-squares mesh step ([`lsmesh`]), in the manner of Sharf et al. 2006 ([`refine`]).
//! The Poisson surface is cleaned up and written as it is extracted, a layer at a time
//! ([`stream`]), into a [`stream::MeshSink`]: the stage's writes `mesh.ply` and its picture.
//! docs/reconstruction.md says why the default is not the paper's.

pub mod apss;
pub mod cleanup;
pub mod cuts;
pub mod freespace;
pub mod handles;
pub mod isosurface;
pub mod join;
pub mod lsmesh;
pub mod parts;
pub mod poisson;
pub mod stage;
pub mod stream;
pub mod tiles;
pub mod union;

/// Version of the reconstruction method, part of the stage's fingerprint: a run directory made
/// by another method recomputes its mesh. 2: by parts (1 was DUB of the whole cloud). 3:
/// cavities and small pieces dropped, projection only where the data supports it. 4: the
/// surface by screened Poisson with the union of balls as prior (`reconstruct.surface`). 5:
/// segment colours from the pictures' palette ([`crate::render::part_colour`]). 6: the prior
/// on by default, its balls checked against the scanner's lines of sight ([`freespace`]). 7:
/// the Poisson surface's pieces that hold scan points joined to the body ([`join`]).
pub const METHOD_VERSION: u32 = 7;

pub use parts::{
    reconstruct_by_parts, reconstruct_by_parts_into, reconstruct_by_parts_on, PartMesh,
    PartSettings, ReconstructReport,
};

use rayon::prelude::*;

use crate::cluster::{split_rows, Comm, Local};
use crate::data::mesh::Mesh;
use crate::data::point_set::Vec3;
use crate::error::Result;

/// Mesh vertices per squared inverse voxel (`reconstruct.voxel`, fraction of the bbox
/// diagonal) that [`estimate_vertices`] assumes: measured 4.0 on the demo hand at voxel
/// 0.01, 0.007 and 0.005 (benches/README.md). It is the surface's area over the squared
/// diagonal times about 2 (an isosurface has about two vertices per cell it crosses per unit
/// area): a sphere gives about 2, a thin or folded shape more.
pub const VERTICES_PER_INVERSE_VOXEL2: f64 = 4.0;

/// Expected vertices of the reconstructed mesh at grid spacing `voxel` (a fraction of the
/// diagonal): `VERTICES_PER_INVERSE_VOXEL2 / voxel²`.
pub fn estimate_vertices(voxel: f64) -> usize {
    if !(voxel.is_finite() && voxel > 0.0) {
        return 0;
    }
    (VERTICES_PER_INVERSE_VOXEL2 / (voxel * voxel)).ceil() as usize
}

/// Nodes of the Poisson grid ([`poisson`]) at spacing `voxel` (a fraction of the diagonal)
/// around points whose bounding box has side lengths `extent`: the box grown by the Dirichlet
/// margin (a twentieth of the largest side and two cells) and the isosurface's margin cells,
/// as [`parts`] lays it out. Trusted balls may grow the box further, so this is a lower bound,
/// and exact without the prior.
pub fn estimate_poisson_nodes(voxel: f64, extent: Vec3) -> usize {
    estimate_poisson_axes(voxel, extent).iter().product()
}

/// The nodes per axis of the grid [`estimate_poisson_nodes`] counts (zeros for a degenerate
/// spacing).
pub fn estimate_poisson_axes(voxel: f64, extent: Vec3) -> [usize; 3] {
    let diag = extent.iter().map(|e| e * e).sum::<f64>().sqrt();
    let h = voxel * diag;
    if !(h.is_finite() && h > 0.0) {
        return [0; 3];
    }
    let largest = extent.iter().copied().fold(0.0, f64::max);
    let margin = 0.05 * largest + 2.0 * h;
    extent.map(|e| {
        ((e + 2.0 * margin) / h).ceil().max(1.0) as usize + 2 * isosurface::MARGIN_CELLS + 1
    })
}

/// The bytes the Poisson surface step holds at its peak besides the working points, for a grid
/// of `nodes` nodes and `n` points: nine node vectors (the solve's six, the diagonal, the
/// prior's weight and target), each point's splat and interpolation stencils `136·n`. Joining
/// the pieces afterwards ([`join`]) holds the values and at most 10 more bytes per node (a
/// label; the search's map and heap, each bounded to an eighth of the nodes), and opening the
/// handles ([`handles`]) 8, within the solve's.
pub fn poisson_min_bytes(nodes: usize, n: usize) -> u64 {
    72 * nodes as u64 + 136 * n as u64
}

/// Bytes per node that a tiled solve and the steps after it hold over the whole grid: the
/// values (8), the pieces' labels (4, [`join`]), the handles' marks and their order of the
/// inside nodes ([`handles`], at most 12).
pub const TILED_BYTES_PER_NODE: u64 = 24;

/// The bytes of the Poisson step solved by `tiling` ([`tiles`]) for a grid of `nodes` nodes
/// and `n` points: the whole grid's [`TILED_BYTES_PER_NODE`], the points' buckets (8 a
/// point), and the largest of the coarse solve and one tile's, each as
/// [`poisson_min_bytes`] has it.
pub fn tiled_min_bytes(nodes: usize, n: usize, tiling: tiles::Tiling) -> u64 {
    let coarse = nodes.div_ceil(tiling.coarse.pow(3));
    // The points bucketed by tile: an index each, and the buckets' growth.
    let buckets = 8 * n as u64;
    TILED_BYTES_PER_NODE * nodes as u64
        + buckets
        + poisson_min_bytes(coarse.max(tiling.tile_nodes().min(nodes)), n)
}

/// How the Poisson grid of `nodes` nodes fitting `n` points is solved within `grid_bytes`:
/// whole (`None`), or by tiles. `"auto"` solves the whole grid when its
/// [`poisson_min_bytes`] fits, else by the largest tiles (a multiple of 8 nodes, at least
/// [`crate::config::MIN_POISSON_TILE`]) whose [`tiled_min_bytes`] fits, or the smallest when
/// none does (the budget check then names what is missing).
pub fn plan_tiling(
    tile: crate::config::PoissonTile,
    nodes: usize,
    n: usize,
    grid_bytes: u64,
) -> Option<tiles::Tiling> {
    use crate::config::{PoissonTile, MIN_POISSON_TILE};
    match tile {
        PoissonTile::Off => None,
        PoissonTile::Nodes(core) => Some(tiles::Tiling::with_core(core)),
        PoissonTile::Auto if poisson_min_bytes(nodes, n) <= grid_bytes => None,
        PoissonTile::Auto => {
            let side = (nodes as f64).cbrt().ceil() as usize;
            let fits = |core: usize| {
                tiled_min_bytes(nodes, n, tiles::Tiling::with_core(core)) <= grid_bytes
            };
            let best = (MIN_POISSON_TILE..=side.max(MIN_POISSON_TILE))
                .step_by(8)
                .take_while(|&c| fits(c))
                .last()
                .unwrap_or(MIN_POISSON_TILE);
            Some(tiles::Tiling::with_core(best))
        }
    }
}

/// The share of the memory budget the Poisson grid plans with: half of what budget-derived
/// plans may take ([`crate::pipeline::plan_share`]), the rest being the stage's points, map
/// and balls and the values the runner holds for later stages.
pub fn grid_share(memory_budget: u64) -> u64 {
    crate::pipeline::plan_share(memory_budget) / 2
}

/// An honest lower estimate of the bytes the reconstruct stage holds at its peak, besides its
/// inputs (points, diffusion map, initial balls; the kernel is streamed), for `n` working
/// points, a diffusion map of `cols` columns, `parts` parts padded with `padding` neighbours,
/// a mesh of `vertices` vertices (e.g. [`estimate_vertices`]) and `ranks` ranks (each rank
/// needs this much). `m` is the padded part sizes summed, counted as its minimum `n`
/// (padding typically adds 15–20 %), `k = min(padding, n − 1)`, `V` = vertices. The peak is
/// the largest of the steps, each with what lives through it (labels `4·n`, membership lists
/// `4·m`, diffused balls `40·m`):
///
/// - parts: [`crate::stages::segment::min_bytes`]`(n, cols, parts)`;
/// - padding k-NN: the reordered map `8·n·cols`, the k-d tree `4·n + (16 + 16·min(cols,
///   12))·n/8`, the neighbours `4·n·k` (with several ranks `16·n·k` more of gather buffers),
///   the membership table `parts·n` bytes;
/// - DUB: the parts' index tables `4·parts·n`, memberships `8·m`, two generations of balls
///   `80·m` (with several ranks `40·m` more gathered);
/// - mesh: the union's balls, owners and cell index `48·m`; the isosurface `112·V` (vertex
///   keys and positions, two faces per vertex); refinement `208·V` (two meshes, the one-rings,
///   projections, six conjugate-gradient vectors, each vertex's part and owner) and the parts'
///   APSS point copies and k-d trees `96·m`.
pub fn min_bytes(
    n: usize,
    cols: usize,
    parts: usize,
    padding: usize,
    vertices: usize,
    ranks: usize,
) -> u64 {
    let (n64, c, p, v) = (n as u64, cols as u64, parts.min(n) as u64, vertices as u64);
    let k = padding.min(n.saturating_sub(1)) as u64;
    let m = n64;
    let split = ranks > 1;
    let labels = 4 * n64;
    let clustering = crate::stages::segment::min_bytes(n, cols, parts);
    let knn = 8 * n64 * c
        + 4 * n64
        + (16 + 16 * c.min(12)) * n64 / 8
        + 4 * n64 * k
        + if split { 16 * n64 * k } else { 0 }
        + p * n64;
    let dub = 4 * m + 4 * p * n64 + 8 * m + 80 * m + if split { 40 * m } else { 0 };
    let mesh = 4 * m + 40 * m + 48 * m + 112 * v + 208 * v + 96 * m;
    labels + clustering.max(knn).max(dub).max(mesh)
}

/// What [`refine`] did, round by round.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineReport {
    /// The least-squares step's report of every round.
    pub rounds: Vec<lsmesh::LsMeshReport>,
    /// Vertices whose projection the data supported, every round.
    pub supported: Vec<usize>,
}

/// The refinement's weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineParams {
    /// The least-squares step; its `weight` holds a supported vertex to its projection.
    pub ls: lsmesh::LsMeshParams,
    /// The weight that holds an unsupported vertex to where it is: well below `ls.weight`,
    /// so that it follows its projected neighbours rather than staying behind as a spike.
    pub free_weight: f64,
    /// How much of its shape an unsupported vertex keeps each round: its target Laplacian
    /// coordinate is this fraction of its current one. 1 keeps the union of balls' shape and
    /// only carries it along with the projected vertices; 0 fairs it fully (its lumps go,
    /// and with them some volume).
    pub free_detail: f64,
}

/// `rounds` times: project every vertex (`project(vertex index, position, unit normal)`, e.g.
/// APSS onto the points of the vertex's own part; `None` where the data does not support a
/// projection), then pull the projections together with the least-squares mesh step
/// ([`lsmesh::solve_weighted`]): a projected vertex is held to its projection with weight
/// `ls.weight` and faired (target Laplacian 0, the paper's step); any other is held to its
/// own position with `free_weight` and keeps `free_detail` of its Laplacian coordinate, so it
/// moves along with its projected neighbours instead of being left behind. The connectivity
/// is kept; the result ends on a least-squares step, so it is smooth and close to, not
/// exactly on, the projected surface.
pub fn refine<P: Fn(usize, Vec3, Vec3) -> Option<Vec3> + Sync>(
    mesh: &Mesh,
    project: &P,
    rounds: usize,
    params: &RefineParams,
) -> Result<(Mesh, RefineReport)> {
    refine_on(&Local, mesh, project, rounds, params)
}

/// As [`refine`], with the projections split over the ranks of `comm` in blocks of
/// [`crate::cluster::SPLIT_BLOCK`] vertices and gathered to every rank (each projection is one rank's, so the
/// result is the same bit for bit for any number of ranks); every rank runs the
/// least-squares step and returns the same mesh. Every rank must call it.
pub fn refine_on<P: Fn(usize, Vec3, Vec3) -> Option<Vec3> + Sync>(
    comm: &dyn Comm,
    mesh: &Mesh,
    project: &P,
    rounds: usize,
    params: &RefineParams,
) -> Result<(Mesh, RefineReport)> {
    let mut out = mesh.clone();
    let mut report = RefineReport {
        rounds: Vec::new(),
        supported: Vec::new(),
    };
    for _ in 0..rounds {
        let normals = out.vertex_normals();
        // Four values a vertex: 1 and the projection, or 0 and the vertex itself.
        let flat = {
            let vertices = &out.vertices;
            split_rows(comm, vertices.len(), 4, |range| {
                range
                    .into_par_iter()
                    .flat_map_iter(|i| match project(i, vertices[i], normals[i]) {
                        Some(p) => [1.0, p[0], p[1], p[2]],
                        None => [0.0, vertices[i][0], vertices[i][1], vertices[i][2]],
                    })
                    .collect()
            })
        };
        let (targets, weights): (Vec<Vec3>, Vec<f64>) = flat
            .chunks_exact(4)
            .map(|c| {
                let w = if c[0] == 1.0 {
                    params.ls.weight
                } else {
                    params.free_weight
                };
                ([c[1], c[2], c[3]], w)
            })
            .unzip();
        let supported = flat.chunks_exact(4).filter(|c| c[0] == 1.0).count();
        report.supported.push(supported);
        let detail = (supported < targets.len() && params.free_detail > 0.0).then(|| {
            let lap = lsmesh::UmbrellaLaplacian::new(&out);
            let mut delta = vec![[0.0; 3]; targets.len()];
            let mut lx = vec![0.0; targets.len()];
            for d in 0..3 {
                let x: Vec<f64> = out.vertices.iter().map(|p| p[d]).collect();
                lap.apply(&x, &mut lx);
                for (i, c) in flat.chunks_exact(4).enumerate() {
                    if c[0] != 1.0 {
                        delta[i][d] = params.free_detail * lx[i];
                    }
                }
            }
            delta
        });
        let (x, r) =
            lsmesh::solve_weighted(&out, &targets, &weights, detail.as_deref(), &params.ls)?;
        out.vertices = x;
        report.rounds.push(r);
        crate::faults::checkpoint("reconstruct: refine round");
    }
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::norm;
    use crate::spatial::KnnIndex;

    #[test]
    fn the_grid_is_tiled_only_when_it_does_not_fit_and_then_the_tiles_fit() {
        use crate::config::PoissonTile;
        let (nodes, n) = (20_000_000, 10_000);
        let whole = poisson_min_bytes(nodes, n);
        assert_eq!(plan_tiling(PoissonTile::Auto, nodes, n, whole), None);
        assert_eq!(plan_tiling(PoissonTile::Off, nodes, n, 1), None);
        assert_eq!(
            plan_tiling(PoissonTile::Nodes(40), nodes, n, u64::MAX),
            Some(tiles::Tiling::with_core(40))
        );
        for share in [whole - 1, whole / 2, whole * 2 / 5] {
            let t = plan_tiling(PoissonTile::Auto, nodes, n, share).expect("tiled");
            assert!(tiled_min_bytes(nodes, n, t) <= share, "{t:?} in {share}");
            // The next size up would not fit (or is past the grid's side).
            let bigger = tiles::Tiling::with_core(t.core + 8);
            assert!(
                tiled_min_bytes(nodes, n, bigger) > share || t.core + 8 > 272,
                "{t:?}"
            );
        }
        // Below what any tiling needs: the smallest tiles, and the budget check refuses.
        let t = plan_tiling(PoissonTile::Auto, nodes, n, 1 << 20).unwrap();
        assert_eq!(t.core, crate::config::MIN_POISSON_TILE);
        assert!(tiled_min_bytes(nodes, n, t) > 1 << 20);
    }

    #[test]
    fn min_bytes_grows_with_every_size_and_covers_its_largest_buffers() {
        let base = min_bytes(8000, 60, 24, 25, 160_000, 1);
        assert!(min_bytes(16_000, 60, 24, 25, 160_000, 1) > base);
        assert!(min_bytes(8000, 60, 24, 25, 320_000, 1) > base);
        assert!(min_bytes(8000, 60, 24, 25, 160_000, 2) >= base);
        assert!(min_bytes(2_000_000, 60, 48, 25, 0, 1) > min_bytes(2_000_000, 60, 24, 25, 0, 1));
        // At least the refinement's two meshes (24 B a vertex, two 12 B faces a vertex) and
        // the DUB's part index tables.
        assert!(base >= 2 * 48 * 160_000);
        assert!(min_bytes(1_000_000, 60, 24, 25, 0, 1) >= 4 * 24 * 1_000_000);
        assert_eq!(estimate_vertices(0.01), 40_000);
        assert_eq!(estimate_vertices(0.0), 0);
    }

    #[test]
    fn refine_pulls_a_shrunken_ball_union_onto_the_points() {
        // Points of the unit sphere; the "union of balls" is one ball of radius 0.85.
        let n = 1500;
        let normals = crate::demo::fibonacci_sphere(n);
        let points = normals.clone();
        let index = KnnIndex::build(&points);
        let balls = union::BallUnion::new(&[[0.0; 3]], &[0.85], 0.2).unwrap();
        let (lo, hi) = balls.bounds().unwrap();
        let mesh = isosurface::extract_batched(
            &|p: &[Vec3], o: &mut [f64]| balls.values(p, o),
            lo,
            hi,
            0.1,
            8,
        )
        .unwrap();
        let params = RefineParams {
            ls: lsmesh::LsMeshParams {
                weight: 2.0,
                ..Default::default()
            },
            free_weight: 2.0,
            free_detail: 0.0,
        };
        let project =
            |_: usize, x: Vec3, _: Vec3| Some(apss::project(&points, &normals, &index, x, 16));
        let (refined, report) = refine(&mesh, &project, 3, &params).unwrap();
        assert_eq!(report.rounds.len(), 3);
        assert_eq!(report.supported, vec![mesh.vertices.len(); 3]);
        assert_eq!(refined.faces, mesh.faces);
        assert!(refined.edge_manifold_report().is_closed_oriented_manifold());
        let mean =
            |m: &Mesh| m.vertices.iter().map(|p| norm(*p)).sum::<f64>() / m.vertices.len() as f64;
        assert!((mean(&mesh) - 0.85).abs() < 0.01);
        // The least-squares step shrinks a little (umbrella smoothing), far less than DUB did.
        assert!(
            (mean(&refined) - 1.0).abs() < 0.01,
            "mean radius {}",
            mean(&refined)
        );
        let worst = refined
            .vertices
            .iter()
            .map(|p| (norm(*p) - 1.0).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.03, "worst radial error {worst}");
    }
}
