//! Joining the pieces of a solved indicator that the scan saw to the body they belong to.
//!
//! # Why
//! A single view sees a thin part (an ear, a thumb, a fingertip) as a patch whose connection
//! to the body is hidden or grazing. The Poisson fit closes the patch on its own, and the level
//! set comes out as a separate small piece beside the body. Dropping it (the clean-up's rule
//! for stray pieces) throws away data the scan has; keeping it gives a mesh of several
//! pieces where the object is one. The indicator itself says where the piece meets the body:
//! between them it stays high along a ridge, below the level only at a saddle. So a piece that
//! holds scan points is joined along the cheapest path to the body, where a step costs its
//! length plus how far the indicator there falls short of the level (so the path crosses the
//! gap over the ridge, and directly), by raising the indicator above the level in a tube
//! around that path. The tube may only make two pieces one: the Euler characteristic of the
//! inside must fall by exactly one, or a thinner tube is tried. A piece whose path would fall
//! below half the level (a separate object) or that holds few points (noise, or a piece only
//! the balls made) is left alone, and the clean-up decides on it as before.
//!
//! # What is inside
//! Node `i` is inside when its value exceeds the level, as [`super::poisson::extract`] has it.
//! Pieces are the components of the inside nodes under the edges of the Kuhn tetrahedra the
//! extractor splits every cube into (the six axis steps, the three face diagonals and the main
//! diagonal, each both ways), so that they are exactly the pieces of the extracted mesh.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

use serde::Serialize;

use super::isosurface::IsoGrid;
use super::poisson::Indicator;
use crate::data::point_set::Vec3;

/// The neighbours of a node along the edges of the Kuhn tetrahedra.
pub(super) const KUHN_STEPS: [[i64; 3]; 14] = [
    [1, 0, 0],
    [-1, 0, 0],
    [0, 1, 0],
    [0, -1, 0],
    [0, 0, 1],
    [0, 0, -1],
    [1, 1, 0],
    [-1, -1, 0],
    [1, 0, 1],
    [-1, 0, -1],
    [0, 1, 1],
    [0, -1, -1],
    [1, 1, 1],
    [-1, -1, -1],
];

/// What [`join_pieces`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct JoinReport {
    /// Pieces of the inside before joining.
    pub pieces: usize,
    /// Pieces holding at least [`JoinParams::min_points`] points.
    pub supported: usize,
    /// Pieces joined to the body.
    pub joined: usize,
    /// Nodes raised above the level.
    pub raised_nodes: usize,
}

/// Parameters of [`join_pieces`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JoinParams {
    /// A piece is joined only when at least this many points lie in cells touching it.
    pub min_points: usize,
    /// A path may not pass a node below `(1 − floor) · level`.
    pub floor: f64,
    /// Most nodes a path search may visit before the piece is given up.
    pub max_visits: usize,
}

impl Default for JoinParams {
    fn default() -> Self {
        JoinParams {
            min_points: 8,
            floor: 0.5,
            max_visits: 1 << 20,
        }
    }
}

/// A node in the path search: its cost, then the node (for a fixed order).
#[derive(PartialEq)]
struct Open(f64, usize);
impl Eq for Open {}
impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // A min-heap on the cost; ties to the lower node.
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
    }
}

fn unpack(grid: &IsoGrid, i: usize) -> [usize; 3] {
    let n = grid.nodes();
    [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])]
}

/// A step's cost beside the deficit: one cell costs as much as a tenth of the level missing.
const STEP_COST: f64 = 0.1;

/// The neighbours of node `i` inside the grid (boundary layer included), with the length of
/// the step in cells.
fn neighbours(grid: &IsoGrid, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
    let n = grid.nodes();
    let c = unpack(grid, i);
    KUHN_STEPS.iter().filter_map(move |s| {
        let mut q = [0usize; 3];
        for a in 0..3 {
            let v = c[a] as i64 + s[a];
            if v < 0 || v >= n[a] as i64 {
                return None;
            }
            q[a] = v as usize;
        }
        let len = ((s[0] * s[0] + s[1] * s[1] + s[2] * s[2]) as f64).sqrt();
        Some((q[0] + n[0] * (q[1] + n[1] * q[2]), len))
    })
}

