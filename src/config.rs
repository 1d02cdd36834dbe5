//! The job file: `[job]` plus one table per stage, with the paper's defaults.
//!
//! Two levels, as ripgrep does it: [`JobConfig`] is what serde reads (unknown keys and wrong
//! types are errors, every missing key takes its default), and [`JobConfig::validate`] checks
//! ranges and cross-field rules, naming the key. The field docs below are the job-file
//! reference; `config/example.toml` shows every key with its default and a test keeps the two
//! in step.
//!
//! Command-line overrides (`--set section.key=value`) are merged into the parsed TOML table
//! before deserialisation, so they obey exactly the same rules as the file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// `job.threads` may ask for at most this many threads per core of the machine: beyond, a
/// run spends its time switching between threads (100,000 threads on 2 cores never finished).
pub const MAX_THREADS_PER_CORE: usize = 8;

/// The largest `ingest.builtin_points`: a demo shape is for trying the tool, and its points
/// are generated in memory (about 100 bytes each with the stages' copies).
pub const MAX_BUILTIN_POINTS: usize = 50_000_000;

/// The tightest `eigen.tolerance`: a few hundred roundings of a unit vector's entries.
pub const MIN_EIGEN_TOLERANCE: f64 = 1e-14;

/// A whole job, as written in `job.toml`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct JobConfig {
    /// `[job]`: input, run directory, budget, threads, seed.
    pub job: JobSection,
    /// `[ingest]`: reading and validating the input.
    pub ingest: IngestConfig,
    /// `[normals]`: normal estimation and orientation.
    pub normals: NormalsConfig,
    /// `[sample]`: the working set.
    pub sample: SampleConfig,
    /// `[kernel]`: the medial (or heat) kernel.
    pub kernel: KernelConfig,
    /// `[eigen]`: the eigensolver.
    pub eigen: EigenConfig,
    /// `[diffusion]`: diffusion map and distances.
    pub diffusion: DiffusionConfig,
    /// `[segment]`: k-means segmentation.
    pub segment: SegmentConfig,
    /// `[dub]`: diffusion of the union of balls.
    pub dub: DubConfig,
    /// `[reconstruct]`: reconstruction by parts.
    pub reconstruct: ReconstructConfig,
    /// `[export]`: the full-resolution cloud with the results, in the formats of other tools.
    pub export: ExportConfig,
}

/// `[job]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct JobSection {
    /// The input cloud: a path (`.ply`, `.xyz`/`.pts`/`.txt`, `.las`/`.laz`, `.e57`) or a
    /// built-in demo shape, `builtin:hand`, `builtin:hand-missing`, `builtin:plates`,
    /// `builtin:capsule`, `builtin:torus`. Relative paths are relative to the job file.
    pub input: String,
    /// Where the run's outputs go. Relative paths are relative to the current directory.
    pub run_dir: PathBuf,
    /// Peak resident memory the run may use, e.g. `"2GiB"`, `"512MiB"` or a byte count.
    pub memory_budget: ByteSize,
    /// Worker threads for the compute pool; 0 means one per core.
    pub threads: usize,
    /// Seed of every random choice (FPS start, Lanczos start block, k-means).
    pub seed: u64,
}

impl Default for JobSection {
    fn default() -> Self {
        JobSection {
            input: String::new(),
            run_dir: PathBuf::from("run"),
            memory_budget: ByteSize(2 << 30),
            threads: 0,
            seed: 1,
        }
    }
}

/// What to do with points that occur twice.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum DuplicatePolicy {
    /// Refuse the input, naming the two indices.
    Error,
    /// Keep the first occurrence, drop the others, and report how many.
    Drop,
}

/// `[ingest]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Exactly coincident points: `"error"` or `"drop"`. Two coincident points have no
    /// bisecting plane, so the kernel cannot relate them.
    pub duplicates: DuplicatePolicy,
    /// Number of points of a `builtin:` demo shape.
    pub builtin_points: usize,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            duplicates: DuplicatePolicy::Error,
            builtin_points: 6000,
        }
    }
}

/// How normals are oriented.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Orientation {
    /// Toward the scanner positions when known, else by MST propagation.
    Auto,
    /// Toward the scanner positions (E57 poses or `normals.viewpoints`); error if none.
    Viewpoints,
    /// Minimum-spanning-tree propagation (Hoppe et al. 1992).
    Mst,
}

/// `[normals]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NormalsConfig {
    /// Estimate normals even when the input has them.
    pub recompute: bool,
    /// Neighbours for PCA and for the orientation graph.
    pub knn: usize,
    /// How estimated normals are oriented.
    pub orient: Orientation,
    /// Scanner positions in the input's coordinates, `[[x, y, z], ...]`; each point is
    /// oriented toward the nearest one.
    pub viewpoints: Vec<[f64; 3]>,
}

impl Default for NormalsConfig {
    fn default() -> Self {
        NormalsConfig {
            recompute: false,
            knn: 16,
            orient: Orientation::Auto,
            viewpoints: vec![],
        }
    }
}

/// `[sample]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SampleConfig {
    /// Working-set size (farthest point sampling); every point when the cloud is smaller.
    pub size: usize,
    /// Above this many input points, FPS runs on voxel representatives first
    /// (one per occupied voxel, ~8 per working point), then exactly on those.
    pub prebin_above: usize,
}

impl Default for SampleConfig {
    fn default() -> Self {
        SampleConfig {
            size: 10_000,
            prebin_above: 2_000_000,
        }
    }
}

/// Which kernel to build.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum KernelKind {
    /// The medial kernel (paper §4).
    Medial,
    /// The heat kernel of Öztireli et al. 2010 (paper eq. 10), for comparison.
    Heat,
}

/// Which pairs the kernel evaluates.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PairMode {
    /// Every unordered pair: the exact kernel.
    All,
    /// Only pairs within a per-point partner radius (soft shrinking ball): scale mode.
    Local,
}

/// `[kernel]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct KernelConfig {
    /// `"medial"` or `"heat"`.
    pub kind: KernelKind,
    /// Emptiness bandwidth σ_e (paper: 2).
    pub sigma_e: f64,
    /// Tangency bandwidth σ_t (paper: 0.7).
    pub sigma_t: f64,
    /// Entries below this are zero (paper: 1e-7).
    pub threshold: f64,
    /// Drop balls with radius above this fraction of the bbox diagonal from the kernel
    /// itself; `"none"` (`None`, the default) is the literal kernel of the paper. 0.5 helped
    /// on most scans measured and doubled the error on one (docs/reconstruction.md), so the
    /// default is still open.
    #[serde(with = "optional_bound")]
    pub max_radius: Option<f64>,
    /// Leave balls above this fraction of the diagonal out of the DUB averages (docs/method.md §11.1).
    pub dub_max_radius: f64,
    /// `"all"` (exact) or `"local"` (scale mode).
    pub pairs: PairMode,
    /// Scale mode keeps a pair when `|p_i − p_j| ≤ 2·local_factor·min(R_i, R_j)`.
    pub local_factor: f64,
    /// Rows per chunk; 0 derives it from the memory budget.
    pub block_rows: usize,
    /// Heat kernel σ_p as a fraction of the bbox diagonal.
    pub heat_sigma_p: f64,
    /// Heat kernel σ_n.
    pub heat_sigma_n: f64,
}

