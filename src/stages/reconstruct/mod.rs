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

pub use parts::{reconstruct_by_parts, PartMesh, PartSettings, ReconstructReport};

use rayon::prelude::*;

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
    let mut out = mesh.clone();
    let mut report = RefineReport { rounds: Vec::new() };
    for _ in 0..rounds {
        let projected: Vec<Vec3> = out
            .vertices
            .par_iter()
            .enumerate()
            .map(|(i, &x)| project(i, x))
            .collect();
        let (x, r) = lsmesh::solve(&out, &projected, params)?;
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