pub(super) fn on_boundary(grid: &IsoGrid, i: usize) -> bool {
    let n = grid.nodes();
    let c = unpack(grid, i);
    (0..3).any(|a| c[a] == 0 || c[a] + 1 == n[a])
}

/// Per node the piece it belongs to (`u32::MAX` outside), and the pieces' node counts.
pub fn pieces(indicator: &Indicator) -> (Vec<u32>, Vec<usize>) {
    let grid = &indicator.grid;
    let values = &indicator.values;
    let mut label = vec![u32::MAX; values.len()];
    let mut sizes = Vec::new();
    let mut stack = Vec::new();
    for start in 0..values.len() {
        if label[start] != u32::MAX || values[start] <= indicator.iso || on_boundary(grid, start) {
            continue;
        }
        let id = sizes.len() as u32;
        let mut size = 0usize;
        label[start] = id;
        stack.push(start);
        while let Some(i) = stack.pop() {
            size += 1;
            for (q, _) in neighbours(grid, i) {
                if label[q] == u32::MAX && values[q] > indicator.iso && !on_boundary(grid, q) {
                    label[q] = id;
                    stack.push(q);
                }
            }
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// Joins every piece of `indicator` that holds at least `params.min_points` of `points` to the
/// largest piece (or one already joined to it), along the cheapest path that stays above
/// `(1 − floor)·level`: the indicator is raised above the level in a tube around the path's
/// nodes below it, of radius half that of a ball of the piece's volume (at least two cells),
/// thinner when that tube would change the topology otherwise. Pieces are taken largest first;
/// the result does not depend on the thread count (nothing here runs in parallel).
pub fn join_pieces(indicator: &mut Indicator, points: &[Vec3], params: &JoinParams) -> JoinReport {
    let grid = indicator.grid;
    let n = grid.nodes();
    let iso = indicator.iso;
    let (label, sizes) = pieces(indicator);
    let mut report = JoinReport {
        pieces: sizes.len(),
        ..JoinReport::default()
    };
    if sizes.len() < 2 {
        return report;
    }
    // Points per piece: a point counts for each piece owning a corner of its cell.
    let mut support = vec![0usize; sizes.len()];
    for p in points {
        let c: [usize; 3] = std::array::from_fn(|a| {
            (((p[a] - grid.origin[a]) / grid.h).floor().max(0.0) as usize).min(n[a] - 2)
        });
        let mut seen: [u32; 8] = [u32::MAX; 8];
        for (corner, slot) in seen.iter_mut().enumerate() {
            let q = (c[0] + (corner & 1))
                + n[0] * ((c[1] + ((corner >> 1) & 1)) + n[1] * (c[2] + (corner >> 2)));
            *slot = label[q];
        }
        seen.sort_unstable();
        let mut last = u32::MAX;
        for l in seen {
            if l != u32::MAX && l != last {
                support[l as usize] += 1;
            }
            last = l;
        }
    }
    let main = (0..sizes.len())
        .max_by(|&a, &b| sizes[a].cmp(&sizes[b]).then(b.cmp(&a)))
        .expect("two pieces");
    let mut body = vec![false; sizes.len()];
    body[main] = true;
    // Larger pieces first, so a small one may join through a larger one already joined.
    let mut order: Vec<usize> = (0..sizes.len())
        .filter(|&p| p != main && support[p] >= params.min_points)
        .collect();
    report.supported = order.len();
    if order.is_empty() {
        return report;
    }
    order.sort_by(|&a, &b| sizes[b].cmp(&sizes[a]).then(a.cmp(&b)));
    let floor = iso * (1.0 - params.floor);
    // The nodes of each piece to be joined, in one pass.
    let mut slot = vec![usize::MAX; sizes.len()];
    for (k, &p) in order.iter().enumerate() {
        slot[p] = k;
    }
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); order.len()];
    for (i, &l) in label.iter().enumerate() {
        if l != u32::MAX && slot[l as usize] != usize::MAX {
            members[slot[l as usize]].push(i);
        }
    }
    // The search's state, per node it reached: (cost, parent). A map, not two arrays over the
    // grid: the search reaches few of the nodes, and a tiled grid is too large for 16 more
    // bytes per node (docs/architecture.md, memory).
    let mut state: HashMap<usize, (f64, usize)> = HashMap::new();
    let cost_of = |state: &HashMap<usize, (f64, usize)>, i: usize| {
        state.get(&i).map_or(f64::INFINITY, |s| s.0)
    };
    let heap_cap = label.len() / 8;
    for (piece, members) in order.into_iter().zip(members) {
        state.clear();
        // Dijkstra from the piece: a step costs its length in cells times (STEP_COST + the
        // node's deficit below the level, relative to the level), so the path crosses the gap
        // where it is narrowest and highest instead of creeping along the body just outside
        // it; it never passes below the floor.
        let mut heap = BinaryHeap::new();
        for &i in &members {
            state.insert(i, (0.0, usize::MAX));
            heap.push(Open(0.0, i));
        }
        let mut reached = None;
        let mut visits = 0usize;
        while let Some(Open(c, i)) = heap.pop() {
            if cost_of(&state, i) < c {
                continue;
            }
            if label[i] != u32::MAX && body[label[i] as usize] {
                reached = Some(i);
                break;
            }
            visits += 1;
            // Bounds the search's memory too: the heap (16 bytes an entry) and the map
            // (about 32) hold at most an eighth of the grid's nodes each, 6 bytes per node.
            if visits > params.max_visits || heap.len() > heap_cap || state.len() > heap_cap {
                break;
            }
            for (q, len) in neighbours(&grid, i) {
                let v = indicator.values[q];
                if v < floor || on_boundary(&grid, q) {
                    continue;
                }
                let next = c + len * (STEP_COST + (iso - v).max(0.0) / iso);
                if next < cost_of(&state, q) {
                    state.insert(q, (next, i));
                    heap.push(Open(next, q));
                }
            }
        }
        let reached = reached.map(|end| {
            let mut path = vec![];
            let mut i = end;
            while i != usize::MAX {
                path.push(i);
                i = state[&i].1;
            }
            let low = path
                .iter()
                .map(|&q| indicator.values[q])
                .fold(f64::INFINITY, f64::min);
            (path, low)
        });
        let radius_cells =
            (0.5 * (3.0 * sizes[piece] as f64 / (4.0 * std::f64::consts::PI)).cbrt()).max(2.0);
        tracing::debug!(
            "join: piece of {} nodes, {} points: {}",
            sizes[piece],
            support[piece],
            match &reached {
                Some((path, b)) => format!(
                    "{} steps, lowest {:.3} (level {:.3}), radius {:.1} cells",
                    path.len(),
                    b,
                    iso,
                    radius_cells
                ),
                None => format!("no path above {:.3} ({} visits)", floor, visits),
            }
        );
        let Some((path, _)) = reached else { continue };
        // Only the stretch below the level needs the tube.
        let path: Vec<usize> = path
            .into_iter()
            .filter(|&q| indicator.values[q] <= iso)
            .collect();
        // The tube must join two pieces and do nothing else: the Euler characteristic of the
        // inside falls by exactly one. A tube that runs along the body and touches it twice
        // would add a handle (two); then a thinner tube is tried.
        let mut rc = radius_cells;
        while rc >= 1.0 {
            let raised = tube(indicator, &path, rc);
            if euler_change(indicator, &raised) == -1 {
                for &(idx, v) in &raised {
                    if indicator.values[idx] <= iso {
                        report.raised_nodes += 1;
                    }
                    indicator.values[idx] = v;
                }
                body[piece] = true;
                report.joined += 1;
                break;
            }
            tracing::debug!("join: tube of {rc:.2} cells changes the topology; thinner");
            rc *= 0.75;
        }
    }
    report
}

/// The raised values of a tube of `radius_cells` around `path`: per node whose value it
/// raises, the new value.
fn tube(indicator: &Indicator, path: &[usize], radius_cells: f64) -> Vec<(usize, f64)> {
    const LIFT: f64 = 0.25;
    let grid = indicator.grid;
    let n = grid.nodes();
    let iso = indicator.iso;
    let reach = radius_cells.ceil() as i64;
    let r2 = radius_cells * radius_cells;
    let mut raised: HashMap<usize, f64> = HashMap::new();
    for &q in path {
        let c = unpack(&grid, q);
        for dk in -reach..=reach {
            for dj in -reach..=reach {
                for di in -reach..=reach {
                    let u = [c[0] as i64 + di, c[1] as i64 + dj, c[2] as i64 + dk];
                    if (0..3).any(|a| u[a] < 1 || u[a] + 1 >= n[a] as i64) {
                        continue;
                    }
                    let d2 = (di * di + dj * dj + dk * dk) as f64;
                    if d2 >= r2 {
                        continue;
                    }
                    let idx = u[0] as usize + n[0] * (u[1] as usize + n[1] * u[2] as usize);
                    let g = iso + LIFT * (1.0 - d2 / r2);
                    if indicator.values[idx] < g {
                        let e = raised.entry(idx).or_insert(g);
                        *e = e.max(g);
                    }
                }
            }
        }
    }
    let mut raised: Vec<(usize, f64)> = raised.into_iter().collect();
    raised.sort_unstable_by_key(|e| e.0);
    raised
}

/// The change of the Euler characteristic of the inside (the full subcomplex of the Kuhn
/// triangulation on the nodes above the level) when the nodes of `raised` take their new
/// values. Only simplices with a changed vertex change, and each has its lowest vertex at
/// most one step below a changed node, so the sum runs over those anchors.
fn euler_change(indicator: &Indicator, raised: &[(usize, f64)]) -> i64 {
    let grid = indicator.grid;
    let n = grid.nodes();
    let iso = indicator.iso;
    let changed: HashMap<usize, f64> = raised.iter().copied().collect();
    // The extractor holds the boundary layer outside, whatever its values.
    let inside_before = |i: usize| indicator.values[i] > iso && !on_boundary(&grid, i);
    let inside_after = |i: usize| {
        changed.get(&i).map_or(indicator.values[i], |v| *v) > iso && !on_boundary(&grid, i)
    };
    let mut anchors: Vec<usize> = Vec::new();
    for &(i, _) in raised {
        let c = unpack(&grid, i);
        for dk in 0..2 {
            for dj in 0..2 {
                for di in 0..2 {
                    if c[0] >= di && c[1] >= dj && c[2] >= dk {
                        anchors.push((c[0] - di) + n[0] * ((c[1] - dj) + n[1] * (c[2] - dk)));
                    }
                }
            }
        }
    }
    anchors.sort_unstable();
    anchors.dedup();
    let chi = |inside: &dyn Fn(usize) -> bool| -> i64 {
        let mut chi = 0i64;
        for &p in &anchors {
            let c = unpack(&grid, p);
            // A vertex p + (bits of s), if in the grid.
            let at = |s: usize| -> Option<usize> {
                let q = [c[0] + (s & 1), c[1] + ((s >> 1) & 1), c[2] + ((s >> 2) & 1)];
                (q[0] < n[0] && q[1] < n[1] && q[2] < n[2])
                    .then(|| q[0] + n[0] * (q[1] + n[1] * q[2]))
            };
            let inn = |s: usize| at(s).is_some_and(inside);
            if !inn(0) {
                continue;
            }
            chi += 1;
            // Simplices anchored at p: chains 0 < u < u|v < u|v|w of subsets of {x, y, z}.
            for u in 1..8usize {
                if !inn(u) {
                    continue;
                }
                chi -= 1;
                for v in 1..8usize {
                    if v & u != 0 || !inn(u | v) {
                        continue;
                    }
                    chi += 1;
                    for w in 1..8usize {
                        if w & (u | v) != 0 || !inn(u | v | w) {
                            continue;
                        }
                        chi -= 1;
                    }
                }
            }
        }
        chi
    };
    chi(&inside_after) - chi(&inside_before)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::{dist2, norm};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::HashSet;

    fn random_indicator(rng: &mut ChaCha8Rng, cells: [usize; 3], inside: f64) -> Indicator {
        let grid = IsoGrid {
            origin: [0.0; 3],
            h: 1.0,
            cells,
        };
        let count: usize = grid.nodes().iter().product();
        let values = (0..count)
            .map(|_| {
                if rng.random::<f64>() < inside {
                    0.9
                } else {
                    0.1
                }
            })
            .collect();
        Indicator {
            grid,
            values,
            iso: 0.5,
            iterations: 0,
            residual: 0.0,
        }
    }

    /// Every simplex of the Kuhn triangulation of the grid, as sorted node lists, built from
    /// the definition: per cube, the six monotone paths from its low to its high corner and
    /// every subset of each path's vertices.
    fn all_simplices(grid: &IsoGrid) -> HashSet<Vec<usize>> {
        let n = grid.nodes();
        let id = |q: [usize; 3]| q[0] + n[0] * (q[1] + n[1] * q[2]);
        let perms = [
            [0, 1, 2],
            [0, 2, 1],
            [1, 0, 2],
            [1, 2, 0],
            [2, 0, 1],
            [2, 1, 0],
        ];
        let mut out = HashSet::new();
        for k in 0..grid.cells[2] {
            for j in 0..grid.cells[1] {
                for i in 0..grid.cells[0] {
                    for p in perms {
                        let mut v = [i, j, k];
                        let mut path = vec![id(v)];
                        for a in p {
                            v[a] += 1;
                            path.push(id(v));
                        }
                        for mask in 1..16usize {
                            let mut s: Vec<usize> = (0..4)
                                .filter(|b| mask >> b & 1 == 1)
                                .map(|b| path[b])
                                .collect();
                            s.sort_unstable();
                            out.insert(s);
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn pieces_are_the_components_of_the_kuhn_edges() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..20 {
            let cells = [
                rng.random_range(2..8),
                rng.random_range(2..8),
                rng.random_range(2..8),
            ];
            let ind = random_indicator(&mut rng, cells, 0.3 + 0.02 * case as f64);
            let (label, sizes) = pieces(&ind);
            // Plain union-find over the edges of every simplex.
            let count = ind.values.len();
            let mut up: Vec<usize> = (0..count).collect();
            fn find(up: &mut [usize], mut i: usize) -> usize {
                while up[i] != i {
                    up[i] = up[up[i]];
                    i = up[i];
                }
                i
            }
            let inside = |i: usize| ind.values[i] > ind.iso && !on_boundary(&ind.grid, i);
            for s in all_simplices(&ind.grid) {
                if s.len() == 2 && inside(s[0]) && inside(s[1]) {
                    let (a, b) = (find(&mut up, s[0]), find(&mut up, s[1]));
                    up[a] = b;
                }
            }
            let mut roots = HashSet::new();
            for i in 0..count {
                assert_eq!(label[i] != u32::MAX, inside(i), "case {case} node {i}");
                if !inside(i) {
                    continue;
                }
                roots.insert(find(&mut up, i));
                for q in 0..count {
                    if inside(q) {
                        let same = find(&mut up, i) == find(&mut up, q);
                        assert_eq!(same, label[i] == label[q], "case {case} nodes {i} {q}");
                    }
                }
            }
            assert_eq!(roots.len(), sizes.len(), "case {case}");
            assert_eq!(
                sizes.iter().sum::<usize>(),
                (0..count).filter(|&i| inside(i)).count()
            );
        }
    }

    #[test]
    fn the_euler_change_matches_a_count_over_the_whole_grid() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for case in 0..30 {
            let cells = [
                rng.random_range(2..7),
                rng.random_range(2..7),
                rng.random_range(2..7),
            ];
            let ind = random_indicator(&mut rng, cells, 0.4);
            let count = ind.values.len();
            let mut raised: Vec<(usize, f64)> = (0..rng.random_range(1..6))
                .map(|_| (rng.random_range(0..count), 0.9))
                .collect();
            raised.sort_unstable_by_key(|e| e.0);
            raised.dedup_by_key(|e| e.0);
            let simplices = all_simplices(&ind.grid);
            let chi = |values: &[f64]| -> i64 {
                simplices
                    .iter()
                    .filter(|s| {
                        s.iter()
                            .all(|&v| values[v] > ind.iso && !on_boundary(&ind.grid, v))
                    })
                    .map(|s| if s.len() % 2 == 1 { 1 } else { -1 })
                    .sum()
            };
            let mut after = ind.values.clone();
            for &(i, v) in &raised {
                after[i] = v;
            }
            assert_eq!(
                euler_change(&ind, &raised),
                chi(&after) - chi(&ind.values),
                "case {case}"
            );
        }
    }

    /// A smooth indicator of a union of balls: 1/(1 + e^((|x − c| − r)/w)), the largest over
    /// the balls (½ on each sphere).
    fn blobs(balls: &[(Vec3, f64)], w: f64) -> impl Fn(Vec3) -> f64 + '_ {
        move |x| {
            balls
                .iter()
                .map(|(c, r)| 1.0 / (1.0 + ((dist2(x, *c).sqrt() - r) / w).exp()))
                .fold(0.0, f64::max)
        }
    }

    fn sphere_points(rng: &mut ChaCha8Rng, c: Vec3, r: f64, count: usize) -> Vec<Vec3> {
        (0..count)
            .map(|_| {
                let d: Vec3 = std::array::from_fn(|_| rng.random::<f64>() - 0.5);
                let l = norm(d);
                std::array::from_fn(|a| c[a] + r * d[a] / l)
            })
            .collect()
    }

    #[test]
    fn a_seen_piece_near_the_body_is_joined_without_a_handle() {
        let body = ([0.0, 0.0, 0.0], 1.0);
        let seen = ([1.45, 0.0, 0.0], 0.3);
        let unseen = ([0.0, 1.45, 0.0], 0.3);
        let far = ([-2.6, 0.0, 0.0], 0.3);
        let balls = [body, seen, unseen, far];
        let f = blobs(&balls, 0.1);
        let grid = IsoGrid::new([-3.1, -1.4, -1.4], [2.0, 2.0, 1.4], 0.06).unwrap();
        let n = grid.nodes();
        let mut values = vec![0.0; n.iter().product()];
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    values[i + n[0] * (j + n[1] * k)] = f(grid.node_position(i, j, k));
                }
            }
        }
        let mut ind = Indicator {
            grid,
            values,
            iso: 0.5,
            iterations: 0,
            residual: 0.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut points = sphere_points(&mut rng, body.0, body.1, 300);
        points.extend(sphere_points(&mut rng, seen.0, seen.1, 40));
        points.extend(sphere_points(&mut rng, far.0, far.1, 40));
        let before = super::super::poisson::extract(&ind).unwrap();
        assert_eq!(before.components().count, 4);

        let report = join_pieces(&mut ind, &points, &JoinParams::default());
        assert_eq!(report.pieces, 4);
        assert_eq!(
            report.supported, 2,
            "the seen and the far piece hold points"
        );
        assert_eq!(report.joined, 1, "only the near one is joined: {report:?}");
        assert!(report.raised_nodes > 0);

        let mesh = super::super::poisson::extract(&ind).unwrap();
        assert!(mesh.edge_manifold_report().is_closed_oriented_manifold());
        let comps = mesh.components();
        assert_eq!(comps.count, 3);
        assert!(
            mesh.genus().iter().all(|g| *g == Some(0)),
            "{:?}",
            mesh.genus()
        );
        // The body and the seen piece are one component.
        let nearest = |x: Vec3| {
            (0..mesh.vertices.len())
                .min_by(|&a, &b| dist2(mesh.vertices[a], x).total_cmp(&dist2(mesh.vertices[b], x)))
                .unwrap()
        };
        let label_of = |v: usize| {
            let f = mesh
                .faces
                .iter()
                .position(|t| t.contains(&(v as u32)))
                .unwrap();
            comps.face_label[f]
        };
        assert_eq!(
            label_of(nearest([-1.0, 0.0, 0.0])),
            label_of(nearest([1.75, 0.0, 0.0]))
        );
        assert_ne!(
            label_of(nearest([-1.0, 0.0, 0.0])),
            label_of(nearest([-2.9, 0.0, 0.0]))
        );
    }
}
