//! Scale mode (`kernel.pairs = "local"`, docs/method.md §11.4): a per-point partner radius so that only
//! pairs that can plausibly share an interior ball are evaluated.
//!
//! For each point the *soft shrinking ball*: the largest ball tangent at `p_i` along `−n_i`
//! (centre `p_i − R n_i`, radius `R`) whose own emptiness γ stays ≤ 1 — found by bisection on
//! `R` with the moment tree's γ. Unlike the classic shrinking ball (first point inside), one
//! noisy point cannot collapse it. `R_i` is the largest soft radius among the point's 16
//! nearest neighbours (itself included). A pair is evaluated when [`PartnerRule`] admits it:
//! it is *near*, `|p_i − p_j| ≤ 2·local_factor·min(R_i, R_j)`, or it is a *huge-ball* pair
//! (its candidate ball may exceed half the diagonal and its normals agree), the nearly
//! half-space balls that the literal kernel keeps but no local radius reaches.
//!
//! Measured (benches/README.md, `cargo bench --bench kernel -- bound mass`): at factor 1.25
//! the near bound alone keeps 97.5–98.0% of the exact kernel's mass Σφ on the demo hands
//! (≥ 99.3% elsewhere); with the huge-ball pairs ≥ 99.9% on every demo shape and data-set
//! cloud tried, for about 1.5× the pairs of the near bound on the hands.

use rayon::prelude::*;

use super::tree::KdTree;
use crate::data::point_set::{dot, scale, sub, Vec3};

/// The huge-ball slab: pairs whose candidate ball may be larger than this fraction of the
/// largest soft ball (the bbox diagonal) are evaluated too, when their normals agree.
pub const HUGE_BALL: f64 = 0.5;

/// Least `n_i·n_j` of a huge-ball pair (see [`PartnerRule`]).
pub const HUGE_COS: f64 = 0.95;

/// Which pairs scale mode evaluates: `(i, j)` when it is *near*,
/// `|p_i − p_j| ≤ 2·factor·min(R_i, R_j)`, or a *huge-ball* pair: both
/// `|n_i·d|, |n_j·d| < |d|²/(2L)` (`d = p_j − p_i`) and `n_i·n_j ≥ cos`.
///
/// Why the second kind. The candidate ball's radius is at most that of the normal-line
/// intersections it chooses between, `|d|²/(2|n·d|)`, so a ball larger than `L` needs both
/// conditions on `n·d`; its tangency `τ ≥ |n_i − n_j| − |d|/r` is small only when the normals
/// agree. Such balls are nearly half-spaces: a point at depth `δ` adds only `≈ 4δ/r` to γ
/// (docs/method.md §11.4), so the literal kernel keeps them although no local radius reaches that far.
/// On the demo hands they carry 2–3% of the mass at n = 3000.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PartnerRule {
    /// `kernel.local_factor`.
    pub factor: f64,
    /// The huge-ball radius `L` (absolute).
    pub huge: f64,
    /// Least `n_i·n_j` of a huge-ball pair.
    pub cos: f64,
}

impl PartnerRule {
    /// The rule for `factor` and a largest soft ball `max_ball`.
    pub fn new(factor: f64, max_ball: f64) -> PartnerRule {
        PartnerRule {
            factor,
            huge: HUGE_BALL * max_ball,
            cos: HUGE_COS,
        }
    }

    /// True when the near bound admits the pair (`d2 = |p_i − p_j|²`).
    #[inline]
    pub fn near(&self, d2: f64, ri: f64, rj: f64) -> bool {
        let lim = 2.0 * self.factor * ri.min(rj);
        d2 <= lim * lim
    }

    /// True when the huge-ball bound admits the pair. Symmetric in `i` and `j`.
    #[inline]
    pub fn huge_ball(&self, pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3) -> bool {
        // Division-free (`|n·d| < |d|²/(2L)` as `2L·|n·d| < |d|²`), normals first: most pairs
        // the walks test are far apart with disagreeing normals.
        if dot(ni, nj) < self.cos {
            return false;
        }
        let d = sub(pj, pi);
        let (two_l, d2) = (2.0 * self.huge, dot(d, d));
        two_l * dot(ni, d).abs() < d2 && two_l * dot(nj, d).abs() < d2
    }

    /// True when scale mode evaluates the pair.
    pub fn admits(&self, pi: Vec3, ni: Vec3, ri: f64, pj: Vec3, nj: Vec3, rj: f64) -> bool {
        let d = sub(pj, pi);
        self.near(dot(d, d), ri, rj) || self.huge_ball(pi, ni, pj, nj)
    }
}

/// The emptiness a soft ball may have.
pub const SOFT_GAMMA: f64 = 1.0;

/// Neighbours (the point included) over which the soft radius is maxed.
pub const NEIGHBOURS: usize = 16;

/// Bisection steps: `max_ball·2⁻⁴⁰` resolution.
const STEPS: usize = 40;

/// The soft shrinking-ball radius of point `i`: the largest `R ≤ max_ball` found by
/// bisection such that the ball `(p − R n, R)` has γ ≤ [`SOFT_GAMMA`].
pub fn soft_radius(tree: &KdTree, p: Vec3, n: Vec3, i: u32, max_ball: f64) -> f64 {
    let rank = tree.rank(i);
    let empty = |r: f64| {
        let c = sub(p, scale(n, r));
        !tree.gamma(0, c, r, [rank, rank], SOFT_GAMMA).exceeded
    };
    if empty(max_ball) {
        return max_ball;
    }
    let (mut lo, mut hi) = (0.0, max_ball);
    for _ in 0..STEPS {
        let mid = 0.5 * (lo + hi);
        if empty(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// `R_i` for every point: the soft radius maxed over the [`NEIGHBOURS`] nearest points.
pub fn partner_radii(tree: &KdTree, points: &[Vec3], normals: &[Vec3], max_ball: f64) -> Vec<f64> {
    let soft: Vec<f64> = (0..points.len())
        .into_par_iter()
        .map(|i| soft_radius(tree, points[i], normals[i], i as u32, max_ball))
        .collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            tree.nearest(points[i], NEIGHBOURS)
                .iter()
                .fold(0.0f64, |m, &(_, j)| m.max(soft[j as usize]))
        })
        .collect()
}
