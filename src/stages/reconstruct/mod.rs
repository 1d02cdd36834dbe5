//! Reconstruction by parts (paper §5.3, DESIGN.md §2): the geometric core. The union of the
//! DUB balls of all parts is one implicit function ([`union::BallUnion`]), isosurfaced into a
//! closed mesh ([`isosurface`]), then refined by interleaving an APSS projection onto the
//! input points of each vertex's own part ([`apss`]) with a least-squares mesh step
//! ([`lsmesh`]).

pub mod apss;
pub mod isosurface;
pub mod lsmesh;
pub mod union;
