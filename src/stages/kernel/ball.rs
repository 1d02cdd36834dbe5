//! The candidate ball of a pair of oriented points (paper §4.1, docs/method.md §3).
//!
//! Both normal lines `p + s·n` are intersected with the bisecting plane of the pair. A line
//! whose intersection lies along `+n` would put the ball outside the shape: the pair is
//! discarded. Among the existing intersections `x_i`, `x_j` and (when both exist) their
//! midpoint, the centre with the smallest radius wins.
//!
//! Everything before the centre is division-free: with `δ = p_j − p_i` the sign of
//! `n_i·u` is the sign of `n_i·δ`, and `|n·u| < ε` is `(n·δ)² < ε²|δ|²`. About a third of all
//! pairs end at that sign test, so it is the first thing done.

use crate::data::point_set::{add, dot, norm, scale, sub, Vec3};

/// A normal line counts as parallel to the bisecting plane (it "fails to intersect") when
/// `|n·u| <` this. Such a line would meet the plane at distance `|δ|/(2|n·u|)`, i.e. more than
/// 5·10⁸ times the pair's separation: far beyond any interior ball of a real shape, while still
/// far above rounding noise of unit vectors (~10⁻¹⁶).
pub const PARALLEL_EPS: f64 = 1e-9;

/// A candidate ball: centre, radius and tangency `τ = |n_i − s_i| + |n_j − s_j|`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ball {
    /// Centre `c_ij`, on the bisecting plane.
    pub c: Vec3,
    /// Radius `r_ij = |p_i − c_ij|`.
    pub r: f64,
    /// Tangency `τ`, with `s = (p − c)/r` the ball's outward normal at `p`.
    pub tau: f64,
}

/// What the candidate step makes of a pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BallOutcome {
    /// A candidate ball.
    Ball(Ball),
    /// One normal line meets the plane along `+n`: the ball would lie outside the shape.
    Exterior,
    /// Neither normal line meets the bisecting plane (both `|n·u| < PARALLEL_EPS`).
    NoIntersection,
    /// `p_i = p_j`: no bisecting plane.
    Coincident,
}

/// The candidate ball of `(p_i, n_i)` and `(p_j, n_j)`.
///
/// Not symmetric to the last bit in `(i, j)` (`r` is measured from `p_i`): the kernel always
/// calls it with `i < j`.
#[inline(always)]
pub fn candidate_ball(pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3) -> BallOutcome {
    let d = sub(pj, pi);
    let d2 = dot(d, d);
    if d2 == 0.0 {
        return BallOutcome::Coincident;
    }
    let ai = dot(ni, d);
    let aj = dot(nj, d);
    let eps2 = PARALLEL_EPS * PARALLEL_EPS * d2;
    let meets_i = ai * ai >= eps2;
    let meets_j = aj * aj >= eps2;
    // s_i = d2 / (2 a_i) must be negative, s_j = −d2 / (2 a_j) must be negative.
    if (meets_i && ai > 0.0) || (meets_j && aj < 0.0) {
        return BallOutcome::Exterior;
    }
    let xi = meets_i.then(|| add(pi, scale(ni, d2 / (2.0 * ai))));
    let xj = meets_j.then(|| add(pj, scale(nj, -d2 / (2.0 * aj))));
    let c = match (xi, xj) {
        (None, None) => return BallOutcome::NoIntersection,
        (Some(x), None) | (None, Some(x)) => x,
        (Some(xi), Some(xj)) => {
            let mid = scale(add(xi, xj), 0.5);
            let mut best = xi;
            let mut best_r2 = dot(sub(pi, xi), sub(pi, xi));
            for x in [mid, xj] {
                let r2 = dot(sub(pi, x), sub(pi, x));
                if r2 < best_r2 {
                    best = x;
                    best_r2 = r2;
                }
            }
            best
        }
    };
    let r = norm(sub(pi, c));
    BallOutcome::Ball(Ball {
        c,
        r,
        tau: tangency(pi, ni, pj, nj, c, r),
    })
}

