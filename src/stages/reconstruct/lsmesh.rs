//! The least-squares mesh step of reconstruction by parts (paper §5.3; Sorkine & Cohen-Or
//! 2004): given target vertex positions `x_proj`, find the positions `x` minimising
//! `‖L x‖² + Σ_i w_i² |x_i − x_proj,i|²` per coordinate, with `L` the uniform (umbrella)
//! Laplacian of the mesh, `(L x)_i = x_i − (1/deg i) Σ_{j ∈ N(i)} x_j`. The normal equations
//! `(LᵀL + W²) x = W² x_proj` are symmetric positive definite (eigenvalues ≥ min w_i²) and
//! solved matrix-free by conjugate gradients from `x_proj`, one coordinate at a time. One
//! weight for every vertex is Sorkine & Cohen-Or's step ([`solve`]). [`solve_weighted`]
//! takes a weight per vertex and target Laplacian coordinates `δ` (minimising
//! `‖L x − δ‖² + Σ_i w_i² |x_i − x_proj,i|²`, normal equations `(LᵀL + W²) x = Lᵀδ + W² x_proj`):
//! with `δ = L x₀` at a vertex, the step keeps the shape of the surface `x₀` there and moves
//! it only as its neighbours move (Sorkine et al. 2004's Laplacian editing), with `δ = 0` it
//! fairs it. That lets the refinement pull the vertices the data supports onto the data and
//! carry the others along smoothly.
//!
//! Determinism: `L` and `Lᵀ` are applied row by row (each output independent), and every dot
//! product sums fixed-size chunks in order, so the result does not depend on the thread count.

use rayon::prelude::*;

use crate::data::mesh::Mesh;
use crate::data::point_set::Vec3;
use crate::error::{Error, Result};

/// Chunk length of the ordered parallel dot products.
const DOT_CHUNK: usize = 4096;

/// Parameters of the least-squares mesh step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LsMeshParams {
    /// Weight `w` of the positional term: large keeps `x_proj`, small smooths more.
    pub weight: f64,
    /// Stop when `‖b − A x‖ ≤ tolerance · ‖b‖`.
    pub tolerance: f64,
    /// Conjugate-gradient iterations at most per coordinate.
    pub max_iterations: usize,
}

impl Default for LsMeshParams {
    fn default() -> Self {
        LsMeshParams {
            weight: 1.0,
            tolerance: 1e-10,
            max_iterations: 1000,
        }
    }
}

/// How the three solves went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LsMeshReport {
    /// CG iterations per coordinate.
    pub iterations: [usize; 3],
    /// Final true relative residual `‖b − A x‖ / ‖b‖` per coordinate (0 when `b = 0`).
    pub relative_residual: [f64; 3],
}

/// The uniform Laplacian of a mesh's vertex graph (one-rings from the face edges), applied
/// matrix-free.
#[derive(Debug, Clone)]
pub struct UmbrellaLaplacian {
    /// CSR: the neighbours of vertex `i` are `neighbours[start[i]..start[i + 1]]`, ascending.
    start: Vec<usize>,
    neighbours: Vec<u32>,
}

impl UmbrellaLaplacian {
    /// Build the one-rings of `mesh` (faces must name existing vertices).
    pub fn new(mesh: &Mesh) -> UmbrellaLaplacian {
        let mut edges: Vec<(u32, u32)> = Vec::with_capacity(mesh.faces.len() * 6);
        for t in &mesh.faces {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a != b {
                    edges.push((a, b));
                    edges.push((b, a));
                }
            }
        }
        edges.par_sort_unstable();
        edges.dedup();
        let n = mesh.vertices.len();
        let mut start = vec![0usize; n + 1];
        for &(a, _) in &edges {
            start[a as usize + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        UmbrellaLaplacian {
            start,
            neighbours: edges.into_iter().map(|e| e.1).collect(),
        }
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.start.len() - 1
    }

    /// True for a mesh without vertices.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn ring(&self, i: usize) -> &[u32] {
        &self.neighbours[self.start[i]..self.start[i + 1]]
    }

