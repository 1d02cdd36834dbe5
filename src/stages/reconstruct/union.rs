//! The union of balls as one implicit function, `f(x) = min_i (|x − c_i| − r_i)`, clamped to
//! `reach` far from every ball (paper §5.3: "we treat all of the union of balls as an implicit
//! surface and isosurface"). Negative inside the union, its zero set is the union's boundary.
//!
//! A uniform grid of cells indexes the balls: a ball is listed in every cell that comes within
//! `r_i + reach` of its centre, so a query only looks at the balls of its own cell. Every ball
//! with `|x − c_i| − r_i < reach` is in `x`'s cell, hence the value is **exactly** the
//! brute-force minimum wherever that minimum is below `reach`, and `reach` elsewhere. The sign
//! is always exact (a point inside a ball is within reach of it). Balls that would fill more
//! than [`BIG_BALL_CELLS`] cells are kept in a short list checked on every query instead, so
//! one huge ball cannot blow the index up.

use crate::data::point_set::{dist2, Vec3};
use crate::error::{Error, Result};

/// A ball overlapping more cells than this is checked on every query instead of being listed.
pub const BIG_BALL_CELLS: usize = 512;

/// Upper bound on index cells: a few per ball, at least 32³.
fn max_cells(balls: usize) -> usize {
    (8 * balls).max(1 << 15)
}

/// The union of balls, indexed for fast evaluation.
#[derive(Debug, Clone)]
pub struct BallUnion {
    centres: Vec<Vec3>,
    radii: Vec<f64>,
    reach: f64,
    origin: Vec3,
    cell: f64,
    dims: [usize; 3],
    /// CSR: the balls of cell `c` are `members[start[c]..start[c + 1]]`, ascending.
    start: Vec<u32>,
    members: Vec<u32>,
    /// Balls too big to list, ascending.
    big: Vec<u32>,
}

impl BallUnion {
    /// Index balls `(centres[i], radii[i])`. `reach > 0` is the distance beyond which the
    /// value is clamped; for isosurfacing at spacing `h` any `reach ≥ 2h` keeps every
    /// interpolated vertex exact.
    pub fn new(centres: &[Vec3], radii: &[f64], reach: f64) -> Result<BallUnion> {
        if centres.len() != radii.len() {
            return Err(Error::config(
                "reconstruct.balls",
                format!("{} centres but {} radii", centres.len(), radii.len()),
            ));
        }
        if centres.len() > u32::MAX as usize {
            return Err(Error::config(
                "reconstruct.balls",
                "more than u32::MAX balls",
            ));
        }
        if !(reach.is_finite() && reach > 0.0) {
            return Err(Error::config(
                "reconstruct.reach",
                format!("must be > 0, got {reach}"),
            ));
        }
        for (i, (c, &r)) in centres.iter().zip(radii).enumerate() {
            if c.iter().any(|v| !v.is_finite()) || !(r.is_finite() && r >= 0.0) {
                return Err(Error::config(
                    "reconstruct.balls",
                    format!("ball {i}: centre {c:?}, radius {r}: need finite values, r ≥ 0"),
                ));
            }
        }
        let mut u = BallUnion {
            centres: centres.to_vec(),
            radii: radii.to_vec(),
            reach,
            origin: [0.0; 3],
            cell: 1.0,
            dims: [0; 3],
            start: vec![0],
            members: Vec::new(),
            big: Vec::new(),
        };
        if !centres.is_empty() {
            u.build_index();
        }
        Ok(u)
    }

    /// Number of balls.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// True when there is no ball (the value is `reach` everywhere).
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// The clamp distance.
    pub fn reach(&self) -> f64 {
        self.reach
    }

