//! PNG previews of a run: a small software renderer of our own for point clouds (z-buffered
//! disc splats) and triangle meshes (z-buffered barycentric rasteriser), a perceptual colormap
//! for scalar fields, a categorical palette for labels, contact sheets and an atomic PNG writer.
//!
//! The previews show what the paper shows in its figures — the segmentation of the working
//! set (§5.1, Figures 1 and 7), the diffusion distance field from a source point (§4, Figure
//! 5) and the reconstruction by parts (§5.2) — so a person can look at a run instead of
//! reading numbers.
//!
//! # Cameras
//!
//! A [`View`] is an orthographic camera: an orthonormal frame (right, up, forward) and the
//! window it shows, fitted to a bounding box: the box's corners are projected onto the image
//! plane, and the image is scaled so that their extent fills it with a margin of
//! [`MARGIN`] on each side, preserving the aspect ratio. [`View::three_views`] gives the
//! front (looking along −z, y up), side (looking along −x, y up) and top (looking along −y,
//! −z up) views. Screen y grows downwards; depth is the coordinate along `forward`, smaller
//! is nearer.
//!
//! # Shading
//!
//! Lambert with a headlight (the light comes from the camera), two-sided because point
//! normals need not be oriented: a surface element of colour `c` with unit normal `n` is drawn
//! as `c · (AMBIENT + (1 − AMBIENT)·|n·forward|)`. Points without normals are drawn flat.
//! Meshes are shaded flat per face, with per-vertex colours interpolated across the face.
//!
//! # Determinism
//!
//! Everything is sequential and depends only on the inputs; at equal depth the element drawn
//! first wins, so the same inputs give the same pixels and, through the PNG encoder, the same
//! bytes.

use std::io::Write;
use std::path::Path;

use image::{ImageEncoder, Rgb, RgbImage};

use crate::data::point_set::{cross, dot, norm, scale, sub};
use crate::data::{Aabb, Vec3};
use crate::error::{Error, Result};

/// Fraction of the image width and height left empty on each side by a fitted [`View`].
pub const MARGIN: f64 = 0.06;
/// Background colour of every render (light grey, so white-ish colours stay visible).
pub const BACKGROUND: [u8; 3] = [245, 245, 245];
/// Colour of points and faces that have none of their own.
pub const DEFAULT_COLOR: [u8; 3] = [170, 180, 200];
/// Colour [`colormap`] gives to NaN values.
pub const NAN_COLOR: [u8; 3] = [128, 128, 128];
/// Share of the light that does not depend on the surface orientation.
const AMBIENT: f64 = 0.25;
/// Splat radius as a multiple of the estimated point spacing: random (not blue-noise)
/// samples leave gaps larger than the mean spacing, and the box-based estimate runs low for
/// shapes with concavities (0.82 of the true spacing for the demo hand); 1.4 closes the
/// holes on the hand without merging its fingers.
const SPLAT_SPACING_FACTOR: f64 = 1.4;
/// The smallest splat radius in pixels, so that every point is visible.
const MIN_SPLAT_RADIUS_PX: f64 = 1.0;

/// An orthographic camera fitted to a bounding box (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    name: String,
    right: Vec3,
    up: Vec3,
    forward: Vec3,
    centre: Vec3,
    /// Half the extent of the fitted box's projection along `right` and `up`.
    half_extent: [f64; 2],
}

impl View {
    /// A camera looking along `forward` with `up` pointing up on screen, fitted to `bounds`.
    /// `up` is made orthogonal to `forward`; if the two are parallel (or either is zero or
    /// not finite) a fixed fallback frame is used instead, so any input gives a valid view.
    pub fn new(name: &str, forward: Vec3, up: Vec3, bounds: &Aabb) -> View {
        let (right, up, forward) = orthonormal_frame(forward, up);
        let centre = bounds.centre();
        let mut half_extent = [0.0f64; 2];
        for corner in box_corners(bounds) {
            let d = sub(corner, centre);
            half_extent[0] = half_extent[0].max(dot(d, right).abs());
            half_extent[1] = half_extent[1].max(dot(d, up).abs());
        }
        View {
            name: name.to_string(),
            right,
            up,
            forward,
            centre,
            half_extent,
        }
    }

    /// Front view: looking along −z (the camera on the +z side), y up.
    pub fn front(bounds: &Aabb) -> View {
        View::new("front", [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], bounds)
    }

    /// Back view: looking along +z (the camera on the −z side), y up.
    pub fn back(bounds: &Aabb) -> View {
        View::new("back", [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], bounds)
    }

    /// Side view: looking along −x (the camera on the +x side), y up.
    pub fn side(bounds: &Aabb) -> View {
        View::new("side", [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], bounds)
    }

    /// Top view: looking down along −y (the camera on the +y side), −z up, so the front is
    /// at the bottom of the image.
    pub fn top(bounds: &Aabb) -> View {
        View::new("top", [0.0, -1.0, 0.0], [0.0, 0.0, -1.0], bounds)
    }

    /// Front, side and top views of `bounds`.
    pub fn three_views(bounds: &Aabb) -> [View; 3] {
        [View::front(bounds), View::side(bounds), View::top(bounds)]
    }

    /// Front, side and top views of the bounding box of the finite points of `points` (a unit
    /// box at the origin when there are none).
    pub fn three_views_of(points: &[Vec3]) -> [View; 3] {
        View::three_views(&finite_bounds(points))
    }

