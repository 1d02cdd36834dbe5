//! Free space seen by the scanner: which balls of the union the lines of sight rule out as
//! inside (docs/reconstruction.md, "Lines of sight").
//!
//! # Why
//! A medial ball tangent to the seen side of a scan grows until it meets another sample. On a
//! single view of a bulky shape it fills the body behind the seen surface, which is what the
//! Poisson prior wants; on a thin shape it grows far past the shape: the ball under a wing seen
//! from above is as wide as the wing is long. Its contacts do not tell the two apart (both are
//! one-sided), but the scanner does: it saw past the wing's edge, so the space beside the wing
//! is empty, and a ball reaching into it is not inside the shape.
//!
//! # The model
//! A view is a scanner position (an eye). Every ray from the eye that recorded a point `q` saw
//! empty space from the eye to `q`; a ray that recorded nothing within the scan's extent saw
//! empty space along its whole length. Each view becomes a depth map: the cloud projected
//! through the eye onto bins about one sample spacing wide (the median over the points facing
//! the eye of spacing / depth), each bin holding the depth of its nearest point. Then per bin:
//!
//! - a bin whose nearest point faces the eye saw empty space up to that depth, less a margin
//!   of [`MARGIN_SPACINGS`] spacings (noise, and the bin's width at grazing angles);
//! - a bin whose nearest point faces away saw something in front of it that is not in the
//!   cloud: nothing is known there;
//! - an empty bin inside a hole of the cloud's projection (closed by [`CLOSE_BINS`] bins: a
//!   morphological closing of the occupied bins) is a missed return, dropout or grazing
//!   surface, not seen space: nothing is known there either;
//! - any other empty bin, out to [`PAD_FRACTION`] of the projection's extent around it, saw
//!   empty space all along; beyond that the scan's field of view is not known.
//!
//! A ball is *seen empty* when its centre or one of 14 points at [`SAMPLE_RADIUS`] of its
//! radius from it lies in a view's empty space: a ball poking a little out of the shape's
//! shadow (the ball's rim, an orthographic estimate's slant) is kept.
//!
//! # Where views come from
//! The scanner positions of the input (E57 poses) and `normals.viewpoints`. Without them, a
//! cloud whose normals all face one way (≥ [`ONE_VIEW_SHARE`] of them within 90° of their
//! mean direction: a single range image) is taken as one view from far along that direction,
//! an orthographic scanner. The bound is tight on purpose: two views 35° apart whose normals
//! spread to 94° (the data set's two-view hand) are not one view, and taking them for one
//! leaves in the balls that only the second view could rule out; single views measured 71–87°
//! at that share (a pinhole's rays fan out, so a few normals pass 90°). A cloud seen from several unknown directions has no views, and
//! the caller decides what that means.

use rayon::prelude::*;

use crate::data::point_set::{add, cross, dot, norm, scale, sub, Vec3};

/// Spacings subtracted from a seen point's depth before the space in front of it counts as
/// empty.
pub const MARGIN_SPACINGS: f64 = 3.0;

/// Holes of the cloud's projection up to twice this many bins across are not seen space.
pub const CLOSE_BINS: usize = 2;

/// How far, as a fraction of the projection's larger side, empty bins around the cloud's
/// projection still count as seen (the rays beside the shape that hit nothing).
pub const PAD_FRACTION: f64 = 0.25;

/// Where the test points of a ball sit, as a fraction of its radius from the centre.
pub const SAMPLE_RADIUS: f64 = 0.7;

/// Share of the normals that must face within 90° of their mean direction for a cloud without
/// scanner positions to count as a single view.
pub const ONE_VIEW_SHARE: f64 = 0.99;

/// Most bins of a depth map per point facing its eye (and at least [`MIN_BIN_CAP`]): a map
/// finer than that (points spread thin over a wide field) is coarsened to it, so that the
/// maps' memory follows the cloud's size ([`min_bytes`]).
const BINS_PER_POINT: usize = 16;

/// The bin cap of a map of few points.
const MIN_BIN_CAP: usize = 1 << 16;

/// The most bins a map of `n` points facing its eye holds.
fn bin_cap(n: usize) -> usize {
    (BINS_PER_POINT * n).max(MIN_BIN_CAP)
}