    /// `out = L x`; a vertex without neighbours has a zero row.
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let ring = self.ring(i);
            *o = if ring.is_empty() {
                0.0
            } else {
                let s: f64 = ring.iter().map(|&j| x[j as usize]).sum();
                x[i] - s / ring.len() as f64
            };
        });
    }

    /// `out = Lᵀ y` (the one-ring relation is symmetric, so row `j` gathers from `N(j)`).
    pub fn apply_transpose(&self, y: &[f64], out: &mut [f64]) {
        out.par_iter_mut().enumerate().for_each(|(j, o)| {
            let ring = self.ring(j);
            if ring.is_empty() {
                *o = 0.0;
                return;
            }
            let s: f64 = ring
                .iter()
                .map(|&i| y[i as usize] / self.ring(i as usize).len() as f64)
                .sum();
            *o = y[j] - s;
        });
    }

    /// `Σ_i |(L x)_i|²` over the three coordinates: the smoothness energy.
    pub fn energy(&self, positions: &[Vec3]) -> f64 {
        let mut total = 0.0;
        let mut lx = vec![0.0; self.len()];
        for d in 0..3 {
            let x: Vec<f64> = positions.iter().map(|p| p[d]).collect();
            self.apply(&x, &mut lx);
            total += ordered_dot(&lx, &lx);
        }
        total
    }
}

/// Solve the least-squares mesh step: the positions minimising
/// `‖L x‖² + w² ‖x − x_proj‖²`, with `L` the umbrella Laplacian of `mesh` and
/// `w = params.weight`.
pub fn solve(
    mesh: &Mesh,
    x_proj: &[Vec3],
    params: &LsMeshParams,
) -> Result<(Vec<Vec3>, LsMeshReport)> {
    let w = params.weight;
    if !(w.is_finite() && w > 0.0) {
        return Err(Error::config(
            "reconstruct.lsmesh.weight",
            format!("must be > 0, got {w}"),
        ));
    }
    solve_weighted(mesh, x_proj, &vec![w; x_proj.len()], None, params)
}

/// The least-squares mesh step with a weight per vertex and target Laplacian coordinates:
/// the positions minimising `‖L x − δ‖² + Σ_i weights_i² |x_i − x_proj,i|²`, `δ = detail`
/// (0 when `None`); `params.weight` is not used.
///
/// # Errors
/// [`Error::Config`] when the lengths disagree or a weight is not a positive finite number;
/// [`Error::Numerical`] when conjugate gradients miss the tolerance.
pub fn solve_weighted(
    mesh: &Mesh,
    x_proj: &[Vec3],
    weights: &[f64],
    detail: Option<&[Vec3]>,
    params: &LsMeshParams,
) -> Result<(Vec<Vec3>, LsMeshReport)> {
    mesh.validate()?;
    if x_proj.len() != mesh.vertices.len() {
        return Err(Error::config(
            "reconstruct.lsmesh",
            format!(
                "{} target positions for {} vertices",
                x_proj.len(),
                mesh.vertices.len()
            ),
        ));
    }
    if weights.len() != x_proj.len() || detail.is_some_and(|d| d.len() != x_proj.len()) {
        return Err(Error::config(
            "reconstruct.lsmesh",
            format!(
                "{} weights and {} Laplacian targets for {} vertices",
                weights.len(),
                detail.map_or(0, |d| d.len()),
                x_proj.len()
            ),
        ));
    }
    if let Some(w) = weights.iter().find(|w| !(w.is_finite() && **w > 0.0)) {
        return Err(Error::config(
            "reconstruct.lsmesh.weight",
            format!("must be > 0, got {w}"),
        ));
    }
    let w2: Vec<f64> = weights.iter().map(|w| w * w).collect();
    let lap = UmbrellaLaplacian::new(mesh);
    let mut out = x_proj.to_vec();
    let mut report = LsMeshReport {
        iterations: [0; 3],
        relative_residual: [0.0; 3],
    };
    for d in 0..3 {
        let target: Vec<f64> = x_proj.iter().map(|p| p[d]).collect();
        let mut b: Vec<f64> = target.iter().zip(&w2).map(|(t, w2)| w2 * t).collect();
        if let Some(detail) = detail {
            let delta: Vec<f64> = detail.iter().map(|p| p[d]).collect();
            let mut lt = vec![0.0; delta.len()];
            lap.apply_transpose(&delta, &mut lt);
            b.iter_mut().zip(&lt).for_each(|(b, l)| *b += l);
        }
        let (x, iterations, residual) = solve_coordinate(&lap, &target, &b, &w2, params);
        if residual.is_nan() || residual > params.tolerance {
            return Err(Error::Numerical {
                stage: "reconstruct".into(),
                reason: format!(
                    "least-squares mesh: CG on coordinate {d} reached relative residual \
                     {residual:e} after {iterations} iterations (tolerance {:e})",
                    params.tolerance
                ),
            });
        }
        report.iterations[d] = iterations;
        report.relative_residual[d] = residual;
        for (o, v) in out.iter_mut().zip(x) {
            o[d] = v;
        }
    }
    Ok((out, report))
}