    /// The view's name (`front`, `side`, `top`, `back` or what was given to [`View::new`]).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The unit viewing direction.
    pub fn forward(&self) -> Vec3 {
        self.forward
    }
}

/// The bounding box of the finite points, or the unit box `[-0.5, 0.5]³` if there are none.
fn finite_bounds(points: &[Vec3]) -> Aabb {
    let finite: Vec<Vec3> = points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    Aabb::of(&finite).unwrap_or(Aabb {
        min: [-0.5; 3],
        max: [0.5; 3],
    })
}

fn box_corners(b: &Aabb) -> [Vec3; 8] {
    let mut out = [[0.0; 3]; 8];
    for (i, c) in out.iter_mut().enumerate() {
        for (axis, v) in c.iter_mut().enumerate() {
            *v = if i >> axis & 1 == 0 {
                b.min[axis]
            } else {
                b.max[axis]
            };
        }
    }
    out
}

fn normalised(v: Vec3) -> Option<Vec3> {
    let n = norm(v);
    (n.is_finite() && n > 1e-300).then(|| scale(v, 1.0 / n))
}

/// (right, up, forward), right-handed with right = forward × up.
fn orthonormal_frame(forward: Vec3, up: Vec3) -> (Vec3, Vec3, Vec3) {
    let fallback = || ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]);
    let Some(f) = normalised(forward) else {
        return fallback();
    };
    let Some(u) = normalised(sub(up, scale(f, dot(up, f)))) else {
        return fallback();
    };
    (cross(f, u), u, f)
}

/// The map from world to screen for one view at one image size.
#[derive(Debug, Clone, Copy)]
struct Projector {
    right: Vec3,
    up: Vec3,
    forward: Vec3,
    centre: Vec3,
    /// Pixels per world unit.
    scale: f64,
    half_w: f64,
    half_h: f64,
}

impl Projector {
    fn new(view: &View, width: u32, height: u32) -> Projector {
        let usable = |pixels: u32| f64::from(pixels) * (1.0 - 2.0 * MARGIN);
        let fit = |pixels: u32, half: f64| (half > 1e-12).then(|| usable(pixels) / (2.0 * half));
        let scale = match (
            fit(width, view.half_extent[0]),
            fit(height, view.half_extent[1]),
        ) {
            (Some(a), Some(b)) => a.min(b),
            (Some(a), None) | (None, Some(a)) => a,
            // A single point (or a box seen end-on along both axes): any scale shows it.
            (None, None) => 1.0,
        };
        Projector {
            right: view.right,
            up: view.up,
            forward: view.forward,
            centre: view.centre,
            scale,
            half_w: f64::from(width) / 2.0,
            half_h: f64::from(height) / 2.0,
        }
    }

    /// (screen x, screen y, depth); pixel `(i, j)` covers `[i, i+1) × [j, j+1)`.
    fn project(&self, p: Vec3) -> [f64; 3] {
        let d = sub(p, self.centre);
        [
            self.half_w + dot(d, self.right) * self.scale,
            self.half_h - dot(d, self.up) * self.scale,
            dot(d, self.forward),
        ]
    }

    /// Headlight Lambert factor for a normal (two-sided; no normal or a zero one: full light).
    fn shade(&self, normal: Option<Vec3>) -> f64 {
        match normal.and_then(normalised) {
            Some(n) => AMBIENT + (1.0 - AMBIENT) * dot(n, self.forward).abs(),
            None => 1.0,
        }
    }
}

fn shaded(c: [u8; 3], light: f64) -> [u8; 3] {
    c.map(|v| (f64::from(v) * light).round().clamp(0.0, 255.0) as u8)
}

fn is_finite3(p: &Vec3) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// A colour image and its depth buffer, written only where a sample is strictly nearer.
struct Canvas {
    img: RgbImage,
    depth: Vec<f64>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Canvas {
        Canvas {
            img: RgbImage::from_pixel(width, height, Rgb(BACKGROUND)),
            depth: vec![f64::INFINITY; width as usize * height as usize],
        }
    }

    fn plot(&mut self, x: u32, y: u32, z: f64, color: [u8; 3]) {
        let i = y as usize * self.img.width() as usize + x as usize;
        if z < self.depth[i] {
            self.depth[i] = z;
            self.img.put_pixel(x, y, Rgb(color));
        }
    }
}

/// Estimated mean spacing of a surface sample of `n` points filling the box `b`: the surface
/// area is taken as `ab + bc + ca` for a box of sides a, b, c — exact for a plane, within 5 %
/// for a sphere, between the two for elongated shapes.
fn spacing_estimate(b: &Aabb, n: usize) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let s = sub(b.max, b.min);
    let area = s[0] * s[1] + s[1] * s[2] + s[2] * s[0];
    (area / n as f64).sqrt()
}

/// Splat radius in pixels for `points` seen through `proj`.
fn splat_radius_px(points: &[Vec3], proj: &Projector) -> f64 {
    let finite: Vec<Vec3> = points.iter().copied().filter(is_finite3).collect();
    let spacing = Aabb::of(&finite).map_or(0.0, |b| spacing_estimate(&b, finite.len()));
    (SPLAT_SPACING_FACTOR * spacing * proj.scale).max(MIN_SPLAT_RADIUS_PX)
}