impl Default for KernelConfig {
    fn default() -> Self {
        KernelConfig {
            kind: KernelKind::Medial,
            sigma_e: 2.0,
            sigma_t: 0.7,
            threshold: 1e-7,
            max_radius: None,
            dub_max_radius: 0.5,
            pairs: PairMode::All,
            local_factor: 1.25,
            block_rows: 0,
            heat_sigma_p: 0.02,
            heat_sigma_n: 0.5,
        }
    }
}

/// How many eigenpairs to compute.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EigenCount {
    /// Exactly this many.
    Fixed(usize),
    /// Until `λ_k^t` is negligible against `λ_2^t`.
    Auto,
}

impl Serialize for EigenCount {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            EigenCount::Fixed(n) => s.serialize_u64(*n as u64),
            EigenCount::Auto => s.serialize_str("auto"),
        }
    }
}

impl<'de> Deserialize<'de> for EigenCount {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = EigenCount;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a positive integer or \"auto\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<EigenCount, E> {
                usize::try_from(v).map(EigenCount::Fixed).map_err(|_| {
                    E::custom(format!(
                        "{v} is negative; expected a positive integer or \"auto\""
                    ))
                })
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<EigenCount, E> {
                Ok(EigenCount::Fixed(v as usize))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<EigenCount, E> {
                if v == "auto" {
                    Ok(EigenCount::Auto)
                } else {
                    Err(E::custom(format!(
                        "\"{v}\" is not \"auto\" or a positive integer"
                    )))
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// `[eigen]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EigenConfig {
    /// Number of largest-algebraic eigenpairs, or `"auto"` (paper: 300).
    pub count: EigenCount,
    /// Residual `‖S v − λ v‖` every returned pair must reach.
    pub tolerance: f64,
    /// Vectors per block in block Lanczos (several vectors per pass over the disk).
    pub block_size: usize,
    /// Give up after this many thick restarts.
    pub max_restarts: usize,
    /// `"auto"` count: stop once `(λ_k/λ_2)^t` falls below this.
    pub auto_cut: f64,
}

impl Default for EigenConfig {
    fn default() -> Self {
        EigenConfig {
            count: EigenCount::Fixed(300),
            tolerance: 1e-8,
            block_size: 8,
            max_restarts: 200,
            auto_cut: 1e-6,
        }
    }
}

/// `[diffusion]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DiffusionConfig {
    /// Diffusion time t (paper: 160).
    pub t: f64,
    /// Source points (indices into the input cloud) whose distance fields the run writes.
    pub sources: Vec<usize>,
    /// Source points given by position (input coordinates): the nearest input point is used.
    pub sources_near: Vec<[f64; 3]>,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        DiffusionConfig {
            t: 160.0,
            sources: vec![],
            sources_near: vec![],
        }
    }
}

/// How diffusion coordinates are normalised before k-means.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Normalize {
    /// Raw diffusion coordinates.
    None,
    /// Each row scaled to unit length.
    Unit,
    /// Each coordinate scaled to zero mean and unit variance.
    Standardize,
}

/// When the export stage writes the cloud as LAS/LAZ (`export.las`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LasExport {
    /// When the input is LAS or LAZ: its records written back with the results.
    Auto,
    /// Always: a new LAS 1.4 file for inputs of other formats.
    Always,
    /// Never.
    Never,
}

/// `[export]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ExportConfig {
    /// `"auto"`, `"always"` or `"never"`: write `11-export/cloud.las` (`.laz` for a LAZ
    /// input), every input point with its part as classification and extra bytes `segment`,
    /// `input_classification`, `distance_N` and the normals.
    pub las: LasExport,
}

impl Default for ExportConfig {
    fn default() -> Self {
        ExportConfig {
            las: LasExport::Auto,
        }
    }
}

impl JobConfig {
    /// Whether the input is a LAS or LAZ file (by its extension, as the readers decide).
    pub fn input_is_las(&self) -> bool {
        let lower = self.job.input.to_ascii_lowercase();
        !lower.starts_with("builtin:") && (lower.ends_with(".las") || lower.ends_with(".laz"))
    }

    /// Whether the export stage writes a LAS/LAZ file for this job.
    pub fn exports_las(&self) -> bool {
        match self.export.las {
            LasExport::Auto => self.input_is_las(),
            LasExport::Always => true,
            LasExport::Never => false,
        }
    }
}

/// How the reconstruct stage makes its surface (`reconstruct.surface`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    /// Screened Poisson fitted to the oriented working points, the union of the parts' balls
    /// as a prior on the inside where the data are missing.
    Poisson,
    /// The union of the parts' balls isosurfaced, then refined onto the points (paper §5.3).
    Balls,
}

/// Which balls the scanner's lines of sight may rule out as inside
/// (`reconstruct.free_space`, [`crate::stages::reconstruct::freespace`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum FreeSpaceMode {
    /// Views from the input's scanner positions and `normals.viewpoints`, else one view
    /// estimated from normals that all face one way; a ball any view saw empty is not trusted,
    /// and without any view the prior is not used (nothing could rule a ball out).
    Auto,
    /// No lines of sight: balls are trusted on their contacts alone.
    Off,
}

/// What holds the Poisson indicator at the edge of its grid (`reconstruct.poisson_boundary`,
/// [`crate::stages::reconstruct::poisson::Boundary`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PoissonBoundary {
    /// `"far"` where the prior is wanted but no view of the scanner is known to rule its
    /// balls out (the prior is then not used: nothing but the boundary shapes a hole, and
    /// flat cuts bound it); `"box"` where the lines of sight and the balls shape the unseen
    /// side, with `free_space = "off"`, for the plain solve and for a tiled solve.
    Auto,
    /// The indicator falls to 0 at infinity: holes close as in an unbounded domain.
    Far,
    /// The grid's outer layer is held at 0 (PoissonRecon's Dirichlet boundary), a twentieth
    /// of the extent beyond the data.
    Box,
}

/// What the Poisson prior says about space outside the trusted balls that no view saw
/// (`reconstruct.poisson_shadow`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PoissonShadow {
    /// Nothing: only space a view saw empty is pulled outside; in the scan's shadow the fit
    /// decides.
    Free,
    /// Outside, as everywhere off the trusted balls.
    Outside,
}

