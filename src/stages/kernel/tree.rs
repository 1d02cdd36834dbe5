//! A kd-tree whose nodes carry the moments of their points: exact emptiness sums (paper §4.2,
//! docs/method.md §5).
//!
//! kiddo (the crate's k-NN tree) exposes no per-node data — no payloads, no boxes — so the
//! emptiness sum needs a tree of its own. This one is a median-split kd-tree over a permuted
//! copy of the points (leaves scan contiguous memory), with tight bounding boxes and leaves of
//! [`LEAF_SIZE`]/2 … [`LEAF_SIZE`] points. Every node stores, about its **own box centre** `o`
//! and in `f64`, the moments of `q = p − o`: count, `Σq`, `Σqqᵀ`, `Σ|q|²`, `Σ|q|²q`, `Σ|q|⁴`.
//! Moments about the origin would lose every digit once coordinates are large against the
//! node; about the node centre every term is of the order of the ball's radius.
//!
//! The emptiness `γ = Σ μ(c, r, p)`, `μ = 1 − (|p−c|/r)⁴` inside the ball, is summed by
//! [`KdTree::gamma`]: a node wholly inside the ball contributes `N − Σ|q − c'|⁴ / r⁴`
//! (`c' = c − o`, expanded in the moments), a node that misses it nothing, a partial node
//! recurses, a leaf sums its points. Because every `μ ≥ 0` the running sum only grows, so the
//! traversal stops as soon as it passes a budget.
//!
//! The same tree answers the radius and k-nearest queries of the heat kernel and of the local
//! pair mode.

use crate::data::point_set::{dist2, dot, sub, Vec3};

/// Largest number of points in a leaf. Nodes above it are split at the median. With 32
/// rather than 16 the emptiness traversals of a real scan test half as many nodes for about
/// the same leaf work (the records in `benches/results/`).
pub const LEAF_SIZE: usize = 32;

/// Subtrees at least this large are built on two threads.
const PARALLEL_BUILD: usize = 4096;

/// Deepest possible tree is ⌈log₂(2³²)⌉; traversal stacks are this long.
pub(crate) const STACK: usize = 64;

/// Marks "no node" (the root is never a child, so 0 serves for leaves' children).
pub const NO_NODE: u32 = u32::MAX;

/// Moments of a node's points `q = p − o` about its centre `o`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Moments {
    /// The centre `o` the moments are taken about (the node's box centre).
    pub centre: Vec3,
    /// Number of points.
    pub count: f64,
    /// `Σ q`.
    pub s1: Vec3,
    /// `Σ q qᵀ` as `[xx, xy, xz, yy, yz, zz]`.
    pub s2: [f64; 6],
    /// `Σ |q|²`.
    pub q2: f64,
    /// `Σ |q|² q`.
    pub q2q: Vec3,
    /// `Σ |q|⁴`.
    pub q4: f64,
}

impl Moments {
    /// The moments of `points` about `centre`, summed in order.
    pub fn of<'a>(points: impl IntoIterator<Item = &'a Vec3>, centre: Vec3) -> Moments {
        let mut m = Moments {
            centre,
            ..Moments::default()
        };
        for p in points {
            let q = sub(*p, centre);
            let a = dot(q, q);
            m.count += 1.0;
            for k in 0..3 {
                m.s1[k] += q[k];
                m.q2q[k] += a * q[k];
            }
            m.s2[0] += q[0] * q[0];
            m.s2[1] += q[0] * q[1];
            m.s2[2] += q[0] * q[2];
            m.s2[3] += q[1] * q[1];
            m.s2[4] += q[1] * q[2];
            m.s2[5] += q[2] * q[2];
            m.q2 += a;
            m.q4 += a * a;
        }
        m
    }

    /// `Σ_p |p − c|⁴` over the node's points, from the moments alone.
    ///
    /// With `c' = c − o`, `a = |q|²`, `b = q·c'`, `k = |c'|²`:
    /// `|q − c'|⁴ = a² + 4b² + k² − 4ab + 2ak − 4bk`.
    #[inline]
    pub fn sum_dist4(&self, c: Vec3) -> f64 {
        let d = sub(c, self.centre);
        let k = dot(d, d);
        let s = &self.s2;
        let quad = d[0] * (s[0] * d[0] + 2.0 * (s[1] * d[1] + s[2] * d[2]))
            + d[1] * (s[3] * d[1] + 2.0 * s[4] * d[2])
            + s[5] * d[2] * d[2];
        self.q4 + 4.0 * quad + self.count * k * k - 4.0 * dot(d, self.q2q) + 2.0 * k * self.q2
            - 4.0 * k * dot(d, self.s1)
    }

    /// `Σ_p (1 − |p − c|⁴/r⁴)` over the node's points: their emptiness when all lie inside.
    #[inline]
    pub fn inside_gamma(&self, c: Vec3, inv_r4: f64) -> f64 {
        self.count - inv_r4 * self.sum_dist4(c)
    }
}

