//! Stage `eigen`: the top-`k` largest-algebraic eigenpairs of the normalised kernel
//! `S = D^{-1/2} M D^{-1/2}` (docs/method.md §6, paper §4.3), by block Lanczos over an
//! operator that may stream the kernel from disk.
//!
//! | module | owns |
//! |---|---|
//! | [`operator`] | [`BlockOperator`] (`y = S x` for a block, fallible), [`CsrOperator`] in memory |
//! | [`operator`] (split) | [`RowBlocks`], [`RowSplit`]: the fixed row blocks and the ranks holding them |
//! | [`lanczos`] | [`block_lanczos`], its [`LanczosParams`], [`EigenResult`] and [`estimate_bytes`] |
//! | [`disk`] | the kernel chunks as operators: streamed, in memory, split over ranks |
//!
//! Cost is counted in operator applications (passes over the kernel): blocks of `b` vectors
//! per pass, thick restarts and one final true-residual pass keep them few. Largest
//! *algebraic*: the kernel is nearly bipartite and its bottom eigenvalue is near −1
//! (docs/method.md §6), so a largest-magnitude solver would return the wrong end.

pub mod disk;
pub mod lanczos;
pub mod operator;
pub mod stage;
mod tall;

#[cfg(test)]
mod tests;

pub use lanczos::{
    block_lanczos, estimate_bytes, estimate_op_bytes, estimate_rank_bytes, EigenResult,
    LanczosParams,
};
pub use operator::{BlockOperator, CsrOperator, RowBlocks, RowSplit};