/// Which oriented points the Poisson solve fits (`reconstruct.poisson_points`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PoissonPoints {
    /// Every input point, merged per half grid cell (the cloud's own resolution, bounded by
    /// the grid's).
    Full,
    /// The working set only (`sample.size` points).
    Working,
}

/// Whether the Poisson solve runs by tiles (`reconstruct.poisson_tile`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoissonTile {
    /// By tiles when the whole grid's solve would not fit its share of the memory budget.
    Auto,
    /// Always the whole grid.
    Off,
    /// Always by tiles of this many nodes a side.
    Nodes(usize),
}

/// Smallest tile side `reconstruct.poisson_tile` accepts, in nodes.
pub const MIN_POISSON_TILE: usize = 16;

impl Serialize for PoissonTile {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            PoissonTile::Auto => s.serialize_str("auto"),
            PoissonTile::Off => s.serialize_str("off"),
            PoissonTile::Nodes(n) => s.serialize_u64(*n as u64),
        }
    }
}

impl<'de> Deserialize<'de> for PoissonTile {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = PoissonTile;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"auto\", \"off\" or a tile side in grid nodes")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<PoissonTile, E> {
                usize::try_from(v).map(PoissonTile::Nodes).map_err(|_| {
                    E::custom(format!(
                        "{v} is negative; expected \"auto\", \"off\" or a tile side in grid nodes"
                    ))
                })
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<PoissonTile, E> {
                Ok(PoissonTile::Nodes(v as usize))
            }
            fn visit_str<E: serde::de::Error>(
                self,
                v: &str,
            ) -> std::result::Result<PoissonTile, E> {
                match v {
                    "auto" => Ok(PoissonTile::Auto),
                    "off" => Ok(PoissonTile::Off),
                    _ => Err(E::custom(format!(
                        "\"{v}\" is not \"auto\", \"off\" or a tile side in grid nodes"
                    ))),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// `[segment]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SegmentConfig {
    /// Number of parts.
    pub parts: usize,
    /// k-means restarts (k-means++ seeding each time); the lowest objective wins.
    pub restarts: usize,
    /// `"none"`, `"unit"` or `"standardize"` (docs/method.md §7; raw coordinates measured best).
    pub normalize: Normalize,
    /// Smallest part as a fraction of the mean part size (points / parts): smaller k-means
    /// clusters (specks of nearly disconnected points) are left out, clustered again and
    /// given their nearest part ([`crate::stages::segment::cluster_map_on`]); also for the
    /// reconstruction's parts. 0 gives plain k-means.
    pub min_part: f64,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        SegmentConfig {
            parts: 6,
            restarts: 10,
            normalize: Normalize::None,
            min_part: 0.15,
        }
    }
}

/// `[dub]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DubConfig {
    /// Diffusion time of the union of balls (paper: 4).
    pub t: usize,
    /// Per-point fields to medialize as `scalar_<name>_medial`: input properties, or
    /// `distance_N`, the diffusion distance from source `N` of `diffusion.sources`.
    pub medialize: Vec<String>,
}

impl Default for DubConfig {
    fn default() -> Self {
        DubConfig {
            t: 4,
            medialize: vec![],
        }
    }
}

/// `[reconstruct]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReconstructConfig {
    /// Build the mesh at all.
    pub enabled: bool,
    /// How the surface is made from the parts' balls and the points.
    pub surface: Surface,
    /// `surface = "poisson"`: weight pulling the indicator's level through the points, per
    /// cell face of points (Kazhdan & Hoppe's point weight).
    pub poisson_screening: f64,
    /// `surface = "poisson"`: length in grid cells over which the indicator relaxes to the
    /// trusted balls away from the data; 0 = no prior (plain screened Poisson). It applies
    /// only where lines of sight can rule balls out (`free_space`, docs/reconstruction.md).
    pub poisson_prior: f64,
    /// `surface = "poisson"`: a ball is trusted as inside when its contacts with the points
    /// are spread this evenly or better (the length of their mean direction, 0 = all round,
    /// 1 = one side only; 1 trusts every ball).
    pub poisson_trust: f64,
    /// `surface = "poisson"`: balls with a radius above this fraction of the bbox diagonal
    /// are not trusted as inside (`"none"`: no bound).
    #[serde(with = "optional_bound")]
    pub poisson_reach: Option<f64>,
    /// `surface = "poisson"`: whether the scanner's lines of sight rule balls out of the prior
    /// (`"auto"`) or not (`"off"`).
    pub free_space: FreeSpaceMode,
    /// `surface = "poisson"`: the indicator falls to 0 at infinity (`"far"`) or at the grid's
    /// box, a twentieth of the extent beyond the data (`"box"`, PoissonRecon's Dirichlet);
    /// `"auto"`: far where the prior is wanted but no scanner view is known, else the box.
    pub poisson_boundary: PoissonBoundary,
    /// `surface = "poisson"` with the far boundary: a flat open side of the data (a
    /// base the object stood on, which no view saw) bounds the closure, the indicator pulled
    /// to 0 beyond its plane at the prior's weight ([`crate::stages::reconstruct::cuts`];
    /// none with `poisson_prior = 0`); `false` lets every hole close as the far domain would.
    pub poisson_cuts: bool,
    /// `surface = "poisson"`: fit every input point, merged per half grid cell (`"full"`), or
    /// the working set only (`"working"`).
    pub poisson_points: PoissonPoints,
    /// `surface = "poisson"`, with lines of sight: space outside the trusted balls that no
    /// view saw is left to the fit (`"free"`) or pulled outside (`"outside"`).
    pub poisson_shadow: PoissonShadow,
    /// `surface = "poisson"`: a separate piece of the surface holding at least this many of
    /// the fitted points (a thin part the scan saw, closed on its own) is joined to the body
    /// along the indicator's ridge, when the ridge stays above half the level; 0 joins
    /// nothing, leaving such pieces to `min_component`.
    pub poisson_join: usize,
    /// `surface = "poisson"`: a handle of the inside born less than this fraction of the
    /// level above it (a bridge where two parts come closer than the grid separates) is
    /// opened before the surface is extracted; 0 keeps every handle.
    pub poisson_handles: f64,
    /// `surface = "poisson"`: solve the grid by tiles of this many nodes a side, a coarse
    /// solve of the whole giving each tile its edge (`"auto"`: when the whole grid's solve
    /// would not fit the memory budget; `"off"`: never).
    pub poisson_tile: PoissonTile,
    /// Parts for reconstruction by parts (paper: 20–30).
    pub parts: usize,
    /// Points of other parts padded onto each part, nearest in diffusion space (paper: 25).
    pub padding: usize,
    /// Grid spacing as a fraction of the bbox diagonal.
    pub voxel: f64,
    /// APSS projection + least-squares mesh rounds.
    pub refine_iterations: usize,
    /// Weight w of the positional term in the least-squares mesh step.
    pub refine_weight: f64,
    /// A vertex is projected only when its projection lands within this many sample spacings
    /// of an input point (and moves at most `refine_max_move`, and faces the way that point
    /// does); 0 projects every vertex, as the paper does.
    pub refine_support: f64,
    /// Farthest a projection may move a vertex, as a fraction of the bbox diagonal.
    pub refine_max_move: f64,
    /// Weight holding an unsupported vertex where it is, in the least-squares step.
    pub refine_free_weight: f64,
    /// Fraction of its shape (Laplacian coordinate) an unsupported vertex keeps each round: 1
    /// carries the union of balls along with the projected vertices unchanged, 0 fairs it.
    pub refine_free_detail: f64,
    /// Pieces of the isosurface enclosing less than this fraction of the largest piece's
    /// volume are dropped (inner cavities always are).
    pub min_component: f64,
    /// Smallest reconstruction part as a fraction of the mean part size (as
    /// `segment.min_part`; lower, since a small part does no harm here, a speck does).
    pub min_part: f64,
    /// Make the union's balls empty: drop balls centred outside the data, cap every radius
    /// at the distance to the nearest working point. `false`: the union as DUB made it.
    pub empty_balls: bool,
}