/// `y = (LᵀL + diag(w2)) x`, using `tmp` for `L x`.
fn apply_normal(lap: &UmbrellaLaplacian, w2: &[f64], x: &[f64], tmp: &mut [f64], y: &mut [f64]) {
    lap.apply(x, tmp);
    lap.apply_transpose(tmp, y);
    y.par_iter_mut()
        .zip(x)
        .zip(w2)
        .for_each(|((y, x), w2)| *y += w2 * x);
}

/// CG on `(LᵀL + diag(w2)) x = b` from `x = t`; returns `(x, iterations, true relative
/// residual)`.
fn solve_coordinate(
    lap: &UmbrellaLaplacian,
    target: &[f64],
    b: &[f64],
    w2: &[f64],
    params: &LsMeshParams,
) -> (Vec<f64>, usize, f64) {
    let n = target.len();
    let b_norm = ordered_dot(b, b).sqrt();
    let mut x = target.to_vec();
    if b_norm == 0.0 {
        return (vec![0.0; n], 0, 0.0);
    }
    let (mut tmp, mut ap) = (vec![0.0; n], vec![0.0; n]);
    apply_normal(lap, w2, &x, &mut tmp, &mut ap);
    let mut r: Vec<f64> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    let mut p = r.clone();
    let mut rr = ordered_dot(&r, &r);
    let goal = params.tolerance * b_norm;
    let mut iterations = 0;
    while rr.sqrt() > goal && iterations < params.max_iterations {
        apply_normal(lap, w2, &p, &mut tmp, &mut ap);
        let alpha = rr / ordered_dot(&p, &ap);
        x.par_iter_mut().zip(&p).for_each(|(x, p)| *x += alpha * p);
        r.par_iter_mut().zip(&ap).for_each(|(r, a)| *r -= alpha * a);
        let rr_next = ordered_dot(&r, &r);
        let beta = rr_next / rr;
        p.par_iter_mut()
            .zip(&r)
            .for_each(|(p, r)| *p = r + beta * *p);
        rr = rr_next;
        iterations += 1;
    }
    apply_normal(lap, w2, &x, &mut tmp, &mut ap);
    let true_r: Vec<f64> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    let residual = ordered_dot(&true_r, &true_r).sqrt() / b_norm;
    (x, iterations, residual)
}

