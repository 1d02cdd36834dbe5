//! The DUB sums of paper eq. 9, accumulated while the kernel is built, exactly.
//!
//! Each point's initial ball is `c_i = Σ_j φ_ij c_ij / Σ_j φ_ij`, `r_i = Σ_j φ_ij r_ij / Σ_j
//! φ_ij` over its kept pairs with `r_ij ≤ dub_max_radius` (docs/method.md §11.1: near-infinite balls
//! would dominate the average). Per-pair centres are never stored: every pair adds its
//! terms to both of its rows as it is evaluated.
//!
//! The sums must not depend on block size, thread count or summation order, so each term is
//! converted to **fixed point** before it is added: `round(x · 2^S)` as `i128`, where the
//! shift `S` comes from a bound `M` on every term (`M = max(1, max|p_k| + dub_max_radius)`:
//! `φ ≤ 1`, `r ≤ dub_max_radius`, `|c_k| ≤ |p_k| + r`). With `2^e ≥ M`, `S = 86 − e`, every
//! term is at most `2^86` in magnitude and `2^40` of them sum to at most `2^126 < 2^127`:
//! no overflow for any kernel of up to 2⁴⁰ kept pairs per row (far beyond any real run).
//! The resolution `2^−S = M·2^−86 ≈ M·1.3·10⁻²⁶` is far below f64 rounding of the terms.
//! Integer addition is associative, hence the exactness.

use std::ops::{Add, AddAssign};

use crate::data::point_set::Vec3;

/// Headroom of the fixed-point format: terms are at most `2^TERM_BITS` in magnitude.
pub const TERM_BITS: i32 = 86;

/// One row's (or one pair's) DUB sums in fixed point: `Σφ`, `Σφc` and `Σφr`, each times `2^S`.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
pub struct DubTerm {
    /// `Σ φ · 2^S`.
    pub w: i128,
    /// `Σ φ c · 2^S`, per coordinate.
    pub c: [i128; 3],
    /// `Σ φ r · 2^S`.
    pub r: i128,
}

/// The fixed-point scale `S` of a kernel's DUB sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct DubScale {
    /// The shift `S`: a term `x` is stored as `round(x · 2^S)`.
    pub shift: i32,
}

impl DubScale {
    /// The scale for points whose coordinates are at most `max_abs_coord` in magnitude and
    /// balls of radius at most `dub_max_radius` (both finite).
    pub fn new(max_abs_coord: f64, dub_max_radius: f64) -> DubScale {
        let m = (max_abs_coord + dub_max_radius).max(1.0);
        let e = m.log2().ceil() as i32;
        // log2 can round down at exact powers of two: make sure 2^e ≥ m.
        let e = if 2f64.powi(e) < m { e + 1 } else { e };
        DubScale {
            shift: TERM_BITS - e,
        }
    }

    /// `round(x · 2^S)`.
    #[inline]
    pub fn fixed(&self, x: f64) -> i128 {
        (x * 2f64.powi(self.shift)).round() as i128
    }

    /// The term of one kept pair with weight `phi`, centre `c` and radius `r`.
    #[inline]
    pub fn term(&self, phi: f64, c: Vec3, r: f64) -> DubTerm {
        DubTerm {
            w: self.fixed(phi),
            c: [
                self.fixed(phi * c[0]),
                self.fixed(phi * c[1]),
                self.fixed(phi * c[2]),
            ],
            r: self.fixed(phi * r),
        }
    }

    /// `Σφ` of `t` as f64.
    pub fn weight(&self, t: &DubTerm) -> f64 {
        t.w as f64 * 2f64.powi(-self.shift)
    }
}

impl DubTerm {
    /// The initial ball `(c_i, r_i)` of eq. 9, or `None` for a row without any DUB pair.
    /// (The scale cancels in the ratios.)
    pub fn ball(&self) -> Option<(Vec3, f64)> {
        if self.w == 0 {
            return None;
        }
        let w = self.w as f64;
        Some((
            [
                self.c[0] as f64 / w,
                self.c[1] as f64 / w,
                self.c[2] as f64 / w,
            ],
            self.r as f64 / w,
        ))
    }
}