impl Default for ReconstructConfig {
    fn default() -> Self {
        ReconstructConfig {
            enabled: true,
            surface: Surface::Poisson,
            poisson_screening: 4.0,
            poisson_prior: 8.0,
            poisson_trust: 0.95,
            poisson_reach: None,
            free_space: FreeSpaceMode::Auto,
            poisson_boundary: PoissonBoundary::Auto,
            poisson_cuts: true,
            poisson_points: PoissonPoints::Working,
            poisson_shadow: PoissonShadow::Free,
            poisson_join: 8,
            poisson_handles: 0.5,
            poisson_tile: PoissonTile::Auto,
            parts: 24,
            padding: 25,
            voxel: 0.005,
            refine_iterations: 3,
            refine_weight: 1.0,
            refine_support: 2.0,
            refine_max_move: 0.1,
            refine_free_weight: 0.1,
            refine_free_detail: 0.5,
            min_component: 0.01,
            min_part: 0.05,
            empty_balls: true,
        }
    }
}

/// A byte count written as an integer or as `"2GiB"`, `"512MiB"`, `"1.5GB"`, `"800k"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct ByteSize(pub u64);

impl ByteSize {
    /// Parse `"2GiB"` and friends.
    pub fn parse(s: &str) -> std::result::Result<ByteSize, String> {
        let t = s.trim();
        let split = t
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(t.len());
        let (num, unit) = t.split_at(split);
        let value: f64 = num
            .parse()
            .map_err(|_| format!("\"{s}\" is not a size like \"2GiB\""))?;
        let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
            "" | "b" => 1.0,
            "k" | "kb" => 1e3,
            "kib" => 1024.0,
            "m" | "mb" => 1e6,
            "mib" => 1024.0 * 1024.0,
            "g" | "gb" => 1e9,
            "gib" => 1024.0 * 1024.0 * 1024.0,
            "t" | "tb" => 1e12,
            "tib" => 1024f64.powi(4),
            other => {
                return Err(format!(
                    "unknown unit \"{other}\" in \"{s}\" (use B, KiB, MiB, GiB, KB, MB, GB)"
                ))
            }
        };
        let bytes = (value * mult).round();
        // 2^64 is the first f64 that does not fit; `as` would saturate silently. Negated so
        // that NaN fails too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(bytes < 18_446_744_073_709_551_616.0) {
            return Err(format!(
                "\"{s}\" is more bytes than a 64-bit count holds (16 EiB)"
            ));
        }
        Ok(ByteSize(bytes as u64))
    }
}

impl std::fmt::Display for ByteSize {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        let b = self.0 as f64;
        if b >= 1024f64.powi(3) {
            write!(f, "{:.2} GiB", b / 1024f64.powi(3))
        } else if b >= 1024f64.powi(2) {
            write!(f, "{:.1} MiB", b / 1024f64.powi(2))
        } else {
            write!(f, "{} B", self.0)
        }
    }
}

impl Serialize for ByteSize {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_u64(self.0)
    }
}

impl<'de> Deserialize<'de> for ByteSize {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = ByteSize;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a byte count or a size such as \"2GiB\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> std::result::Result<ByteSize, E> {
                u64::try_from(v)
                    .map(ByteSize)
                    .map_err(|_| E::custom("a size cannot be negative"))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> std::result::Result<ByteSize, E> {
                Ok(ByteSize(v))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> std::result::Result<ByteSize, E> {
                ByteSize::parse(v).map_err(E::custom)
            }
        }
        d.deserialize_any(V)
    }
}

/// Where a job came from, to resolve relative paths and to point errors at lines.
#[derive(Debug, Clone, Default)]
pub struct Source {
    /// The job file, when there is one.
    pub path: Option<PathBuf>,
    /// Its text.
    pub text: String,
    /// The `--set` overrides as given, in order (`section.key`, the whole argument).
    pub overrides: Vec<(String, String)>,
    /// Every `section.key` the job file or an override sets (the others are defaults).
    pub explicit: std::collections::BTreeSet<String>,
}

impl Source {
    /// Whether the job set `key` (`section.key`) itself, in the file or with `--set`, rather
    /// than leaving it to its default: a default that does not fit the data is adapted with
    /// a warning, a value the user chose is an error.
    pub fn is_explicit(&self, key: &str) -> bool {
        self.explicit.contains(key)
    }

    /// Where the value of `key` came from, for an error about it: the last `--set` argument
    /// that set it (or a key under it), else its line in the job file.
    pub fn origin_of(&self, key: &str) -> String {
        // The key itself, or a table holding it, set on the command line.
        let set = self.overrides.iter().rev().find(|(k, _)| {
            k == key || key.starts_with(&format!("{k}.")) || key.starts_with(&format!("{k}["))
        });
        match set {
            Some((_, arg)) => format!(" (from --set {arg})"),
            None => where_(self, locate_key(&self.text, key)),
        }
    }
}

