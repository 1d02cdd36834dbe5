//! The medial kernel engine: every unordered pair once, in row blocks (paper §4, docs/method.md §5).
//!
//! [`KernelEngine`] builds the moment tree once; [`KernelEngine::evaluate_upper_block`] then
//! evaluates, for each row `i` of a range, the pairs `(i, j)` with `j > i` — rows in parallel,
//! each row sequentially in ascending `j`, so the output depends only on the input, never on
//! the thread count or on how the rows are split into blocks.
//!
//! Per pair: the division-free exterior test and the candidate ball ([`super::ball`]), the
//! optional radius cap, the tangency `τ` (it sets the emptiness budget
//! `γ_max = σ_e·√(ln(1/threshold) − (τ/σ_t)²)`), then the emptiness traversal with early exit.
//!
//! **Witness cache.** Neighbouring partners of a row have similar balls, and a ball that is
//! not empty is usually proven so by the same crowded nodes. Each row remembers the nodes
//! that contributed to the last traversal that proved a ball non-empty (up to 16 disjoint
//! nodes, [`Contributors`]); the next pair first sums those nodes alone, without descending
//! into any ([`KdTree::lower_bound`]) — a lower bound of `γ` since every `μ ≥ 0` — and when
//! that already exceeds the budget the pair is zero without a traversal (on the 10k-point
//! real bunny scan: 63% of all pairs, 94% of the rejections). Otherwise the full traversal
//! runs from zero, so a kept pair's `γ` never depends on the cache. The cache is reset at
//! every row, so blocks and threads see the same state.

use std::ops::{Add, AddAssign, Range};

use rayon::prelude::*;

use super::ball::{candidate_ball, Ball, BallOutcome};
use super::dub::{DubScale, DubSums, DubTerm};
use super::local;
use super::tree::{Contributors, KdTree};
use crate::config::{KernelConfig, PairMode};
use crate::data::point_set::{dot, Vec3};
use crate::error::{Error, Result};

/// The early exit fires only once `γ` exceeds its budget by this relative margin, so that a
/// pair right at the threshold is decided by the final `φ ≥ threshold` test, exactly as a brute
/// force decides it.
const EXIT_MARGIN: f64 = 1e-9;

/// Rows per parallel task. A row `i` has `n − 1 − i` partners, so the cost of a range of rows
/// falls steeply along the block; rayon's adaptive split leaves ranges of about a quarter of
/// the block that no idle thread can steal from, and the first of them holds most of the
/// work (at 10k points one core sat idle for a third of the stage). Small tasks let the
/// threads share the tail; a row costs at least microseconds, so the scheduling is noise.
pub(crate) const ROWS_PER_TASK: usize = 8;

/// `PARALLEL_EPS²`: the sign test's threshold, squared, for the tangent-plane skip.
const PRUNE_EPS2: f64 = super::ball::PARALLEL_EPS * super::ball::PARALLEL_EPS;

/// Which pairs the engine evaluates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PairSelection {
    /// Every unordered pair: the exact kernel.
    All,
    /// Scale mode (docs/method.md §11.4): only pairs with `|p_i − p_j| ≤ 2·factor·min(R_i, R_j)`.
    Local {
        /// `kernel.local_factor`.
        factor: f64,
        /// Largest soft ball radius considered (absolute; the bbox diagonal).
        max_ball: f64,
        /// Least `n_i·n_j` of a huge-ball pair ([`local::PartnerRule`]); above 1: none.
        huge_cos: f64,
    },
}

/// Kernel parameters, all lengths absolute (in the point set's frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelParams {
    /// Emptiness bandwidth σ_e.
    pub sigma_e: f64,
    /// Tangency bandwidth σ_t.
    pub sigma_t: f64,
    /// Entries below this are zero.
    pub threshold: f64,
    /// Balls with a larger radius are dropped from the kernel (absolute); `None`: literal.
    pub max_radius: Option<f64>,
    /// Balls with a larger radius are left out of the DUB sums (absolute, finite).
    pub dub_max_radius: f64,
    /// Which pairs are evaluated.
    pub pairs: PairSelection,
}

