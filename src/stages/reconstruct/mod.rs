//! Reconstruction by parts (paper §5.3, DESIGN.md §2): the geometric core. The union of the
//! DUB balls of all parts is one implicit function ([`union::BallUnion`]), isosurfaced into a
//! closed mesh ([`isosurface`]), then refined by interleaving an APSS projection onto the
//! input points of each vertex's own part ([`apss`]) with a least-squares mesh step
//! ([`lsmesh`]), in the manner of Sharf et al. 2006 ([`refine`]).

pub mod apss;
pub mod isosurface;
pub mod lsmesh;
pub mod parts;
pub mod union;

/// Version of the reconstruction method, part of the stage's fingerprint: a run directory made
/// by another method recomputes its mesh. 2: by parts (1 was DUB of the whole cloud).
pub const METHOD_VERSION: u32 = 2;

pub use parts::{
    reconstruct_by_parts, reconstruct_by_parts_on, PartMesh, PartSettings, ReconstructReport,
};

use rayon::prelude::*;

use crate::cluster::{owner, Comm, Local};
use crate::data::mesh::Mesh;
use crate::data::point_set::Vec3;
use crate::error::Result;

/// What [`refine`] did, round by round.
#[derive(Debug, Clone, PartialEq)]
pub struct RefineReport {
    /// The least-squares step's report of every round.
    pub rounds: Vec<lsmesh::LsMeshReport>,
}

/// `rounds` times: project every vertex (`project(vertex index, position)`, e.g. APSS onto the
/// points of the vertex's own part), then pull the projections together with the
/// least-squares mesh step. The connectivity is kept; the result ends on a least-squares step,
/// so it is smooth and close to, not exactly on, the projected surface.
pub fn refine<P: Fn(usize, Vec3) -> Vec3 + Sync>(
    mesh: &Mesh,
    project: &P,
    rounds: usize,
    params: &lsmesh::LsMeshParams,
) -> Result<(Mesh, RefineReport)> {
    refine_on(&Local, mesh, project, rounds, params)
}

/// Vertices (or rows) per block of the rank split: block `b` belongs to rank
/// [`crate::cluster::owner`]`(b, size)`.
/// Unit tests use small blocks so that their small inputs spread over several ranks.
pub const SPLIT_BLOCK: usize = if cfg!(test) { 64 } else { 1024 };

/// As [`refine`], with the projections split over the ranks of `comm` in blocks of
/// [`SPLIT_BLOCK`] vertices and gathered to every rank (each projection is one rank's, so the
/// result is the same bit for bit for any number of ranks); every rank runs the
/// least-squares step and returns the same mesh. Every rank must call it.
pub fn refine_on<P: Fn(usize, Vec3) -> Vec3 + Sync>(
    comm: &dyn Comm,
    mesh: &Mesh,
    project: &P,
    rounds: usize,
    params: &lsmesh::LsMeshParams,
) -> Result<(Mesh, RefineReport)> {
    let mut out = mesh.clone();
    let mut report = RefineReport { rounds: Vec::new() };
    for _ in 0..rounds {
        let projected: Vec<Vec3> = {
            let vertices = &out.vertices;
            let flat = split_rows(comm, vertices.len(), 3, |range| {
                range
                    .into_par_iter()
                    .flat_map_iter(|i| project(i, vertices[i]))
                    .collect()
            });
            flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
        };
        let (x, r) = lsmesh::solve(&out, &projected, params)?;
        out.vertices = x;
        report.rounds.push(r);
        crate::faults::checkpoint("reconstruct: refine round");
    }
    Ok((out, report))
}

/// Rows `0..rows` of `width` values each, computed in blocks of [`SPLIT_BLOCK`] rows by their
/// owning ranks (`f(range)` returns the `range.len() × width` values of a block) and gathered:
/// every rank returns all `rows × width` values. With one rank, `f(0..rows)`.
pub fn split_rows<F: Fn(std::ops::Range<usize>) -> Vec<f64>>(
    comm: &dyn Comm,
    rows: usize,
    width: usize,
    f: F,
) -> Vec<f64> {
    if comm.size() == 1 {
        return f(0..rows);
    }
    let blocks = rows.div_ceil(SPLIT_BLOCK);
    let range = |b: usize| b * SPLIT_BLOCK..((b + 1) * SPLIT_BLOCK).min(rows);
    let lens: Vec<usize> = (0..blocks).map(|b| range(b).len() * width).collect();
    let mine = (0..blocks)
        .filter(|&b| owner(b, comm.size()) == comm.rank())
        .flat_map(|b| {
            let v = f(range(b));
            assert_eq!(v.len(), lens[b], "split_rows: a block of the wrong length");
            v
        })
        .collect();
    gather_owned(comm, &lens, mine).concat()
}

/// Items `0..lens.len()` (item `i` is `lens[i]` values, owned by rank
/// [`owner`]`(i, size)`), each rank holding its own items concatenated in order in `local`:
/// every item's values, on every rank. Pure data movement, so exact.
pub fn gather_owned(comm: &dyn Comm, lens: &[usize], local: Vec<f64>) -> Vec<Vec<f64>> {
    let size = comm.size();
    let mut counts = vec![0usize; size];
    for (i, &l) in lens.iter().enumerate() {
        counts[owner(i, size)] += l;
    }
    assert_eq!(counts[comm.rank()], local.len(), "gather_owned: own length");
    let all = if size == 1 {
        local
    } else {
        comm.allgatherv_f64(&local, &counts)
    };
    // Rank r's items start at the sum of the counts before it, in item order.
    let mut cursor: Vec<usize> = counts
        .iter()
        .scan(0, |acc, &c| {
            let start = *acc;
            *acc += c;
            Some(start)
        })
        .collect();
    lens.iter()
        .enumerate()
        .map(|(i, &l)| {
            let r = owner(i, size);
            let item = all[cursor[r]..cursor[r] + l].to_vec();
            cursor[r] += l;
            item
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::norm;
    use crate::spatial::KnnIndex;

    #[test]
    fn refine_pulls_a_shrunken_ball_union_onto_the_points() {
        // Points of the unit sphere; the "union of balls" is one ball of radius 0.85.
        let n = 1500;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let normals: Vec<Vec3> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let s = (1.0 - z * z).sqrt();
                let a = golden * i as f64;
                [s * a.cos(), s * a.sin(), z]
            })
            .collect();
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
        let params = lsmesh::LsMeshParams {
            weight: 2.0,
            ..Default::default()
        };
        let project = |_: usize, x: Vec3| apss::project(&points, &normals, &index, x, 16);
        let (refined, report) = refine(&mesh, &project, 3, &params).unwrap();
        assert_eq!(report.rounds.len(), 3);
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
