//! APSS projection (Guennebaud & Gross 2007, "Algebraic point set surfaces"): the MLS
//! projection of reconstruction by parts (paper §5.3), which pulls the slightly shrunken
//! union-of-balls mesh back onto the input points of each vertex's own part.
//!
//! At a query `q`, an algebraic sphere `s(x) = u0 + u·x + u4|x|²` is fitted to the `k`
//! nearest input points with their normals, weighted by `w = (1 − d²/h²)⁴` with `h` twice the
//! distance to the `k`-th neighbour. The fit is GG07's closed form: the gradient `∇s(p_i)`
//! matches `n_i` in the weighted least-squares sense, then `u0` puts the points on the zero
//! set. We express it about the neighbours' weighted centroid, where the sums simplify
//! (`Σ w p = 0`) and no digits are lost to a far-away origin:
//! `u4 = ½ Σ w p·n / Σ w |p|²`, `u = Σ w n / Σ w`, `u0 = −u4 Σ w |p|² / Σ w`.
//! `q` then moves along the gradient line of `s` (which passes through the sphere's centre)
//! to the nearest root of the quadratic `s(q + tĝ) = 0`. The root is taken in the stable form
//! `t = −2s / (|∇s| + √(|∇s|² − 4 u4 s))`, which tends to the plane projection `−s/|∇s|`
//! as `u4 → 0`, so planes need no special case. The fit–project step is repeated from the
//! projected point until it moves less than `1e-10·h` (or [`ApssParams::max_iterations`]).

use rayon::prelude::*;

use crate::data::point_set::{add, dot, norm, scale, sub, Vec3};
use crate::spatial::KnnIndex;

/// Tuning of the APSS projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApssParams {
    /// Neighbours per fit.
    pub k: usize,
    /// Support radius as a multiple of the distance to the `k`-th neighbour.
    pub support: f64,
    /// Fit–project rounds at most.
    pub max_iterations: usize,
    /// Stop when a round moves the point less than this times the support radius.
    pub tolerance: f64,
}

impl Default for ApssParams {
    fn default() -> Self {
        ApssParams {
            k: 16,
            support: 2.0,
            max_iterations: 8,
            tolerance: 1e-10,
        }
    }
}

/// An algebraic sphere `s(x) = u0 + u·(x − basis) + u4 |x − basis|²`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlgebraicSphere {
    /// The point the coefficients are expressed about (the weighted centroid of the fit).
    pub basis: Vec3,
    /// Constant coefficient.
    pub u0: f64,
    /// Linear coefficients.
    pub u: Vec3,
    /// Quadratic coefficient (`1/(2R)` for a sphere of radius R with outward normals, 0 for a
    /// plane).
    pub u4: f64,
    /// The support radius used for the weights.
    pub support: f64,
}

impl AlgebraicSphere {
    /// Fit to the `params.k` nearest points of `q`. `None` when there are no points or they
    /// all coincide.
    pub fn fit(
        points: &[Vec3],
        normals: &[Vec3],
        index: &KnnIndex,
        q: Vec3,
        params: &ApssParams,
    ) -> Option<AlgebraicSphere> {
        assert_eq!(points.len(), normals.len(), "one normal per point");
        assert_eq!(points.len(), index.len(), "index built over `points`");
        let nbrs = index.knn(q, params.k);
        let far2 = nbrs.last()?.1;
        let h2 = params.support * params.support * far2;
        if h2.is_nan() || h2 <= 0.0 {
            return None;
        }
        let weights: Vec<f64> = nbrs
            .iter()
            .map(|&(_, d2)| (1.0 - d2 / h2).max(0.0).powi(4))
            .collect();
        let sum_w: f64 = weights.iter().sum();
        if sum_w.is_nan() || sum_w <= 0.0 {
            return None;
        }
        let mut m = [0.0; 3];
        for (&(i, _), &w) in nbrs.iter().zip(&weights) {
            m = add(m, scale(sub(points[i as usize], q), w));
        }
        let basis = add(q, scale(m, 1.0 / sum_w));
        let (mut sum_n, mut sum_pn, mut sum_pp) = ([0.0; 3], 0.0, 0.0);
        for (&(i, _), &w) in nbrs.iter().zip(&weights) {
            let p = sub(points[i as usize], basis);
            let n = normals[i as usize];
            sum_n = add(sum_n, scale(n, w));
            sum_pn += w * dot(p, n);
            sum_pp += w * dot(p, p);
        }
        if sum_pp.is_nan() || sum_pp <= 0.0 {
            return None;
        }
        let u4 = 0.5 * sum_pn / sum_pp;
        Some(AlgebraicSphere {
            basis,
            u0: -u4 * sum_pp / sum_w,
            u: scale(sum_n, 1.0 / sum_w),
            u4,
            support: h2.sqrt(),
        })
    }

