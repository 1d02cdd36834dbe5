//! Plain brute-force references for the kernels, for tests and benchmarks.
//!
//! Nothing here shares code with the engine beyond the vector helpers: the candidate ball is
//! computed literally as docs/method.md §3–4 writes it (with `u`, `m` and divisions), every point of the
//! cloud is summed directly into γ, there is no early exit. `O(n)` per pair, `O(n³)` for a
//! kernel: keep `n` to a few hundred in debug tests.

use rayon::prelude::*;

use super::ball::PARALLEL_EPS;
use super::eval::KernelParams;
use super::heat::HeatParams;
use crate::data::point_set::{add, dist2, dot, norm, scale, sub, Vec3};

/// The candidate ball `(c, r)` of a pair, or `None` when the pair is discarded (coincident,
/// exterior, no intersection), straight from the definition.
pub fn reference_ball(pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3) -> Option<(Vec3, f64)> {
    let d = norm(sub(pj, pi));
    if d == 0.0 {
        return None;
    }
    let u = scale(sub(pj, pi), 1.0 / d);
    let m = scale(add(pi, pj), 0.5);
    let intersect = |p: Vec3, n: Vec3| -> Result<Option<Vec3>, ()> {
        let nu = dot(n, u);
        if nu.abs() < PARALLEL_EPS {
            return Ok(None);
        }
        let s = dot(sub(m, p), u) / nu;
        if s > 0.0 {
            Err(())
        } else {
            Ok(Some(add(p, scale(n, s))))
        }
    };
    let xi = intersect(pi, ni).ok()?;
    let xj = intersect(pj, nj).ok()?;
    let mut cands = Vec::new();
    cands.extend(xi);
    if let (Some(a), Some(b)) = (xi, xj) {
        cands.push(scale(add(a, b), 0.5));
    }
    cands.extend(xj);
    let mut best: Option<(Vec3, f64)> = None;
    for c in cands {
        let r = norm(sub(pi, c));
        if best.is_none_or(|(_, br)| r < br) {
            best = Some((c, r));
        }
    }
    best
}

/// `(γ, τ)` of the pair's candidate ball, summing every point; `None` when discarded.
pub fn brute_force_dissimilarity(
    points: &[Vec3],
    normals: &[Vec3],
    i: usize,
    j: usize,
) -> Option<(Vec3, f64, f64, f64)> {
    let (c, r) = reference_ball(points[i], normals[i], points[j], normals[j])?;
    let gamma: f64 = points
        .iter()
        .map(|p| {
            let t = norm(sub(*p, c)) / r;
            if t < 1.0 {
                1.0 - t.powi(4)
            } else {
                0.0
            }
        })
        .sum();
    let si = scale(sub(points[i], c), 1.0 / r);
    let sj = scale(sub(points[j], c), 1.0 / r);
    let tau = norm(sub(normals[i], si)) + norm(sub(normals[j], sj));
    Some((c, r, gamma, tau))
}

/// φ of pair `(i, j)` (not thresholded), or `None` when the pair is discarded (coincident,
/// exterior, no intersection, or radius above `params.max_radius`).
pub fn brute_force_phi(
    points: &[Vec3],
    normals: &[Vec3],
    i: usize,
    j: usize,
    params: &KernelParams,
) -> Option<f64> {
    let (_, r, gamma, tau) = brute_force_dissimilarity(points, normals, i, j)?;
    if params.max_radius.is_some_and(|m| r > m) {
        return None;
    }
    Some((-(gamma / params.sigma_e).powi(2) - (tau / params.sigma_t).powi(2)).exp())
}

/// Every pair `i < j` with `φ ≥ threshold`, ordered by `(i, j)`. Rows run in parallel.
pub fn brute_force_kernel(
    points: &[Vec3],
    normals: &[Vec3],
    params: &KernelParams,
) -> Vec<(u32, u32, f64)> {
    let n = points.len();
    (0..n)
        .into_par_iter()
        .flat_map_iter(|i| {
            (i + 1..n).filter_map(move |j| {
                let phi = brute_force_phi(points, normals, i, j, params)?;
                (phi >= params.threshold).then_some((i as u32, j as u32, phi))
            })
        })
        .collect()
}

/// The DUB initial balls of eq. 9 in plain f64: per point the φ-weighted mean centre and
/// radius over its kept pairs (both orders) with `r ≤ dub_max_radius`.
pub fn brute_force_dub(
    points: &[Vec3],
    normals: &[Vec3],
    params: &KernelParams,
) -> Vec<Option<(Vec3, f64)>> {
    let n = points.len();
    let mut acc = vec![(0.0, [0.0; 3], 0.0); n];
    for i in 0..n {
        for j in i + 1..n {
            let Some((c, r, gamma, tau)) = brute_force_dissimilarity(points, normals, i, j) else {
                continue;
            };
            if params.max_radius.is_some_and(|m| r > m) || r > params.dub_max_radius {
                continue;
            }
            let phi = (-(gamma / params.sigma_e).powi(2) - (tau / params.sigma_t).powi(2)).exp();
            if phi < params.threshold {
                continue;
            }
            for k in [i, j] {
                acc[k].0 += phi;
                acc[k].1 = add(acc[k].1, scale(c, phi));
                acc[k].2 += phi * r;
            }
        }
    }
    acc.into_iter()
        .map(|(w, c, r)| (w > 0.0).then(|| (scale(c, 1.0 / w), r / w)))
        .collect()
}

/// The heat kernel's DUB balls (eq. 9 with the heat kernel as the weight of each pair's
/// candidate ball), pair by pair.
pub fn brute_force_heat_dub(
    points: &[Vec3],
    normals: &[Vec3],
    params: &HeatParams,
) -> Vec<Option<(Vec3, f64)>> {
    let n = points.len();
    let mut acc = vec![(0.0, [0.0; 3], 0.0); n];
    for (i, j, k) in brute_force_heat(points, normals, params) {
        let (i, j) = (i as usize, j as usize);
        let Some((c, r, _, _)) = brute_force_dissimilarity(points, normals, i, j) else {
            continue;
        };
        if r > params.dub_max_radius {
            continue;
        }
        for m in [i, j] {
            acc[m].0 += k;
            acc[m].1 = add(acc[m].1, scale(c, k));
            acc[m].2 += k * r;
        }
    }
    acc.into_iter()
        .map(|(w, c, r)| (w > 0.0).then(|| (scale(c, 1.0 / w), r / w)))
        .collect()
}

/// Every pair `i < j` with heat kernel value `≥ threshold`, ordered by `(i, j)`.
pub fn brute_force_heat(
    points: &[Vec3],
    normals: &[Vec3],
    params: &HeatParams,
) -> Vec<(u32, u32, f64)> {
    let mut out = Vec::new();
    for i in 0..points.len() {
        for j in i + 1..points.len() {
            let k = (-dist2(points[i], points[j]) / params.sigma_p.powi(2)
                - dist2(normals[i], normals[j]) / params.sigma_n.powi(2))
            .exp();
            if k >= params.threshold {
                out.push((i as u32, j as u32, k));
            }
        }
    }
    out
}