impl JobConfig {
    /// Load `path` (if any), apply `--set` overrides, deserialise and validate.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be read; [`Error::Config`] naming the key for syntax
    /// errors, unknown keys, wrong types and out-of-range values.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<(JobConfig, Source)> {
        let source = match path {
            Some(p) => Source {
                path: Some(p.to_path_buf()),
                // A job file that cannot be read is a usage error (exit 2), like a bad one.
                text: std::fs::read_to_string(p).map_err(|e| {
                    let why = match e.kind() {
                        std::io::ErrorKind::NotFound => "does not exist".to_string(),
                        _ => e.to_string(),
                    };
                    Error::config("--config", format!("{}: {why}", p.display()))
                })?,
                ..Source::default()
            },
            None => Source::default(),
        };
        JobConfig::parse(source, overrides)
    }

    /// [`JobConfig::load`] of a job whose text is at hand (`source.path` names it in errors).
    ///
    /// # Errors
    /// As [`JobConfig::load`], I/O aside.
    pub fn parse(mut source: Source, overrides: &[String]) -> Result<(JobConfig, Source)> {
        let mut table: toml::Table = source.text.parse().map_err(|e: toml::de::Error| {
            let line = e.span().map(|s| line_of(&source.text, s.start));
            Error::config(
                "(syntax)",
                format!("{}{}", e.message().trim(), where_(&source, line)),
            )
        })?;
        for o in overrides {
            let key = apply_override(&mut table, o)?;
            source.overrides.push((key, o.clone()));
        }
        source.explicit = leaf_keys(&table);
        let cfg: JobConfig =
            serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
                let mut key = e.path().to_string();
                // An unknown key's error is about its table; name the key itself, so that
                // its origin (file line or `--set`) is found.
                let msg = e.inner().message();
                if let Some(field) = msg
                    .strip_prefix("unknown field `")
                    .and_then(|r| r.split('`').next())
                {
                    if !key.ends_with(field) {
                        key = if key == "." || key.is_empty() {
                            field.to_string()
                        } else {
                            format!("{key}.{field}")
                        };
                    }
                }
                let origin = source.origin_of(&key);
                Error::config(key, format!("{}{origin}", e.inner().message().trim()))
            })?;
        cfg.validate().map_err(|e| match e {
            Error::Config { key, reason } => {
                let origin = source.origin_of(&key);
                Error::Config {
                    reason: format!("{reason}{origin}"),
                    key,
                }
            }
            other => other,
        })?;
        Ok((cfg, source))
    }

    /// Check ranges and cross-field rules.
    ///
    /// # Errors
    /// [`Error::Config`] naming the first offending key.
    pub fn validate(&self) -> Result<()> {
        let pos = require_positive;
        fn at_most(key: &str, v: usize, max: usize) -> Result<()> {
            if v <= max {
                Ok(())
            } else {
                Err(Error::config(
                    key,
                    format!("must be at most {max}, got {v}"),
                ))
            }
        }
        // `v` in [0, 1] (NaN is not), `what` saying of what, if anything.
        fn fraction(key: &str, v: f64, what: &str) -> Result<()> {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(Error::config(
                    key,
                    format!("must be between 0 and 1{what}, got {v}"),
                ))
            }
        }
        fn at_least(key: &str, v: usize, min: usize) -> Result<()> {
            if v >= min {
                Ok(())
            } else {
                Err(Error::config(
                    key,
                    format!("must be at least {min}, got {v}"),
                ))
            }
        }
        if self.job.input.trim().is_empty() {
            return Err(Error::config(
                "job.input",
                "missing: give a cloud file or builtin:hand (in the job file or with --set job.input=...)",
            ));
        }
        if self.job.run_dir.as_os_str().is_empty() {
            return Err(Error::config(
                "job.run_dir",
                "is empty: name a directory for the run's outputs",
            ));
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if self.job.threads > MAX_THREADS_PER_CORE * cores {
            return Err(Error::config(
                "job.threads",
                format!(
                    "{} is more than {MAX_THREADS_PER_CORE} per core of this machine's {cores}                      (0 starts one per core)",
                    self.job.threads
                ),
            ));
        }
        if self.job.memory_budget.0 < 64 << 20 {
            return Err(Error::config(
                "job.memory_budget",
                format!("{} is below the 64 MiB minimum", self.job.memory_budget),
            ));
        }
        at_least("ingest.builtin_points", self.ingest.builtin_points, 16)?;
        at_most(
            "ingest.builtin_points",
            self.ingest.builtin_points,
            MAX_BUILTIN_POINTS,
        )?;
        at_most("normals.knn", self.normals.knn, 256)?;
        at_least("normals.knn", self.normals.knn, 3)?;
        for (i, v) in self.normals.viewpoints.iter().enumerate() {
            if v.iter().any(|c| !c.is_finite()) {
                return Err(Error::config(
                    format!("normals.viewpoints[{i}]"),
                    "is not finite",
                ));
            }
        }
        at_least("sample.size", self.sample.size, 2)?;
        pos("kernel.sigma_e", self.kernel.sigma_e)?;
        pos("kernel.sigma_t", self.kernel.sigma_t)?;
        pos("kernel.threshold", self.kernel.threshold)?;
        if self.kernel.threshold >= 1.0 {
            return Err(Error::config("kernel.threshold", "must be below 1"));
        }
        if let Some(r) = self.kernel.max_radius {
            pos("kernel.max_radius", r)?;
        }
        pos("kernel.dub_max_radius", self.kernel.dub_max_radius)?;
        pos("kernel.local_factor", self.kernel.local_factor)?;
        pos("kernel.heat_sigma_p", self.kernel.heat_sigma_p)?;
        pos("kernel.heat_sigma_n", self.kernel.heat_sigma_n)?;
        if let EigenCount::Fixed(k) = self.eigen.count {
            at_least("eigen.count", k, 1)?;
        }
        pos("eigen.tolerance", self.eigen.tolerance)?;
        // Residuals of unit vectors of an operator of norm 1 do not go below rounding: a
        // tighter tolerance would only spend every restart and warn.
        if !(MIN_EIGEN_TOLERANCE..1.0).contains(&self.eigen.tolerance) {
            return Err(Error::config(
                "eigen.tolerance",
                format!(
                    "must be between {MIN_EIGEN_TOLERANCE:e} (rounding) and 1, got {:e}",
                    self.eigen.tolerance
                ),
            ));
        }
        at_least("eigen.block_size", self.eigen.block_size, 1)?;
        at_most("eigen.block_size", self.eigen.block_size, 256)?;
        at_most("eigen.max_restarts", self.eigen.max_restarts, 100_000)?;
        pos("eigen.auto_cut", self.eigen.auto_cut)?;
        if self.eigen.auto_cut >= 1.0 {
            return Err(Error::config(
                "eigen.auto_cut",
                format!(
                    "must be below 1 (a fraction of λ_2^t), got {}",
                    self.eigen.auto_cut
                ),
            ));
        }
        for (i, v) in self.diffusion.sources_near.iter().enumerate() {
            if v.iter().any(|c| !c.is_finite()) {
                return Err(Error::config(
                    format!("diffusion.sources_near[{i}]"),
                    "is not finite",
                ));
            }
        }
        pos("diffusion.t", self.diffusion.t)?;
        at_least("segment.parts", self.segment.parts, 1)?;
        at_least("segment.restarts", self.segment.restarts, 1)?;
        at_most("segment.restarts", self.segment.restarts, 10_000)?;
        at_most("dub.t", self.dub.t, 1_000)?;
        // Counts of the working set cannot exceed it (the cloud's own size is checked when
        // the working set is known, `crate::pipeline::job`).
        let size = self.sample.size;
        let fixed = match self.eigen.count {
            EigenCount::Fixed(k) => Some(k),
            EigenCount::Auto => None,
        };
        for (key, v) in [
            ("eigen.count", fixed),
            ("segment.parts", Some(self.segment.parts)),
            ("reconstruct.parts", Some(self.reconstruct.parts)),
            ("reconstruct.padding", Some(self.reconstruct.padding)),
        ] {
            if let Some(v) = v.filter(|&v| v > size) {
                return Err(Error::config(
                    key,
                    format!("{v} is more than the {size} working points (sample.size)"),
                ));
            }
        }
        at_most(
            "reconstruct.refine_iterations",
            self.reconstruct.refine_iterations,
            100,
        )?;
        const OF_PART: &str = " (a fraction of the mean part size)";
        fraction("segment.min_part", self.segment.min_part, OF_PART)?;
        at_least("reconstruct.parts", self.reconstruct.parts, 1)?;
        pos("reconstruct.voxel", self.reconstruct.voxel)?;
        if !(1e-4..=0.25).contains(&self.reconstruct.voxel) {
            return Err(Error::config(
                "reconstruct.voxel",
                format!(
                    "must be between 1e-4 (10,000 cells along the diagonal) and 0.25 of the \
                     diagonal, got {}",
                    self.reconstruct.voxel
                ),
            ));
        }
        pos("reconstruct.refine_weight", self.reconstruct.refine_weight)?;
        let r = &self.reconstruct;
        if !(r.refine_support.is_finite() && r.refine_support >= 0.0) {
            return Err(Error::config(
                "reconstruct.refine_support",
                format!(
                    "must be 0 (project every vertex) or a positive number of spacings, got {}",
                    r.refine_support
                ),
            ));
        }
        pos("reconstruct.refine_max_move", r.refine_max_move)?;
        pos("reconstruct.refine_free_weight", r.refine_free_weight)?;
        fraction("reconstruct.refine_free_detail", r.refine_free_detail, "")?;
        fraction("reconstruct.min_part", r.min_part, OF_PART)?;
        for (key, v) in [
            ("reconstruct.poisson_screening", r.poisson_screening),
            ("reconstruct.poisson_prior", r.poisson_prior),
        ] {
            if !(v.is_finite() && (0.0..=1e6).contains(&v)) {
                return Err(Error::config(
                    key,
                    format!("must be a number between 0 and 1e6, got {v}"),
                ));
            }
        }
        if let Some(f) = r.poisson_reach {
            pos("reconstruct.poisson_reach", f)?;
        }
        fraction(
            "reconstruct.poisson_handles",
            r.poisson_handles,
            " (a fraction of the level)",
        )?;
        if let PoissonTile::Nodes(t) = r.poisson_tile {
            if !(MIN_POISSON_TILE..=4096).contains(&t) {
                return Err(Error::config(
                    "reconstruct.poisson_tile",
                    format!(
                        "a tile side of {t} nodes is outside {MIN_POISSON_TILE}..=4096 \
                         (or \"auto\", \"off\")"
                    ),
                ));
            }
            if r.poisson_boundary == PoissonBoundary::Far {
                return Err(Error::config(
                    "reconstruct.poisson_tile",
                    "tiles need reconstruct.poisson_boundary = \"box\" (a tile's edge is \
                     held, so the grid's must be too)",
                ));
            }
        }
        fraction("reconstruct.poisson_trust", r.poisson_trust, "")?;
        fraction("reconstruct.min_component", r.min_component, "")?;
        Ok(())
    }

    /// `job.input` as a path resolved against the job file's folder, or `None` for `builtin:`.
    pub fn input_path(&self, source: &Source) -> Option<PathBuf> {
        if self.job.input.starts_with("builtin:") {
            return None;
        }
        let p = PathBuf::from(&self.job.input);
        Some(match (&source.path, p.is_relative()) {
            (Some(job), true) => job.parent().map(|d| d.join(&p)).unwrap_or(p),
            _ => p,
        })
    }
}