    /// `s(x)`.
    pub fn value(&self, x: Vec3) -> f64 {
        let d = sub(x, self.basis);
        self.u0 + dot(self.u, d) + self.u4 * dot(d, d)
    }

    /// `∇s(x)`.
    pub fn gradient(&self, x: Vec3) -> Vec3 {
        add(self.u, scale(sub(x, self.basis), 2.0 * self.u4))
    }

    /// The nearest point of the zero set along the gradient line through `x` (`x` itself when
    /// the gradient vanishes).
    pub fn project(&self, x: Vec3) -> Vec3 {
        let g = self.gradient(x);
        let gn = norm(g);
        if gn.is_nan() || gn <= 0.0 {
            return x;
        }
        let s = self.value(x);
        let disc = gn * gn - 4.0 * self.u4 * s;
        // An imaginary sphere (disc < 0) has no root on the line: take the first-order step.
        let t = -2.0 * s / (gn + disc.max(0.0).sqrt());
        add(x, scale(g, t / gn))
    }
}

/// Project `q` onto the APSS surface of `points` (with unit outward `normals`, indexed by
/// `index`) using `k` neighbours and the default [`ApssParams`] otherwise.
pub fn project(points: &[Vec3], normals: &[Vec3], index: &KnnIndex, q: Vec3, k: usize) -> Vec3 {
    let params = ApssParams {
        k,
        ..ApssParams::default()
    };
    project_with(points, normals, index, q, &params)
}

/// Project `q` with explicit parameters: fit, project, refit at the projection, until the
/// step is below `tolerance · support`. `q` is returned unchanged when no fit exists.
pub fn project_with(
    points: &[Vec3],
    normals: &[Vec3],
    index: &KnnIndex,
    q: Vec3,
    params: &ApssParams,
) -> Vec3 {
    let mut x = q;
    for _ in 0..params.max_iterations.max(1) {
        let Some(sphere) = AlgebraicSphere::fit(points, normals, index, x, params) else {
            return x;
        };
        let next = sphere.project(x);
        let step = norm(sub(next, x));
        if !next.iter().all(|c| c.is_finite()) {
            return x;
        }
        x = next;
        if step <= params.tolerance * sphere.support {
            break;
        }
    }
    x
}

/// When a projection counts as supported by the data ([`project_supported`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupportGate {
    /// The projected point must lie within `support × spacing` of its nearest input point,
    /// where `spacing` is that point's own sample spacing. `f64::INFINITY` accepts every
    /// projection (the paper's refinement).
    pub support: f64,
    /// The projection may move the vertex at most this far (absolute).
    pub max_move: f64,
    /// The nearest input point's normal and the vertex's normal must agree at least this much
    /// (cosine): a vertex on the unseen side must not be pulled onto the seen side's sheet.
    pub min_cos: f64,
}

impl SupportGate {
    /// A gate that accepts every projection.
    pub const OPEN: SupportGate = SupportGate {
        support: f64::INFINITY,
        max_move: f64::INFINITY,
        min_cos: -1.0,
    };
}