/// The pixels whose centres lie within `r` of `(sx, sy)`, clipped to the image.
fn disc_pixels(
    sx: f64,
    sy: f64,
    r: f64,
    width: u32,
    height: u32,
) -> impl Iterator<Item = (u32, u32)> {
    let lo = |c: f64| (c - r - 0.5).floor().max(0.0) as i64;
    let hi = |c: f64, n: u32| ((c + r - 0.5).ceil() as i64).min(i64::from(n) - 1);
    let (x0, x1, y0, y1) = (lo(sx), hi(sx, width), lo(sy), hi(sy, height));
    (y0..=y1).flat_map(move |y| {
        (x0..=x1).filter_map(move |x| {
            let dx = x as f64 + 0.5 - sx;
            let dy = y as f64 + 0.5 - sy;
            (dx * dx + dy * dy <= r * r).then_some((x as u32, y as u32))
        })
    })
}

/// Render `points` as z-buffered disc splats seen through `view` into a `width × height`
/// image.
///
/// The splat radius is 1.4 × the cloud's estimated point spacing in pixels (at least one
/// pixel); the spacing is `√(A / n)` for n finite points with the surface area A estimated
/// as `ab + bc + ca` from the sides a, b, c of their bounding box. Point `i` has colour `colors[i]`
/// ([`DEFAULT_COLOR`] where `colors` is shorter) and, when `normals` is given and holds a
/// non-zero finite `normals[i]`, headlight Lambert shading; otherwise it is drawn flat.
/// Points with a non-finite coordinate are skipped. At equal depth the earlier point wins.
pub fn render_points(
    points: &[Vec3],
    normals: Option<&[Vec3]>,
    colors: &[[u8; 3]],
    view: &View,
    width: u32,
    height: u32,
) -> RgbImage {
    let proj = Projector::new(view, width, height);
    let r = splat_radius_px(points, &proj);
    let mut canvas = Canvas::new(width, height);
    for (i, &p) in points.iter().enumerate() {
        if !is_finite3(&p) {
            continue;
        }
        let [sx, sy, z] = proj.project(p);
        let base = colors.get(i).copied().unwrap_or(DEFAULT_COLOR);
        let color = shaded(base, proj.shade(normals.and_then(|n| n.get(i).copied())));
        for (x, y) in disc_pixels(sx, sy, r, width, height) {
            canvas.plot(x, y, z, color);
        }
    }
    canvas.img
}

/// A screen-space vertex: position, depth, colour as floats.
#[derive(Debug, Clone, Copy)]
struct ScreenVertex {
    x: f64,
    y: f64,
    z: f64,
    c: [f64; 3],
}

/// Twice the signed area of (a, b, p): positive when p is on the interior side of a → b for a
/// triangle wound clockwise on screen (y down).
fn edge(a: &ScreenVertex, b: &ScreenVertex, px: f64, py: f64) -> f64 {
    (b.x - a.x) * (py - a.y) - (b.y - a.y) * (px - a.x)
}

/// Whether the edge a → b of a positively wound triangle is a top or a left edge (with y
/// down): a top edge is horizontal with the interior below it, a left edge goes up.
fn is_top_left(a: &ScreenVertex, b: &ScreenVertex) -> bool {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    dy < 0.0 || (dy == 0.0 && dx > 0.0)
}

/// Call `emit(x, y, depth, colour)` for every pixel whose centre the triangle covers. Pixel
/// centres on an edge belong to the triangle only if the edge is a top or left edge, so two
/// triangles sharing an edge cover each pixel on it exactly once. Degenerate triangles
/// cover nothing.
fn rasterise_triangle(
    tri: [ScreenVertex; 3],
    width: u32,
    height: u32,
    mut emit: impl FnMut(u32, u32, f64, [f64; 3]),
) {
    let [v0, mut v1, mut v2] = tri;
    let mut area = edge(&v0, &v1, v2.x, v2.y);
    if area < 0.0 {
        std::mem::swap(&mut v1, &mut v2);
        area = -area;
    }
    if !(area > 0.0 && area.is_finite()) {
        return;
    }
    let min_x = v0.x.min(v1.x).min(v2.x);
    let max_x = v0.x.max(v1.x).max(v2.x);
    let min_y = v0.y.min(v1.y).min(v2.y);
    let max_y = v0.y.max(v1.y).max(v2.y);
    // Pixel i's centre is i + 0.5; scan the centres inside the bounding box.
    let x0 = (min_x - 0.5).ceil().max(0.0) as i64;
    let x1 = ((max_x - 0.5).floor() as i64).min(i64::from(width) - 1);
    let y0 = (min_y - 0.5).ceil().max(0.0) as i64;
    let y1 = ((max_y - 0.5).floor() as i64).min(i64::from(height) - 1);
    let tl = [
        is_top_left(&v1, &v2),
        is_top_left(&v2, &v0),
        is_top_left(&v0, &v1),
    ];
    let inside = |w: f64, top_left: bool| w > 0.0 || (w == 0.0 && top_left);
    for y in y0..=y1 {
        let py = y as f64 + 0.5;
        for x in x0..=x1 {
            let px = x as f64 + 0.5;
            let w = [
                edge(&v1, &v2, px, py),
                edge(&v2, &v0, px, py),
                edge(&v0, &v1, px, py),
            ];
            if !(0..3).all(|k| inside(w[k], tl[k])) {
                continue;
            }
            let b = w.map(|wk| wk / area);
            let z = b[0] * v0.z + b[1] * v1.z + b[2] * v2.z;
            let c = [0, 1, 2].map(|k| b[0] * v0.c[k] + b[1] * v1.c[k] + b[2] * v2.c[k]);
            emit(x as u32, y as u32, z, c);
        }
    }
}