/// `Ok` when `v` is a positive finite number, else [`Error::Config`] naming `key`. The one
/// range check every stage's parameters share.
///
/// # Errors
/// [`Error::Config`].
pub fn require_positive(key: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::config(
            key,
            format!("must be a positive number, got {v}"),
        ))
    }
}

fn where_(source: &Source, line: Option<usize>) -> String {
    match (&source.path, line) {
        (Some(p), Some(l)) => format!(" ({} line {l})", p.display()),
        (Some(p), None) => format!(" ({})", p.display()),
        (None, _) => String::new(),
    }
}

fn line_of(text: &str, byte: usize) -> usize {
    text[..byte.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// The 1-based line of `section.key` in `text`, found by a plain scan for the table header and
/// the key: serde errors from a `toml::Value` carry no span, and this is enough for job files.
fn locate_key(text: &str, path: &str) -> Option<usize> {
    let mut parts = path.split('.');
    let section = parts.next()?;
    let key = parts.next();
    let mut in_section = false;
    let mut section_line = None;
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.starts_with('[') {
            in_section = line.trim_matches(|c| c == '[' || c == ']').trim() == section;
            if in_section && section_line.is_none() {
                section_line = Some(i + 1);
            }
            continue;
        }
        if let (true, Some(k)) = (in_section, key) {
            let name = line.split('=').next().unwrap_or("").trim();
            if line.contains('=') && name == k {
                return Some(i + 1);
            }
        }
    }
    section_line
}

/// The dotted names of the keys of `table` that hold values (`section.key`), tables walked.
fn leaf_keys(table: &toml::Table) -> std::collections::BTreeSet<String> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut std::collections::BTreeSet<String>) {
        for (k, v) in t {
            let name = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(inner) => walk(&name, inner, out),
                _ => {
                    out.insert(name);
                }
            }
        }
    }
    let mut out = std::collections::BTreeSet::new();
    walk("", table, &mut out);
    out
}