/// A tree node: tight box, range of the permuted points, children.
#[derive(Debug, Clone, Copy)]
pub struct Node {
    /// Box minimum.
    pub lo: Vec3,
    /// Box maximum.
    pub hi: Vec3,
    /// First point (position in the permuted order).
    pub start: u32,
    /// One past the last point.
    pub end: u32,
    /// Left child, or [`NO_NODE`] for a leaf.
    pub left: u32,
    /// Right child, or [`NO_NODE`] for a leaf.
    pub right: u32,
    /// Split axis (children: left has coordinates ≤ `split`, right ≥).
    pub axis: u32,
    /// Split coordinate.
    pub split: f64,
    /// Largest original index among the node's points (lets a row skip nodes of earlier rows).
    pub max_index: u32,
}

impl Default for Node {
    fn default() -> Self {
        Node {
            lo: [0.0; 3],
            hi: [0.0; 3],
            start: 0,
            end: 0,
            left: NO_NODE,
            right: NO_NODE,
            axis: 0,
            split: 0.0,
            max_index: 0,
        }
    }
}

impl Node {
    /// True for a leaf.
    #[inline]
    pub fn is_leaf(&self) -> bool {
        self.left == NO_NODE
    }

    /// Push this inner node's children onto a traversal stack (`stack[..top]` in use), the
    /// child on `c`'s side of the split last, so that it is popped first.
    #[inline]
    pub fn push_children(&self, c: Vec3, stack: &mut [u32], top: &mut usize) {
        let (near, far) = if c[self.axis as usize] < self.split {
            (self.left, self.right)
        } else {
            (self.right, self.left)
        };
        stack[*top] = far;
        stack[*top + 1] = near;
        *top += 2;
    }

    /// Squared distance from `c` to the nearest point of the box.
    #[inline]
    pub fn min_dist2(&self, c: Vec3) -> f64 {
        let mut s = 0.0;
        for k in 0..3 {
            let e = (self.lo[k] - c[k]).max(0.0).max(c[k] - self.hi[k]);
            s += e * e;
        }
        s
    }

    /// Squared distance from `c` to the farthest corner of the box.
    #[inline]
    pub fn max_dist2(&self, c: Vec3) -> f64 {
        let mut s = 0.0;
        for k in 0..3 {
            let e = (c[k] - self.lo[k]).abs().max((self.hi[k] - c[k]).abs());
            s += e * e;
        }
        s
    }

    /// [`Node::min_dist2`] and [`Node::max_dist2`] in one pass over the axes.
    #[inline]
    pub fn dist2_range(&self, c: Vec3) -> (f64, f64) {
        let (mut lo, mut hi) = (0.0, 0.0);
        for k in 0..3 {
            let (a, b) = (self.lo[k] - c[k], c[k] - self.hi[k]);
            let e = a.max(0.0).max(b);
            let f = a.abs().max(b.abs());
            lo += e * e;
            hi += f * f;
        }
        (lo, hi)
    }

    /// True when the point at permuted position `rank` belongs to this node.
    #[inline]
    pub fn holds(&self, rank: u32) -> bool {
        self.start <= rank && rank < self.end
    }
}

/// What [`KdTree::gamma`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GammaSum {
    /// The emptiness summed so far (all of it unless `exceeded`).
    pub gamma: f64,
    /// True when the sum passed the budget and the traversal stopped early.
    pub exceeded: bool,
    /// Nodes whose boxes were tested.
    pub visits: u32,
}