/// Render the triangle mesh (`vertices`, `faces`) seen through `view` into a `width × height`
/// image with a z-buffer, flat headlight Lambert shading per face and, when `colors` is
/// given, per-vertex colours interpolated across each face ([`DEFAULT_COLOR`] otherwise and
/// for vertices beyond the end of `colors`).
///
/// Faces with an index out of range or a non-finite vertex are skipped, as are degenerate
/// (zero-area) faces. At equal depth the earlier face wins.
pub fn render_mesh(
    vertices: &[Vec3],
    faces: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    view: &View,
    width: u32,
    height: u32,
) -> RgbImage {
    let mut painter = MeshPainter::new(view, width, height);
    paint_faces(&mut painter, vertices, faces, colors);
    painter.canvas.img
}

fn paint_faces(
    painter: &mut MeshPainter,
    vertices: &[Vec3],
    faces: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
) {
    let vertex_color = |i: usize| {
        colors
            .and_then(|c| c.get(i).copied())
            .unwrap_or(DEFAULT_COLOR)
    };
    for face in faces {
        let idx = face.map(|i| i as usize);
        if idx.iter().any(|&i| i >= vertices.len()) {
            continue;
        }
        painter.triangle(idx.map(|i| vertices[i]), idx.map(vertex_color));
    }
}

/// One view's canvas that triangles are painted into one at a time, as [`render_mesh`]
/// paints a mesh's faces.
struct MeshPainter {
    proj: Projector,
    canvas: Canvas,
    width: u32,
    height: u32,
}

impl MeshPainter {
    fn new(view: &View, width: u32, height: u32) -> MeshPainter {
        MeshPainter {
            proj: Projector::new(view, width, height),
            canvas: Canvas::new(width, height),
            width,
            height,
        }
    }

    fn triangle(&mut self, p: [Vec3; 3], colors: [[u8; 3]; 3]) {
        if !p.iter().all(is_finite3) {
            return;
        }
        let light = self
            .proj
            .shade(Some(cross(sub(p[1], p[0]), sub(p[2], p[0]))));
        let tri = [0, 1, 2].map(|k| {
            let [x, y, z] = self.proj.project(p[k]);
            let c = shaded(colors[k], light).map(f64::from);
            ScreenVertex { x, y, z, c }
        });
        let canvas = &mut self.canvas;
        rasterise_triangle(tri, self.width, self.height, |x, y, z, c| {
            canvas.plot(x, y, z, c.map(|v| v.round().clamp(0.0, 255.0) as u8));
        });
    }
}

/// The picture [`mesh_sheet`] makes, painted from triangles as they come, so that a mesh
/// written as it is made ([`crate::stages::reconstruct::stream`]) never has to be held
/// whole: the same views of the same bounds and the same faces in the same order give the
/// same pixels.
pub struct MeshSheet {
    painters: Vec<MeshPainter>,
}

impl MeshSheet {
    /// The three views of `bounds` (the mesh's vertices' bounding box; a unit box at the
    /// origin when there is none), each `size` pixels square.
    pub fn new(bounds: Option<&Aabb>, size: u32) -> MeshSheet {
        let views = View::three_views(&bounds.copied().unwrap_or_else(|| finite_bounds(&[])));
        MeshSheet {
            painters: views
                .iter()
                .map(|v| MeshPainter::new(v, size, size))
                .collect(),
        }
    }

    /// Paint one triangle (corners and their colours) into every view; at equal depth the
    /// earlier triangle wins.
    pub fn triangle(&mut self, p: [Vec3; 3], colors: [[u8; 3]; 3]) {
        for painter in &mut self.painters {
            painter.triangle(p, colors);
        }
    }

    /// The views side by side.
    pub fn finish(self) -> RgbImage {
        let images: Vec<RgbImage> = self.painters.into_iter().map(|p| p.canvas.img).collect();
        contact_sheet(&images, 3)
    }
}

/// Viridis as a degree-6 polynomial per channel (Matt Zucker's least-squares fit to
/// matplotlib's table, shadertoy WlfXRN), coefficients from the constant term up.
const VIRIDIS_POLY: [[f64; 7]; 3] = [
    [
        0.2777273272234177,
        0.1050930431085774,
        -0.3308618287255563,
        -4.634230498983486,
        6.228269936347081,
        4.776384997670288,
        -5.435455855934631,
    ],
    [
        0.005407344544966578,
        1.404613529898575,
        0.214847559468213,
        -5.799100973351585,
        14.17993336680509,
        -13.74514537774601,
        4.645852612178535,
    ],
    [
        0.3340998053353061,
        1.384590162594685,
        0.09509516302823659,
        -19.33244095627987,
        56.69055260068105,
        -65.35303263337234,
        26.3124352495832,
    ],
];

/// Viridis at `t ∈ [0, 1]` (clamped), as sRGB channels in `[0, 1]` (clamped).
fn viridis_f(t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    VIRIDIS_POLY.map(|c| {
        c.iter()
            .rev()
            .fold(0.0, |acc, &ck| acc * t + ck)
            .clamp(0.0, 1.0)
    })
}

/// Viridis at `t ∈ [0, 1]` (clamped), rounded to 8 bits.
fn viridis(t: f64) -> [u8; 3] {
    viridis_f(t).map(|v| (v * 255.0).round() as u8)
}

/// The 256-entry viridis table.
fn viridis_table() -> [[u8; 3]; 256] {
    std::array::from_fn(|i| viridis(i as f64 / 255.0))
}