/// Merge `section.key=value` into `table` and give back `section.key`. The value is read as
/// TOML; a bare word that is not valid TOML is taken as a string, so `--set
/// job.input=scan.ply` works without quotes.
fn apply_override(table: &mut toml::Table, spec: &str) -> Result<String> {
    let (key, value) = spec
        .split_once('=')
        .ok_or_else(|| Error::config(spec, "--set needs section.key=value"))?;
    let key = key.trim();
    let path: Vec<&str> = key.split('.').collect();
    if path.len() < 2 || path.iter().any(|p| p.is_empty()) {
        return Err(Error::config(
            key,
            "--set needs a dotted key such as kernel.sigma_e",
        ));
    }
    let parsed = format!("v = {}", value.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
    let mut node = table;
    for part in &path[..path.len() - 1] {
        let entry = node
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = entry
            .as_table_mut()
            .ok_or_else(|| Error::config(key, format!("`{part}` is not a table")))?;
    }
    node.insert(path[path.len() - 1].to_string(), parsed);
    Ok(key.to_string())
}

/// `kernel.max_radius`: a number, or the string `"none"` for no bound (`None`).
mod optional_bound {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(x) => s.serialize_f64(*x),
            None => s.serialize_str("none"),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Word(String),
        }
        match Raw::deserialize(d) {
            Ok(Raw::Number(x)) => Ok(Some(x)),
            Ok(Raw::Word(w)) if w == "none" => Ok(None),
            Ok(Raw::Word(w)) => Err(D::Error::custom(format!(
                "expected a fraction of the diagonal or \"none\", got \"{w}\""
            ))),
            Err(_) => Err(D::Error::custom(
                "expected a fraction of the diagonal or \"none\"",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load_str(text: &str, sets: &[&str]) -> Result<JobConfig> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("job.toml");
        std::fs::write(&p, text).unwrap();
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        JobConfig::load(Some(&p), &sets).map(|(c, _)| c)
    }

    #[test]
    fn defaults_follow_the_paper() {
        let c = load_str("[job]\ninput = \"builtin:hand\"\n", &[]).unwrap();
        assert_eq!(c.kernel.sigma_e, 2.0);
        assert_eq!(c.kernel.sigma_t, 0.7);
        assert_eq!(c.kernel.threshold, 1e-7);
        assert_eq!(c.eigen.count, EigenCount::Fixed(300));
        assert_eq!(c.diffusion.t, 160.0);
        assert_eq!(c.dub.t, 4);
        assert_eq!(c.reconstruct.parts, 24);
        assert_eq!(c.reconstruct.padding, 25);
    }

    #[test]
    fn unknown_key_names_key_and_line() {
        let e = load_str(
            "[job]\ninput = \"x.ply\"\n[kernel]\nsigma_e = 2.0\nsigma_x = 1\n",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("sigma_x"), "{e}");
        assert!(e.contains("line 5"), "{e}");
    }

    #[test]
    fn unknown_section_is_an_error() {
        let e = load_str("[job]\ninput = \"x.ply\"\n[kernal]\n", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("kernal"), "{e}");
    }

    #[test]
    fn wrong_type_names_key_and_line() {
        let e = load_str(
            "[job]\ninput = \"x.ply\"\n\n[kernel]\nsigma_e = \"big\"\n",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("kernel.sigma_e"), "{e}");
        assert!(e.contains("line 5"), "{e}");
    }

    #[test]
    fn out_of_range_names_key() {
        let e = load_str("[job]\ninput = \"x.ply\"\n[kernel]\nsigma_e = -1.0\n", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("kernel.sigma_e") && e.contains("positive"),
            "{e}"
        );
    }

    #[test]
    fn max_radius_is_a_fraction_or_none_and_the_new_keys_are_range_checked() {
        let base = "[job]\ninput = \"x.ply\"\n";
        assert_eq!(load_str(base, &[]).unwrap().kernel.max_radius, None);
        let c = load_str(base, &["kernel.max_radius=0.5", "kernel.max_radius=none"]).unwrap();
        assert_eq!(c.kernel.max_radius, None);
        let c = load_str(&format!("{base}[kernel]\nmax_radius = 1\n"), &[]).unwrap();
        assert_eq!(c.kernel.max_radius, Some(1.0));
        let e = load_str(base, &["kernel.max_radius=\"huge\""])
            .unwrap_err()
            .to_string();
        assert!(e.contains("kernel.max_radius") && e.contains("none"), "{e}");
        for (set, key) in [
            ("segment.min_part=1.5", "segment.min_part"),
            ("reconstruct.min_part=-0.1", "reconstruct.min_part"),
            (
                "reconstruct.refine_support=-1",
                "reconstruct.refine_support",
            ),
            (
                "reconstruct.refine_free_detail=2",
                "reconstruct.refine_free_detail",
            ),
            (
                "reconstruct.refine_free_weight=0",
                "reconstruct.refine_free_weight",
            ),
            ("reconstruct.min_component=3", "reconstruct.min_component"),
            ("reconstruct.poisson_join=-1", "poisson_join"),
            ("reconstruct.poisson_join=2.5", "poisson_join"),
            ("reconstruct.poisson_handles=1.5", "poisson_handles"),
            ("reconstruct.poisson_tile=8", "poisson_tile"),
            ("reconstruct.poisson_tile=-3", "poisson_tile"),
            ("reconstruct.poisson_tile=\"big\"", "poisson_tile"),
            ("reconstruct.poisson_handles=-0.1", "poisson_handles"),
        ] {
            let e = load_str(base, &[set]).unwrap_err().to_string();
            assert!(e.contains(key), "{set}: {e}");
        }
        let e = load_str(
            base,
            &[
                "reconstruct.poisson_tile=64",
                "reconstruct.poisson_boundary=\"far\"",
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("poisson_tile") && e.contains("box"), "{e}");
        for (set, want) in [
            ("reconstruct.poisson_tile=\"off\"", PoissonTile::Off),
            ("reconstruct.poisson_tile=48", PoissonTile::Nodes(48)),
        ] {
            assert_eq!(
                load_str(base, &[set]).unwrap().reconstruct.poisson_tile,
                want
            );
        }
    }

    #[test]
    fn set_overrides_file_and_reads_toml_or_bare_words() {
        let c = load_str(
            "[job]\ninput = \"x.ply\"\n",
            &[
                "eigen.count=50",
                "job.input=scan.ply",
                "eigen.tolerance=1e-6",
                "eigen.count=auto",
            ],
        )
        .unwrap();
        assert_eq!(c.job.input, "scan.ply");
        assert_eq!(c.eigen.tolerance, 1e-6);
        assert_eq!(c.eigen.count, EigenCount::Auto);
        let c = JobConfig::load(
            None,
            &["job.input=\"a b.ply\"".into(), "eigen.count=50".into()],
        )
        .unwrap()
        .0;
        assert_eq!(c.job.input, "a b.ply");
        assert_eq!(c.eigen.count, EigenCount::Fixed(50));
    }

    #[test]
    fn set_of_unknown_key_is_an_error() {
        let e = JobConfig::load(None, &["job.input=x.ply".into(), "eigen.cuont=5".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("cuont") && e.contains("--set"), "{e}");
    }

    #[test]
    fn errors_say_whether_the_value_came_from_the_file_or_a_set() {
        let file = "[job]\ninput = \"x\"\n[eigen]\ncount = 10.5\n";
        let e = load_str(file, &["eigen.tolerance=1e-6"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 4") && !e.contains("--set"), "{e}");
        let e = load_str("[job]\ninput = \"x\"\n", &["eigen.count=10.5"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--set eigen.count=10.5") && !e.contains("line"),
            "{e}"
        );
        // An unknown key: in the file beside a valid --set of the same section, and on
        // the command line beside a valid file.
        let file = "[job]\ninput = \"x\"\n[eigen]\ncuont = 5\n";
        let e = load_str(file, &["eigen.count=5"]).unwrap_err().to_string();
        assert!(e.contains("cuont") && !e.contains("--set"), "{e}");
        let file = "[job]\ninput = \"x\"\n[eigen]\ncount = 5\n";
        let e = load_str(file, &["eigen.cuont=5"]).unwrap_err().to_string();
        assert!(
            e.contains("cuont") && e.contains("--set eigen.cuont=5"),
            "{e}"
        );
        // A range error found after loading names its origin too.
        let e = load_str("[job]\ninput = \"x\"\n", &["kernel.sigma_e=-1"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--set kernel.sigma_e=-1"), "{e}");
        let e = load_str("[job]\ninput = \"x\"\n\n[kernel]\nsigma_e = -1\n", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 5"), "{e}");
    }

    #[test]
    fn poisson_boundary_and_points_take_their_names_only() {
        let base = "[job]\ninput = \"x\"\n";
        let c = load_str(
            base,
            &[
                "reconstruct.poisson_boundary=\"far\"",
                "reconstruct.poisson_points=\"full\"",
                "reconstruct.poisson_cuts=false",
            ],
        )
        .unwrap();
        assert_eq!(c.reconstruct.poisson_boundary, PoissonBoundary::Far);
        assert_eq!(c.reconstruct.poisson_points, PoissonPoints::Full);
        assert!(!c.reconstruct.poisson_cuts);
        assert!(load_str(base, &[]).unwrap().reconstruct.poisson_cuts);
        for set in [
            "reconstruct.poisson_boundary=\"round\"",
            "reconstruct.poisson_points=\"all\"",
            "reconstruct.poisson_cuts=\"auto\"",
        ] {
            let e = load_str(base, &[set]).unwrap_err().to_string();
            let key = set.split('=').next().unwrap().rsplit('.').next().unwrap();
            assert!(e.contains(key), "{set}: {e}");
        }
    }

    #[test]
    fn ceilings_and_overflowing_sizes_are_errors() {
        let base = "[job]\ninput = \"x\"\n";
        for (set, key) in [
            ("job.threads=100000", "job.threads"),
            (
                "ingest.builtin_points=1000000000000",
                "ingest.builtin_points",
            ),
            ("segment.restarts=1000000000", "segment.restarts"),
            ("dub.t=1000000000", "dub.t"),
            ("segment.parts=20000", "segment.parts"),
            ("eigen.count=20000", "eigen.count"),
            (
                "job.memory_budget=\"99999999999999999999\"",
                "job.memory_budget",
            ),
            ("job.run_dir=\"\"", "job.run_dir"),
            ("eigen.tolerance=1e-300", "eigen.tolerance"),
            ("eigen.auto_cut=5", "eigen.auto_cut"),
            (
                "diffusion.sources_near=[[nan, 0, 0]]",
                "diffusion.sources_near[0]",
            ),
            ("reconstruct.voxel=1e-6", "reconstruct.voxel"),
        ] {
            let e = load_str(base, &[set]).unwrap_err().to_string();
            assert!(e.contains(key), "{set}: {e}");
        }
        assert!(ByteSize::parse("20000000TiB")
            .unwrap_err()
            .contains("64-bit"));
        assert_eq!(
            ByteSize::parse("15.9GiB").unwrap().0,
            (15.9 * (1u64 << 30) as f64).round() as u64
        );
    }

    #[test]
    fn explicit_keys_are_told_from_defaults() {
        let (_, source) =
            JobConfig::load(None, &["job.input=x".into(), "eigen.count=5".into()]).unwrap();
        assert!(source.is_explicit("eigen.count") && source.is_explicit("job.input"));
        assert!(!source.is_explicit("segment.parts"));
    }

    #[test]
    fn missing_input_is_an_error() {
        let e = JobConfig::load(None, &[]).unwrap_err().to_string();
        assert!(e.contains("job.input"), "{e}");
    }

    #[test]
    fn byte_sizes() {
        assert_eq!(ByteSize::parse("2GiB").unwrap().0, 2 << 30);
        assert_eq!(ByteSize::parse("512 MiB").unwrap().0, 512 << 20);
        assert_eq!(ByteSize::parse("1.5GB").unwrap().0, 1_500_000_000);
        assert!(ByteSize::parse("lots").is_err());
        let c = load_str("[job]\ninput=\"x\"\nmemory_budget = 1073741824\n", &[]).unwrap();
        assert_eq!(c.job.memory_budget.0, 1 << 30);
    }

    #[test]
    fn example_config_shows_every_key_with_its_default() {
        let text = include_str!("../config/example.toml");
        let parsed: toml::Table = text.parse().unwrap();
        let mut cfg = JobConfig::default();
        cfg.job.input = parsed["job"]["input"].as_str().unwrap().to_string();
        let defaults = toml::Table::try_from(&cfg).unwrap();
        // Every default key appears in the example, with the same value (job.input aside).
        for (section, table) in &defaults {
            let ex = parsed
                .get(section)
                .and_then(|v| v.as_table())
                .unwrap_or_else(|| panic!("config/example.toml lacks [{section}]"));
            for (key, value) in table.as_table().unwrap() {
                let shown = ex
                    .get(key)
                    .unwrap_or_else(|| panic!("example lacks {section}.{key}"));
                let shown_value = JobConfig::load(
                    None,
                    &[
                        "job.input=x".to_string(),
                        format!("{section}.{key}={shown}"),
                    ],
                )
                .map(|(c, _)| toml::Table::try_from(&c).unwrap()[section][key].clone())
                .unwrap();
                assert_eq!(
                    &shown_value, value,
                    "{section}.{key} in example differs from default"
                );
            }
        }
        // And the example itself loads.
        JobConfig::load(Some(Path::new("config/example.toml")), &[]).unwrap();
    }
}