    /// The box `[min, max]` every ball lies in, grown by `reach`; `None` without balls.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        if self.is_empty() {
            return None;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for (c, r) in self.centres.iter().zip(&self.radii) {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] - r - self.reach);
                hi[a] = hi[a].max(c[a] + r + self.reach);
            }
        }
        Some((lo, hi))
    }

    /// `min(reach, min_i |x − c_i| − r_i)`.
    pub fn value(&self, x: Vec3) -> f64 {
        self.value_and_ball(x).0
    }

    /// The value at `x` and the ball attaining it (lowest index on ties); `None` where the
    /// value is clamped to `reach`.
    pub fn value_and_ball(&self, x: Vec3) -> (f64, Option<u32>) {
        let mut best = (self.reach, None);
        let mut visit = |i: u32| {
            let v = ball_value(self.centres[i as usize], self.radii[i as usize], x);
            if v < best.0 || (v == best.0 && best.1.is_some_and(|b| i < b)) {
                best = (v, Some(i));
            }
        };
        self.big.iter().for_each(|&i| visit(i));
        if let Some(c) = self.cell_of(x) {
            let (s, e) = (self.start[c] as usize, self.start[c + 1] as usize);
            self.members[s..e].iter().for_each(|&i| visit(i));
        }
        best
    }

    /// Evaluate at many points (the batched form the isosurfacer takes).
    pub fn values(&self, points: &[Vec3], out: &mut [f64]) {
        for (p, o) in points.iter().zip(out) {
            *o = self.value(*p);
        }
    }

    fn cell_of(&self, x: Vec3) -> Option<usize> {
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let t = ((x[a] - self.origin[a]) / self.cell).floor();
            if !(t >= 0.0 && t < self.dims[a] as f64) {
                return None;
            }
            idx[a] = t as usize;
        }
        Some(idx[0] + self.dims[0] * (idx[1] + self.dims[1] * idx[2]))
    }

    fn build_index(&mut self) {
        let (lo, hi) = self.bounds().expect("balls exist");
        let mut sorted: Vec<f64> = self.radii.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let extent: [f64; 3] = std::array::from_fn(|a| (hi[a] - lo[a]).max(f64::MIN_POSITIVE));
        let mut cell = (median + self.reach).max(f64::MIN_POSITIVE);
        let count =
            |cell: f64| -> f64 { extent.iter().map(|e| (e / cell).ceil().max(1.0)).product() };
        let limit = max_cells(self.len()) as f64;
        while count(cell) > limit {
            cell *= (count(cell) / limit).cbrt().max(1.01);
        }
        self.cell = cell;
        self.origin = lo;
        self.dims = std::array::from_fn(|a| (extent[a] / cell).ceil().max(1.0) as usize);
        // Two passes (count, fill) over the same cell ranges give a CSR with balls ascending.
        let ncells = self.dims.iter().product::<usize>();
        let mut counts = vec![0u32; ncells + 1];
        let mut big = Vec::new();
        for i in 0..self.len() {
            if !self.for_each_cell(i, |_| {}) {
                big.push(i as u32);
            }
        }
        self.big = big;
        let mut is_big = vec![false; self.len()];
        self.big.iter().for_each(|&i| is_big[i as usize] = true);
        for i in (0..self.len()).filter(|&i| !is_big[i]) {
            self.for_each_cell(i, |c| counts[c + 1] += 1);
        }
        for c in 0..ncells {
            counts[c + 1] += counts[c];
        }
        let mut fill = counts.clone();
        let mut members = vec![0u32; counts[ncells] as usize];
        for i in (0..self.len()).filter(|&i| !is_big[i]) {
            self.for_each_cell(i, |c| {
                members[fill[c] as usize] = i as u32;
                fill[c] += 1;
            });
        }
        self.start = counts;
        self.members = members;
    }

    /// Call `visit` on every cell within `r_i + reach` of ball `i`'s centre; false (and no
    /// call) when the ball's box spans more than [`BIG_BALL_CELLS`] cells.
    fn for_each_cell(&self, i: usize, mut visit: impl FnMut(usize)) -> bool {
        let (c, r) = (self.centres[i], self.radii[i] + self.reach);
        // Slack so that a query point rounded into a neighbouring cell still finds the ball.
        let r = r * (1.0 + 1e-12) + self.cell * 1e-9;
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for a in 0..3 {
            let t0 = ((c[a] - r - self.origin[a]) / self.cell).floor().max(0.0);
            let t1 = ((c[a] + r - self.origin[a]) / self.cell).floor();
            lo[a] = t0 as usize;
            hi[a] = (t1.max(0.0) as usize).min(self.dims[a] - 1);
        }
        let span: usize = (0..3).map(|a| hi[a] + 1 - lo[a]).product();
        if span > BIG_BALL_CELLS {
            return false;
        }
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for ii in lo[0]..=hi[0] {
                    let idx = [ii, j, k];
                    // Squared distance from the centre to the cell box.
                    let d2: f64 = (0..3)
                        .map(|a| {
                            let b0 = self.origin[a] + idx[a] as f64 * self.cell;
                            let d = (b0 - c[a]).max(c[a] - (b0 + self.cell)).max(0.0);
                            d * d
                        })
                        .sum();
                    if d2 <= r * r {
                        visit(ii + self.dims[0] * (j + self.dims[1] * k));
                    }
                }
            }
        }
        true
    }
}

