//! One module per pipeline stage, in DAG order.

pub mod diffusion;
pub mod dub;
pub mod eigen;
pub mod ingest;
pub mod kernel;
pub mod medialize;
pub mod normals;
pub mod reconstruct;
pub mod sample;
pub mod segment;