/// The APSS projection of vertex `q` (outward unit normal `q_normal`) when the data supports
/// it, else `None` (see [`SupportGate`]). `spacing[i]` is point `i`'s sample spacing.
///
/// Why a gate: APSS fits a sphere to the nearest points whatever their distance, so a vertex
/// where the scan saw nothing is projected onto an extrapolation of some far sheet: on the
/// unseen side of a scan that makes flaps and needles (mesh areas 4–7 times the truth). Where
/// the data is, the projection lands on it; elsewhere the union of balls is the only evidence
/// and the vertex should keep it.
#[allow(clippy::too_many_arguments)]
pub fn project_supported(
    points: &[Vec3],
    normals: &[Vec3],
    index: &KnnIndex,
    spacing: &[f64],
    q: Vec3,
    q_normal: Vec3,
    params: &ApssParams,
    gate: &SupportGate,
) -> Option<Vec3> {
    assert_eq!(spacing.len(), points.len(), "one spacing per point");
    if points.is_empty() {
        return None;
    }
    let p = project_with(points, normals, index, q, params);
    if norm(sub(p, q)) > gate.max_move {
        return None;
    }
    let (j, d2) = index.nearest(p);
    let j = j as usize;
    if d2.sqrt() > gate.support * spacing[j] {
        return None;
    }
    (dot(normals[j], q_normal) >= gate.min_cos).then_some(p)
}

/// Each point's sample spacing: the distance to its `k`-th nearest other point (0 with
/// fewer than two points).
pub fn spacing(points: &[Vec3], index: &KnnIndex, k: usize) -> Vec<f64> {
    points
        .par_iter()
        .map(|&p| {
            // k + 1: the point itself comes first.
            let nbrs = index.knn(p, k + 1);
            nbrs.last()
                .filter(|_| nbrs.len() > 1)
                .map_or(0.0, |&(_, d2)| d2.sqrt())
        })
        .collect()
}

