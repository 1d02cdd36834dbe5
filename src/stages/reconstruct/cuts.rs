//! Flat cuts: open sides of a scan that lie flat on a plane, such as the base of an object
//! scanned on a turntable or a table, which no view saw and which the shape does not extend
//! beyond.
//!
//! With `reconstruct.poisson_boundary = "far"` a hole closes as it would in an unbounded
//! domain, following the curvature of the data around it. That is right for the gaps between
//! the views of a round body and wrong for a base the object stood on: the closure domes out
//! under it (docs/reconstruction.md). What tells a base apart is that its rim lies on a plane
//! that every point is on one side of (a *support plane*), and that the surface meets that
//! plane side-on: near a base's rim the normals lie in the plane, while near the point where a
//! round body touches its support plane they are along the plane's normal.
//!
//! So [`flat_cuts`] looks in a fixed set of directions for support planes, turns each towards
//! the plane of the points that touch it (a few steps of a plane fit), and keeps a plane whose
//! side-on contacts run along a rim at least [`CutParams::min_rim`] long. The solve then pulls
//! the indicator to 0 beyond each kept plane ([`beyond`]).
//!
//! The signature is not proof: an unseen round cap whose rim meets its support plane within
//! 30° of side-on (a ball seen down to a little below its equator) is taken for a base and
//! closed flat. A scan that stops short of a real base closes at its last ring too.
//!
//! Directions, their order and every sum are fixed, so the cuts do not depend on the thread
//! count.

use std::collections::BTreeSet;

use rayon::prelude::*;

use crate::data::point_set::Vec3;
use crate::stages::normals::smallest_eigenvector;

/// A flat open side: the points lie where `normal · x ≤ offset`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cut {
    /// Unit, pointing away from the data.
    pub normal: Vec3,
    /// The support plane's offset along `normal` (the points' largest `normal · x`).
    pub offset: f64,
    /// Length of the rim the points' side-on contacts run along, as a fraction of the data's
    /// bounding-box diagonal.
    pub rim: f64,
}

/// How [`flat_cuts`] looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CutParams {
    /// Directions tried, spread evenly over the sphere.
    pub directions: usize,
    /// A point touches a plane within this fraction of the diagonal, or within the points'
    /// spacing where they are sparser (so that the band holds a row of them).
    pub touch: f64,
    /// The rim is measured in squares of this fraction of the diagonal, laid out in the
    /// plane: its length is the number of squares holding a side-on contact times the side
    /// (a measure, not a true length: a curved or slanting rim counts up to √2 more).
    pub rim_cell: f64,
    /// A cut's rim measures at least this fraction of the diagonal.
    pub min_rim: f64,
    /// A contact is side-on when its normal is within `acos(side)` of the plane (|n·d| < side).
    pub side: f64,
    /// Plane-fit steps per direction.
    pub steps: usize,
    /// A step may turn the plane by at most `acos(max_turn)`: a fit that tilts further is not
    /// a plane the points lie on.
    pub max_turn: f64,
}

impl Default for CutParams {
    fn default() -> Self {
        // Measured on benches/eval: a base's or a wrist's rim runs over 0.3–0.5 of the
        // diagonal, the side-on contacts at a round body's support plane over 0.2 at most.
        CutParams {
            directions: 128,
            touch: 0.005,
            rim_cell: 0.02,
            min_rim: 0.24,
            side: 0.5,
            steps: 20,
            max_turn: 0.8,
        }
    }
}

fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `n` unit directions on a Fibonacci spiral (even over the sphere, fixed).
fn directions(n: usize) -> Vec<Vec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - (2.0 * i as f64 + 1.0) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = i as f64 * golden;
            [r * phi.cos(), r * phi.sin(), z]
        })
        .collect()
}

/// The points' largest `d · x`.
fn support(points: &[Vec3], d: Vec3) -> f64 {
    points
        .iter()
        .map(|p| dot(*p, d))
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The normal of the plane fitted to `near` (least squares), turned to agree with `d`.
fn plane_normal(near: &[Vec3], d: Vec3) -> Vec3 {
    let n = near.len() as f64;
    let mut c = [0.0; 3];
    for p in near {
        for a in 0..3 {
            c[a] += p[a];
        }
    }
    c = c.map(|x| x / n);
    let mut m = [[0.0; 3]; 3];
    for p in near {
        let q = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] += q[a] * q[b];
            }
        }
    }
    let e = smallest_eigenvector(m);
    if dot(e, d) < 0.0 {
        e.map(|x| -x)
    } else {
        e
    }
}

