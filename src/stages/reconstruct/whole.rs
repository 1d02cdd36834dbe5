//! The `reconstruct` stage as it runs today: the union of the diffused DUB balls of the whole
//! working set, isosurfaced on a grid of `reconstruct.voxel × diagonal`, refined by
//! `reconstruct.refine_iterations` rounds of APSS projection onto the working points and the
//! least-squares mesh step. Each vertex gets the part (segment) of the working point whose ball
//! attains the union's minimum there.
//!
//! Reconstruction *by parts* (§5.3: DUB inside each padded part on the restricted kernel) is
//! the next step; this whole-cloud version is the paper's Figure 8 "mid-left" baseline.

use serde::Serialize;

use super::apss::{project_with, ApssParams};
use super::isosurface::extract_batched;
use super::lsmesh::LsMeshParams;
use super::refine;
use super::union::BallUnion;
use crate::config::ReconstructConfig;
use crate::data::mesh::Mesh;
use crate::data::{PointSet, Vec3};
use crate::error::{Error, Result};
use crate::spatial::KnnIndex;

/// A reconstructed mesh with each vertex's part.
#[derive(Debug, Clone)]
pub struct PartMesh {
    /// The mesh, in the point set's local frame.
    pub mesh: Mesh,
    /// Part of every vertex.
    pub vertex_part: Vec<u32>,
}

/// What the reconstruction reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReconstructReport {
    /// Balls in the union.
    pub balls: usize,
    /// Grid spacing (absolute).
    pub h: f64,
    /// Vertices and faces of the final mesh.
    pub vertices: usize,
    /// Faces.
    pub faces: usize,
    /// Connected components.
    pub components: usize,
    /// Genus per component (`null` where not a closed oriented manifold).
    pub genus: Vec<Option<u32>>,
    /// Whether every edge has exactly two consistently oriented faces.
    pub closed_manifold: bool,
    /// Enclosed volume and surface area.
    pub volume: f64,
    /// Surface area.
    pub area: f64,
}

/// Reconstruct from the diffused balls of the working set (`None`: no ball) with the working
/// points' segment `labels`.
///
/// # Errors
/// [`Error::Numerical`] when there are no balls; isosurfacing and least-squares errors.
pub fn reconstruct_union(
    cfg: &ReconstructConfig,
    points: &PointSet,
    balls: &[Option<(Vec3, f64)>],
    labels: &[u32],
) -> Result<(PartMesh, ReconstructReport)> {
    let owners: Vec<usize> = (0..balls.len()).filter(|&i| balls[i].is_some()).collect();
    if owners.is_empty() {
        return Err(Error::Numerical {
            stage: "reconstruct".into(),
            reason: "no DUB ball to reconstruct from".into(),
        });
    }
    let centres: Vec<Vec3> = owners.iter().map(|&i| balls[i].unwrap().0).collect();
    let radii: Vec<f64> = owners.iter().map(|&i| balls[i].unwrap().1).collect();
    let diag = points.bbox().map(|b| b.diagonal()).unwrap_or(1.0);
    let h = cfg.voxel * diag;
    let union = BallUnion::new(&centres, &radii, 2.0 * h)?;
    let (lo, hi) = union.bounds().expect("non-empty union");
    let mesh = extract_batched(
        &|xs: &[Vec3], out: &mut [f64]| union.values(xs, out),
        lo,
        hi,
        h,
        32,
    )?;
    let normals = points
        .normals
        .as_deref()
        .expect("working points are oriented");
    let index = KnnIndex::build(&points.positions);
    let apss = ApssParams::default();
    let project = |_: usize, x: Vec3| project_with(&points.positions, normals, &index, x, &apss);
    let params = LsMeshParams {
        weight: cfg.refine_weight,
        ..Default::default()
    };
    let (mesh, _) = refine(&mesh, &project, cfg.refine_iterations, &params)?;
    let vertex_part = mesh
        .vertices
        .iter()
        .map(|&v| {
            union
                .value_and_ball(v)
                .1
                .map(|b| labels[owners[b as usize]])
                .unwrap_or(0)
        })
        .collect();
    let edges = mesh.edge_manifold_report();
    let comps = mesh.components();
    let report = ReconstructReport {
        balls: owners.len(),
        h,
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
        components: comps.count,
        genus: mesh.genus(),
        closed_manifold: edges.is_closed_oriented_manifold(),
        volume: mesh.volume(),
        area: mesh.area(),
    };
    Ok((PartMesh { mesh, vertex_part }, report))
}
