//! # medial-stream
//!
//! Volume-aware distances, volumetric segmentation and reconstruction by parts of incomplete
//! 3D scans with the *medial kernel* (Berger & Silva, "Medial Kernels", CGF 2012), built to
//! run out of core: clouds are memory-mapped, the kernel is spilled to disk as compressed
//! sparse row-block chunks, and the eigensolver streams them.
//!
//! ```text
//!  input ──► ingest ──► normals ──► sample ──► kernel ──► eigen ──► diffusion ──► segment
//!  (PLY/XYZ/    (validate,  (PCA k-NN,  (FPS working  (row-block   (block      (map, distance   (k-means)
//!   LAS/E57/     recentre)   MST orient)  set + carry-  chunks on    Lanczos     fields)            │
//!   builtin:)                             back map)     disk)        over disk)                     ▼
//!                                                          └──► DUB sums ──► dub ──► reconstruct ──► mesh
//! ```
//!
//! | module | owns |
//! |---|---|
//! | [`cluster`] | running as several MPI ranks (feature `mpi`), Slurm submission |
//! | [`config`] | the job file: `[job]` and one table per stage |
//! | [`data`] | the few types that cross stage boundaries: [`data::PointSet`], kernel chunks |
//! | [`io`] | point-cloud readers (PLY, text, LAS/LAZ, E57) and the PLY writer |
//! | [`demo`] | built-in demo shapes with ground-truth parts |
//! | [`stages`] | one module per pipeline stage, in DAG order |
//! | [`pipeline`] | running the stages in a run directory |
//! | [`render`] | PNG previews of a run: point splats, meshes, colormaps |
//! | [`spatial`] | k-nearest-neighbour queries (kiddo) |
//! | [`faults`] | fault injection for the crash tests (`MEDIAL_STREAM_KILL_AT`) |
//! | [`eval`] | surface comparison: mesh sampling, point-to-mesh distance, Chamfer / Hausdorff, F-score, normal consistency, self-intersections |
#![warn(missing_docs)]

pub mod cluster;
pub mod config;
pub mod data;
pub mod demo;
pub mod error;
pub mod eval;
pub mod faults;
pub mod io;
pub mod pipeline;
pub mod render;
pub mod spatial;
pub mod stages;

pub use error::{Error, Result};
