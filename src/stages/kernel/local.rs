//! Scale mode (`kernel.pairs = "local"`, DESIGN §2a): a per-point partner radius so that only
//! pairs that can plausibly share an interior ball are evaluated.
//!
//! For each point the *soft shrinking ball*: the largest ball tangent at `p_i` along `−n_i`
//! (centre `p_i − R n_i`, radius `R`) whose own emptiness γ stays ≤ 1 — found by bisection on
//! `R` with the moment tree's γ. Unlike the classic shrinking ball (first point inside), one
//! noisy point cannot collapse it. `R_i` is the largest soft radius among the point's 16
//! nearest neighbours (itself included). A pair is evaluated only when
//! `|p_i − p_j| ≤ 2·local_factor·min(R_i, R_j)`; measured on 9 clouds this kept ≥ 99.7% of the
//! mass of the kernel restricted to `r ≤ ½·diagonal` at factor 1.25.

use rayon::prelude::*;

use super::tree::KdTree;
use crate::data::point_set::{scale, sub, Vec3};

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
