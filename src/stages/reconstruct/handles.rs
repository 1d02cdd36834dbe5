//! Opening the thin handles of a solved indicator before it is isosurfaced
//! (`reconstruct.poisson_handles`).
//!
//! # Why
//! Where two parts of a shape come closer than the grid can separate (a camel's tail hanging
//! along its hind leg, two legs crossing), the fitted indicator stays a little above the level
//! between them, and the surface grows a bridge: a handle the object does not have. The
//! complete 10k-point camel came out of genus 2, and so did every Poisson peer but one
//! (genus 1–3). A real handle (a mug's, a torus's) is different: its inside is as deep as
//! the rest of the shape, so its indicator rises well above the level.
//!
//! # How
//! The inside is the full subcomplex of the Kuhn triangulation on the nodes above the level
//! (as [`super::poisson::extract`] and [`super::join`] have it). It is grown node by node from
//! the deepest (highest indicator) down, keeping its components in a union-find. Adding a node
//! cones off its link: the inside nodes among its 14 Kuhn neighbours, whose components under
//! the link's edges are counted. By Mayer–Vietoris the new node creates one 1-cycle per link
//! component beyond the first that is already connected to another of them elsewhere — a
//! handle born at the node's value. Such a handle lives from that value down to the level;
//! when that is less than `depth` it is thin, and the node is left outside (its value mirrored
//! below the level, so the surface moves as far as the node was inside). A deferred node is
//! tried again after the pass (later nodes may have joined its link components), until a pass
//! admits none. A node that would also merge separate pieces is always admitted: opening a
//! handle never splits the shape. Everything else — new pieces, merges, closing a tunnel,
//! cavities (the clean-up removes those) — goes in as it is. So the growth keeps every
//! handle born deeper than `depth` and opens the others; the result depends only on the
//! values (ties broken by node index).

use serde::Serialize;

use super::join::{on_boundary, KUHN_STEPS};
use super::poisson::Indicator;

/// What [`open_thin_handles`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct HandleReport {
    /// Nodes left outside, each of which would have given the inside a thin handle (the
    /// handles themselves show in the mesh's genus, in the stage's report).
    pub nodes_opened: usize,
}

/// `ADJ[a]`: the link neighbours of step `a`, as a bit mask over [`KUHN_STEPS`]: `b` such
/// that `s_a − s_b` is itself a Kuhn step (the Kuhn triangulation is a flag complex, so these
/// are the link's edges).
fn link_adjacency() -> [u16; 14] {
    let mut adj = [0u16; 14];
    for (a, sa) in KUHN_STEPS.iter().enumerate() {
        for (b, sb) in KUHN_STEPS.iter().enumerate() {
            let d = [sa[0] - sb[0], sa[1] - sb[1], sa[2] - sb[2]];
            if KUHN_STEPS.contains(&d) {
                adj[a] |= 1 << b;
            }
        }
    }
    adj
}

/// Path-halving find over `up`.
fn find(up: &mut [u32], mut i: u32) -> u32 {
    while up[i as usize] != i {
        let g = up[up[i as usize] as usize];
        up[i as usize] = g;
        i = g;
    }
    i
}

/// What adding a node would do to the inside.
struct Cone {
    /// Roots of the link's components, one per component.
    roots: [u32; 14],
    /// Link components.
    comps: usize,
    /// Distinct roots among them.
    distinct: usize,
}