/// The flat open sides of the oriented `points` (unit `normals`, outward; `spacing` their
/// typical spacing, the stage's median distance to the sixth nearest neighbour), most rim
/// first. Two directions that settle on the
/// same plane (within about 8°) give one cut.
pub fn flat_cuts(points: &[Vec3], normals: &[Vec3], spacing: f64, params: &CutParams) -> Vec<Cut> {
    assert_eq!(points.len(), normals.len(), "one normal per point");
    let Some(b) = crate::data::point_set::Aabb::of(points) else {
        return Vec::new();
    };
    let diag = (0..3)
        .map(|a| (b.max[a] - b.min[a]).powi(2))
        .sum::<f64>()
        .sqrt();
    if diag == 0.0 {
        return Vec::new();
    }
    let touch = (params.touch * diag).max(spacing);
    let cell = params.rim_cell * diag;
    // Directions are independent; collected in their order, so the result is the same on
    // any number of threads.
    let found: Vec<Option<Cut>> = directions(params.directions)
        .into_par_iter()
        .map(|d| cut_along(points, normals, d, touch, cell, params))
        .collect();
    let mut found: Vec<Cut> = found.into_iter().flatten().collect();
    // Most rim first (ties in direction order: the sort is stable), then one cut per plane.
    found.sort_by(|a, b| b.rim.total_cmp(&a.rim));
    let mut cuts: Vec<Cut> = Vec::new();
    for c in found {
        if cuts.iter().all(|k| dot(k.normal, c.normal) < 0.99) {
            cuts.push(c);
        }
    }
    cuts
}

