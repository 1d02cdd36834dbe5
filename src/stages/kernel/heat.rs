//! The comparison kernel (paper §6, eq. 10): the heat kernel of Öztireli et al. 2010,
//! `k = exp(−(|p_i−p_j|/σ_p)² − (|n_i−n_j|/σ_n)²)`, `σ_p = heat_sigma_p·diagonal`.
//!
//! An entry can reach the threshold only when `(|p_i−p_j|/σ_p)² ≤ ln(1/threshold)`, so each
//! row asks the tree for the points within `σ_p·√ln(1/threshold)` and evaluates those with
//! `j > i`. Output is the same [`UpperBlock`] as the medial kernel's. The heat kernel has no
//! balls of its own; so that the whole chain (DUB, reconstruction) can be compared on it,
//! its DUB sums are eq. 9 with the heat kernel as the weight: every kept pair adds its medial
//! candidate ball ([`candidate_ball`], the same construction as the medial kernel's) weighted
//! by `k_ij`, under the same `kernel.dub_max_radius` bound. Of the statistics only
//! `evaluated` (pairs within reach), `kept` and `below_threshold` are used.

use std::ops::Range;

use rayon::prelude::*;

use super::ball::{candidate_ball, BallOutcome};
use super::dub::DubScale;
use super::eval::{assemble, KernelInput, RowOut, UpperBlock};
use super::tree::KdTree;
use crate::config::KernelConfig;
use crate::data::point_set::{dist2, Vec3};
use crate::error::{Error, Result};

/// Heat-kernel parameters (absolute lengths).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeatParams {
    /// Position bandwidth σ_p.
    pub sigma_p: f64,
    /// Normal bandwidth σ_n.
    pub sigma_n: f64,
    /// Entries below this are zero.
    pub threshold: f64,
    /// Candidate balls bigger than this stay out of the DUB sums (absolute).
    pub dub_max_radius: f64,
}

impl HeatParams {
    /// From the `[kernel]` table: `σ_p = heat_sigma_p·diagonal`, `σ_n = heat_sigma_n`.
    ///
    /// # Errors
    /// [`Error::Config`] naming the key when a value is out of range.
    pub fn from_config(cfg: &KernelConfig, diagonal: f64) -> Result<HeatParams> {
        let p = HeatParams {
            sigma_p: cfg.heat_sigma_p * diagonal,
            sigma_n: cfg.heat_sigma_n,
            threshold: cfg.threshold,
            dub_max_radius: cfg.dub_max_radius * diagonal,
        };
        let pos = crate::config::require_positive;
        pos("kernel.heat_sigma_p", p.sigma_p)?;
        pos("kernel.heat_sigma_n", p.sigma_n)?;
        pos("kernel.threshold", p.threshold)?;
        pos("kernel.dub_max_radius", p.dub_max_radius)?;
        if p.threshold >= 1.0 {
            return Err(Error::config("kernel.threshold", "must be below 1"));
        }
        Ok(p)
    }

    /// The heat kernel of two oriented points.
    #[inline]
    pub fn value(&self, pi: Vec3, ni: Vec3, pj: Vec3, nj: Vec3) -> f64 {
        let a = dist2(pi, pj) / (self.sigma_p * self.sigma_p);
        let b = dist2(ni, nj) / (self.sigma_n * self.sigma_n);
        (-a - b).exp()
    }
}

/// The prepared heat kernel.
#[derive(Debug)]
pub struct HeatEngine<'a> {
    input: KernelInput<'a>,
    params: HeatParams,
    tree: KdTree,
    scale: DubScale,
    reach2: f64,
}

impl<'a> HeatEngine<'a> {
    /// Validate the input and build the tree.
    ///
    /// # Errors
    /// [`Error::Numerical`] for bad input (see [`KernelInput::validate`]).
    pub fn new(input: KernelInput<'a>, params: HeatParams) -> Result<HeatEngine<'a>> {
        input.validate()?;
        let log_budget = -params.threshold.ln();
        Ok(HeatEngine {
            input,
            params,
            tree: KdTree::build(input.points),
            scale: DubScale::new(input.max_abs_coord(), params.dub_max_radius),
            // A hair more than the exact reach, so that rounding never loses an entry.
            reach2: params.sigma_p * params.sigma_p * log_budget * (1.0 + 1e-9),
        })
    }

    /// The fixed-point scale of the DUB sums.
    pub fn dub_scale(&self) -> DubScale {
        self.scale
    }

    /// Number of points (rows).
    pub fn len(&self) -> usize {
        self.input.points.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.input.points.is_empty()
    }

    /// The heat kernel value of one pair (not thresholded).
    pub fn phi_pair(&self, i: u32, j: u32) -> f64 {
        let (p, n) = (self.input.points, self.input.normals);
        let (i, j) = (i as usize, j as usize);
        self.params.value(p[i], n[i], p[j], n[j])
    }

    /// Entries `(i, j)`, `j > i`, `k ≥ threshold`, of every row in `rows`; rows in parallel,
    /// output independent of thread count and block split.
    ///
    /// # Panics
    /// When `rows` is not within `0..len()`.
    pub fn evaluate_upper_block(&self, rows: Range<u32>) -> UpperBlock {
        let n = self.len() as u32;
        assert!(
            rows.start <= rows.end && rows.end <= n,
            "rows {rows:?} outside 0..{n}"
        );
        // Row i's partners are the points j > i within reach: small tasks, as the medial
        // kernel's, so that the threads share the costly first rows.
        let out: Vec<RowOut> = rows
            .clone()
            .into_par_iter()
            .with_max_len(super::eval::ROWS_PER_TASK)
            .map(|i| self.eval_row(i))
            .collect();
        assemble(rows.start, out, self.scale)
    }

    fn eval_row(&self, i: u32) -> RowOut {
        let mut js = Vec::new();
        self.tree
            .for_each_within(self.input.points[i as usize], self.reach2, |j, _| {
                if j > i {
                    js.push(j);
                }
            });
        js.sort_unstable();
        let mut out = RowOut::default();
        for j in js {
            out.stats.evaluated += 1;
            let k = self.phi_pair(i, j);
            if k >= self.params.threshold {
                out.stats.kept += 1;
                out.cols.push(j);
                out.vals.push(k);
                let (p, n) = (self.input.points, self.input.normals);
                let (a, b) = (i as usize, j as usize);
                if let BallOutcome::Ball(ball) = candidate_ball(p[a], n[a], p[b], n[b]) {
                    if ball.r <= self.params.dub_max_radius {
                        let t = self.scale.term(k, ball.c, ball.r);
                        out.dub += t;
                        out.partners.push((j, t));
                    }
                }
            } else {
                out.stats.below_threshold += 1;
            }
        }
        out
    }
}