/// `Σ a_i b_i`, summed in fixed chunks in a fixed order (independent of the thread count).
pub(crate) fn ordered_dot(a: &[f64], b: &[f64]) -> f64 {
    let partial: Vec<f64> = a
        .par_chunks(DOT_CHUNK)
        .zip(b.par_chunks(DOT_CHUNK))
        .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>())
        .collect();
    partial.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::norm;
    use crate::stages::reconstruct::isosurface;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A coarse, noisy sphere mesh.
    fn noisy_sphere(h: f64, noise: f64, seed: u64) -> (Mesh, Vec<Vec3>) {
        let m = isosurface::extract(&|x: Vec3| norm(x) - 1.0, [-1.0; 3], [1.0; 3], h, 8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noisy = m
            .vertices
            .iter()
            .map(|p| std::array::from_fn(|d| p[d] + noise * rng.random_range(-1.0..1.0)))
            .collect();
        (m, noisy)
    }

    #[test]
    fn transpose_is_the_adjoint() {
        let (m, _) = noisy_sphere(0.3, 0.0, 1);
        let lap = UmbrellaLaplacian::new(&m);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let x: Vec<f64> = (0..lap.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let y: Vec<f64> = (0..lap.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let (mut lx, mut lty) = (vec![0.0; lap.len()], vec![0.0; lap.len()]);
        lap.apply(&x, &mut lx);
        lap.apply_transpose(&y, &mut lty);
        let (a, b) = (ordered_dot(&lx, &y), ordered_dot(&x, &lty));
        assert!((a - b).abs() < 1e-12 * a.abs().max(1.0), "{a} vs {b}");
    }

    /// The umbrella Laplacian of `m` as a dense matrix, column by column from `apply`.
    fn dense_laplacian(m: &Mesh) -> Vec<Vec<f64>> {
        let n = m.vertices.len();
        let lap = UmbrellaLaplacian::new(m);
        let mut l = vec![vec![0.0; n]; n];
        let (mut e, mut col) = (vec![0.0; n], vec![0.0; n]);
        for j in 0..n {
            e[j] = 1.0;
            lap.apply(&e, &mut col);
            e[j] = 0.0;
            for i in 0..n {
                l[i][j] = col[i];
            }
        }
        l
    }

    #[test]
    fn matches_a_dense_solve() {
        let (m, x_proj) = noisy_sphere(0.35, 0.05, 3);
        let n = m.vertices.len();
        assert!(n > 50 && n < 600, "{n} vertices");
        // Dense L, then A = LᵀL + w² I.
        let l = dense_laplacian(&m);
        let w: f64 = 0.5;
        let params = LsMeshParams {
            weight: w,
            tolerance: 1e-12,
            max_iterations: 2000,
        };
        let (x, report) = solve(&m, &x_proj, &params).unwrap();
        let mut normal = vec![vec![0.0; n + 1]; n];
        for i in 0..n {
            for j in 0..n {
                normal[i][j] = (0..n).map(|k| l[k][i] * l[k][j]).sum::<f64>();
            }
            normal[i][i] += w * w;
        }
        for d in 0..3 {
            let mut a = normal.clone();
            for i in 0..n {
                a[i][n] = w * w * x_proj[i][d];
            }
            let dense = gauss_solve(a);
            for i in 0..n {
                assert!(
                    (dense[i] - x[i][d]).abs() < 1e-9,
                    "vertex {i} coordinate {d}"
                );
            }
            assert!(report.relative_residual[d] <= 1e-12);
        }
    }

    #[test]
    fn weighted_matches_a_dense_solve() {
        let (m, x_proj) = noisy_sphere(0.35, 0.05, 8);
        let n = m.vertices.len();
        let l = dense_laplacian(&m);
        // Some vertices held firmly, the others barely: the refinement's pattern.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let w: Vec<f64> = (0..n)
            .map(|_| if rng.random_bool(0.5) { 1.0 } else { 0.05 })
            .collect();
        let params = LsMeshParams {
            tolerance: 1e-12,
            max_iterations: 5000,
            ..Default::default()
        };
        let delta: Vec<Vec3> = (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(-0.01..0.01)))
            .collect();
        let (x, _) = solve_weighted(&m, &x_proj, &w, Some(&delta), &params).unwrap();
        for d in 0..3 {
            let mut a = vec![vec![0.0; n + 1]; n];
            for i in 0..n {
                for j in 0..n {
                    a[i][j] = (0..n).map(|k| l[k][i] * l[k][j]).sum::<f64>();
                }
                a[i][i] += w[i] * w[i];
                // Lᵀδ: column i of L against δ.
                let lt_delta: f64 = (0..n).map(|k| l[k][i] * delta[k][d]).sum();
                a[i][n] = w[i] * w[i] * x_proj[i][d] + lt_delta;
            }
            let dense = gauss_solve(a);
            for i in 0..n {
                assert!(
                    (dense[i] - x[i][d]).abs() < 1e-8,
                    "vertex {i} coordinate {d}"
                );
            }
        }
        // One weight for all is `solve`, bit for bit.
        let one = LsMeshParams {
            weight: 0.7,
            ..params
        };
        assert_eq!(
            solve(&m, &x_proj, &one).unwrap(),
            solve_weighted(&m, &x_proj, &vec![0.7; n], None, &one).unwrap()
        );
        assert!(solve_weighted(&m, &x_proj, &w[1..], None, &params).is_err());
        assert!(solve_weighted(&m, &x_proj, &w, Some(&delta[1..]), &params).is_err());
        let mut bad = w.clone();
        bad[3] = 0.0;
        assert!(solve_weighted(&m, &x_proj, &bad, None, &params).is_err());
    }

    #[allow(clippy::needless_range_loop)]
    fn gauss_solve(mut a: Vec<Vec<f64>>) -> Vec<f64> {
        let n = a.len();
        for c in 0..n {
            let piv = (c..n)
                .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
                .unwrap();
            a.swap(c, piv);
            for r in c + 1..n {
                let f = a[r][c] / a[c][c];
                for k in c..=n {
                    a[r][k] -= f * a[c][k];
                }
            }
        }
        let mut x = vec![0.0; n];
        for r in (0..n).rev() {
            let s: f64 = (r + 1..n).map(|k| a[r][k] * x[k]).sum();
            x[r] = (a[r][n] - s) / a[r][r];
        }
        x
    }

    #[test]
    fn huge_weight_returns_the_input() {
        let (m, x_proj) = noisy_sphere(0.1, 0.02, 4);
        let params = LsMeshParams {
            weight: 1e6,
            ..LsMeshParams::default()
        };
        let (x, report) = solve(&m, &x_proj, &params).unwrap();
        for (a, b) in x.iter().zip(&x_proj) {
            for d in 0..3 {
                assert!((a[d] - b[d]).abs() <= 1e-9 * norm(*b), "{a:?} vs {b:?}");
            }
        }
        assert!(report
            .relative_residual
            .iter()
            .all(|&r| r <= params.tolerance));
    }

    #[test]
    fn small_weight_smooths_and_converges() {
        let (m, x_proj) = noisy_sphere(0.1, 0.02, 5);
        let lap = UmbrellaLaplacian::new(&m);
        let before = lap.energy(&x_proj);
        let mut last = before;
        for w in [2.0, 0.5, 0.2] {
            let params = LsMeshParams {
                weight: w,
                ..LsMeshParams::default()
            };
            let (x, report) = solve(&m, &x_proj, &params).unwrap();
            let e = lap.energy(&x);
            assert!(e < last, "w {w}: energy {e} not below {last}");
            assert!(report
                .relative_residual
                .iter()
                .all(|&r| r <= params.tolerance));
            assert!(report.iterations.iter().all(|&i| i > 0));
            last = e;
        }
        assert!(last < 0.5 * before);
    }

    #[test]
    fn thread_count_does_not_change_the_result() {
        let (m, x_proj) = noisy_sphere(0.1, 0.02, 7);
        let params = LsMeshParams {
            weight: 0.3,
            ..LsMeshParams::default()
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| solve(&m, &x_proj, &params)).unwrap()
        };
        assert_eq!(run(1), run(3));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (m, x_proj) = noisy_sphere(0.5, 0.0, 6);
        assert!(solve(&m, &x_proj[1..], &LsMeshParams::default()).is_err());
        let zero = LsMeshParams {
            weight: 0.0,
            ..LsMeshParams::default()
        };
        assert!(solve(&m, &x_proj, &zero).is_err());
        let starved = LsMeshParams {
            weight: 1e-3,
            tolerance: 1e-14,
            max_iterations: 1,
        };
        let e = solve(&m, &x_proj, &starved).unwrap_err();
        assert!(e.to_string().contains("residual"), "{e}");
    }
}