/// `τ = |n_i − s_i| + |n_j − s_j|` with `s = (p − c)/r`.
#[inline(always)]
pub fn tangency(pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3, c: Vec3, r: f64) -> f64 {
    let inv = 1.0 / r;
    let si = scale(sub(pi, c), inv);
    let sj = scale(sub(pj, c), inv);
    norm(sub(ni, si)) + norm(sub(nj, sj))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::dist2;
    use proptest::prelude::*;

    fn unit(v: Vec3) -> Vec3 {
        scale(v, 1.0 / norm(v))
    }

    #[test]
    fn two_points_of_a_sphere_give_the_sphere() {
        let pi = unit([1.0, 0.2, -0.3]);
        let pj = unit([-0.4, 0.9, 0.1]);
        let BallOutcome::Ball(b) = candidate_ball(pi, pi, pj, pj) else {
            panic!("no ball")
        };
        assert!(norm(b.c) < 1e-12, "{:?}", b.c);
        assert!((b.r - 1.0).abs() < 1e-12);
        assert!(b.tau < 1e-12);
    }

    #[test]
    fn outward_pointing_pair_is_exterior() {
        // Points on a sphere with inward normals: the balls lie outside.
        let pi = unit([1.0, 0.0, 0.0]);
        let pj = unit([0.0, 1.0, 0.0]);
        let out = candidate_ball(pi, scale(pi, -1.0), pj, scale(pj, -1.0));
        assert_eq!(out, BallOutcome::Exterior);
    }

    #[test]
    fn coincident_and_parallel() {
        let p = [0.5, 0.5, 0.5];
        assert_eq!(
            candidate_ball(p, [0.0, 0.0, 1.0], p, [1.0, 0.0, 0.0]),
            BallOutcome::Coincident
        );
        // Two points on a plane z = 0 with normal +z: both normals parallel to the plane.
        let out = candidate_ball(
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
        );
        assert_eq!(out, BallOutcome::NoIntersection);
    }

    #[test]
    fn one_parallel_line_uses_the_other_intersection() {
        // n_i parallel to the plane; n_j = +x meets it at x = 0.5 behind p_j.
        let pi = [0.0, 0.0, 0.0];
        let pj = [1.0, 0.0, 0.0];
        let BallOutcome::Ball(b) = candidate_ball(pi, [0.0, 0.0, 1.0], pj, [1.0, 0.0, 0.0]) else {
            panic!("no ball")
        };
        assert!(dist2(b.c, [0.5, 0.0, 0.0]) < 1e-24);
        assert!((b.r - 0.5).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn ball_is_equidistant_and_on_the_bisector(
            a in prop::array::uniform3(-1.0f64..1.0), b in prop::array::uniform3(-1.0f64..1.0),
            na in prop::array::uniform3(-1.0f64..1.0), nb in prop::array::uniform3(-1.0f64..1.0),
        ) {
            prop_assume!(norm(na) > 1e-3 && norm(nb) > 1e-3 && dist2(a, b) > 1e-6);
            let (na, nb) = (unit(na), unit(nb));
            if let BallOutcome::Ball(ball) = candidate_ball(a, na, b, nb) {
                let ra = norm(sub(a, ball.c));
                let rb = norm(sub(b, ball.c));
                prop_assert!((ra - rb).abs() <= 1e-9 * ra.max(1.0), "{ra} {rb}");
                prop_assert!((ball.r - ra).abs() <= 1e-12 * ra.max(1.0));
                // The centre lies on the bisecting plane.
                let u = sub(b, a);
                let m = scale(add(a, b), 0.5);
                prop_assert!(dot(sub(ball.c, m), u).abs() <= 1e-9 * ra.max(1.0) * norm(u));
                prop_assert!(ball.tau >= 0.0 && ball.tau <= 4.0 + 1e-12);
            }
        }
    }
}