/// `|x − c| − r`, the one formula both the index and the brute force use.
pub fn ball_value(c: Vec3, r: f64, x: Vec3) -> f64 {
    dist2(x, c).sqrt() - r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::reconstruct::isosurface;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute(centres: &[Vec3], radii: &[f64], x: Vec3) -> f64 {
        centres
            .iter()
            .zip(radii)
            .map(|(c, r)| ball_value(*c, *r, x))
            .fold(f64::INFINITY, f64::min)
    }

    fn random_balls(rng: &mut ChaCha8Rng, n: usize) -> (Vec<Vec3>, Vec<f64>) {
        let centres = (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let radii = (0..n)
            .map(|i| {
                if i % 50 == 0 {
                    rng.random_range(0.5..1.5) // a few big balls, some on the short list
                } else {
                    rng.random_range(0.0..0.1)
                }
            })
            .collect();
        (centres, radii)
    }

    #[test]
    fn matches_brute_force_on_random_queries() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (n, reach) in [(1, 0.05), (7, 0.3), (400, 0.02), (400, 0.2)] {
            let (c, r) = random_balls(&mut rng, n);
            let u = BallUnion::new(&c, &r, reach).unwrap();
            if n == 400 {
                assert!(
                    !u.big.is_empty() && !u.members.is_empty(),
                    "both paths tested"
                );
            }
            for _ in 0..3000 {
                let x: Vec3 = std::array::from_fn(|_| rng.random_range(-2.5..2.5));
                let b = brute(&c, &r, x);
                let v = u.value(x);
                if b < reach {
                    assert_eq!(v, b, "n {n} reach {reach} at {x:?}");
                } else {
                    assert_eq!(v, reach, "n {n} reach {reach} at {x:?}, brute {b}");
                }
            }
        }
    }

    #[test]
    fn queries_on_cell_boundaries_and_centres_are_exact() {
        let c = vec![[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.7, 0.2]];
        let r = vec![0.1, 0.2, 0.05];
        let u = BallUnion::new(&c, &r, 0.1).unwrap();
        for i in 0..=40 {
            for j in 0..=40 {
                let x = [
                    -0.5 + i as f64 * u.cell / 4.0,
                    -0.5 + j as f64 * u.cell / 4.0,
                    0.0,
                ];
                let b = brute(&c, &r, x);
                assert_eq!(u.value(x), b.min(0.1), "{x:?}");
            }
        }
        assert_eq!(u.value_and_ball([0.3, 0.0, 0.0]), (-0.2, Some(1)));
        assert_eq!(u.value_and_ball([5.0, 0.0, 0.0]), (0.1, None));
    }

    #[test]
    fn bad_balls_are_errors_and_no_balls_is_clamped() {
        assert!(BallUnion::new(&[[0.0; 3]], &[], 0.1).is_err());
        assert!(BallUnion::new(&[[0.0; 3]], &[-1.0], 0.1).is_err());
        assert!(BallUnion::new(&[[f64::NAN, 0.0, 0.0]], &[1.0], 0.1).is_err());
        assert!(BallUnion::new(&[[0.0; 3]], &[1.0], 0.0).is_err());
        let u = BallUnion::new(&[], &[], 0.5).unwrap();
        assert_eq!(u.value([1.0, 2.0, 3.0]), 0.5);
    }

    fn union_mesh(c: &[Vec3], r: &[f64]) -> crate::data::mesh::Mesh {
        let h = 0.05;
        let u = BallUnion::new(c, r, 2.0 * h).unwrap();
        let (lo, hi) = u.bounds().unwrap();
        isosurface::extract_batched(&|p: &[Vec3], o: &mut [f64]| u.values(p, o), lo, hi, h, 16)
            .unwrap()
    }

    #[test]
    fn overlapping_balls_one_component_distant_balls_two() {
        let r = [0.4, 0.3];
        let m = union_mesh(&[[0.0; 3], [0.5, 0.0, 0.0]], &r);
        assert!(m.edge_manifold_report().is_closed_oriented_manifold());
        assert_eq!(m.components().count, 1);
        assert_eq!(m.genus(), vec![Some(0)]);
        let m = union_mesh(&[[0.0; 3], [2.0, 0.0, 0.0]], &r);
        assert!(m.edge_manifold_report().is_closed_oriented_manifold());
        assert_eq!(m.components().count, 2);
        assert_eq!(m.genus(), vec![Some(0), Some(0)]);
        // Two disjoint spheres: the volume is the sum, to isosurfacing accuracy.
        let v = 4.0 / 3.0 * std::f64::consts::PI * (0.4f64.powi(3) + 0.3f64.powi(3));
        assert!((m.volume() - v).abs() < 0.03 * v, "{} vs {v}", m.volume());
    }
}
