//! The reconstruct stage's shape: what it reads, its memory estimate, and [`run`], which
//! meshes the parts (a collective: the parts' k-means restarts, padding, DUB and projections
//! are split over the ranks) and writes `mesh.ply` and its picture on the root rank.

use crate::config::{FreeSpaceMode, JobConfig, PoissonPoints, Surface};
use crate::data::point_set::{add, sub};
use crate::data::PointSet;
use crate::error::Result;
use crate::io::ply::{write_ply, PlyData};
use crate::pipeline::{StageCtx, StageOutput};
use crate::render;
use crate::stages::{diffusion, files, ingest, kernel, segment};

/// What the stage reads.
pub struct Inputs<'a> {
    /// The job (`[reconstruct]`, and the segmentation, DUB and normals keys it shares).
    pub cfg: &'a JobConfig,
    /// The ingested cloud (its scanner positions).
    pub ing: &'a ingest::Ingested,
    /// The working points, in working order.
    pub working_points: &'a PointSet,
    /// The whole oriented cloud (the normals stage's), which the Poisson solve fits.
    pub cloud: &'a PointSet,
    /// The kernel's chunks and initial balls.
    pub kernel: &'a kernel::stage::KernelArtifacts,
    /// The diffusion map.
    pub map: &'a diffusion::DiffusionMap,
    /// The segmentation (the mesh's colours).
    pub segments: &'a segment::Clustering,
    /// MPI ranks sharing the work.
    pub ranks: usize,
}

/// Peak bytes of the stage: the parts' refinement or, for the Poisson surface, its grid and
/// the lines of sight's depth maps (one per scanner position, or the one estimated).
pub fn min_bytes(x: &Inputs<'_>) -> u64 {
    let (cfg, w) = (&x.cfg.reconstruct, x.working_points);
    let need = super::min_bytes(
        w.len(),
        x.map.cols,
        cfg.parts,
        cfg.padding,
        super::estimate_vertices(cfg.voxel),
        x.ranks,
    );
    let lines_of_sight = if cfg.poisson_prior > 0.0 && cfg.free_space == FreeSpaceMode::Auto {
        let views = x.ing.scanner_positions(&x.cfg.normals.viewpoints).len();
        super::freespace::min_bytes(w.len(), views.max(1))
    } else {
        0
    };
    // The points the solve fits: the cloud merged per half cell is at most the cloud, and at
    // most about four bins per mesh vertex (a vertex per cell the surface crosses, eight half
    // cells per cell, half of them on the surface); each bin's position, normal and spacing.
    let (fitted, merged) = match cfg.poisson_points {
        PoissonPoints::Full => {
            let bins = x
                .cloud
                .len()
                .min(4 * super::estimate_vertices(cfg.voxel))
                .max(1);
            (bins, 56 * bins as u64)
        }
        PoissonPoints::Working => (w.len(), 0),
    };
    // The Poisson surface replaces the refinement's peak with the grid's, whole or by tiles.
    let nodes =
        super::estimate_poisson_nodes(cfg.voxel, w.bbox().map_or([0.0; 3], |b| sub(b.max, b.min)));
    let grid = match super::plan_tiling(
        cfg.poisson_tile,
        nodes,
        fitted,
        super::grid_share(x.cfg.job.memory_budget.0),
    ) {
        None => super::poisson_min_bytes(nodes, fitted),
        // The whole grid's values outlive the solve by tiles into the extraction, whose mesh
        // (`112·V`, [`super::min_bytes`]) the whole solve's vectors would have covered.
        Some(tiling) => {
            super::tiled_min_bytes(nodes, fitted, tiling)
                + 112 * super::estimate_vertices(cfg.voxel) as u64
        }
    };
    match cfg.surface {
        Surface::Poisson => need.max(4 * w.len() as u64 + grid + merged + lines_of_sight),
        Surface::Balls => need,
    }
}

/// Mesh the parts on every rank and write the mesh on the root rank.
///
/// # Errors
/// Chunk and numerical errors of the reconstruction; I/O errors naming the file.
pub fn run(ctx: &StageCtx, x: &Inputs<'_>) -> Result<((), StageOutput)> {
    let cfg = x.cfg;
    let matrix = kernel::stage::open_matrix(&x.kernel.chunks)?;
    let settings = super::PartSettings {
        normalize: cfg.segment.normalize,
        restarts: cfg.segment.restarts,
        seed: cfg.job.seed,
        min_part: cfg.reconstruct.min_part,
        dub_t: cfg.dub.t,
        viewpoints: x.ing.scanner_positions(&cfg.normals.viewpoints),
        cloud: Some(x.cloud),
        grid_bytes: super::grid_share(cfg.job.memory_budget.0),
    };
    let (mesh, report) = super::reconstruct_by_parts_on(
        ctx.comm().as_ref(),
        &cfg.reconstruct,
        &settings,
        x.working_points,
        x.map,
        &matrix,
        &x.kernel.balls,
    )?;
    if !ctx.is_root() {
        return Ok(((), StageOutput::default()));
    }
    if report.components > 1 {
        tracing::warn!(
            "reconstruct: the mesh has {} components{}",
            report.components,
            if cfg.kernel.max_radius.is_none() {
                "; on scans with missing data, huge nearly-empty balls can pull parts apart: \
                 try kernel.max_radius = 0.5"
            } else {
                ""
            }
        );
    }
    let origin = x.working_points.origin;
    let abs: Vec<_> = mesh.mesh.vertices.iter().map(|v| add(*v, origin)).collect();
    let normals = mesh.mesh.vertex_normals();
    let parts: Vec<i32> = mesh.vertex_part.iter().map(|&p| p as i32).collect();
    // Colour by the segmentation (what the user looks at); `part` is the reconstruction part
    // (reconstruct.parts clusters).
    let segments: Vec<i32> = mesh
        .vertex_owner
        .iter()
        .map(|&i| x.segments.labels[i as usize] as i32)
        .collect();
    let colours: Vec<[u8; 3]> = segments
        .iter()
        .map(|&s| render::part_colour(s as u32))
        .collect();
    let ply = ctx.dir.join("mesh.ply");
    let mut data = PlyData::new(&abs);
    data.double = files::needs_double(x.working_points);
    data.normals = Some(&normals);
    data.ints
        .push(("part", crate::data::PerPoint::Each(&parts)));
    data.ints
        .push(("segment", crate::data::PerPoint::Each(&segments)));
    data.colors = Some(&colours);
    data.faces = Some(&mesh.mesh.faces);
    data.comments
        .push("medial-stream reconstruction by parts (union of per-part DUB balls)".into());
    write_ply(&ply, &data)?;
    let img = render::mesh_sheet(
        &mesh.mesh.vertices,
        &mesh.mesh.faces,
        Some(&colours),
        files::PREVIEW_PIXELS,
    );
    let png = ctx.dir.join("preview.png");
    render::write_png(&png, &img)?;
    let report = serde_json::to_value(&report).expect("reports serialise");
    Ok(((), files::outputs(vec![ply, png], report)))
}