impl KernelParams {
    /// The paper's parameters (σ_e = 2, σ_t = 0.7, 10⁻⁷) for a cloud of bbox `diagonal`, with
    /// the DUB cap at half the diagonal and every pair evaluated.
    pub fn paper(diagonal: f64) -> KernelParams {
        KernelParams {
            sigma_e: 2.0,
            sigma_t: 0.7,
            threshold: 1e-7,
            max_radius: None,
            dub_max_radius: 0.5 * diagonal,
            pairs: PairSelection::All,
        }
    }

    /// From the `[kernel]` table; relative radii are scaled by the bbox `diagonal`.
    ///
    /// # Errors
    /// [`Error::Config`] naming the key when a value is out of range.
    pub fn from_config(cfg: &KernelConfig, diagonal: f64) -> Result<KernelParams> {
        if !(diagonal.is_finite() && diagonal > 0.0) {
            return Err(Error::config(
                "kernel",
                format!("the bounding-box diagonal is {diagonal}; the kernel needs a positive one"),
            ));
        }
        let p = KernelParams {
            sigma_e: cfg.sigma_e,
            sigma_t: cfg.sigma_t,
            threshold: cfg.threshold,
            max_radius: cfg.max_radius.map(|r| r * diagonal),
            dub_max_radius: cfg.dub_max_radius * diagonal,
            pairs: match cfg.pairs {
                PairMode::All => PairSelection::All,
                PairMode::Local => PairSelection::Local {
                    factor: cfg.local_factor,
                    max_ball: diagonal,
                    huge_cos: local::HUGE_COS,
                },
            },
        };
        p.validate()?;
        Ok(p)
    }

    /// Check ranges.
    ///
    /// # Errors
    /// [`Error::Config`] naming the `kernel.*` key.
    pub fn validate(&self) -> Result<()> {
        let pos = crate::config::require_positive;
        pos("kernel.sigma_e", self.sigma_e)?;
        pos("kernel.sigma_t", self.sigma_t)?;
        pos("kernel.threshold", self.threshold)?;
        if self.threshold >= 1.0 {
            return Err(Error::config("kernel.threshold", "must be below 1"));
        }
        if let Some(r) = self.max_radius {
            pos("kernel.max_radius", r)?;
        }
        pos("kernel.dub_max_radius", self.dub_max_radius)?;
        if let PairSelection::Local {
            factor, max_ball, ..
        } = self.pairs
        {
            pos("kernel.local_factor", factor)?;
            pos("kernel.local_factor", max_ball)?;
        }
        Ok(())
    }

    /// `ln(1/threshold)`: a pair is zero once `(γ/σ_e)² + (τ/σ_t)²` exceeds it.
    pub fn log_budget(&self) -> f64 {
        -self.threshold.ln()
    }
}

/// The oriented points the kernel is built over: recentred positions, unit normals.
#[derive(Debug, Clone, Copy)]
pub struct KernelInput<'a> {
    /// Positions (recentred near the origin, see [`crate::data::PointSet`]).
    pub points: &'a [Vec3],
    /// Unit outward normals, one per point.
    pub normals: &'a [Vec3],
}

impl KernelInput<'_> {
    /// Check lengths, finiteness and unit normals.
    ///
    /// # Errors
    /// [`Error::Numerical`] (stage `kernel`) naming the first offending point.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| Error::Numerical {
            stage: "kernel".into(),
            reason,
        };
        if self.points.len() != self.normals.len() {
            return Err(bad(format!(
                "{} points but {} normals",
                self.points.len(),
                self.normals.len()
            )));
        }
        if self.points.len() >= u32::MAX as usize {
            return Err(bad(format!(
                "{} points: the kernel indexes points with u32",
                self.points.len()
            )));
        }
        for (i, (p, n)) in self.points.iter().zip(self.normals).enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(bad(format!("point {i} has a non-finite coordinate {p:?}")));
            }
            let len = dot(*n, *n).sqrt();
            if !(len - 1.0).abs().le(&1e-6) {
                return Err(bad(format!(
                    "normal {i} has length {len}, the kernel needs unit normals"
                )));
            }
        }
        Ok(())
    }

    /// Largest coordinate magnitude (sets the DUB fixed-point scale).
    pub fn max_abs_coord(&self) -> f64 {
        self.points
            .iter()
            .flat_map(|p| p.iter())
            .fold(0.0f64, |m, x| m.max(x.abs()))
    }
}