impl Add for DubTerm {
    type Output = DubTerm;
    fn add(mut self, o: DubTerm) -> DubTerm {
        self += o;
        self
    }
}

impl AddAssign for DubTerm {
    fn add_assign(&mut self, o: DubTerm) {
        self.w += o.w;
        self.c[0] += o.c[0];
        self.c[1] += o.c[1];
        self.c[2] += o.c[2];
        self.r += o.r;
    }
}

/// DUB sums of a run of consecutive rows.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DubSums {
    /// The fixed-point scale of every term.
    pub scale: DubScale,
    /// First row.
    pub row_start: u32,
    /// One term per row, from `row_start`.
    pub rows: Vec<DubTerm>,
}

/// Collects a whole kernel's DUB sums from its upper blocks, in any order.
#[derive(Debug, Clone)]
pub struct DubTotals {
    scale: DubScale,
    rows: Vec<DubTerm>,
}

impl DubTotals {
    /// Empty totals for `n` rows.
    pub fn new(n: usize, scale: DubScale) -> DubTotals {
        DubTotals {
            scale,
            rows: vec![DubTerm::default(); n],
        }
    }

    /// Add one block's contributions: its own rows and its partner rows.
    ///
    /// # Panics
    /// When the block belongs to a kernel of another size or scale.
    pub fn add_block(&mut self, own: &DubSums, partners: &[(u32, DubTerm)]) {
        assert_eq!(own.scale, self.scale, "DUB sums of another kernel");
        for (k, t) in own.rows.iter().enumerate() {
            self.rows[own.row_start as usize + k] += *t;
        }
        for (j, t) in partners {
            self.rows[*j as usize] += *t;
        }
    }

    /// The fixed-point sums per row.
    pub fn rows(&self) -> &[DubTerm] {
        &self.rows
    }

    /// The scale.
    pub fn scale(&self) -> DubScale {
        self.scale
    }

    /// Initial balls `(c_i, r_i)` per row (`None`: no DUB pair).
    pub fn balls(&self) -> Vec<Option<(Vec3, f64)>> {
        self.rows.iter().map(DubTerm::ball).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_bounds_every_term() {
        for (m, r) in [(0.3, 0.5), (1.0, 1.0), (1e6, 10.0), (2.0, 2.0)] {
            let s = DubScale::new(m, r);
            let big = s.fixed(m + r);
            assert!(big.unsigned_abs() <= 1u128 << TERM_BITS, "{m} {r}");
            assert!(s.fixed(1.0) > 0);
        }
    }

    #[test]
    fn sums_are_order_independent_and_give_the_weighted_mean() {
        let s = DubScale::new(2.0, 1.0);
        let terms: Vec<DubTerm> = (0..1000)
            .map(|k| {
                let x = k as f64 * 0.001_234_567;
                s.term(
                    0.1 + x.sin().abs(),
                    [x.cos(), -x, 0.3 * x],
                    0.5 + 0.1 * x.sin(),
                )
            })
            .collect();
        let fwd = terms.iter().fold(DubTerm::default(), |a, t| a + *t);
        let rev = terms.iter().rev().fold(DubTerm::default(), |a, t| a + *t);
        assert_eq!(fwd, rev);
        let (mut w, mut cx, mut r) = (0.0, 0.0, 0.0);
        for k in 0..1000 {
            let x = k as f64 * 0.001_234_567;
            let phi = 0.1 + x.sin().abs();
            w += phi;
            cx += phi * x.cos();
            r += phi * (0.5 + 0.1 * x.sin());
        }
        let (c, rr) = fwd.ball().unwrap();
        assert!((c[0] - cx / w).abs() < 1e-13 && (rr - r / w).abs() < 1e-13);
        assert!((s.weight(&fwd) - w).abs() < 1e-10);
        assert_eq!(DubTerm::default().ball(), None);
    }
}