/// The support plane found from direction `d`, if it is a cut.
fn cut_along(
    points: &[Vec3],
    normals: &[Vec3],
    mut d: Vec3,
    touch: f64,
    cell: f64,
    params: &CutParams,
) -> Option<Cut> {
    {
        for _ in 0..params.steps {
            let s = support(points, d);
            let near: Vec<Vec3> = points
                .iter()
                .filter(|p| dot(**p, d) > s - touch)
                .copied()
                .collect();
            if near.len() < 3 {
                break;
            }
            let e = plane_normal(&near, d);
            // A NaN fit (degenerate contacts) stops too.
            let turn = dot(e, d);
            if turn.is_nan() || turn < params.max_turn {
                break;
            }
            d = e;
        }
        let s = support(points, d);
        // The rim: side-on contacts, counted in squares of the plane.
        let helper = if d[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let along = dot(helper, d);
        let u = [
            helper[0] - along * d[0],
            helper[1] - along * d[1],
            helper[2] - along * d[2],
        ];
        let len = dot(u, u).sqrt();
        let u = u.map(|x| x / len);
        let v = [
            d[1] * u[2] - d[2] * u[1],
            d[2] * u[0] - d[0] * u[2],
            d[0] * u[1] - d[1] * u[0],
        ];
        let squares: BTreeSet<(i64, i64)> = points
            .iter()
            .zip(normals)
            // A unit normal within the side bound; a zero or broken normal is no evidence.
            .filter(|(p, n)| {
                dot(**p, d) > s - touch && dot(**n, **n) > 0.5 && dot(**n, d).abs() < params.side
            })
            .map(|(p, _)| {
                (
                    (dot(*p, u) / cell).floor() as i64,
                    (dot(*p, v) / cell).floor() as i64,
                )
            })
            .collect();
        let rim = squares.len() as f64 * params.rim_cell;
        (rim >= params.min_rim).then_some(Cut {
            normal: d,
            offset: s,
            rim,
        })
    }
}

/// Whether `x` lies more than `margin` beyond one of the `cuts`.
pub fn beyond(cuts: &[Cut], x: Vec3, margin: f64) -> bool {
    cuts.iter().any(|c| dot(c.normal, x) > c.offset + margin)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The points' spacing as the stage computes it: the median distance to the sixth
    /// nearest neighbour.
    fn spacing(p: &[Vec3]) -> f64 {
        let index = crate::spatial::KnnIndex::build(p);
        let mut d = crate::stages::reconstruct::apss::spacing(p, &index, 6);
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    }

    /// Points and outward normals on the side of a cylinder of radius 1 standing on `z = 0`
    /// and on the dome of a half sphere capping it, open at the bottom (as a turntable scan),
    /// turned by `tilt` about the x axis.
    fn open_cylinder(n: usize, tilt: f64, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (c, s) = (tilt.cos(), tilt.sin());
        let turn = |p: Vec3| [p[0], c * p[1] - s * p[2], s * p[1] + c * p[2]];
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for _ in 0..n {
            let a = rng.random::<f64>() * std::f64::consts::TAU;
            if rng.random::<f64>() < 0.7 {
                let z = rng.random::<f64>() * 1.5;
                pts.push(turn([a.cos(), a.sin(), z]));
                nrm.push(turn([a.cos(), a.sin(), 0.0]));
            } else {
                // Uniform on the half sphere: z uniform in [0, 1].
                let z = rng.random::<f64>();
                let r = (1.0 - z * z).sqrt();
                let q = [r * a.cos(), r * a.sin(), z];
                pts.push(turn([q[0], q[1], 1.5 + q[2]]));
                nrm.push(turn(q));
            }
        }
        (pts, nrm)
    }

    /// Points and outward normals on a sphere of radius 1 with the band `|z| < 0.3` unseen
    /// (two views from the poles).
    fn banded_sphere(n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pts = Vec::new();
        while pts.len() < n {
            let p: Vec3 = [
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
            ];
            let r = dot(p, p).sqrt();
            if !(1e-3..=1.0).contains(&r) {
                continue;
            }
            let q = p.map(|x| x / r);
            if q[2].abs() >= 0.3 {
                pts.push(q);
            }
        }
        let nrm = pts.clone();
        (pts, nrm)
    }

    #[test]
    fn an_open_base_is_a_cut_on_its_plane_whatever_its_tilt() {
        for (seed, tilt) in [(1, 0.0), (2, 0.3), (3, -0.7), (4, 1.1)] {
            let (p, n) = open_cylinder(6000, tilt, seed);
            let cuts = flat_cuts(&p, &n, spacing(&p), &CutParams::default());
            // The base's plane, its normal pointing away from the data: the tilted -z.
            let want = [0.0, tilt.sin(), -tilt.cos()];
            let base = cuts
                .iter()
                .find(|c| dot(c.normal, want) > 0.999)
                .unwrap_or_else(|| panic!("tilt {tilt}: no cut along the base: {cuts:?}"));
            // Every point lies on its side; the plane is the base's (z = 0), to the touch.
            assert!(p
                .iter()
                .all(|x| dot(*x, base.normal) <= base.offset + 1e-12));
            assert!(base.offset.abs() < 0.005 * 3.0, "{base:?}");
            // The dome touches its support planes face-on: every cut is the base's plane or
            // one tilted onto a stretch of its rim (the touching band is a spacing thick),
            // never one over the dome.
            assert!(
                cuts.iter().all(|c| dot(c.normal, want) > 0.85),
                "tilt {tilt}: {cuts:?}"
            );
        }
    }

    #[test]
    fn a_round_body_has_no_cut() {
        for seed in 0..3 {
            let (p, n) = banded_sphere(6000, seed);
            let cuts = flat_cuts(&p, &n, spacing(&p), &CutParams::default());
            assert!(cuts.is_empty(), "seed {seed}: {cuts:?}");
        }
    }

    #[test]
    fn beyond_is_past_any_cut_by_more_than_the_margin() {
        let cuts = [
            Cut {
                normal: [0.0, 0.0, -1.0],
                offset: 0.0,
                rim: 1.0,
            },
            Cut {
                normal: [1.0, 0.0, 0.0],
                offset: 2.0,
                rim: 1.0,
            },
        ];
        assert!(!beyond(&cuts, [0.0, 0.0, -0.05], 0.1));
        assert!(beyond(&cuts, [0.0, 0.0, -0.15], 0.1));
        assert!(!beyond(&cuts, [2.05, 0.0, 1.0], 0.1));
        assert!(beyond(&cuts, [2.2, 0.0, 1.0], 0.1));
        assert!(!beyond(&[], [9.0; 3], 0.0));
    }
}