/// Counts of what happened to the evaluated pairs. Every evaluated pair lands in exactly one of
/// `coincident`, `exterior`, `no_intersection`, `too_large`, `tau_rejected`, `early_exit`,
/// `below_threshold`, `kept`. In the exact mode the pairs of tree nodes skipped wholesale
/// (wholly outside `p_i`'s tangent plane) count as evaluated and exterior, so `evaluated` is
/// every pair; scale mode counts only the partner pairs it looks at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PairStats {
    /// Pairs looked at.
    pub evaluated: u64,
    /// `p_i = p_j`: discarded.
    pub coincident: u64,
    /// A normal line meets the bisecting plane along `+n`: discarded.
    pub exterior: u64,
    /// Neither normal line meets the bisecting plane: discarded.
    pub no_intersection: u64,
    /// Radius above `max_radius`: dropped.
    pub too_large: u64,
    /// Tangency alone puts φ below the threshold.
    pub tau_rejected: u64,
    /// The emptiness traversal stopped early: φ is below the threshold.
    pub early_exit: u64,
    /// Fully evaluated, φ below the threshold.
    pub below_threshold: u64,
    /// φ ≥ threshold: an entry of the kernel.
    pub kept: u64,
    /// Tree nodes visited by emptiness traversals.
    pub node_visits: u64,
    /// Of `early_exit`, the pairs settled by the row's witness node alone.
    pub witness_exits: u64,
}

impl PairStats {
    /// Count one outcome.
    #[inline]
    pub fn count(&mut self, o: &PairOutcome) {
        self.evaluated += 1;
        match o {
            PairOutcome::Coincident => self.coincident += 1,
            PairOutcome::Exterior => self.exterior += 1,
            PairOutcome::NoIntersection => self.no_intersection += 1,
            PairOutcome::TooLarge(_) => self.too_large += 1,
            PairOutcome::TauRejected(_) => self.tau_rejected += 1,
            PairOutcome::EarlyExit { .. } => self.early_exit += 1,
            PairOutcome::BelowThreshold { .. } => self.below_threshold += 1,
            PairOutcome::Kept { .. } => self.kept += 1,
        }
    }
}

impl AddAssign for PairStats {
    fn add_assign(&mut self, o: PairStats) {
        self.evaluated += o.evaluated;
        self.coincident += o.coincident;
        self.exterior += o.exterior;
        self.no_intersection += o.no_intersection;
        self.too_large += o.too_large;
        self.tau_rejected += o.tau_rejected;
        self.early_exit += o.early_exit;
        self.below_threshold += o.below_threshold;
        self.kept += o.kept;
        self.node_visits += o.node_visits;
        self.witness_exits += o.witness_exits;
    }
}

impl Add for PairStats {
    type Output = PairStats;
    fn add(mut self, o: PairStats) -> PairStats {
        self += o;
        self
    }
}

/// What the engine makes of one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PairOutcome {
    /// `p_i = p_j`.
    Coincident,
    /// The ball would lie outside the shape.
    Exterior,
    /// Neither normal line meets the bisecting plane.
    NoIntersection,
    /// Radius above `max_radius`.
    TooLarge(Ball),
    /// `(τ/σ_t)² > ln(1/threshold)`.
    TauRejected(Ball),
    /// The emptiness passed its budget: φ < threshold. `gamma` is the partial sum.
    EarlyExit {
        /// The candidate ball.
        ball: Ball,
        /// Emptiness summed when the traversal stopped (a lower bound).
        gamma: f64,
    },
    /// Fully evaluated, φ < threshold.
    BelowThreshold {
        /// The candidate ball.
        ball: Ball,
        /// Emptiness.
        gamma: f64,
        /// Kernel value.
        phi: f64,
    },
    /// φ ≥ threshold.
    Kept {
        /// The candidate ball.
        ball: Ball,
        /// Emptiness.
        gamma: f64,
        /// Kernel value.
        phi: f64,
    },
}