/// How a ball meets a tree node ([`KdTree::gamma`]'s three cases).
enum Meets {
    /// The sphere misses the node's box.
    Misses,
    /// The box lies inside the ball: the node's `Σ μ`, by its moments.
    Inside(f64),
    /// The sphere cuts the box (or the node holds a point of the sphere): the box's least
    /// squared distance to the centre.
    Cuts(f64),
}

/// How many contributing nodes [`KdTree::gamma_recording`] remembers.
pub const CONTRIBUTORS: usize = 16;

/// A node contributing more than this to a traversal's `γ` is remembered: about a thirtieth
/// of the smallest budget `σ_e·√(ln(1/threshold) − …)` of the paper's parameters, so a few
/// of them prove a ball non-empty.
const CONTRIBUTION: f64 = 0.25;

/// Disjoint tree nodes that contributed to one traversal's `γ` (the first
/// [`CONTRIBUTORS`] above a quarter point each): [`KdTree::lower_bound`] over them is a
/// lower bound of any ball's `γ`, since every `μ ≥ 0`.
#[derive(Debug, Clone, Copy)]
pub struct Contributors {
    ids: [u32; CONTRIBUTORS],
    adds: [f64; CONTRIBUTORS],
    len: usize,
}

impl Default for Contributors {
    fn default() -> Self {
        Contributors {
            ids: [NO_NODE; CONTRIBUTORS],
            adds: [0.0; CONTRIBUTORS],
            len: 0,
        }
    }
}

impl Contributors {
    /// The nodes, in the order the traversal met them.
    #[inline]
    pub fn nodes(&self) -> &[u32] {
        &self.ids[..self.len]
    }

    #[inline]
    fn note(&mut self, k: u32, add: f64) {
        if add > CONTRIBUTION && self.len < CONTRIBUTORS {
            self.ids[self.len] = k;
            self.adds[self.len] = add;
            self.len += 1;
        }
    }

    /// Order the nodes by what they contributed, largest first (ties: in the order met), so
    /// that a lower bound over the next, similar ball passes its budget after as few nodes
    /// as it can.
    pub fn sort_by_contribution(&mut self) {
        for a in 1..self.len {
            let mut b = a;
            while b > 0 && self.adds[b - 1] < self.adds[b] {
                self.ids.swap(b - 1, b);
                self.adds.swap(b - 1, b);
                b -= 1;
            }
        }
    }
}

/// The moment kd-tree.
#[derive(Debug, Clone, Default)]
pub struct KdTree {
    nodes: Vec<Node>,
    moments: Vec<Moments>,
    /// Points in tree order.
    pos: Vec<Vec3>,
    /// The same, one array per coordinate: the leaf sums of [`KdTree::gamma`] run over them
    /// two points per SIMD instruction.
    soa: [Vec<f64>; 3],
    /// Tree order → original index.
    index: Vec<u32>,
    /// Original index → tree order.
    rank: Vec<u32>,
}

/// Number of nodes of a median-split tree over `m` points.
fn node_count(m: usize) -> usize {
    if m <= LEAF_SIZE {
        1
    } else {
        1 + node_count(m / 2) + node_count(m - m / 2)
    }
}