/// [`project_with`] for many queries, in parallel; `out[i]` is the projection of
/// `queries[i]`.
pub fn project_all(
    points: &[Vec3],
    normals: &[Vec3],
    index: &KnnIndex,
    queries: &[Vec3],
    params: &ApssParams,
) -> Vec<Vec3> {
    queries
        .par_iter()
        .map(|&q| project_with(points, normals, index, q, params))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Fibonacci points on a sphere, with exact outward normals.
    fn sphere_samples(n: usize, c: Vec3, r: f64) -> (Vec<Vec3>, Vec<Vec3>) {
        let normals = crate::demo::fibonacci_sphere(n);
        let points = normals.iter().map(|n| add(c, scale(*n, r))).collect();
        (points, normals)
    }

    #[test]
    fn projects_onto_a_sphere() {
        let (c, r) = ([10.3, -20.2, 5.1], 2.0);
        let (pts, nrm) = sphere_samples(2000, c, r);
        let index = KnnIndex::build(&pts);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let dir: Vec3 = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let dir = scale(dir, 1.0 / norm(dir));
            let q = add(c, scale(dir, r * rng.random_range(0.8..1.2)));
            let p = project(&pts, &nrm, &index, q, 16);
            let err = (norm(sub(p, c)) - r).abs();
            assert!(err <= 1e-6 * r, "q {q:?} -> {p:?}: off by {err}");
            // Along the normal: the projection keeps the direction from the centre.
            assert!(dot(sub(p, c), dir) > 0.999 * r);
        }
    }

    #[test]
    fn the_gate_accepts_projections_onto_the_data_only() {
        // The upper half of a unit sphere: a vertex above it is supported, one below the
        // missing half is not (its projection lands a radius away from any point), nor one
        // whose normal faces the other way, nor one that would move too far.
        let (all, all_n) = sphere_samples(4000, [0.0; 3], 1.0);
        let (pts, nrm): (Vec<Vec3>, Vec<Vec3>) = all
            .iter()
            .zip(&all_n)
            .filter(|(p, _)| p[2] > 0.0)
            .map(|(p, n)| (*p, *n))
            .unzip();
        let index = KnnIndex::build(&pts);
        let sp = spacing(&pts, &index, 6);
        // Against a brute force: the 6th nearest other point.
        for i in [0, 17, pts.len() - 1] {
            let mut d: Vec<f64> = (0..pts.len())
                .filter(|&j| j != i)
                .map(|j| norm(sub(pts[i], pts[j])))
                .collect();
            d.sort_by(f64::total_cmp);
            assert_eq!(sp[i], d[5]);
        }
        let params = ApssParams::default();
        let gate = SupportGate {
            support: 2.0,
            max_move: 0.5,
            min_cos: 0.5,
        };
        let up = [0.0, 0.6, 0.7];
        let up_n = scale(up, 1.0 / norm(up));
        let at = |x: Vec3, n: Vec3, gate: &SupportGate| {
            project_supported(&pts, &nrm, &index, &sp, x, n, &params, gate)
        };
        let p = at(scale(up_n, 0.9), up_n, &gate).expect("supported");
        assert!((norm(p) - 1.0).abs() < 1e-3);
        let (down, down_n) = ([0.0, 0.0, -0.85], [0.0, 0.0, -1.0]);
        assert_eq!(at(down, down_n, &gate), None);
        // The open gate takes it anyway.
        assert!(at(down, down_n, &SupportGate::OPEN).is_some());
        // A vertex facing away from the data, or one that would move too far, is not.
        assert_eq!(at(scale(up_n, 0.9), scale(up_n, -1.0), &gate), None);
        let short = SupportGate {
            max_move: 0.05,
            ..gate
        };
        assert_eq!(at(scale(up_n, 0.9), up_n, &short), None);
    }

    #[test]
    fn exact_sphere_fit_has_the_right_coefficients() {
        let (c, r) = ([0.5, 0.0, -1.0], 3.0);
        let (pts, nrm) = sphere_samples(500, c, r);
        let index = KnnIndex::build(&pts);
        let s = AlgebraicSphere::fit(&pts, &nrm, &index, c, &ApssParams::default());
        // From the centre, the 16 neighbours are arbitrary points of the sphere.
        let s = s.unwrap();
        assert!((s.u4 - 0.5 / r).abs() < 1e-12);
        for p in &pts[..20] {
            assert!(s.value(*p).abs() < 1e-12);
        }
    }

    #[test]
    fn projects_onto_a_plane() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = {
            let v = [0.3, -0.5, 0.8];
            scale(v, 1.0 / norm(v))
        };
        let (e1, e2) = {
            let a = [1.0, 0.0, 0.0];
            let e1 = sub(a, scale(n, dot(a, n)));
            let e1 = scale(e1, 1.0 / norm(e1));
            let e2 = crate::data::point_set::cross(n, e1);
            (e1, e2)
        };
        let o = [100.0, 50.0, -30.0];
        let pts: Vec<Vec3> = (0..1500)
            .map(|_| {
                let (a, b) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                add(o, add(scale(e1, a), scale(e2, b)))
            })
            .collect();
        let nrm = vec![n; pts.len()];
        let index = KnnIndex::build(&pts);
        for _ in 0..200 {
            let (a, b) = (rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7));
            let q = add(
                o,
                add(
                    add(scale(e1, a), scale(e2, b)),
                    scale(n, rng.random_range(-0.2..0.2)),
                ),
            );
            let p = project(&pts, &nrm, &index, q, 16);
            assert!(
                dot(sub(p, o), n).abs() < 1e-9,
                "off the plane by {}",
                dot(sub(p, o), n)
            );
            // Orthogonal projection: the in-plane coordinates are kept.
            assert!((dot(sub(p, o), e1) - a).abs() < 1e-9);
            assert!((dot(sub(p, o), e2) - b).abs() < 1e-9);
        }
    }

    #[test]
    fn batch_equals_single_and_degenerate_inputs_return_the_query() {
        let (pts, nrm) = sphere_samples(300, [0.0; 3], 1.0);
        let index = KnnIndex::build(&pts);
        let qs: Vec<Vec3> = (0..50).map(|i| [0.02 * i as f64, 0.9, 0.1]).collect();
        let params = ApssParams::default();
        let all = project_all(&pts, &nrm, &index, &qs, &params);
        for (q, p) in qs.iter().zip(&all) {
            assert_eq!(*p, project_with(&pts, &nrm, &index, *q, &params));
        }
        let empty = KnnIndex::build(&[]);
        assert_eq!(
            project(&[], &[], &empty, [1.0, 2.0, 3.0], 8),
            [1.0, 2.0, 3.0]
        );
        let one = [[0.0; 3]];
        let idx1 = KnnIndex::build(&one);
        assert_eq!(
            project(&one, &[[0.0, 0.0, 1.0]], &idx1, [0.0; 3], 8),
            [0.0; 3]
        );
    }
}