impl PairOutcome {
    /// The kernel entry: φ when kept, else `None`.
    pub fn kept_phi(&self) -> Option<f64> {
        match self {
            PairOutcome::Kept { phi, .. } => Some(*phi),
            _ => None,
        }
    }
}

/// The upper-triangle entries (`j > i`) of a range of rows, as CSR, with the block's DUB
/// contributions and statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct UpperBlock {
    /// First row.
    pub row_start: u32,
    /// Row `row_start + k` has entries `row_ptr[k]..row_ptr[k+1]`; `rows + 1` long.
    pub row_ptr: Vec<u64>,
    /// Columns, ascending within a row, all greater than the row.
    pub cols: Vec<u32>,
    /// Values, all ≥ threshold.
    pub vals: Vec<f64>,
    /// Contributions of the block's pairs `(i, j)` to their rows `i` (the block's own).
    pub dub_rows: DubSums,
    /// Contributions of the block's pairs `(i, j)` to their partner rows `j`, summed per `j`,
    /// sorted by `j`. (A pair adds the same ball to both of its rows.)
    pub dub_partners: Vec<(u32, DubTerm)>,
    /// What happened to the block's pairs.
    pub stats: PairStats,
}

impl UpperBlock {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.row_ptr.len() - 1
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.cols.len()
    }

    /// Columns and values of the block's `k`-th row.
    pub fn row(&self, k: usize) -> (&[u32], &[f64]) {
        let (a, b) = (self.row_ptr[k] as usize, self.row_ptr[k + 1] as usize);
        (&self.cols[a..b], &self.vals[a..b])
    }

    /// Entries as `(i, j, φ)` triplets.
    pub fn triplets(&self) -> Vec<(u32, u32, f64)> {
        (0..self.rows())
            .flat_map(|k| {
                let (c, v) = self.row(k);
                let i = self.row_start + k as u32;
                c.iter().zip(v).map(move |(&j, &x)| (i, j, x))
            })
            .collect()
    }
}

/// True when every point `q` of `node` has `|n·(q − p)| ≥ |q − p|²/(2L)`, with margin: no
/// pair with `p` is a huge-ball pair of [`local::PartnerRule`].
#[inline]
fn outside_slab(p: Vec3, n: Vec3, node: &super::tree::Node, inv_two_l: f64) -> bool {
    let (mut lo, mut hi) = (0.0, 0.0);
    for k in 0..3 {
        let (a, b) = (n[k] * (node.lo[k] - p[k]), n[k] * (node.hi[k] - p[k]));
        lo += a.min(b);
        hi += a.max(b);
    }
    let max_d2 = node.max_dist2(p);
    let slab = max_d2 * inv_two_l * (1.0 + 1e-9) + 1e-12 * max_d2.sqrt();
    lo > slab || hi < -slab
}

/// One row's results.
#[derive(Default)]
pub(crate) struct RowOut {
    pub cols: Vec<u32>,
    pub vals: Vec<f64>,
    pub dub: DubTerm,
    pub partners: Vec<(u32, DubTerm)>,
    pub stats: PairStats,
}

/// Assemble per-row results into a block (rows in order).
pub(crate) fn assemble(row_start: u32, rows: Vec<RowOut>, scale: DubScale) -> UpperBlock {
    let nnz: usize = rows.iter().map(|r| r.cols.len()).sum();
    let mut row_ptr = Vec::with_capacity(rows.len() + 1);
    row_ptr.push(0u64);
    let mut cols = Vec::with_capacity(nnz);
    let mut vals = Vec::with_capacity(nnz);
    let mut dub = Vec::with_capacity(rows.len());
    let mut partners = Vec::new();
    let mut stats = PairStats::default();
    for r in rows {
        cols.extend_from_slice(&r.cols);
        vals.extend_from_slice(&r.vals);
        row_ptr.push(cols.len() as u64);
        dub.push(r.dub);
        partners.extend_from_slice(&r.partners);
        stats += r.stats;
    }
    partners.sort_unstable_by_key(|p| p.0);
    let mut merged: Vec<(u32, DubTerm)> = Vec::new();
    for (j, t) in partners {
        match merged.last_mut() {
            Some((k, acc)) if *k == j => *acc += t,
            _ => merged.push((j, t)),
        }
    }
    UpperBlock {
        row_start,
        row_ptr,
        cols,
        vals,
        dub_rows: DubSums {
            scale,
            row_start,
            rows: dub,
        },
        dub_partners: merged,
        stats,
    }
}