fn bbox(points: &[Vec3], idx: &[u32]) -> (Vec3, Vec3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &i in idx {
        let p = points[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Build the subtree over `idx` into `nodes` (its first element is the subtree's root, which
/// has absolute index `base`); `start` is `idx`'s offset in the whole permutation.
fn build_rec(
    points: &[Vec3],
    idx: &mut [u32],
    start: u32,
    nodes: &mut [Node],
    moments: &mut [Moments],
    base: u32,
) {
    let (lo, hi) = bbox(points, idx);
    let centre = [
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    ];
    let m = idx.len();
    let mut node = Node {
        lo,
        hi,
        start,
        end: start + m as u32,
        max_index: idx.iter().copied().max().unwrap_or(0),
        ..Node::default()
    };
    moments[0] = Moments::of(idx.iter().map(|&i| &points[i as usize]), centre);
    if m > LEAF_SIZE {
        let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let axis = (0..3).fold(0, |a, k| if ext[k] > ext[a] { k } else { a });
        let mid = m / 2;
        // A total order (coordinate, then index) makes the partition unique.
        idx.select_nth_unstable_by(mid, |&a, &b| {
            points[a as usize][axis]
                .total_cmp(&points[b as usize][axis])
                .then(a.cmp(&b))
        });
        node.axis = axis as u32;
        node.split = points[idx[mid] as usize][axis];
        let nl = node_count(mid);
        node.left = base + 1;
        node.right = base + 1 + nl as u32;
        let (li, ri) = idx.split_at_mut(mid);
        let (ln, rn) = nodes[1..].split_at_mut(nl);
        let (lm, rm) = moments[1..].split_at_mut(nl);
        let rstart = start + mid as u32;
        let (lb, rb) = (node.left, node.right);
        if m >= PARALLEL_BUILD {
            rayon::join(
                || build_rec(points, li, start, ln, lm, lb),
                || build_rec(points, ri, rstart, rn, rm, rb),
            );
        } else {
            build_rec(points, li, start, ln, lm, lb);
            build_rec(points, ri, rstart, rn, rm, rb);
        }
    }
    nodes[0] = node;
}

impl KdTree {
    /// Build the tree over `points` (in parallel for large inputs). Deterministic: the same
    /// points give the same tree whatever the thread count.
    ///
    /// # Panics
    /// When there are 2³² points or more (indices are `u32`; the engine checks first).
    pub fn build(points: &[Vec3]) -> KdTree {
        let n = points.len();
        assert!(
            n < u32::MAX as usize,
            "kd-tree over {n} points: indices are u32"
        );
        if n == 0 {
            return KdTree::default();
        }
        let mut index: Vec<u32> = (0..n as u32).collect();
        let count = node_count(n);
        let mut nodes = vec![Node::default(); count];
        let mut moments = vec![Moments::default(); count];
        build_rec(points, &mut index, 0, &mut nodes, &mut moments, 0);
        let pos: Vec<Vec3> = index.iter().map(|&i| points[i as usize]).collect();
        let mut rank = vec![0u32; n];
        for (r, &i) in index.iter().enumerate() {
            rank[i as usize] = r as u32;
        }
        let soa = std::array::from_fn(|k| index.iter().map(|&i| points[i as usize][k]).collect());
        KdTree {
            nodes,
            moments,
            pos,
            soa,
            index,
            rank,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when the tree holds no points.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// The nodes; the root is node 0.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// The moments of node `k`.
    pub fn moments(&self, k: u32) -> &Moments {
        &self.moments[k as usize]
    }

    /// Original indices of the points of node `k`.
    pub fn node_points(&self, k: u32) -> &[u32] {
        let n = &self.nodes[k as usize];
        &self.index[n.start as usize..n.end as usize]
    }

    /// Positions in tree order (node `k` holds `pos()[start..end]`).
    pub fn pos(&self) -> &[Vec3] {
        &self.pos
    }

    /// Original indices in tree order.
    pub fn index(&self) -> &[u32] {
        &self.index
    }

    /// Position of original point `i` in the tree order.
    #[inline]
    pub fn rank(&self, i: u32) -> u32 {
        self.rank[i as usize]
    }

    /// The emptiness `γ = Σ_p μ(c, r, p)` of the ball `(c, r)` over the points of the subtree
    /// rooted at `root` (0: all points), stopping as soon as the sum exceeds `budget`.
    ///
    /// `on_sphere` are the tree ranks of the two points that define the ball: they lie on
    /// its sphere (rounding may put them a hair inside), so a node holding one is never
    /// summed by its moments.
    pub fn gamma(&self, root: u32, c: Vec3, r: f64, on_sphere: [u32; 2], budget: f64) -> GammaSum {
        self.traverse::<false>(root, c, r, on_sphere, budget, &mut Contributors::default())
    }

    /// [`KdTree::gamma`] from the root, noting the nodes that contributed in `rec` (cleared
    /// first).
    #[inline(always)]
    pub fn gamma_recording(
        &self,
        c: Vec3,
        r: f64,
        on_sphere: [u32; 2],
        budget: f64,
        rec: &mut Contributors,
    ) -> GammaSum {
        rec.len = 0;
        self.traverse::<true>(0, c, r, on_sphere, budget, rec)
    }

    /// Whether the ball `(c, r)` is proven non-empty beyond `budget` by the disjoint `nodes`
    /// alone: each is summed whole (by its moments when it lies inside the ball, point by
    /// point when it is a leaf) or, when it is an inner node the sphere cuts, left out. Every
    /// `μ ≥ 0`, so the sum is a lower bound of `γ`. Returns the sum (as far as it went), the
    /// verdict and the nodes tested.
    #[inline(always)]
    pub fn lower_bound(
        &self,
        nodes: &[u32],
        c: Vec3,
        r: f64,
        on_sphere: [u32; 2],
        budget: f64,
    ) -> (f64, bool, u32) {
        let r2 = r * r;
        let inv_r2 = 1.0 / r2;
        let inv_r4 = inv_r2 * inv_r2;
        let mut g = 0.0;
        for (t, &k) in nodes.iter().enumerate() {
            match self.meets(k, c, r2, inv_r4, on_sphere) {
                Meets::Misses => {}
                Meets::Inside(add) => g += add,
                Meets::Cuts(_) => {
                    let node = &self.nodes[k as usize];
                    if node.is_leaf() {
                        g += self.leaf_sum(node, c, r2, inv_r2);
                    }
                }
            }
            if g > budget {
                return (g, true, t as u32 + 1);
            }
        }
        (g, false, nodes.len() as u32)
    }

    /// How the ball `(c, r)` (`r2 = r²`, `inv_r4 = 1/r⁴`) meets node `k`: it misses it, holds
    /// it wholly (the node's `Σ μ` by its moments; never for a node holding one of the ball's
    /// own points `on_sphere`), or cuts it (with the node's least squared distance to `c`).
    #[inline(always)]
    fn meets(&self, k: u32, c: Vec3, r2: f64, inv_r4: f64, on_sphere: [u32; 2]) -> Meets {
        let node = &self.nodes[k as usize];
        let (lo, hi) = node.dist2_range(c);
        if lo >= r2 {
            Meets::Misses
        } else if hi <= r2 && !node.holds(on_sphere[0]) && !node.holds(on_sphere[1]) {
            Meets::Inside(self.moments[k as usize].inside_gamma(c, inv_r4))
        } else {
            Meets::Cuts(lo)
        }
    }

    /// `Σ μ` over the points of leaf `node`.
    #[inline(always)]
    fn leaf_sum(&self, node: &Node, c: Vec3, r2: f64, inv_r2: f64) -> f64 {
        let r = node.start as usize..node.end as usize;
        leaf_gamma(
            [
                &self.soa[0][r.clone()],
                &self.soa[1][r.clone()],
                &self.soa[2][r],
            ],
            c,
            r2,
            inv_r2,
        )
    }

    /// The traversal of [`KdTree::gamma`]. Both children of a node are tested at once: one
    /// the sphere misses is dropped, one wholly inside is summed by its moments, and only
    /// those the sphere cuts go on the stack, the nearer popped first so the crowded side
    /// comes early. With `REC`, contributing nodes are noted in `rec`.
    #[inline(always)]
    fn traverse<const REC: bool>(
        &self,
        root: u32,
        c: Vec3,
        r: f64,
        on_sphere: [u32; 2],
        budget: f64,
        rec: &mut Contributors,
    ) -> GammaSum {
        let mut out = GammaSum {
            gamma: 0.0,
            exceeded: false,
            visits: 0,
        };
        if self.nodes.is_empty() {
            return out;
        }
        let r2 = r * r;
        let inv_r2 = 1.0 / r2;
        let inv_r4 = inv_r2 * inv_r2;
        let mut g = 0.0;
        let mut stack = [0u32; STACK];
        let mut top = 0;
        out.visits += 1;
        match self.meets(root, c, r2, inv_r4, on_sphere) {
            Meets::Misses => return out,
            Meets::Inside(add) => {
                g = add;
                if REC {
                    rec.note(root, g);
                }
            }
            Meets::Cuts(_) => {
                stack[0] = root;
                top = 1;
            }
        }
        if g > budget {
            out.gamma = g;
            out.exceeded = true;
            return out;
        }
        while top > 0 {
            top -= 1;
            let k = stack[top];
            let node = &self.nodes[k as usize];
            if node.is_leaf() {
                let add = self.leaf_sum(node, c, r2, inv_r2);
                g += add;
                if REC {
                    rec.note(k, add);
                }
            } else {
                let mut cut = [(0u32, 0.0f64); 2];
                let mut ncut = 0;
                for ch in [node.left, node.right] {
                    out.visits += 1;
                    match self.meets(ch, c, r2, inv_r4, on_sphere) {
                        Meets::Misses => {}
                        Meets::Inside(add) => {
                            g += add;
                            if REC {
                                rec.note(ch, add);
                            }
                        }
                        Meets::Cuts(lo) => {
                            cut[ncut] = (ch, lo);
                            ncut += 1;
                        }
                    }
                }
                // The nearer cut child last, so that it is popped first (ties: the left).
                if ncut == 2 && cut[1].1 < cut[0].1 {
                    cut.swap(0, 1);
                }
                for t in (0..ncut).rev() {
                    stack[top] = cut[t].0;
                    top += 1;
                }
            }
            if g > budget {
                out.gamma = g;
                out.exceeded = true;
                return out;
            }
        }
        out.gamma = g;
        out
    }

    /// Call `f(original index, squared distance)` for every point within `sqrt(r2)` of `c`
    /// (distance² ≤ r2), in tree order.
    pub fn for_each_within(&self, c: Vec3, r2: f64, mut f: impl FnMut(u32, f64)) {
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = [0u32; STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if node.min_dist2(c) > r2 {
                continue;
            }
            if node.is_leaf() {
                for t in node.start..node.end {
                    let d2 = dist2(self.pos[t as usize], c);
                    if d2 <= r2 {
                        f(self.index[t as usize], d2);
                    }
                }
            } else {
                stack[top] = node.left;
                stack[top + 1] = node.right;
                top += 2;
            }
        }
    }

    /// The `k` nearest points to `q` as `(squared distance, original index)`, nearest first,
    /// ties broken by index. Includes a point at `q` itself.
    pub fn nearest(&self, q: Vec3, k: usize) -> Vec<(f64, u32)> {
        let mut best: Vec<(f64, u32)> = Vec::with_capacity(k + 1);
        if self.nodes.is_empty() || k == 0 {
            return best;
        }
        let worse = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let mut stack = [0u32; STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if best.len() == k && node.min_dist2(q) > best[k - 1].0 {
                continue;
            }
            if node.is_leaf() {
                for t in node.start..node.end {
                    let cand = (dist2(self.pos[t as usize], q), self.index[t as usize]);
                    if best.len() < k || worse(&cand, &best[k - 1]).is_lt() {
                        let at = best.partition_point(|b| worse(b, &cand).is_lt());
                        best.insert(at, cand);
                        best.truncate(k);
                    }
                }
            } else {
                node.push_children(q, &mut stack, &mut top);
            }
        }
        best
    }
}

/// `Σ μ` over the points of a leaf.
#[inline(always)]
fn leaf_gamma(xyz: [&[f64]; 3], c: Vec3, r2: f64, inv_r2: f64) -> f64 {
    // Four running sums (added in a fixed order at the end), so the loop vectorises; the
    // select keeps it branch-free.
    const LANES: usize = 4;
    let [xs, ys, zs] = xyz;
    let mut acc = [0.0f64; LANES];
    let len = xs.len();
    let mut k = 0;
    while k + LANES <= len {
        for l in 0..LANES {
            let (dx, dy, dz) = (xs[k + l] - c[0], ys[k + l] - c[1], zs[k + l] - c[2]);
            let d2 = dx * dx + dy * dy + dz * dz;
            let t = d2 * inv_r2;
            acc[l] += if d2 < r2 { 1.0 - t * t } else { 0.0 };
        }
        k += LANES;
    }
    for t in k..len {
        let (dx, dy, dz) = (xs[t] - c[0], ys[t] - c[1], zs[t] - c[2]);
        let d2 = dx * dx + dy * dy + dz * dz;
        let u = d2 * inv_r2;
        acc[t - k] += if d2 < r2 { 1.0 - u * u } else { 0.0 };
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(n: usize, seed: u64, offset: f64) -> Vec<Vec3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    offset + rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                ]
            })
            .collect()
    }

    fn direct_gamma(points: &[Vec3], c: Vec3, r: f64) -> f64 {
        points
            .iter()
            .map(|p| {
                let t = dist2(*p, c).sqrt() / r;
                if t < 1.0 {
                    1.0 - t.powi(4)
                } else {
                    0.0
                }
            })
            .sum()
    }

    /// The witness path: the nodes one traversal notes are disjoint and contributed, and
    /// their sum over any other ball is a lower bound of that ball's direct `γ`, so a ball
    /// [`KdTree::lower_bound`] proves non-empty has a direct `γ` above the budget.
    #[test]
    fn noted_nodes_give_a_lower_bound_of_any_ball() {
        let pts = cloud(3000, 8, 0.0);
        let t = KdTree::build(&pts);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let ball = |rng: &mut ChaCha8Rng| -> (Vec3, f64) {
            let c = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.5..0.5),
            ];
            (c, rng.random_range(0.05..0.6))
        };
        let (mut proven, mut noted) = (0, 0);
        for _ in 0..300 {
            let (c, r) = ball(&mut rng);
            let mut rec = Contributors::default();
            let g = t.gamma_recording(c, r, [NO_NODE; 2], 8.0, &mut rec);
            let nodes = rec.nodes();
            noted += nodes.len();
            for (a, &x) in nodes.iter().enumerate() {
                let nx = &t.nodes()[x as usize];
                for &y in &nodes[a + 1..] {
                    let ny = &t.nodes()[y as usize];
                    assert!(
                        nx.end <= ny.start || ny.end <= nx.start,
                        "overlapping nodes"
                    );
                }
                let direct = direct_gamma(&t.pos()[nx.start as usize..nx.end as usize], c, r);
                assert!(direct > CONTRIBUTION - 1e-9, "a node noted with {direct}");
            }
            assert!(g.exceeded || nodes.len() <= CONTRIBUTORS);
            for _ in 0..10 {
                let (c2, r2) = ball(&mut rng);
                let truth = direct_gamma(&pts, c2, r2);
                let budget = rng.random_range(0.5..12.0);
                let (lower, yes, _) = t.lower_bound(nodes, c2, r2, [NO_NODE; 2], budget);
                assert!(lower <= truth * (1.0 + 1e-12) + 1e-12, "{lower} > {truth}");
                if yes {
                    proven += 1;
                    assert!(truth > budget * (1.0 - 1e-12), "{truth} ≤ {budget}");
                }
            }
        }
        assert!(
            proven > 100 && noted > 300,
            "{proven} proven, {noted} noted"
        );
    }

    /// Sorting the noted nodes keeps the same nodes, orders their contributions largest
    /// first and keeps the traversal's order among equal ones.
    #[test]
    fn sorting_the_noted_nodes_orders_them_by_contribution() {
        let pts = cloud(3000, 11, 0.0);
        let t = KdTree::build(&pts);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut moved = 0;
        for _ in 0..200 {
            let c = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.5..0.5),
            ];
            let mut rec = Contributors::default();
            t.gamma_recording(c, rng.random_range(0.05..0.6), [NO_NODE; 2], 8.0, &mut rec);
            let before: Vec<(u32, f64)> = rec.nodes().iter().copied().zip(rec.adds).collect();
            rec.sort_by_contribution();
            let after: Vec<(u32, f64)> = rec.nodes().iter().copied().zip(rec.adds).collect();
            let mut plain = before.clone();
            // A stable sort, largest first: the obviously right order.
            plain.sort_by(|a, b| b.1.total_cmp(&a.1));
            assert_eq!(after, plain);
            moved += usize::from(after != before);
        }
        // The traversal meets the crowded nodes first, so most lists are in order already.
        assert!(moved > 5, "only {moved} of 200 lists changed order");
    }

    #[test]
    fn structure_is_a_partition_with_tight_boxes() {
        let pts = cloud(1000, 3, 0.0);
        let t = KdTree::build(&pts);
        let mut seen = t.index.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..1000).collect::<Vec<u32>>());
        for (k, node) in t.nodes().iter().enumerate() {
            let idx = t.node_points(k as u32);
            let (lo, hi) = bbox(&pts, idx);
            assert_eq!((lo, hi), (node.lo, node.hi));
            assert_eq!(Some(&node.max_index), idx.iter().max());
            if node.is_leaf() {
                assert!(idx.len() <= LEAF_SIZE && idx.len() >= LEAF_SIZE / 2);
            } else {
                let (l, r) = (&t.nodes[node.left as usize], &t.nodes[node.right as usize]);
                assert_eq!((l.start, l.end, r.end), (node.start, r.start, node.end));
            }
        }
        for i in 0..1000u32 {
            assert_eq!(t.index[t.rank(i) as usize], i);
        }
    }

    #[test]
    fn build_does_not_depend_on_thread_count() {
        let pts = cloud(20_000, 5, 0.0);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let a = one.install(|| KdTree::build(&pts));
        let b = two.install(|| KdTree::build(&pts));
        assert_eq!(a.index, b.index);
        assert_eq!(a.moments, b.moments);
    }

    #[test]
    fn gamma_matches_direct_sum_and_stops_early() {
        let pts = cloud(3000, 9, 0.0);
        let t = KdTree::build(&pts);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let c = [
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.0..1.0),
            ];
            let r = rng.random_range(0.01..2.5);
            let want = direct_gamma(&pts, c, r);
            let got = t.gamma(0, c, r, [NO_NODE; 2], f64::INFINITY);
            assert!(!got.exceeded);
            assert!(
                (got.gamma - want).abs() <= 1e-10 * want.max(1.0),
                "{} {want}",
                got.gamma
            );
            let budget = 0.5 * want;
            if want > 0.0 {
                let early = t.gamma(0, c, r, [NO_NODE; 2], budget);
                assert!(early.exceeded && early.gamma > budget && early.gamma <= want + 1e-9);
                assert!(early.visits <= got.visits);
            }
        }
    }

    #[test]
    fn queries_match_brute_force() {
        let pts = cloud(2000, 11, 0.0);
        let t = KdTree::build(&pts);
        let q = [0.1, -0.2, 0.05];
        let mut got = vec![];
        t.for_each_within(q, 0.09, |i, _| got.push(i));
        got.sort_unstable();
        let want: Vec<u32> = (0..2000u32)
            .filter(|&i| dist2(pts[i as usize], q) <= 0.09)
            .collect();
        assert_eq!(got, want);
        let mut all: Vec<(f64, u32)> = (0..2000u32)
            .map(|i| (dist2(pts[i as usize], q), i))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        assert_eq!(t.nearest(q, 16), all[..16].to_vec());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// The moment form of any node equals the direct sum over its points, for any centre,
        /// also far from the origin (clouds offset by 10⁶, moments about node centres).
        #[test]
        fn node_moments_equal_direct_sums(
            seed in 0u64..1000, n in 1usize..400, offset in prop::sample::select(vec![0.0, 1e6]),
            cx in -2.0f64..2.0, cy in -2.0f64..2.0, cz in -2.0f64..2.0, r in 0.5f64..4.0,
        ) {
            let pts = cloud(n, seed, offset);
            let t = KdTree::build(&pts);
            let c = [offset + cx, cy, cz];
            let inv_r4 = 1.0 / r.powi(4);
            for k in 0..t.nodes().len() as u32 {
                let idx = t.node_points(k);
                let direct: f64 = idx.iter().map(|&i| {
                    let d2 = dist2(pts[i as usize], c);
                    1.0 - d2 * d2 * inv_r4
                }).sum();
                let m = t.moments(k);
                let got = m.inside_gamma(c, inv_r4);
                let scale = idx.len() as f64 * (1.0 + 16.0 * inv_r4 * 4.0f64.powi(4));
                prop_assert!((got - direct).abs() <= 1e-12 * scale, "{got} {direct}");
                let d4: f64 = idx.iter().map(|&i| dist2(pts[i as usize], c).powi(2)).sum();
                prop_assert!((m.sum_dist4(c) - d4).abs() <= 1e-12 * d4.max(1.0));
                prop_assert_eq!(m.count as usize, idx.len());
            }
        }
    }
}