/// Colour `values` with viridis (dark blue → yellow, luminance increasing) over the range of
/// their finite values: the minimum maps to the first entry of a 256-entry table, the
/// maximum to the last. +∞ takes the last colour, −∞ the first, NaN [`NAN_COLOR`]; if all
/// finite values are equal they take the middle colour.
pub fn colormap(values: &[f32]) -> Vec<[u8; 3]> {
    let table = viridis_table();
    let (lo, hi) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(f64::from(v)), hi.max(f64::from(v)))
        });
    let span = hi - lo;
    values
        .iter()
        .map(|&v| {
            if v.is_nan() {
                return NAN_COLOR;
            }
            let t = if v == f32::INFINITY {
                1.0
            } else if v == f32::NEG_INFINITY {
                0.0
            } else if span > 0.0 {
                (f64::from(v) - lo) / span
            } else {
                0.5
            };
            table[(t * 255.0).round().clamp(0.0, 255.0) as usize]
        })
        .collect()
}

/// A categorical palette for the first parts (Okabe–Ito's colour-blind-safe colours followed
/// by a few more distinct ones); [`part_colour`] continues it.
const PALETTE: [[u8; 3]; 12] = [
    [230, 159, 0],
    [86, 180, 233],
    [0, 158, 115],
    [240, 228, 66],
    [0, 114, 178],
    [213, 94, 0],
    [204, 121, 167],
    [120, 120, 120],
    [140, 86, 75],
    [23, 190, 207],
    [188, 189, 34],
    [148, 103, 189],
];

/// The colour of part `part`, the same in every output (pictures, `segments.ply`, the mesh):
/// the `PALETTE` for the first 12 parts, then hues a golden angle apart with alternating
/// lightness, distinct from each other and from the palette for as many parts as a job has.
pub fn part_colour(part: u32) -> [u8; 3] {
    if let Some(&c) = PALETTE.get(part as usize) {
        return c;
    }
    let h = (part as f64 * 0.618_033_988_749_895).fract() * 6.0;
    let (s, v) = (0.75, if part.is_multiple_of(2) { 0.95 } else { 0.75 });
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m) * 255.0) as u8)
}

/// The colour of each label ([`part_colour`]).
pub fn label_colors(labels: &[u32]) -> Vec<[u8; 3]> {
    labels.iter().map(|&l| part_colour(l)).collect()
}

/// Put `images` on a grid of `columns` columns (at least one), left to right then top to
/// bottom, each in a cell the size of the largest image, on the [`BACKGROUND`] colour. No
/// images give a 1 × 1 background image (a PNG cannot be empty).
pub fn contact_sheet(images: &[RgbImage], columns: u32) -> RgbImage {
    if images.is_empty() {
        return RgbImage::from_pixel(1, 1, Rgb(BACKGROUND));
    }
    let columns = columns.clamp(1, images.len() as u32);
    let rows = (images.len() as u32).div_ceil(columns);
    let cell_w = images.iter().map(RgbImage::width).max().unwrap_or(1).max(1);
    let cell_h = images
        .iter()
        .map(RgbImage::height)
        .max()
        .unwrap_or(1)
        .max(1);
    let mut sheet = RgbImage::from_pixel(columns * cell_w, rows * cell_h, Rgb(BACKGROUND));
    for (k, img) in images.iter().enumerate() {
        let (col, row) = (k as u32 % columns, k as u32 / columns);
        image::imageops::replace(
            &mut sheet,
            img,
            i64::from(col * cell_w),
            i64::from(row * cell_h),
        );
    }
    sheet
}

/// Front, side and top renders of a point cloud (see [`render_points`]), each `size × size`,
/// side by side, with the views fitted to the cloud's bounding box.
pub fn points_sheet(
    points: &[Vec3],
    normals: Option<&[Vec3]>,
    colors: &[[u8; 3]],
    size: u32,
) -> RgbImage {
    let views = View::three_views_of(points);
    let images: Vec<RgbImage> = views
        .iter()
        .map(|v| render_points(points, normals, colors, v, size, size))
        .collect();
    contact_sheet(&images, 3)
}

/// Front, side and top renders of a mesh (see [`render_mesh`]), each `size × size`, side by
/// side, with the views fitted to the bounding box of its vertices.
pub fn mesh_sheet(
    vertices: &[Vec3],
    faces: &[[u32; 3]],
    colors: Option<&[[u8; 3]]>,
    size: u32,
) -> RgbImage {
    let mut sheet = MeshSheet::new(Some(&finite_bounds(vertices)), size);
    for painter in &mut sheet.painters {
        paint_faces(painter, vertices, faces, colors);
    }
    sheet.finish()
}

/// Write `img` as a PNG at `path`, atomically (see [`crate::io::atomic::write_atomic`]).
///
/// # Errors
/// [`Error::Io`] naming `path` if the file cannot be written or the image cannot be encoded
/// (e.g. it is empty).
pub fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    crate::io::atomic::write_atomic(path, |w| {
        image::codecs::png::PngEncoder::new(&mut *w)
            .write_image(
                img.as_raw(),
                img.width(),
                img.height(),
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| Error::io(path, image_error_to_io(e)))?;
        w.flush().map_err(|e| Error::io(path, e))
    })
}