/// A row's witness cache: the nodes that contributed to the last traversal that proved a
/// ball non-empty ([`Contributors`]; disjoint, so their sums add up to a lower bound).
type Witnesses = Contributors;

/// The prepared medial kernel: input, parameters and the moment tree.
#[derive(Debug)]
pub struct KernelEngine<'a> {
    input: KernelInput<'a>,
    params: KernelParams,
    tree: KdTree,
    scale: DubScale,
    log_budget: f64,
    /// The normals in tree order (`tree.index()[t]`'s at `t`): the walks over partners read
    /// them sequentially, not scattered over the input order.
    normals: Vec<Vec3>,
    /// Scale mode: the partner radius `R_i` of every point, in tree order.
    local: Option<Vec<f64>>,
}

/// The partner `j` of a pair as the walks meet it: original index, tree rank, position and
/// normal.
#[derive(Debug, Clone, Copy)]
struct Partner {
    j: u32,
    rank: u32,
    p: Vec3,
    n: Vec3,
}

impl<'a> KernelEngine<'a> {
    /// Validate the input and parameters and build the tree (and, in scale mode, the
    /// partner radii).
    ///
    /// # Errors
    /// [`Error::Numerical`] for bad input (mismatched lengths, non-finite coordinates,
    /// non-unit normals), [`Error::Config`] for out-of-range parameters.
    pub fn new(input: KernelInput<'a>, params: KernelParams) -> Result<KernelEngine<'a>> {
        input.validate()?;
        params.validate()?;
        let tree = KdTree::build(input.points);
        let in_tree_order =
            |v: &[Vec3]| -> Vec<Vec3> { tree.index().iter().map(|&j| v[j as usize]).collect() };
        let normals = in_tree_order(input.normals);
        let local = match params.pairs {
            PairSelection::All => None,
            PairSelection::Local { max_ball, .. } => {
                let radii = local::partner_radii(&tree, input.points, input.normals, max_ball);
                Some(tree.index().iter().map(|&j| radii[j as usize]).collect())
            }
        };
        Ok(KernelEngine {
            input,
            params,
            tree,
            scale: DubScale::new(input.max_abs_coord(), params.dub_max_radius),
            log_budget: params.log_budget(),
            normals,
            local,
        })
    }

    /// Number of points (rows).
    pub fn len(&self) -> usize {
        self.input.points.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.input.points.is_empty()
    }

    /// The parameters.
    pub fn params(&self) -> &KernelParams {
        &self.params
    }

    /// The moment tree.
    pub fn tree(&self) -> &KdTree {
        &self.tree
    }

    /// The fixed-point scale of the DUB sums.
    pub fn dub_scale(&self) -> DubScale {
        self.scale
    }

    /// Scale mode: every point's partner radius `R_i` (in input order); `None` when every
    /// pair is evaluated.
    pub fn local_radii(&self) -> Option<Vec<f64>> {
        self.local.as_ref().map(|tree_order| {
            let mut radii = vec![0.0; tree_order.len()];
            for (&j, &r) in self.tree.index().iter().zip(tree_order) {
                radii[j as usize] = r;
            }
            radii
        })
    }

    /// Original point `j` as a partner.
    fn partner(&self, j: u32) -> Partner {
        self.partner_at(self.tree.rank(j) as usize)
    }

    /// The point at tree position `t` as a partner (what the walks meet in a leaf).
    #[inline]
    fn partner_at(&self, t: usize) -> Partner {
        Partner {
            j: self.tree.index()[t],
            rank: t as u32,
            p: self.tree.pos()[t],
            n: self.normals[t],
        }
    }

    /// Evaluate one pair (in either order; it is evaluated as `(min, max)`, as the blocks do),
    /// regardless of the pair selection.
    ///
    /// # Panics
    /// When an index is out of range.
    pub fn phi_pair(&self, i: u32, j: u32) -> PairOutcome {
        let (i, j) = (i.min(j), i.max(j));
        let mut witness = Witnesses::default();
        let mut stats = PairStats::default();
        self.eval_pair(self.partner(i), self.partner(j), &mut witness, &mut stats)
    }

    #[inline(always)]
    fn eval_pair(
        &self,
        a: Partner,
        b: Partner,
        witness: &mut Witnesses,
        stats: &mut PairStats,
    ) -> PairOutcome {
        let ball = match candidate_ball(a.p, a.n, b.p, b.n) {
            BallOutcome::Ball(b) => b,
            BallOutcome::Exterior => return PairOutcome::Exterior,
            BallOutcome::NoIntersection => return PairOutcome::NoIntersection,
            BallOutcome::Coincident => return PairOutcome::Coincident,
        };
        if let Some(mr) = self.params.max_radius {
            if ball.r > mr {
                return PairOutcome::TooLarge(ball);
            }
        }
        let t = ball.tau / self.params.sigma_t;
        let et = t * t;
        if et > self.log_budget {
            return PairOutcome::TauRejected(ball);
        }
        let budget = self.params.sigma_e * (self.log_budget - et).sqrt() * (1.0 + EXIT_MARGIN);
        let ranks = [a.rank, b.rank];
        if !witness.nodes().is_empty() {
            let (lower, proven, visits) =
                self.tree
                    .lower_bound(witness.nodes(), ball.c, ball.r, ranks, budget);
            stats.node_visits += visits as u64;
            if proven {
                stats.witness_exits += 1;
                return PairOutcome::EarlyExit { ball, gamma: lower };
            }
        }
        let mut rec = Contributors::default();
        let g = self
            .tree
            .gamma_recording(ball.c, ball.r, ranks, budget, &mut rec);
        stats.node_visits += g.visits as u64;
        if g.exceeded {
            rec.sort_by_contribution();
            *witness = rec;
            return PairOutcome::EarlyExit {
                ball,
                gamma: g.gamma,
            };
        }
        let e = g.gamma / self.params.sigma_e;
        let phi = (-(e * e) - et).exp();
        if phi >= self.params.threshold {
            PairOutcome::Kept {
                ball,
                gamma: g.gamma,
                phi,
            }
        } else {
            PairOutcome::BelowThreshold {
                ball,
                gamma: g.gamma,
                phi,
            }
        }
    }

    /// Evaluate one partner `b` of row `a` into the row's results.
    #[inline(always)]
    fn visit(&self, a: Partner, b: Partner, witness: &mut Witnesses, out: &mut RowOut) {
        let o = self.eval_pair(a, b, witness, &mut out.stats);
        self.record(b, o, out);
    }

    /// Count a pair's outcome and keep its entry and DUB term if it is kept.
    #[inline(always)]
    fn record(&self, b: Partner, o: PairOutcome, out: &mut RowOut) {
        out.stats.count(&o);
        if let PairOutcome::Kept { ball, phi, .. } = o {
            let j = b.j;
            out.cols.push(j);
            out.vals.push(phi);
            if ball.r <= self.params.dub_max_radius {
                let t = self.scale.term(phi, ball.c, ball.r);
                out.dub += t;
                out.partners.push((j, t));
            }
        }
    }

    /// Put a row's entries, found in tree order, into ascending column order. The DUB terms
    /// are exact fixed-point sums, so their order does not matter.
    fn finish_row(mut out: RowOut) -> RowOut {
        if !out.cols.is_sorted() {
            let mut e: Vec<(u32, f64)> = out
                .cols
                .iter()
                .copied()
                .zip(out.vals.iter().copied())
                .collect();
            e.sort_unstable_by_key(|x| x.0);
            out.cols = e.iter().map(|x| x.0).collect();
            out.vals = e.iter().map(|x| x.1).collect();
        }
        out
    }

    /// Row `i` of the exact kernel: every partner `j > i`, visited in tree order so that
    /// consecutive partners are neighbours in space and the witness cache keeps working
    /// whatever the input order (an FPS working set is as incoherent as an order gets).
    ///
    /// Two exact skips: a node whose points all have indices `≤ i` belongs to earlier rows,
    /// and a node lying wholly on the outer side of `p_i`'s tangent plane (every partner has
    /// `n_i·(p_j − p_i) > 0` by a margin far above rounding) holds only pairs that
    /// [`candidate_ball`] would reject as exterior — they are counted as such, unvisited.
    #[inline(always)]
    fn eval_row_all(&self, i: u32) -> RowOut {
        let mut out = RowOut::default();
        let mut witness = Witnesses::default();
        let tree = &self.tree;
        let (nodes, pos, index) = (tree.nodes(), tree.pos(), tree.index());
        if nodes.is_empty() {
            return out;
        }
        let row = self.partner(i);
        let (p, nrm) = (row.p, row.n);
        let mut stack = [0u32; super::tree::STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &nodes[stack[top] as usize];
            if node.max_index <= i {
                continue;
            }
            if self.outside_tangent_plane(p, nrm, node) {
                let skipped = index[node.start as usize..node.end as usize]
                    .iter()
                    .filter(|&&j| j > i)
                    .count() as u64;
                out.stats.evaluated += skipped;
                out.stats.exterior += skipped;
                continue;
            }
            if node.is_leaf() {
                // The partners of a leaf that belong to this row, gathered without a branch:
                // in an FPS working set `j > i` is a coin toss, which a branch mispredicts
                // half the time.
                let mut later = [0u32; super::tree::LEAF_SIZE];
                let mut m = 0;
                for t in node.start..node.end {
                    later[m] = t;
                    m += usize::from(index[t as usize] > i);
                }
                for &t in &later[..m] {
                    debug_assert_eq!(
                        pos[t as usize],
                        self.input.points[index[t as usize] as usize]
                    );
                    self.visit(row, self.partner_at(t as usize), &mut witness, &mut out);
                }
            } else {
                node.push_children(p, &mut stack, &mut top);
            }
        }
        Self::finish_row(out)
    }

    /// True when every point `q` of `node` has `n·(q − p) ≥ 2·10⁻⁹·|q − p|`: each pair with
    /// `p` is exterior by the sign test of [`candidate_ball`] (`PARALLEL_EPS` = 10⁻⁹). The
    /// box bounds `n·(q − p)` from below and `|q − p|` from above; the margin of one more
    /// `10⁻⁹·|q − p|` dwarfs the rounding of either side (~10⁻¹⁶ relative).
    #[inline]
    fn outside_tangent_plane(&self, p: Vec3, n: Vec3, node: &super::tree::Node) -> bool {
        let mut min_a = 0.0;
        for k in 0..3 {
            let edge = if n[k] > 0.0 { node.lo[k] } else { node.hi[k] };
            min_a += n[k] * (edge - p[k]);
        }
        min_a > 0.0 && min_a * min_a > 4.0 * PRUNE_EPS2 * node.max_dist2(p)
    }

    /// Row `i` in scale mode: the partners `j > i` that [`local::PartnerRule`] admits, in
    /// tree order. A node is skipped when it holds only earlier rows, lies wholly outside
    /// `p_i`'s tangent plane (exterior pairs), or is both beyond the near reach and wholly
    /// outside the huge-ball slab `|n_i·d| < |d|²/(2L)` (bounded over its box, with a margin
    /// so that rounding never skips a pair the per-pair test admits).
    #[inline(always)]
    fn eval_row_local(&self, i: u32, radii: &[f64], rule: &local::PartnerRule) -> RowOut {
        let mut out = RowOut::default();
        let mut witness = Witnesses::default();
        let tree = &self.tree;
        let (nodes, index) = (tree.nodes(), tree.index());
        if nodes.is_empty() {
            return out;
        }
        let row = self.partner(i);
        let (p, nrm, ri) = (row.p, row.n, radii[row.rank as usize]);
        let reach = 2.0 * rule.factor * ri;
        let reach2 = reach * reach;
        let inv_two_l = 1.0 / (2.0 * rule.huge);
        let mut stack = [0u32; super::tree::STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &nodes[stack[top] as usize];
            if node.max_index <= i || self.outside_tangent_plane(p, nrm, node) {
                continue;
            }
            if node.min_dist2(p) > reach2 && outside_slab(p, nrm, node, inv_two_l) {
                continue;
            }
            if node.is_leaf() {
                for t in node.start as usize..node.end as usize {
                    let j = index[t];
                    if j <= i {
                        continue;
                    }
                    let b = self.partner_at(t);
                    let d2 = crate::data::point_set::dist2(p, b.p);
                    if rule.near(d2, ri, radii[t]) || rule.huge_ball(p, nrm, b.p, b.n) {
                        self.visit(row, b, &mut witness, &mut out);
                    }
                }
            } else {
                node.push_children(p, &mut stack, &mut top);
            }
        }
        Self::finish_row(out)
    }

    /// Evaluate the pairs `(i, j)`, `j > i`, of every row `i` in `rows` (all pairs, or in
    /// scale mode the local partners). Rows run in parallel on the current rayon pool; the
    /// result is identical for any thread count and any split of the rows into blocks.
    ///
    /// # Panics
    /// When `rows` is not within `0..len()`.
    pub fn evaluate_upper_block(&self, rows: Range<u32>) -> UpperBlock {
        self.evaluate_upper_block_on(rows, wide::detected())
    }

    /// [`KernelEngine::evaluate_upper_block`] with the row walks compiled for AVX2 when `wide`
    /// (which must then be [`wide::detected`]) or for the baseline unit: the same bytes
    /// either way, which a test checks.
    pub(crate) fn evaluate_upper_block_on(&self, rows: Range<u32>, wide: bool) -> UpperBlock {
        let n = self.len() as u32;
        assert!(
            rows.start <= rows.end && rows.end <= n,
            "rows {rows:?} outside 0..{n}"
        );
        assert!(!wide || wide::detected(), "AVX2 asked for but not present");
        let rows_par = rows.clone().into_par_iter().with_max_len(ROWS_PER_TASK);
        let out: Vec<RowOut> = match (self.params.pairs, &self.local) {
            (
                PairSelection::Local {
                    factor,
                    max_ball,
                    huge_cos,
                },
                Some(radii),
            ) => {
                let rule = local::PartnerRule {
                    cos: huge_cos,
                    ..local::PartnerRule::new(factor, max_ball)
                };
                rows_par
                    .map(|i| {
                        if wide {
                            // SAFETY: the processor has the unit (asserted above).
                            unsafe { wide::row_local(self, i, radii, &rule) }
                        } else {
                            self.eval_row_local(i, radii, &rule)
                        }
                    })
                    .collect()
            }
            _ => rows_par
                .map(|i| {
                    if wide {
                        // SAFETY: the processor has the unit (asserted above).
                        unsafe { wide::row_all(self, i) }
                    } else {
                        self.eval_row_all(i)
                    }
                })
                .collect(),
        };
        assemble(rows.start, out, self.scale)
    }
}

/// The row walks compiled a second time for AVX2, picked at run time. Rust never fuses a
/// multiply and an add unless told to, so the wider unit runs the same IEEE operations in the
/// same order (the leaf sums keep their four fixed running sums; they just fit one register)
/// and the kernel's bytes do not depend on the machine.
pub(crate) mod wide {
    use super::{local, KernelEngine, RowOut};

    /// True when the row walks may use AVX2 on this processor.
    pub(crate) fn detected() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// [`KernelEngine::eval_row_all`] with AVX2.
    ///
    /// # Safety
    /// The processor must have AVX2 ([`detected`]).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    pub(super) unsafe fn row_all(e: &KernelEngine<'_>, i: u32) -> RowOut {
        e.eval_row_all(i)
    }

    /// [`KernelEngine::eval_row_local`] with AVX2.
    ///
    /// # Safety
    /// The processor must have AVX2 ([`detected`]).
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
    pub(super) unsafe fn row_local(
        e: &KernelEngine<'_>,
        i: u32,
        radii: &[f64],
        rule: &local::PartnerRule,
    ) -> RowOut {
        e.eval_row_local(i, radii, rule)
    }
}
