//! Stage `kernel`: the medial kernel (paper §4) and the heat kernel it is compared with (§6),
//! evaluated in memory as row blocks of the upper triangle.
//!
//! | module | owns |
//! |---|---|
//! | [`ball`] | the candidate ball of a pair (§4.1): exterior sign test, bisecting plane |
//! | [`tree`] | the kd-tree with per-node moments: exact, early-exit emptiness γ (§4.2) |
//! | [`eval`] | [`KernelEngine`]: φ (§4.3) for every unordered pair once, as [`UpperBlock`]s |
//! | [`dub`] | the DUB sums of eq. 9, exact in fixed point |
//! | [`local`] | scale mode: per-point partner radii from soft shrinking balls |
//! | [`heat`] | the heat kernel of Öztireli et al. 2010 (eq. 10) |
//! | [`reference`](mod@reference) | plain O(n³) brute forces, the oracle of every test |
//!
//! The engine writes nothing: the chunk writer stores the blocks it returns.
//!
//! A block covers rows `i ∈ [a, b)` and holds the entries `(i, j)` with `j > i`; the whole
//! symmetric kernel is the union of all blocks and their transposes. Each pair contributes the
//! same ball to both of its rows' DUB sums: to row `i` in [`UpperBlock::dub_rows`], to row `j`
//! in [`UpperBlock::dub_partners`]; [`DubTotals`] adds them up.

pub mod ball;
pub mod dub;
pub mod eval;
pub mod heat;
pub mod local;
pub mod reference;
pub mod stage;
pub mod tree;

#[cfg(test)]
mod tests;

pub use ball::{candidate_ball, Ball, BallOutcome};
pub use dub::{DubScale, DubSums, DubTerm, DubTotals};
pub use eval::{
    KernelEngine, KernelInput, KernelParams, PairOutcome, PairSelection, PairStats, UpperBlock,
};
pub use heat::{HeatEngine, HeatParams};
pub use tree::KdTree;