/// The bytes [`FreeSpace::new`] holds for `views` views of `n` points: each map's depths
/// (8 bytes a bin), and while one is built its nearest depths, masks and the projected points.
pub fn min_bytes(n: usize, views: usize) -> u64 {
    let bins = bin_cap(n) as u64;
    views as u64 * 8 * bins
        + if views > 0 {
            19 * bins + 56 * n as u64
        } else {
            0
        }
}

/// Farthest a point may be from a view's axis, as tan of the angle (60°); a panoramic scan's
/// points behind or beside its eye are left out of that view's map.
const MAX_SLOPE: f64 = 1.732;

/// One view's depth map.
#[derive(Debug, Clone)]
pub struct View {
    eye: Vec3,
    /// Image axes `u`, `v` and the viewing direction `f`.
    axes: [Vec3; 3],
    /// Image coordinates (slopes `w·u / w·f`, `w·v / w·f`) of bin (0, 0)'s corner.
    corner: [f64; 2],
    bin: f64,
    dims: [usize; 2],
    /// Per bin, the depth along `f` up to which the view saw empty space (∞: all along; 0:
    /// nothing known).
    free: Vec<f64>,
}

impl View {
    /// The depth map of `points` (with unit outward `normals` and sample `spacing`) seen from
    /// `eye`; `None` when no point faces the eye within the view's cone.
    pub fn new(eye: Vec3, points: &[Vec3], normals: &[Vec3], spacing: &[f64]) -> Option<View> {
        let n = points.len();
        if n == 0 {
            return None;
        }
        let centroid = scale(
            points.iter().fold([0.0; 3], |s, p| add(s, *p)),
            1.0 / n as f64,
        );
        let f = sub(centroid, eye);
        let len = norm(f);
        if !(len.is_finite() && len > 0.0) {
            return None;
        }
        let f = scale(f, 1.0 / len);
        let helper = if f[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let u = cross(f, helper);
        let u = scale(u, 1.0 / norm(u));
        let v = cross(f, u);
        let axes = [u, v, f];
        // Image coordinates, depth, and whether the point faces the eye.
        let projected: Vec<Option<([f64; 2], f64, bool)>> = points
            .par_iter()
            .zip(normals)
            .map(|(p, nrm)| {
                let (ab, z) = image(eye, &axes, *p)?;
                if ab[0].abs() > MAX_SLOPE || ab[1].abs() > MAX_SLOPE {
                    return None;
                }
                Some((ab, z, dot(*nrm, sub(*p, eye)) < 0.0))
            })
            .collect();
        let mut slopes: Vec<f64> = projected
            .iter()
            .zip(spacing)
            .filter_map(|(p, s)| p.filter(|p| p.2).map(|p| s / p.1))
            .collect();
        let mut spacings: Vec<f64> = projected
            .iter()
            .zip(spacing)
            .filter_map(|(p, s)| p.filter(|p| p.2).map(|_| *s))
            .collect();
        if slopes.is_empty() {
            return None;
        }
        let mid = slopes.len() / 2;
        let mut bin = *slopes.select_nth_unstable_by(mid, f64::total_cmp).1;
        let margin = MARGIN_SPACINGS * *spacings.select_nth_unstable_by(mid, f64::total_cmp).1;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for ([a, b], _, _) in projected.iter().flatten().filter(|p| p.2) {
            lo = [lo[0].min(*a), lo[1].min(*b)];
            hi = [hi[0].max(*a), hi[1].max(*b)];
        }
        let side = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        if !(bin.is_finite() && bin > 0.0) {
            bin = (side / 256.0).max(f64::MIN_POSITIVE);
        }
        let facing = spacings.len();
        let layout = |bin: f64| {
            let pad = PAD_FRACTION * side + (CLOSE_BINS + 2) as f64 * bin;
            let corner = [lo[0] - pad, lo[1] - pad];
            let dims = [
                (((hi[0] + pad - corner[0]) / bin).ceil().max(1.0)),
                (((hi[1] + pad - corner[1]) / bin).ceil().max(1.0)),
            ];
            (corner, dims)
        };
        let (mut corner, mut dims) = layout(bin);
        // Coarsen until the map fits its cap (the padding grows with the bin, so twice may
        // not do).
        while dims[0] * dims[1] > bin_cap(facing) as f64 {
            bin *= (dims[0] * dims[1] / bin_cap(facing) as f64)
                .sqrt()
                .max(1.01);
            (corner, dims) = layout(bin);
        }
        let dims = dims.map(|d| d as usize);
        let mut view = View {
            eye,
            axes,
            corner,
            bin,
            dims,
            free: vec![],
        };
        // Nearest point per bin, with whether it faces the eye (ties: the facing one).
        let mut nearest: Vec<(f64, bool)> = vec![(f64::INFINITY, false); dims[0] * dims[1]];
        for (ab, z, facing) in projected.iter().flatten() {
            if let Some(b) = view.bin_of(*ab) {
                let slot = &mut nearest[b];
                if *z < slot.0 || (*z == slot.0 && *facing) {
                    *slot = (*z, *facing);
                }
            }
        }
        let occupied: Vec<bool> = nearest.iter().map(|s| s.0.is_finite()).collect();
        let closed = close(&occupied, dims, CLOSE_BINS);
        view.free = nearest
            .iter()
            .zip(&closed)
            .map(|(&(z, facing), &closed)| {
                if z.is_finite() {
                    if facing {
                        (z - margin).max(0.0)
                    } else {
                        0.0
                    }
                } else if closed {
                    0.0
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        Some(view)
    }

    /// The bin of image coordinates `ab`, if inside the map.
    fn bin_of(&self, ab: [f64; 2]) -> Option<usize> {
        let i = ((ab[0] - self.corner[0]) / self.bin).floor();
        let j = ((ab[1] - self.corner[1]) / self.bin).floor();
        if i < 0.0 || j < 0.0 || i >= self.dims[0] as f64 || j >= self.dims[1] as f64 {
            return None;
        }
        Some(i as usize + self.dims[0] * j as usize)
    }

    /// Whether this view saw `x` empty.
    pub fn sees_empty(&self, x: Vec3) -> bool {
        image(self.eye, &self.axes, x)
            .and_then(|(ab, z)| self.bin_of(ab).map(|b| z < self.free[b]))
            .unwrap_or(false)
    }
}

/// Where `x` lands in the image of a view from `eye` with `axes` (`u`, `v`, viewing direction
/// `f`): its slopes `(w·u / w·f, w·v / w·f)` and its depth `w·f`, `w = x − eye`; `None`
/// behind the eye.
fn image(eye: Vec3, axes: &[Vec3; 3], x: Vec3) -> Option<([f64; 2], f64)> {
    let w = sub(x, eye);
    let z = dot(w, axes[2]);
    (z > 0.0).then(|| ([dot(w, axes[0]) / z, dot(w, axes[1]) / z], z))
}

/// Morphological closing (dilate, then erode) of a `dims` mask by a square of half-width `r`.
fn close(mask: &[bool], dims: [usize; 2], r: usize) -> Vec<bool> {
    let dilated = square_filter(mask, dims, r, true);
    square_filter(&dilated, dims, r, false)
}

/// Dilation (`any = true`: a bin is set when any bin within `r` in both axes is) or erosion
/// (`any = false`: when all are; bins past the edge count as set, so the border is not eaten).
fn square_filter(mask: &[bool], dims: [usize; 2], r: usize, any: bool) -> Vec<bool> {
    let [w, h] = dims;
    let pass = |src: &[bool], along_rows: bool| -> Vec<bool> {
        let mut out = vec![false; src.len()];
        for j in 0..h {
            for i in 0..w {
                let (c, len) = if along_rows { (i, w) } else { (j, h) };
                let lo = c.saturating_sub(r);
                let hi = (c + r).min(len - 1);
                let at = |k: usize| {
                    if along_rows {
                        src[k + w * j]
                    } else {
                        src[i + w * k]
                    }
                };
                // Bins past the edge are left out: set, for the erosion.
                out[i + w * j] = if any {
                    (lo..=hi).any(at)
                } else {
                    (lo..=hi).all(at)
                };
            }
        }
        out
    };
    let rows = pass(mask, true);
    pass(&rows, false)
}

/// The lines of sight of a scan: its views' depth maps.
#[derive(Debug, Clone)]
pub struct FreeSpace {
    views: Vec<View>,
    /// Whether the one view was estimated from the normals.
    pub estimated: bool,
}

impl FreeSpace {
    /// The depth maps of `points` from every `eye`; with no eyes, one view estimated from the
    /// normals when they all face one way (module docs), else none.
    pub fn new(eyes: &[Vec3], points: &[Vec3], normals: &[Vec3], spacing: &[f64]) -> FreeSpace {
        if eyes.is_empty() {
            let views: Vec<View> = one_view(points, normals)
                .and_then(|eye| View::new(eye, points, normals, spacing))
                .into_iter()
                .collect();
            let estimated = !views.is_empty();
            return FreeSpace { views, estimated };
        }
        FreeSpace {
            views: eyes
                .iter()
                .filter_map(|&e| View::new(e, points, normals, spacing))
                .collect(),
            estimated: false,
        }
    }

    /// The views.
    pub fn views(&self) -> &[View] {
        &self.views
    }

    /// Whether any view saw `x` empty.
    pub fn sees_empty(&self, x: Vec3) -> bool {
        self.views.iter().any(|v| v.sees_empty(x))
    }

    /// Whether a view saw part of the ball (`centre`, `radius`) empty: its centre or one of
    /// its 14 test points (module docs).
    pub fn ball_seen_empty(&self, centre: Vec3, radius: f64) -> bool {
        let r = SAMPLE_RADIUS * radius;
        let d = r / 3f64.sqrt();
        let mut tests = vec![centre];
        for a in 0..3 {
            for s in [-1.0, 1.0] {
                let mut x = centre;
                x[a] += s * r;
                tests.push(x);
            }
        }
        for sx in [-d, d] {
            for sy in [-d, d] {
                for sz in [-d, d] {
                    tests.push(add(centre, [sx, sy, sz]));
                }
            }
        }
        tests.into_iter().any(|x| self.sees_empty(x))
    }
}

/// The eye of a single view estimated from the normals: far (10⁴ diagonals) along their mean
/// direction, when at least [`ONE_VIEW_SHARE`] of them face within 90° of it; else `None`.
pub fn one_view(points: &[Vec3], normals: &[Vec3]) -> Option<Vec3> {
    if points.is_empty() || normals.len() != points.len() {
        return None;
    }
    let sum = normals.iter().fold([0.0; 3], |s, n| add(s, *n));
    let len = norm(sum);
    if !(len.is_finite() && len > 0.0) {
        return None;
    }
    let m = scale(sum, 1.0 / len);
    let facing = normals.iter().filter(|n| dot(**n, m) >= 0.0).count();
    if (facing as f64) < ONE_VIEW_SHARE * normals.len() as f64 {
        return None;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let diag = norm(sub(hi, lo)).max(f64::MIN_POSITIVE);
    let centre = scale(add(lo, hi), 0.5);
    Some(add(centre, scale(m, 1e4 * diag)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spatial::KnnIndex;

    /// Of `n` points of the unit sphere spread evenly ([`crate::demo::fibonacci_sphere`]), those with
    /// `keep(point)`, with their outward normals and their sample spacing.
    fn sphere(n: usize, keep: impl Fn(Vec3) -> bool) -> (Vec<Vec3>, Vec<Vec3>, Vec<f64>) {
        let points: Vec<Vec3> = crate::demo::fibonacci_sphere(n)
            .into_iter()
            .filter(|p| keep(*p))
            .collect();
        let index = KnnIndex::build(&points);
        let spacing = super::super::apss::spacing(&points, &index, 6);
        (points.clone(), points, spacing)
    }

    const EYE: Vec3 = [0.0, 0.0, 10.0];

    #[test]
    fn a_view_sees_empty_in_front_of_the_surface_and_beside_it_not_behind() {
        let (p, n, s) = sphere(6000, |p| p[2] > 0.0);
        let view = View::new(EYE, &p, &n, &s).unwrap();
        assert!(view.sees_empty([0.0, 0.0, 1.5]), "in front of the pole");
        assert!(view.sees_empty([0.0, 0.0, 9.0]), "just before the eye");
        assert!(view.sees_empty([1.2, 0.0, 0.0]), "beside the silhouette");
        assert!(view.sees_empty([0.0, -1.6, -3.0]), "beside, deep");
        assert!(
            !view.sees_empty([0.0, 0.0, 0.97]),
            "within the margin of the pole"
        );
        assert!(!view.sees_empty([0.0, 0.0, 0.0]), "behind the surface");
        assert!(!view.sees_empty([0.3, 0.2, -2.0]), "in the shadow");
        assert!(!view.sees_empty([0.0, 0.0, 11.0]), "behind the eye");
        assert!(
            !view.sees_empty([9.0, 0.0, 0.0]),
            "outside the field of view"
        );
        let free = FreeSpace::new(&[EYE], &p, &n, &s);
        assert!(!free.estimated);
        assert!(
            !free.ball_seen_empty([0.0, 0.0, 0.0], 0.9),
            "the sphere's own ball"
        );
        assert!(
            !free.ball_seen_empty([0.0, 0.0, -2.0], 0.9),
            "a ball in the shadow"
        );
        assert!(
            free.ball_seen_empty([0.0, 0.0, -1.0], 2.0),
            "a ball wider than the shadow"
        );
        assert!(
            free.ball_seen_empty([0.0, 0.0, 1.5], 0.2),
            "a ball in front"
        );
    }

    #[test]
    fn a_hole_in_the_scan_is_not_seen_space_but_a_gap_beside_it_is() {
        // A hole about two spacings across at the pole: closed, so nothing is known behind it
        // (nor, conservatively, in front of it).
        let (p, n, s) = sphere(6000, |p| p[2] > 0.0 && p[0].hypot(p[1]) > 0.08);
        let view = View::new(EYE, &p, &n, &s).unwrap();
        assert!(!view.sees_empty([0.0, 0.0, 0.5]));
        assert!(
            view.sees_empty([0.3, 0.0, 1.5]),
            "in front of the cap beside the hole"
        );
        // A cut through the cap half the radius wide is seen through.
        let (p, n, s) = sphere(6000, |p| p[2] > 0.0 && p[0].abs() > 0.25);
        let view = View::new(EYE, &p, &n, &s).unwrap();
        assert!(view.sees_empty([0.0, 0.0, 0.5]));
    }

    #[test]
    fn behind_a_point_that_faces_away_nothing_is_known() {
        // The back half of the sphere seen from the front (its points face away), with a patch
        // facing the eye to one side so that the view has a scale.
        let (mut p, mut n, mut s) = sphere(6000, |p| p[2] < 0.0);
        let (fp, fnr, fs) = sphere(6000, |p| p[2] > 0.0 && p[0] > 0.8);
        p.extend(fp);
        n.extend(fnr);
        s.extend(fs);
        let view = View::new(EYE, &p, &n, &s).unwrap();
        assert!(!view.sees_empty([0.0, 0.0, 0.5]));
        assert!(!view.sees_empty([0.0, 0.0, -0.5]));
        assert!(!view.sees_empty([0.0, 0.0, 5.0]));
    }

    #[test]
    fn a_dense_cluster_in_a_wide_field_is_coarsened_to_the_bin_cap() {
        // A cap of 2000 points a thousandth across, and four points a unit away: the median
        // spacing alone would ask for billions of bins.
        let (mut p, n, mut s) = sphere(2000, |p| p[2] > 0.0);
        p.iter_mut().for_each(|x| *x = scale(*x, 1e-3));
        s.iter_mut().for_each(|x| *x *= 1e-3);
        let mut n = n;
        for c in [
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
        ] {
            p.push(c);
            n.push([0.0, 0.0, 1.0]);
            s.push(1e-3);
        }
        let view = View::new(EYE, &p, &n, &s).unwrap();
        assert!(
            view.dims[0] * view.dims[1] <= bin_cap(p.len()),
            "{:?}",
            view.dims
        );
        assert!(view.sees_empty([0.5, 0.5, 0.0]), "between the far points");
        assert!(min_bytes(p.len(), 1) >= 8 * (view.dims[0] * view.dims[1]) as u64);
        assert_eq!(min_bytes(p.len(), 0), 0);
        assert!(min_bytes(p.len(), 3) > min_bytes(p.len(), 1));
    }

    #[test]
    fn one_view_is_estimated_only_from_normals_that_face_one_way() {
        let (p, n, s) = sphere(3000, |p| p[2] > 0.0);
        let eye = one_view(&p, &n).unwrap();
        assert!(eye[2] > 1e3 && eye[2] / norm(eye) > 0.999, "{eye:?}");
        let free = FreeSpace::new(&[], &p, &n, &s);
        assert!(free.estimated && free.views().len() == 1);
        assert!(free.sees_empty([1.2, 0.0, 0.0]));
        assert!(!free.sees_empty([0.0, 0.0, 0.0]));
        // A whole sphere, or two views 90° apart, face more than one way.
        let (p, n, s) = sphere(3000, |_| true);
        assert!(one_view(&p, &n).is_none());
        let free = FreeSpace::new(&[], &p, &n, &s);
        assert!(!free.estimated && free.views().is_empty());
        assert!(!free.ball_seen_empty([5.0, 0.0, 0.0], 1.0));
        let (p, n, _) = sphere(3000, |p| p[2] > 0.0 || p[0] > 0.0);
        assert!(one_view(&p, &n).is_none());
    }
}
