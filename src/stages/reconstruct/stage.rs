//! The reconstruct stage's shape: what it reads, its memory estimate, and [`run`], which
//! meshes the parts (a collective: the parts' k-means restarts, padding, DUB and projections
//! are split over the ranks) and writes `mesh.ply` and its picture on the root rank.

use std::collections::VecDeque;
use std::path::PathBuf;

use super::stream::{MeshSink, VertexChunk};
use crate::config::{FreeSpaceMode, JobConfig, PoissonPoints, Surface};
use crate::data::point_set::{sub, Aabb, Vec3};
use crate::data::PointSet;
use crate::error::Result;
use crate::io::ply::{PlyData, PlyMeshWriter};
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
/// the lines of sight's depth maps (one per scanner position, or the one estimated). The
/// Poisson surface is written as it is extracted ([`super::stream`]), so its mesh is not
/// counted, only the grid's labels and a window of layers.
pub fn min_bytes(x: &Inputs<'_>) -> u64 {
    let (cfg, w) = (&x.cfg.reconstruct, x.working_points);
    let vertices = super::estimate_vertices(cfg.voxel);
    let need = super::min_bytes(
        w.len(),
        x.map.cols,
        cfg.parts,
        cfg.padding,
        match cfg.surface {
            Surface::Balls => vertices,
            Surface::Poisson => 0,
        },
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
            let bins = x.cloud.len().min(4 * vertices).max(1);
            (bins, 56 * bins as u64)
        }
        PoissonPoints::Working => (w.len(), 0),
    };
    // The Poisson surface replaces the refinement's peak with the grid's, whole or by tiles,
    // then the values (8 bytes a node, within either) and what streaming the surface holds.
    let axes =
        super::estimate_poisson_axes(cfg.voxel, w.bbox().map_or([0.0; 3], |b| sub(b.max, b.min)));
    let nodes = axes.iter().product();
    let stream = super::stream::min_bytes(vertices, axes[2]);
    let grid = match super::plan_tiling(
        cfg.poisson_tile,
        nodes,
        fitted,
        super::grid_share(x.cfg.job.memory_budget.0),
    ) {
        None => super::poisson_min_bytes(nodes, fitted).max(8 * nodes as u64 + stream),
        Some(tiling) => super::tiled_min_bytes(nodes, fitted, tiling) + stream,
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
    let mut files = MeshFiles::new(ctx, x);
    let mut null = super::stream::NullSink;
    let sink: &mut dyn MeshSink = match files.as_mut() {
        Some(f) => f,
        None => &mut null,
    };
    let report = super::reconstruct_by_parts_into(
        ctx.comm().as_ref(),
        &cfg.reconstruct,
        &settings,
        x.working_points,
        x.map,
        &matrix,
        &x.kernel.balls,
        sink,
    )?;
    let Some(files) = files else {
        return Ok(((), StageOutput::default()));
    };
    if report.mesh.components > 1 {
        tracing::warn!(
            "reconstruct: the mesh has {} components{}",
            report.mesh.components,
            if cfg.kernel.max_radius.is_none() {
                "; on scans with missing data, huge nearly-empty balls can pull parts apart: \
                 try kernel.max_radius = 0.5"
            } else {
                ""
            }
        );
    }
    let (ply, png) = files.finish()?;
    let report = serde_json::to_value(&report).expect("reports serialise");
    Ok(((), files::outputs(vec![ply, png], report)))
}

/// `mesh.ply` and its picture, written as the reconstruction sends the mesh (on the root
/// rank): the vertices in absolute coordinates with their normal, reconstruction part,
/// segment and the segment's colour, the faces after them, and the picture painted face by
/// face. Only the vertices a later face may still use are kept, for the picture.
struct MeshFiles<'a> {
    dir: PathBuf,
    x: &'a Inputs<'a>,
    writer: Option<PlyMeshWriter>,
    sheet: Option<render::MeshSheet>,
    /// Positions and colours of the vertices from `window_start` on.
    window: VecDeque<(Vec3, [u8; 3])>,
    window_start: u32,
}

impl<'a> MeshFiles<'a> {
    /// The root rank's files; `None` on the other ranks.
    fn new(ctx: &StageCtx, x: &'a Inputs<'a>) -> Option<MeshFiles<'a>> {
        ctx.is_root().then(|| MeshFiles {
            dir: ctx.dir.clone(),
            x,
            writer: None,
            sheet: None,
            window: VecDeque::new(),
            window_start: 0,
        })
    }

    /// The layout of `mesh.ply`, with these arrays.
    fn layout<'b>(
        &self,
        positions: &'b [Vec3],
        normals: &'b [Vec3],
        parts: &'b [i32],
        segments: &'b [i32],
        colours: &'b [[u8; 3]],
    ) -> PlyData<'b> {
        let mut data = PlyData::new(positions);
        data.origin = Some(self.x.working_points.origin);
        data.double = files::needs_double(self.x.working_points);
        data.normals = Some(normals);
        data.ints.push(("part", crate::data::PerPoint::Each(parts)));
        data.ints
            .push(("segment", crate::data::PerPoint::Each(segments)));
        data.colors = Some(colours);
        data.faces = Some(&[]);
        data.comments
            .push("medial-stream reconstruction by parts (union of per-part DUB balls)".into());
        data
    }

    fn finish(self) -> Result<(PathBuf, PathBuf)> {
        let (ply, png) = (self.dir.join("mesh.ply"), self.dir.join("preview.png"));
        self.writer
            .expect("the reconstruction began the mesh")
            .finish()?;
        let img = self
            .sheet
            .expect("the reconstruction began the mesh")
            .finish();
        render::write_png(&png, &img)?;
        Ok((ply, png))
    }
}

impl MeshSink for MeshFiles<'_> {
    fn begin(&mut self, vertices: usize, faces: usize, bounds: Option<Aabb>) -> Result<()> {
        let layout = self.layout(&[], &[], &[], &[], &[]);
        self.writer = Some(PlyMeshWriter::create(
            &self.dir.join("mesh.ply"),
            &layout,
            vertices,
            faces,
        )?);
        self.sheet = Some(render::MeshSheet::new(
            bounds.as_ref(),
            files::PREVIEW_PIXELS,
        ));
        Ok(())
    }

    fn vertices(&mut self, c: &VertexChunk<'_>) -> Result<()> {
        let parts: Vec<i32> = c.parts.iter().map(|&p| p as i32).collect();
        // Coloured by the segmentation (what the user looks at); `part` is the
        // reconstruction part (reconstruct.parts clusters).
        let segments: Vec<i32> = c
            .owners
            .iter()
            .map(|&i| self.x.segments.labels[i as usize] as i32)
            .collect();
        let colours: Vec<[u8; 3]> = segments
            .iter()
            .map(|&s| render::part_colour(s as u32))
            .collect();
        let data = self.layout(c.positions, c.normals, &parts, &segments, &colours);
        self.writer.as_mut().expect("begun").vertices(&data)?;
        self.window
            .extend(c.positions.iter().copied().zip(colours.iter().copied()));
        Ok(())
    }

    fn faces(&mut self, faces: &[[u32; 3]], retired: u32) -> Result<()> {
        self.writer.as_mut().expect("begun").faces(faces)?;
        let sheet = self.sheet.as_mut().expect("begun");
        for f in faces {
            let v = f.map(|i| self.window[(i - self.window_start) as usize]);
            sheet.triangle(v.map(|v| v.0), v.map(|v| v.1));
        }
        while self.window_start < retired && !self.window.is_empty() {
            self.window.pop_front();
            self.window_start += 1;
        }
        Ok(())
    }
}
