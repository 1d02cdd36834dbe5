//! The small core of types that cross stage boundaries.

pub mod chunk;
pub mod point_set;

pub use point_set::{Aabb, PointSet, Vec3};