fn image_error_to_io(e: image::ImageError) -> std::io::Error {
    match e {
        image::ImageError::IoError(e) => e,
        other => std::io::Error::other(other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const RED: [u8; 3] = [220, 20, 20];
    const BLUE: [u8; 3] = [20, 20, 220];

    fn px(img: &RgbImage, x: u32, y: u32) -> [u8; 3] {
        img.get_pixel(x, y).0
    }

    /// A 21 × 21 grid of points on the unit square in the plane z = 0.
    fn square(n: usize) -> Vec<Vec3> {
        let mut out = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let s = |k: usize| k as f64 / (n - 1) as f64 - 0.5;
                out.push([s(i), s(j), 0.0]);
            }
        }
        out
    }

    #[test]
    fn square_of_points_shows_its_colour_at_the_centre_and_background_at_the_corners() {
        let pts = square(21);
        let normals = vec![[0.0, 0.0, 1.0]; pts.len()];
        let colors = vec![RED; pts.len()];
        let view = View::front(&Aabb::of(&pts).unwrap());
        for normals in [None, Some(&normals[..])] {
            let img = render_points(&pts, normals, &colors, &view, 64, 48);
            assert_eq!(px(&img, 32, 24), RED);
            for (x, y) in [(0, 0), (63, 0), (0, 47), (63, 47)] {
                assert_eq!(px(&img, x, y), BACKGROUND, "corner ({x}, {y})");
            }
        }
    }

    #[test]
    fn z_buffer_shows_the_nearer_point() {
        let pts = vec![[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let bounds = Aabb::of(&pts).unwrap();
        for order in [[0, 1], [1, 0]] {
            let p: Vec<Vec3> = order.iter().map(|&i| pts[i]).collect();
            let c: Vec<[u8; 3]> = order.iter().map(|&i| [RED, BLUE][i]).collect();
            let front = render_points(&p, None, &c, &View::front(&bounds), 32, 32);
            let back = render_points(&p, None, &c, &View::back(&bounds), 32, 32);
            assert_eq!(px(&front, 16, 16), RED);
            assert_eq!(px(&back, 16, 16), BLUE);
        }
    }

    /// The unit cube [0, 1]³ as 12 triangles.
    fn cube() -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let v = box_corners(&Aabb {
            min: [0.0; 3],
            max: [1.0; 3],
        })
        .to_vec();
        // Corner index bit k is coordinate k; each face is two triangles.
        let quads = [
            [0, 2, 6, 4],
            [1, 5, 7, 3],
            [0, 4, 5, 1],
            [2, 3, 7, 6],
            [0, 1, 3, 2],
            [4, 6, 7, 5],
        ];
        let faces = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        (v, faces)
    }

    #[test]
    fn cube_covers_the_centre_of_every_view() {
        let (v, f) = cube();
        for view in View::three_views_of(&v) {
            let img = render_mesh(&v, &f, None, &view, 40, 40);
            // The face seen head-on fills [MARGIN, 1 − MARGIN] of the image: its inner 70 %
            // must have no background, including along the triangles' shared diagonals.
            for y in 6..34 {
                for x in 6..34 {
                    assert_eq!(px(&img, x, y), DEFAULT_COLOR, "{} ({x}, {y})", view.name());
                }
            }
            assert_eq!(px(&img, 0, 0), BACKGROUND);
        }
    }

    #[test]
    fn mesh_depth_and_vertex_colours() {
        // Two parallel quads facing the camera: the near one (red) hides the far one (blue)
        // in the front view and the far one shows from the back.
        let v = vec![
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ];
        let f = vec![[4, 5, 6], [4, 6, 7], [0, 1, 2], [0, 2, 3]];
        let colors: Vec<[u8; 3]> = (0..8).map(|i| if i < 4 { RED } else { BLUE }).collect();
        let b = Aabb::of(&v).unwrap();
        let front = render_mesh(&v, &f, Some(&colors), &View::front(&b), 30, 30);
        let back = render_mesh(&v, &f, Some(&colors), &View::back(&b), 30, 30);
        assert_eq!(px(&front, 15, 15), RED);
        assert_eq!(px(&back, 15, 15), BLUE);
        // Out-of-range faces are skipped, not a panic.
        let bad = render_mesh(&v, &[[0, 1, 99]], None, &View::front(&b), 30, 30);
        assert!(bad.pixels().all(|p| p.0 == BACKGROUND));
    }

    /// Brute-force splatting: for each pixel, the nearest point whose disc covers its centre.
    #[test]
    fn splats_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..5 {
            let n = rng.random_range(1..60);
            let pts: Vec<Vec3> = (0..n)
                .map(|_| [0; 3].map(|_: i32| rng.random_range(-1.0..1.0)))
                .collect();
            let colors: Vec<[u8; 3]> = (0..n).map(|_| [0; 3].map(|_: i32| rng.random())).collect();
            let view = View::new(
                "any",
                [rng.random(), rng.random(), -1.0],
                [0.0, 1.0, 0.0],
                &Aabb::of(&pts).unwrap(),
            );
            let (w, h) = (37, 29);
            let img = render_points(&pts, None, &colors, &view, w, h);
            let proj = Projector::new(&view, w, h);
            let r = splat_radius_px(&pts, &proj);
            for y in 0..h {
                for x in 0..w {
                    let mut best = (f64::INFINITY, BACKGROUND);
                    for (p, c) in pts.iter().zip(&colors) {
                        let [sx, sy, z] = proj.project(*p);
                        let (dx, dy) = (x as f64 + 0.5 - sx, y as f64 + 0.5 - sy);
                        if dx * dx + dy * dy <= r * r && z < best.0 {
                            best = (z, *c);
                        }
                    }
                    assert_eq!(px(&img, x, y), best.1, "pixel ({x}, {y})");
                }
            }
        }
    }

    /// A convex polygon with vertices on pixel centres, cut into a fan from its first vertex:
    /// every pixel whose centre is strictly inside the polygon is covered exactly once (the
    /// top-left rule at the shared edges, which pass through pixel centres), every pixel
    /// strictly outside never.
    #[test]
    fn fan_covers_each_interior_pixel_exactly_once() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (w, h) = (40u32, 40u32);
        let mut tested = 0;
        while tested < 20 {
            let k = rng.random_range(3..9);
            let mut angles: Vec<f64> = (0..k)
                .map(|_| rng.random_range(0.0..std::f64::consts::TAU))
                .collect();
            angles.sort_by(f64::total_cmp);
            let poly: Vec<ScreenVertex> = angles
                .iter()
                .map(|&a| ScreenVertex {
                    x: (20.0 + 17.0 * a.cos()).round() + 0.5,
                    y: (20.0 + 17.0 * a.sin()).round() + 0.5,
                    z: 0.0,
                    c: [0.0; 3],
                })
                .collect();
            // Rounding to pixel centres can break strict convexity: such polygons are skipped.
            let Some(sign) = convex_sign(&poly) else {
                continue;
            };
            tested += 1;
            let mut count = vec![0u32; (w * h) as usize];
            for i in 1..k - 1 {
                rasterise_triangle([poly[0], poly[i], poly[i + 1]], w, h, |x, y, _, _| {
                    count[(y * w + x) as usize] += 1
                });
            }
            for y in 0..h {
                for x in 0..w {
                    let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                    let e: Vec<f64> = (0..k)
                        .map(|i| sign * edge(&poly[i], &poly[(i + 1) % k], px, py))
                        .collect();
                    let c = count[(y * w + x) as usize];
                    if e.iter().all(|&v| v > 0.0) {
                        assert_eq!(c, 1, "interior pixel ({x}, {y})");
                    } else if e.iter().any(|&v| v < 0.0) {
                        assert_eq!(c, 0, "exterior pixel ({x}, {y})");
                    } else {
                        assert!(c <= 1, "boundary pixel ({x}, {y}) covered {c} times");
                    }
                }
            }
        }
    }

    /// +1 or −1 for a strictly convex polygon (the sign of its winding), None otherwise.
    fn convex_sign(poly: &[ScreenVertex]) -> Option<f64> {
        let n = poly.len();
        let turns: Vec<f64> = (0..n)
            .map(|i| {
                let c = &poly[(i + 2) % n];
                edge(&poly[i], &poly[(i + 1) % n], c.x, c.y)
            })
            .collect();
        if turns.iter().all(|&s| s > 0.0) {
            Some(1.0)
        } else if turns.iter().all(|&s| s < 0.0) {
            Some(-1.0)
        } else {
            None
        }
    }

    #[test]
    fn shared_edge_is_covered_once() {
        // A square split along its diagonal, with the diagonal through pixel centres.
        let v = |x: f64, y: f64| ScreenVertex {
            x,
            y,
            z: 0.0,
            c: [0.0; 3],
        };
        let (a, b, c, d) = (v(2.5, 2.5), v(12.5, 2.5), v(12.5, 12.5), v(2.5, 12.5));
        let mut count = vec![0u32; 16 * 16];
        for t in [[a, b, c], [a, c, d]] {
            rasterise_triangle(t, 16, 16, |x, y, _, _| count[(y * 16 + x) as usize] += 1);
        }
        for y in 0..16u32 {
            for x in 0..16u32 {
                // Pixel centres (x + 0.5, y + 0.5) inside [2.5, 12.5)² under the top-left rule.
                let expected = u32::from((2..12).contains(&x) && (2..12).contains(&y));
                assert_eq!(count[(y * 16 + x) as usize], expected, "pixel ({x}, {y})");
            }
        }
    }

    /// Relative luminance of sRGB channels in [0, 1].
    fn luminance(c: [f64; 3]) -> f64 {
        let lin = c.map(|s| {
            if s <= 0.04045 {
                s / 12.92
            } else {
                ((s + 0.055) / 1.055).powf(2.4)
            }
        });
        0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]
    }

    #[test]
    fn colormap_endpoints_and_monotonic_luminance() {
        let table = viridis_table();
        // matplotlib's viridis runs from #440154 to #fde725; the fit is within a few levels.
        let close = |a: [u8; 3], b: [u8; 3]| (0..3).all(|k| a[k].abs_diff(b[k]) <= 4);
        assert!(close(table[0], [0x44, 0x01, 0x54]), "{:?}", table[0]);
        assert!(close(table[255], [0xfd, 0xe7, 0x25]), "{:?}", table[255]);
        // The polynomial itself is strictly increasing in luminance...
        let fine: Vec<f64> = (0..=2560)
            .map(|i| luminance(viridis_f(i as f64 / 2560.0)))
            .collect();
        for i in 1..fine.len() {
            assert!(
                fine[i] > fine[i - 1],
                "luminance drops at t = {}",
                i as f64 / 2560.0
            );
        }
        // ...and rounding to 8 bits moves each channel by at most half a level, which moves
        // the luminance by at most 0.5/255 · max d(linear)/d(sRGB) (= 2.4 / 1.055 · 1.0^1.4).
        let rounding = 0.5 / 255.0 * 2.4 / 1.055;
        let lum8 = |c: [u8; 3]| luminance(c.map(|v| f64::from(v) / 255.0));
        for i in 1..256 {
            assert!(
                lum8(table[i]) >= lum8(table[i - 1]) - 2.0 * rounding,
                "8-bit luminance drops at {i}"
            );
        }
        let c = colormap(&[3.0, f32::NAN, -1.0, 1.0, f32::INFINITY, f32::NEG_INFINITY]);
        assert_eq!(
            c,
            vec![table[255], NAN_COLOR, table[0], table[128], table[255], table[0]]
        );
        assert_eq!(colormap(&[2.0, 2.0]), vec![table[128]; 2]);
        assert!(colormap(&[]).is_empty());
    }

    #[test]
    fn contact_sheet_places_cells() {
        let a = RgbImage::from_pixel(4, 3, Rgb(RED));
        let b = RgbImage::from_pixel(2, 5, Rgb(BLUE));
        let s = contact_sheet(&[a.clone(), b, a], 2);
        assert_eq!(s.dimensions(), (8, 10));
        assert_eq!(px(&s, 0, 0), RED);
        assert_eq!(px(&s, 4, 0), BLUE);
        assert_eq!(px(&s, 7, 0), BACKGROUND);
        assert_eq!(px(&s, 3, 5), RED);
        assert_eq!(px(&s, 7, 9), BACKGROUND);
        assert_eq!(contact_sheet(&[], 3).dimensions(), (1, 1));
    }

    #[test]
    fn png_round_trip_and_determinism() {
        let dir = tempfile::tempdir().unwrap();
        let (v, f) = cube();
        let pts = square(15);
        let colors = colormap(&pts.iter().map(|p| p[0] as f32).collect::<Vec<_>>());
        let render = || {
            contact_sheet(
                &[
                    points_sheet(&pts, None, &colors, 48),
                    mesh_sheet(&v, &f, None, 48),
                ],
                1,
            )
        };
        let img = render();
        assert_eq!(img, render());
        let (p1, p2) = (dir.path().join("a.png"), dir.path().join("b.png"));
        write_png(&p1, &img).unwrap();
        write_png(&p2, &render()).unwrap();
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        let back = image::open(&p1).unwrap().to_rgb8();
        assert_eq!(back, img);
    }

    #[test]
    fn write_png_errors_name_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing-dir").join("x.png");
        let err = write_png(&p, &RgbImage::new(2, 2)).unwrap_err();
        assert!(matches!(err, Error::Io { .. }), "{err}");
        let empty = dir.path().join("empty.png");
        let err = write_png(&empty, &RgbImage::new(0, 0)).unwrap_err();
        assert!(err.to_string().contains("empty.png"), "{err}");
        assert!(!empty.exists());
    }

    #[test]
    fn part_colours_are_distinct_for_a_hundred_parts_and_one_palette_serves_all() {
        let cs: std::collections::HashSet<_> = (0..100).map(part_colour).collect();
        assert_eq!(cs.len(), 100);
        assert_eq!(part_colour(0), PALETTE[0]);
        let labels = [3u32, 0, 17, 3];
        let by_label: Vec<_> = labels.iter().map(|&l| part_colour(l)).collect();
        assert_eq!(label_colors(&labels), by_label);
    }

    /// Renders the demo hand coloured by its parts into /tmp/hand_preview.png, by the
    /// Euclidean distance from its first point into /tmp/hand_field_preview.png, and a
    /// torus mesh into /tmp/torus_mesh_preview.png, for a person to look at.
    #[test]
    #[ignore]
    fn hand_preview() {
        let hand = crate::demo::builtin("hand", 4000, 1).unwrap();
        let colors = label_colors(&hand.labels);
        let img = points_sheet(&hand.points, Some(&hand.normals), &colors, 320);
        write_png(Path::new("/tmp/hand_preview.png"), &img).unwrap();

        let p0 = hand.points[0];
        let field: Vec<f32> = hand
            .points
            .iter()
            .map(|&p| crate::data::point_set::dist2(p, p0).sqrt() as f32)
            .collect();
        let img = points_sheet(&hand.points, Some(&hand.normals), &colormap(&field), 320);
        write_png(Path::new("/tmp/hand_field_preview.png"), &img).unwrap();

        let (v, f) = torus_mesh(48, 24);
        let heights: Vec<f32> = v.iter().map(|p| p[2] as f32).collect();
        let img = contact_sheet(
            &[
                mesh_sheet(&v, &f, None, 320),
                mesh_sheet(&v, &f, Some(&colormap(&heights)), 320),
            ],
            1,
        );
        write_png(Path::new("/tmp/torus_mesh_preview.png"), &img).unwrap();
    }

    /// A torus about z tilted a little about x, major radius 0.5, tube radius 0.18.
    fn torus_mesh(nu: u32, nv: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut v = Vec::new();
        for i in 0..nu {
            for j in 0..nv {
                let (u, w) = (
                    i as f64 / nu as f64 * std::f64::consts::TAU,
                    j as f64 / nv as f64 * std::f64::consts::TAU,
                );
                let r = 0.5 + 0.18 * w.cos();
                let (x, y, z) = (r * u.cos(), r * u.sin(), 0.18 * w.sin());
                let (s, c) = 0.5f64.sin_cos();
                v.push([x, c * y - s * z, s * y + c * z]);
            }
        }
        let id = |i: u32, j: u32| (i % nu) * nv + (j % nv);
        let mut f = Vec::new();
        for i in 0..nu {
            for j in 0..nv {
                f.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                f.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        (v, f)
    }
}
