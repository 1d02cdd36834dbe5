//! The small core of types that cross stage boundaries.

pub mod blob;
pub mod chunk;
pub mod column;
pub mod matrix;
pub mod mesh;
pub mod point_set;
pub(crate) mod scratch;
pub mod transpose;

pub use column::{Column, PerPoint};
pub use point_set::{Aabb, PointSet, Vec3};