/// Leaves outside the nodes whose admission would create a handle living less than `depth`
/// above the level (see the module docs). `depth ≤ 0` changes nothing.
///
/// Holds a `u32` per grid node and per inside node beside the values: less than the solve
/// that made them.
pub fn open_thin_handles(indicator: &mut Indicator, depth: f64) -> HandleReport {
    // Node ids are u32 here; a grid that large (32 GB of values) never gets this far, but
    // leaving it alone is the honest answer if one does.
    if depth <= 0.0 || indicator.values.len() >= u32::MAX as usize {
        return HandleReport::default();
    }
    let grid = indicator.grid;
    let n = grid.nodes();
    let iso = indicator.iso;
    let values = &indicator.values;
    let inside = |i: usize| values[i] > iso && !on_boundary(&grid, i);
    let mut order: Vec<u32> = (0..values.len() as u32)
        .filter(|&i| inside(i as usize))
        .collect();
    // Deepest first; ties by index, so the growth is a function of the values alone.
    order.sort_unstable_by(|&a, &b| {
        values[b as usize]
            .total_cmp(&values[a as usize])
            .then(a.cmp(&b))
    });
    const OUT: u32 = u32::MAX;
    let mut up = vec![OUT; values.len()];
    let adj = link_adjacency();
    let step_offset: [i64; 14] = std::array::from_fn(|a| {
        let s = KUHN_STEPS[a];
        s[0] + n[0] as i64 * (s[1] + n[1] as i64 * s[2])
    });
    // The link of node `x` among the admitted nodes: its components and their roots. The
    // boundary layer is never inside, so every neighbour of an inside node is in the grid.
    let cone = |up: &mut [u32], x: u32| -> Cone {
        debug_assert!(!on_boundary(&grid, x as usize));
        let mut mask = 0u16;
        for (a, off) in step_offset.iter().enumerate() {
            let q = (x as i64 + off) as usize;
            if up[q] != OUT {
                mask |= 1 << a;
            }
        }
        let mut out = Cone {
            roots: [0; 14],
            comps: 0,
            distinct: 0,
        };
        while mask != 0 {
            let seed = mask.trailing_zeros() as usize;
            let mut comp = 1u16 << seed;
            loop {
                let mut grown = comp;
                let mut bits = comp;
                while bits != 0 {
                    let a = bits.trailing_zeros() as usize;
                    bits &= bits - 1;
                    grown |= adj[a] & mask;
                }
                if grown == comp {
                    break;
                }
                comp = grown;
            }
            mask &= !comp;
            let q = (x as i64 + step_offset[seed]) as u32;
            let r = find(up, q);
            if !out.roots[..out.comps].contains(&r) {
                out.distinct += 1;
            }
            out.roots[out.comps] = r;
            out.comps += 1;
        }
        out
    };
    // Admit `x`, or return false when it would only open a thin handle.
    let admit = |up: &mut [u32], x: u32| -> bool {
        let c = cone(up, x);
        // Several link components, all of one piece: only loops, no merge.
        if c.comps > 1 && c.distinct == 1 && values[x as usize] - iso < depth {
            return false;
        }
        up[x as usize] = x;
        for &r in &c.roots[..c.comps] {
            let (a, b) = (find(up, r), find(up, x));
            if a != b {
                // The smaller index is the root: the forest depends on the order alone.
                up[a.max(b) as usize] = a.min(b);
            }
        }
        true
    };
    let mut deferred: Vec<u32> = Vec::new();
    for &x in &order {
        if !admit(&mut up, x) {
            deferred.push(x);
        }
    }
    loop {
        let before = deferred.len();
        deferred.retain(|&x| !admit(&mut up, x));
        if deferred.len() == before {
            break;
        }
    }
    let values = &mut indicator.values;
    for &x in &deferred {
        let v = &mut values[x as usize];
        *v = iso - (*v - iso);
    }
    HandleReport {
        nodes_opened: deferred.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::{norm, Vec3};
    use crate::stages::reconstruct::isosurface::IsoGrid;
    use crate::stages::reconstruct::join::pieces;
    use crate::stages::reconstruct::poisson::{self, grid_around, solve, PoissonParams};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The Euler characteristic of the inside (the full subcomplex of the Kuhn triangulation
    /// on the nodes above the level, the boundary layer left out), from its simplices: every
    /// chain `p < p+u < p+(u|v) < p+(u|v|w)` of the cube at `p`.
    fn euler(ind: &Indicator) -> i64 {
        let grid = ind.grid;
        let n = grid.nodes();
        let id = |q: [usize; 3]| q[0] + n[0] * (q[1] + n[1] * q[2]);
        let inn = |q: [usize; 3]| {
            q.iter().zip(&n).all(|(a, b)| a < b)
                && ind.values[id(q)] > ind.iso
                && !on_boundary(&grid, id(q))
        };
        let at = |c: [usize; 3], s: usize| {
            [c[0] + (s & 1), c[1] + ((s >> 1) & 1), c[2] + ((s >> 2) & 1)]
        };
        let mut chi = 0i64;
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let c = [i, j, k];
                    if !inn(c) {
                        continue;
                    }
                    chi += 1;
                    for u in 1..8usize {
                        if !inn(at(c, u)) {
                            continue;
                        }
                        chi -= 1;
                        for v in 1..8usize {
                            if v & u != 0 || !inn(at(c, u | v)) {
                                continue;
                            }
                            chi += 1;
                            for w in 1..8usize {
                                if w & (u | v) == 0 && inn(at(c, u | v | w)) {
                                    chi -= 1;
                                }
                            }
                        }
                    }
                }
            }
        }
        chi
    }

    /// Betti numbers `(b0, b1, b2)` of the inside: `b0` its pieces, `b2` the pieces of the
    /// outside that do not reach the boundary layer (cavities; the outside's complex is the
    /// full subcomplex on the other nodes), `b1 = b0 + b2 − χ`.
    fn betti(ind: &Indicator) -> (i64, i64, i64) {
        let b0 = pieces(ind).1.len() as i64;
        // The outside, as an indicator of its own: nodes at or below the level, boundary
        // layer included (its pieces are counted by a flood from the boundary).
        let mut out = ind.clone();
        for v in out.values.iter_mut() {
            *v = if *v > ind.iso { 0.0 } else { 1.0 };
        }
        let (label, sizes) = pieces(&out);
        let n = ind.grid.nodes();
        // Pieces of the outside (boundary excluded by `pieces`) touching the boundary layer
        // are not cavities.
        let mut open = vec![false; sizes.len()];
        for (i, &l) in label.iter().enumerate() {
            if l == u32::MAX {
                continue;
            }
            let c = [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])];
            if (0..3).any(|a| c[a] <= 1 || c[a] + 2 >= n[a]) {
                open[l as usize] = true;
            }
        }
        let b2 = open.iter().filter(|o| !**o).count() as i64;
        (b0, b0 + b2 - euler(ind), b2)
    }

    /// The field of a solid torus about the z axis (radii `big`, `small`), one cell wide at
    /// its surface: 1 deep inside, the level 0.5 on the surface.
    fn torus(big: f64, small: f64, h: f64) -> impl Fn(Vec3) -> f64 {
        move |x: Vec3| {
            let q = (x[0] * x[0] + x[1] * x[1]).sqrt() - big;
            let d = (q * q + x[2] * x[2]).sqrt() - small;
            0.5 - 0.5 * (d / h).tanh()
        }
    }

    #[test]
    fn a_thick_handle_stays_and_a_bridge_across_a_gap_opens() {
        let h = 0.05;
        let grid = IsoGrid::new([-1.5, -1.5, -0.6], [1.5, 1.5, 0.6], h).unwrap();
        let ring = torus(1.0, 0.3, h);
        let mut whole = Indicator::from_fn(grid, 0.5, &ring);
        assert_eq!(betti(&whole), (1, 1, 0));
        assert_eq!(open_thin_handles(&mut whole, 0.25).nodes_opened, 0);
        assert_eq!(betti(&whole), (1, 1, 0), "a deep handle is kept");
        // The same ring cut across at x > 0, |y| < h/2, where the field only just reaches
        // above the level: a bridge that the cut's two faces do not resolve.
        let cut = |x: Vec3| {
            let v = ring(x);
            if x[0] > 0.0 && x[1].abs() < 0.5 * h {
                v.min(0.55)
            } else {
                v
            }
        };
        let mut split = Indicator::from_fn(grid, 0.5, cut);
        assert_eq!(betti(&split), (1, 1, 0));
        let before = split.values.clone();
        let report = open_thin_handles(&mut split, 0.25);
        assert_eq!(betti(&split), (1, 0, 0), "{report:?}");
        assert!(report.nodes_opened > 0);
        // Only bridge nodes changed, each mirrored below the level.
        for (i, (a, b)) in before.iter().zip(&split.values).enumerate() {
            if a != b {
                assert!(
                    *a > 0.5 && *a <= 0.55 && (*b - (1.0 - a)).abs() < 1e-15,
                    "node {i}: {a} → {b}"
                );
            }
        }
        // With a bound below the bridge's height it stays.
        let mut kept = Indicator::from_fn(grid, 0.5, cut);
        assert_eq!(open_thin_handles(&mut kept, 0.04).nodes_opened, 0);
        assert_eq!(betti(&kept), (1, 1, 0));
    }

    #[test]
    fn random_insides_never_gain_a_piece_or_a_handle() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut opened = 0;
        for case in 0..60 {
            let cells = [
                rng.random_range(3..9),
                rng.random_range(3..9),
                rng.random_range(3..9),
            ];
            let grid = IsoGrid {
                origin: [0.0; 3],
                h: 1.0,
                cells,
            };
            let inside = 0.35 + 0.005 * case as f64;
            let mut ind = Indicator::from_fn(grid, 0.5, |_| 0.0);
            for v in ind.values.iter_mut() {
                *v = if rng.random::<f64>() < inside {
                    rng.random_range(0.5001..1.0)
                } else {
                    0.1
                };
            }
            let (b0, b1, _) = betti(&ind);
            let report = open_thin_handles(&mut ind, 1.0);
            let (a0, a1, _) = betti(&ind);
            assert_eq!(a0, b0, "case {case}: pieces {b0} → {a0}");
            assert!(a1 <= b1, "case {case}: handles {b1} → {a1}");
            opened += report.nodes_opened;
            // Whatever the order of the nodes, a second pass finds nothing more to open
            // below the bound that the first left.
            let again = open_thin_handles(&mut ind.clone(), 1.0);
            assert_eq!(again.nodes_opened, 0, "case {case}");
        }
        assert!(opened > 0, "the random insides had thin handles to open");
    }

    #[test]
    fn a_sampled_thin_ring_keeps_its_handle_at_the_default_bound() {
        // A torus whose tube is three cells across, sampled on its upper half only (a view
        // from above) and solved as the stage does: a real handle, however thin, rises well
        // above the level. (This one is born at 0.7–0.8 of the level above it: a bound of
        // 0.8 opens it.)
        let (big, small, h) = (1.0, 0.075, 0.05);
        let (mut p, mut nrm, mut a) = (vec![], vec![], vec![]);
        let (nu, nv) = (400, 40);
        for iu in 0..nu {
            let u = iu as f64 / nu as f64 * std::f64::consts::TAU;
            for iv in 0..nv {
                let v = iv as f64 / nv as f64 * std::f64::consts::TAU;
                let n = [u.cos() * v.cos(), u.sin() * v.cos(), v.sin()];
                if n[2] < 0.0 {
                    continue;
                }
                let c = [big * u.cos(), big * u.sin(), 0.0];
                p.push([c[0] + small * n[0], c[1] + small * n[1], small * n[2]]);
                nrm.push(n);
                let ring = big + small * v.cos();
                a.push(
                    std::f64::consts::TAU * ring / nu as f64 * std::f64::consts::TAU * small
                        / nv as f64,
                );
            }
        }
        let grid = grid_around([-1.2, -1.2, -0.2], [1.2, 1.2, 0.2], h, 0.1).unwrap();
        let spacing: Vec<f64> = vec![0.0; p.len()];
        let mut ind = solve(
            &grid,
            &p,
            &nrm,
            &a,
            &spacing,
            None,
            &PoissonParams::default(),
        )
        .unwrap();
        let depth = crate::config::ReconstructConfig::default().poisson_handles * ind.iso;
        let report = open_thin_handles(&mut ind, depth);
        let mesh = poisson::extract(&ind).unwrap();
        assert_eq!(mesh.genus(), vec![Some(1)], "{report:?}");
        assert!(mesh.vertices.iter().all(|v| norm(*v) < 1.2));
    }
}
