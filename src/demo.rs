//! Built-in demo shapes (`input = "builtin:NAME"`) with exact normals and ground-truth part
//! labels.
//!
//! They are the input of the demo job and the ground truth of the tests of later stages
//! (segmentation ARI against [`DemoShape::labels`], reconstruction Chamfer distance through
//! [`signed_distance`] and [`sample_surface`], diffusion-distance checks). Each shape is a
//! union of simple solids (rounded boxes, capsules, a torus) whose signed distance functions
//! are known in closed form, so positions and normals are exact to rounding.
//!
//! # Sampling
//!
//! Area-uniform on the boundary of the union: a primitive is drawn with probability
//! proportional to its surface area, a point is drawn area-uniformly on its surface (with the
//! analytic outward normal), and the point is rejected when it lies strictly inside any other
//! primitive. What survives lies exactly on the union's boundary, uniformly by area, and its
//! normal is the union's outward normal (away from the measure-zero junction curves). The
//! random stream is `ChaCha8Rng::seed_from_u64(seed)`; points come out in generation order, so
//! a seed fixes the cloud bit for bit. The label of a point is the part of the primitive it
//! came from.
//!
//! # The shapes (units: the hand's bounding-box diagonal is ≈ 1.9)
//!
//! | name | parts | dimensions |
//! |---|---|---|
//! | `hand` | 0 palm, 1 thumb, 2 index, 3 middle, 4 ring, 5 little | palm: rounded box 0.98 × 0.84 × 0.20 (edge radius 0.06) centred at the origin, normal axis z; fingers: capsules of radius 0.09 along +y in the plane z = 0, axes 0.245 apart, so the **gap between neighbouring fingers is 0.065**; they leave the palm's top face (y = 0.42) and reach 0.40 / 0.46 / 0.42 / 0.32 beyond it (index … little, plus the tip's radius); thumb: capsule of radius 0.095 from (0.30, −0.22, 0) to (0.66, 0.06, 0) |
//! | `hand-missing` | as `hand` | the same samples with every point of a digit (labels 1..=5) whose normal has z-component below −0.5 dropped: the undersides of the fingers are missing (paper §5.1, Figure 7) |
//! | `plates` | 0 lower plate, 1 upper plate | two boxes 1.0 × 0.7 × 0.05 (sharp edges; faces and rims sampled), stacked along z with a **gap of 0.05** between them |
//! | `capsule` | 0 | segment from (−0.4, 0, 0) to (0.4, 0, 0), radius 0.2 |
//! | `torus` | 0 | axis z, major radius 0.5, tube radius 0.18 |
//!
//! The hand's surface area is ≈ 3.34, so its point spacing `√(area / n)` is ≈ 0.029 at the demo
//! job's n = 4000 and ≈ 0.024 at the default n = 6000: the finger gap is 2.25–2.75 spacings —
//! clearly resolved by the samples, yet under 0.4 of a finger's diameter, so points of
//! neighbouring fingers are much closer to each other than to the far side of their own
//! finger. That is the configuration that fools Euclidean (and heat-kernel) distances and
//! that the medial kernel is meant to handle (paper Figure 1). The plates' area is ≈ 3.1
//! (spacing ≈ 0.028 at n = 4000), so their gap and thickness are each ≈ 1.8 spacings.
//!
//! # Signed distance
//!
//! [`signed_distance`] is the minimum of the primitives' exact signed distances. Its sign
//! and zero set are those of the solid exactly, and outside the solid it is the exact
//! Euclidean distance to it; inside, near the junctions of two primitives, it can
//! underestimate the depth (the usual union bound), which no test of a surface relies on.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::data::point_set::{add, cross, dot, norm, scale, sub};
use crate::data::Vec3;
use crate::error::{Error, Result};

/// The names accepted after `builtin:`.
pub const NAMES: &[&str] = &["hand", "hand-missing", "plates", "capsule", "torus"];

/// Radius of the hand's four fingers.
pub const HAND_FINGER_RADIUS: f64 = 0.09;
/// Gap between the surfaces of two neighbouring fingers of the hand.
pub const HAND_FINGER_GAP: f64 = 0.065;
/// `hand-missing` drops digit points whose normal's z-component is below this.
pub const HAND_MISSING_NORMAL_Z: f64 = -0.5;
/// Thickness of each of the two plates.
pub const PLATES_THICKNESS: f64 = 0.05;
/// Gap between the two plates.
pub const PLATES_GAP: f64 = 0.05;

/// A generated demo cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoShape {
    /// The shape's name, one of [`NAMES`].
    pub name: String,
    /// Surface points.
    pub points: Vec<Vec3>,
    /// Exact unit outward normals, one per point.
    pub normals: Vec<Vec3>,
    /// Ground-truth part of each point, an index into `part_names`.
    pub labels: Vec<u32>,
    /// Name of each part.
    pub part_names: Vec<String>,
}

/// Generate `n` points of the built-in shape `name` (with or without the `builtin:` prefix)
/// from `seed`.
pub fn builtin(name: &str, n: usize, seed: u64) -> Result<DemoShape> {
    let shape = Shape::parse(name).ok_or_else(|| {
        let available: Vec<String> = NAMES.iter().map(|s| format!("builtin:{s}")).collect();
        Error::config(
            "job.input",
            format!(
                "unknown built-in shape `{}`; available: {}",
                bare(name),
                available.join(", ")
            ),
        )
    })?;
    let model = shape.model();
    let mut sampler = UnionSampler::new(&model.parts, seed);
    let mut out = DemoShape {
        name: shape.name().to_string(),
        points: Vec::with_capacity(n),
        normals: Vec::with_capacity(n),
        labels: Vec::with_capacity(n),
        part_names: model.part_names.iter().map(|s| s.to_string()).collect(),
    };
    while out.points.len() < n {
        let (p, nrm, label) = sampler.next_sample();
        if shape == Shape::HandMissing && is_finger_underside(nrm, label) {
            continue;
        }
        out.points.push(p);
        out.normals.push(nrm);
        out.labels.push(label);
    }
    Ok(out)
}

/// `n` points of the unit sphere spread evenly (a Fibonacci lattice: point `i` at height
/// `z = 1 − (2i + 1)/n`, turned by the golden angle from the one before); each is also its
/// own outward normal. Deterministic, so tests and benches share one even sphere.
pub fn fibonacci_sphere(n: usize) -> Vec<Vec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let s = (1.0 - z * z).sqrt();
            let a = golden * i as f64;
            [s * a.cos(), s * a.sin(), z]
        })
        .collect()
}

/// The exact signed distance of the solid `name` at `p` (negative inside; see the module
/// docs for the union). `hand-missing` is the hand's solid. An unknown name gives NaN.
pub fn signed_distance(name: &str, p: Vec3) -> f64 {
    match Shape::parse(name) {
        Some(shape) => union_sdf(&shape.model().parts, p),
        None => f64::NAN,
    }
}

/// `n` area-uniform samples (positions, normals) of the whole surface of `name`, from the
/// same generator as [`builtin`] but with nothing removed (`hand-missing` gives the complete
/// hand). An unknown name gives no samples.
pub fn sample_surface(name: &str, n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let Some(shape) = Shape::parse(name) else {
        return (Vec::new(), Vec::new());
    };
    let model = shape.model();
    let mut sampler = UnionSampler::new(&model.parts, seed);
    (0..n)
        .map(|_| {
            let (p, nrm, _) = sampler.next_sample();
            (p, nrm)
        })
        .unzip()
}

fn bare(name: &str) -> &str {
    name.strip_prefix("builtin:").unwrap_or(name)
}

fn is_finger_underside(normal: Vec3, label: u32) -> bool {
    label != 0 && normal[2] < HAND_MISSING_NORMAL_Z
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shape {
    Hand,
    HandMissing,
    Plates,
    Capsule,
    Torus,
}

/// A union of labelled primitives.
struct Model {
    parts: Vec<Part>,
    part_names: &'static [&'static str],
}

struct Part {
    prim: Primitive,
    label: u32,
}

impl Shape {
    fn parse(name: &str) -> Option<Shape> {
        match bare(name) {
            "hand" => Some(Shape::Hand),
            "hand-missing" => Some(Shape::HandMissing),
            "plates" => Some(Shape::Plates),
            "capsule" => Some(Shape::Capsule),
            "torus" => Some(Shape::Torus),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Shape::Hand => "hand",
            Shape::HandMissing => "hand-missing",
            Shape::Plates => "plates",
            Shape::Capsule => "capsule",
            Shape::Torus => "torus",
        }
    }

    fn model(self) -> Model {
        match self {
            Shape::Hand | Shape::HandMissing => hand(),
            Shape::Plates => plates(),
            Shape::Capsule => Model {
                parts: vec![Part {
                    prim: Primitive::Capsule {
                        a: [-0.4, 0.0, 0.0],
                        b: [0.4, 0.0, 0.0],
                        r: 0.2,
                    },
                    label: 0,
                }],
                part_names: &["capsule"],
            },
            Shape::Torus => Model {
                parts: vec![Part {
                    prim: Primitive::Torus {
                        major: 0.5,
                        minor: 0.18,
                    },
                    label: 0,
                }],
                part_names: &["torus"],
            },
        }
    }
}

/// Palm outer half-extents; fingers leave its top face `y = HAND_PALM_HALF[1]`.
const HAND_PALM_HALF: Vec3 = [0.49, 0.42, 0.10];
const HAND_PALM_EDGE_RADIUS: f64 = 0.06;
/// How far the fingers' axes start inside the palm, below its top face.
const HAND_FINGER_ROOT_DEPTH: f64 = 0.12;
/// Axis length beyond the palm's top face: index, middle, ring, little.
const HAND_FINGER_LENGTHS: [f64; 4] = [0.40, 0.46, 0.42, 0.32];

/// x of finger `k` (0 = index, next to the thumb, … 3 = little).
fn hand_finger_x(k: usize) -> f64 {
    let pitch = 2.0 * HAND_FINGER_RADIUS + HAND_FINGER_GAP;
    (1.5 - k as f64) * pitch
}

/// The hand's four fingers as capsules `(axis start, axis end, radius)`, index first: the
/// ground truth that reconstruction tests check finger separation against.
pub fn hand_fingers() -> Vec<(Vec3, Vec3, f64)> {
    let top = HAND_PALM_HALF[1];
    HAND_FINGER_LENGTHS
        .iter()
        .enumerate()
        .map(|(k, len)| {
            let x = hand_finger_x(k);
            (
                [x, top - HAND_FINGER_ROOT_DEPTH, 0.0],
                [x, top + len, 0.0],
                HAND_FINGER_RADIUS,
            )
        })
        .collect()
}

fn hand() -> Model {
    let rho = HAND_PALM_EDGE_RADIUS;
    let mut parts = vec![
        Part {
            prim: Primitive::RoundedBox {
                centre: [0.0; 3],
                half: HAND_PALM_HALF.map(|h| h - rho),
                radius: rho,
            },
            label: 0,
        },
        Part {
            prim: Primitive::Capsule {
                a: [0.30, -0.22, 0.0],
                b: [0.66, 0.06, 0.0],
                r: 0.095,
            },
            label: 1,
        },
    ];
    for (k, (a, b, r)) in hand_fingers().into_iter().enumerate() {
        parts.push(Part {
            prim: Primitive::Capsule { a, b, r },
            label: 2 + k as u32,
        });
    }
    Model {
        parts,
        part_names: &["palm", "thumb", "index", "middle", "ring", "little"],
    }
}

const PLATES_HALF: Vec3 = [0.5, 0.35, 0.5 * PLATES_THICKNESS];

fn plates() -> Model {
    let dz = 0.5 * (PLATES_GAP + PLATES_THICKNESS);
    let plate = |z: f64, label: u32| Part {
        prim: Primitive::RoundedBox {
            centre: [0.0, 0.0, z],
            half: PLATES_HALF,
            radius: 0.0,
        },
        label,
    };
    Model {
        parts: vec![plate(-dz, 0), plate(dz, 1)],
        part_names: &["lower plate", "upper plate"],
    }
}

/// A solid with a closed-form signed distance and an area-uniform surface sampler.
#[derive(Debug, Clone, Copy)]
enum Primitive {
    /// The points within `radius` of the box `centre ± half` (a sharp box when `radius` is 0).
    RoundedBox {
        centre: Vec3,
        half: Vec3,
        radius: f64,
    },
    /// The points within `r` of the segment `a`–`b`.
    Capsule { a: Vec3, b: Vec3, r: f64 },
    /// Torus about the z axis through the origin.
    Torus { major: f64, minor: f64 },
}

impl Primitive {
    fn sdf(&self, p: Vec3) -> f64 {
        match *self {
            Primitive::RoundedBox {
                centre,
                half,
                radius,
            } => {
                let d = sub(p, centre);
                let q: Vec3 = std::array::from_fn(|k| d[k].abs() - half[k]);
                let outside = norm(q.map(|v| v.max(0.0)));
                let inside = q[0].max(q[1]).max(q[2]).min(0.0);
                outside + inside - radius
            }
            Primitive::Capsule { a, b, r } => {
                let ab = sub(b, a);
                let t = (dot(sub(p, a), ab) / dot(ab, ab)).clamp(0.0, 1.0);
                norm(sub(p, add(a, scale(ab, t)))) - r
            }
            Primitive::Torus { major, minor } => {
                let rho = p[0].hypot(p[1]) - major;
                rho.hypot(p[2]) - minor
            }
        }
    }

    fn area(&self) -> f64 {
        use std::f64::consts::PI;
        match *self {
            Primitive::RoundedBox { half, radius, .. } => {
                let [x, y, z] = half;
                8.0 * (x * y + y * z + z * x)
                    + 4.0 * PI * radius * (x + y + z)
                    + 4.0 * PI * radius * radius
            }
            Primitive::Capsule { a, b, r } => 2.0 * PI * r * norm(sub(b, a)) + 4.0 * PI * r * r,
            Primitive::Torus { major, minor } => 4.0 * PI * PI * major * minor,
        }
    }

    /// An area-uniform point of the surface and its outward normal.
    fn sample(&self, rng: &mut ChaCha8Rng) -> (Vec3, Vec3) {
        match *self {
            Primitive::RoundedBox {
                centre,
                half,
                radius,
            } => sample_rounded_box(centre, half, radius, rng),
            Primitive::Capsule { a, b, r } => sample_capsule(a, b, r, rng),
            Primitive::Torus { major, minor } => sample_torus(major, minor, rng),
        }
    }
}

fn random_sign(rng: &mut ChaCha8Rng) -> f64 {
    if rng.random::<bool>() {
        1.0
    } else {
        -1.0
    }
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// A uniformly distributed unit vector (rejection from the cube: exact and branch-simple).
fn unit_vector(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v: Vec3 = std::array::from_fn(|_| uniform(rng, -1.0, 1.0));
        let l2 = dot(v, v);
        if l2 > 1e-12 && l2 <= 1.0 {
            return scale(v, 1.0 / l2.sqrt());
        }
    }
}

/// Index of the piece whose cumulative weight first exceeds `u` (the last piece on overflow).
fn pick(cumulative: &[f64], u: f64) -> usize {
    cumulative
        .partition_point(|&c| c <= u)
        .min(cumulative.len() - 1)
}

/// The rounded box's surface is 6 faces, 12 quarter-cylinder edges and 8 sphere octants; pick
/// a family and axis by area, then the signs uniformly.
fn sample_rounded_box(centre: Vec3, half: Vec3, radius: f64, rng: &mut ChaCha8Rng) -> (Vec3, Vec3) {
    use std::f64::consts::{FRAC_PI_2, PI};
    let others = |a: usize| ((a + 1) % 3, (a + 2) % 3);
    // Weights: faces normal to x, y, z; edges along x, y, z; corners.
    let mut weights = [0.0; 7];
    for a in 0..3 {
        let (b, c) = others(a);
        weights[a] = 8.0 * half[b] * half[c];
        weights[3 + a] = 4.0 * PI * radius * half[a];
    }
    weights[6] = 4.0 * PI * radius * radius;
    let mut cumulative = [0.0; 7];
    let mut acc = 0.0;
    for (c, w) in cumulative.iter_mut().zip(weights) {
        acc += w;
        *c = acc;
    }
    let piece = pick(&cumulative, rng.random::<f64>() * acc);
    let (local, normal) = match piece {
        0..=2 => {
            let a = piece;
            let (b, c) = others(a);
            let s = random_sign(rng);
            let mut p = [0.0; 3];
            p[a] = s * (half[a] + radius);
            p[b] = uniform(rng, -half[b], half[b]);
            p[c] = uniform(rng, -half[c], half[c]);
            let mut n = [0.0; 3];
            n[a] = s;
            (p, n)
        }
        3..=5 => {
            let a = piece - 3;
            let (b, c) = others(a);
            let (sb, sc) = (random_sign(rng), random_sign(rng));
            let theta = uniform(rng, 0.0, FRAC_PI_2);
            let mut n = [0.0; 3];
            n[b] = sb * theta.cos();
            n[c] = sc * theta.sin();
            let mut p = scale(n, radius);
            p[a] = uniform(rng, -half[a], half[a]);
            p[b] += sb * half[b];
            p[c] += sc * half[c];
            (p, n)
        }
        _ => {
            let d = unit_vector(rng);
            let n: Vec3 = d.map(|v| v.abs() * random_sign(rng));
            let corner: Vec3 = std::array::from_fn(|k| n[k].signum() * half[k]);
            (add(corner, scale(n, radius)), n)
        }
    };
    (add(centre, local), normal)
}

/// Cylinder by area, else a uniform sphere direction placed on the cap it points into.
fn sample_capsule(a: Vec3, b: Vec3, r: f64, rng: &mut ChaCha8Rng) -> (Vec3, Vec3) {
    use std::f64::consts::TAU;
    let ab = sub(b, a);
    let len = norm(ab);
    let u = scale(ab, 1.0 / len);
    let cylinder = TAU * r * len;
    let total = cylinder + 2.0 * TAU * r * r;
    if rng.random::<f64>() * total < cylinder {
        let (e1, e2) = frame(u);
        let t = uniform(rng, 0.0, len);
        let phi = uniform(rng, 0.0, TAU);
        let n = add(scale(e1, phi.cos()), scale(e2, phi.sin()));
        (add(add(a, scale(u, t)), scale(n, r)), n)
    } else {
        let n = unit_vector(rng);
        let end = if dot(n, u) < 0.0 { a } else { b };
        (add(end, scale(n, r)), n)
    }
}

/// Two unit vectors completing `u` to an orthonormal frame.
fn frame(u: Vec3) -> (Vec3, Vec3) {
    let k = (0..3)
        .min_by(|&i, &j| u[i].abs().total_cmp(&u[j].abs()))
        .unwrap_or(0);
    let mut axis = [0.0; 3];
    axis[k] = 1.0;
    let e1 = cross(u, axis);
    let e1 = scale(e1, 1.0 / norm(e1));
    (e1, cross(u, e1))
}

/// Uniform angle around the axis; the tube angle φ by rejection against the area element
/// `(major + minor·cos φ)`.
fn sample_torus(major: f64, minor: f64, rng: &mut ChaCha8Rng) -> (Vec3, Vec3) {
    use std::f64::consts::TAU;
    let theta = uniform(rng, 0.0, TAU);
    let phi = loop {
        let phi = uniform(rng, 0.0, TAU);
        if rng.random::<f64>() * (major + minor) <= major + minor * phi.cos() {
            break phi;
        }
    };
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = phi.sin_cos();
    let n = [cp * ct, cp * st, sp];
    let ring = major + minor * cp;
    ([ring * ct, ring * st, minor * sp], n)
}

fn union_sdf(parts: &[Part], p: Vec3) -> f64 {
    parts
        .iter()
        .map(|part| part.prim.sdf(p))
        .fold(f64::INFINITY, f64::min)
}

/// Area-uniform samples of the boundary of a union of primitives.
struct UnionSampler<'a> {
    parts: &'a [Part],
    cumulative: Vec<f64>,
    rng: ChaCha8Rng,
}

impl<'a> UnionSampler<'a> {
    fn new(parts: &'a [Part], seed: u64) -> Self {
        let cumulative = parts
            .iter()
            .scan(0.0, |acc, part| {
                *acc += part.prim.area();
                Some(*acc)
            })
            .collect();
        UnionSampler {
            parts,
            cumulative,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The next sample that is not strictly inside another primitive: (point, normal, label).
    fn next_sample(&mut self) -> (Vec3, Vec3, u32) {
        let total = *self.cumulative.last().expect("a shape has primitives");
        loop {
            let i = pick(&self.cumulative, self.rng.random::<f64>() * total);
            let (p, n) = self.parts[i].prim.sample(&mut self.rng);
            let covered = self
                .parts
                .iter()
                .enumerate()
                .any(|(j, other)| j != i && other.prim.sdf(p) < 0.0);
            if !covered {
                return (p, n, self.parts[i].label);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::dist2;

    const N: usize = 4000;
    const SEEDS: [u64; 2] = [1, 20250607];

    /// Points farther than this from every other primitive count as "away from junctions".
    const JUNCTION_CLEARANCE: f64 = 1e-3;

    fn clearance_from_others(parts: &[Part], p: Vec3, label: u32) -> f64 {
        parts
            .iter()
            .filter(|part| part.label != label)
            .map(|part| part.prim.sdf(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// True near a sharp edge of a (radius-0) box, where the SDF has no gradient.
    fn near_sharp_edge(parts: &[Part], p: Vec3) -> bool {
        parts.iter().any(|part| match part.prim {
            Primitive::RoundedBox {
                centre,
                half,
                radius: 0.0,
            } => {
                let d = sub(p, centre);
                let near = (0..3)
                    .filter(|&k| (d[k].abs() - half[k]).abs() < JUNCTION_CLEARANCE)
                    .count();
                near >= 2
            }
            _ => false,
        })
    }

    fn gradient(name: &str, p: Vec3) -> Vec3 {
        let h = 1e-6;
        std::array::from_fn(|k| {
            let mut a = p;
            let mut b = p;
            a[k] += h;
            b[k] -= h;
            (signed_distance(name, a) - signed_distance(name, b)) / (2.0 * h)
        })
    }

    #[test]
    fn every_shape_gives_n_points_on_the_surface_with_exact_normals() {
        for &name in NAMES {
            let parts = Shape::parse(name).unwrap().model().parts;
            for seed in SEEDS {
                let s = builtin(name, N, seed).unwrap();
                assert_eq!(s.name, name);
                assert_eq!(s.points.len(), N, "{name}");
                assert_eq!(s.normals.len(), N, "{name}");
                assert_eq!(s.labels.len(), N, "{name}");
                let mut checked = 0;
                let mut straddle = 0;
                for ((&p, &n), &l) in s.points.iter().zip(&s.normals).zip(&s.labels) {
                    assert!((l as usize) < s.part_names.len());
                    let d = signed_distance(name, p);
                    assert!(d.abs() < 1e-9, "{name}: sdf {d:e} at {p:?}");
                    assert!((norm(n) - 1.0).abs() < 1e-12, "{name}: |n| = {}", norm(n));
                    let eps = 1e-4;
                    if signed_distance(name, add(p, scale(n, eps))) > 0.0
                        && signed_distance(name, sub(p, scale(n, eps))) < 0.0
                    {
                        straddle += 1;
                    }
                    if clearance_from_others(&parts, p, l) > JUNCTION_CLEARANCE
                        && !near_sharp_edge(&parts, p)
                    {
                        let g = gradient(name, p);
                        let err = norm(sub(g, n));
                        assert!(
                            err < 1e-4,
                            "{name}: normal {n:?} vs gradient {g:?} at {p:?}"
                        );
                        checked += 1;
                    }
                }
                assert!(
                    checked as f64 >= 0.95 * N as f64,
                    "{name}: {checked} checked"
                );
                assert!(
                    straddle as f64 >= 0.995 * N as f64,
                    "{name}: {straddle} straddle"
                );
            }
        }
    }

    #[test]
    fn same_seed_same_cloud_other_seed_other_cloud() {
        for &name in NAMES {
            let a = builtin(name, 500, 7).unwrap();
            let b = builtin(name, 500, 7).unwrap();
            let c = builtin(name, 500, 8).unwrap();
            assert_eq!(a, b, "{name}");
            assert_ne!(a.points, c.points, "{name}");
        }
    }

    #[test]
    fn prefix_is_optional_and_unknown_names_are_reported() {
        let a = builtin("builtin:torus", 50, 3).unwrap();
        let b = builtin("torus", 50, 3).unwrap();
        assert_eq!(a, b);
        let err = builtin("builtin:teapot", 10, 0).unwrap_err().to_string();
        assert_eq!(
            err,
            "config: `job.input`: unknown built-in shape `teapot`; available: builtin:hand, \
             builtin:hand-missing, builtin:plates, builtin:capsule, builtin:torus"
        );
        assert!(signed_distance("teapot", [0.0; 3]).is_nan());
        assert!(sample_surface("teapot", 10, 0).0.is_empty());
        assert!(builtin("capsule", 0, 0).unwrap().points.is_empty());
    }

    #[test]
    fn hand_has_every_part_and_a_real_finger_gap() {
        let s = builtin("hand", N, 11).unwrap();
        assert_eq!(s.part_names.len(), 6);
        let mut counts = [0usize; 6];
        for &l in &s.labels {
            counts[l as usize] += 1;
        }
        assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
        // Halfway between two finger axes, beside the palm: outside by half the gap.
        for k in 0..3 {
            let x = 0.5 * (hand_finger_x(k) + hand_finger_x(k + 1));
            let d = signed_distance("hand", [x, HAND_PALM_HALF[1] + 0.2, 0.0]);
            assert!(
                (d - 0.5 * HAND_FINGER_GAP).abs() < 1e-12,
                "gap {k}: sdf {d}"
            );
        }
        // Points of neighbouring fingers come within about the gap of each other (never
        // closer), much closer than the opposite side of their own finger.
        let spacing = (3.34 / N as f64).sqrt();
        let finger = |l: u32| -> Vec<Vec3> {
            s.points
                .iter()
                .zip(&s.labels)
                .filter(|(p, &ll)| ll == l && p[1] > HAND_PALM_HALF[1] + 0.02)
                .map(|(p, _)| *p)
                .collect()
        };
        for l in 2..5 {
            let (a, b) = (finger(l), finger(l + 1));
            let across = a
                .iter()
                .flat_map(|p| b.iter().map(move |q| dist2(*p, *q)))
                .fold(f64::INFINITY, f64::min)
                .sqrt();
            assert!(
                across >= HAND_FINGER_GAP - 1e-12,
                "fingers {l},{}: {across}",
                l + 1
            );
            assert!(
                across < HAND_FINGER_GAP + spacing,
                "fingers {l},{}: {across}",
                l + 1
            );
            assert!(across < 0.5 * 2.0 * HAND_FINGER_RADIUS);
            let own_far = a
                .iter()
                .flat_map(|p| a.iter().map(move |q| dist2(*p, *q)))
                .fold(0.0, f64::max)
                .sqrt();
            assert!(own_far > 3.0 * across);
        }
        // The gap is resolved: several spacings wide at this n.
        assert!(HAND_FINGER_GAP > 2.0 * spacing);
    }

    #[test]
    fn hand_missing_drops_the_finger_undersides_only() {
        let full = builtin("hand", N, 5).unwrap();
        let miss = builtin("hand-missing", N, 5).unwrap();
        assert_eq!(miss.points.len(), N);
        assert_eq!(miss.part_names, full.part_names);
        assert!(miss
            .normals
            .iter()
            .zip(&miss.labels)
            .all(|(n, &l)| l == 0 || n[2] >= HAND_MISSING_NORMAL_Z));
        // Same generator: the missing cloud is the full stream with the undersides removed.
        let kept: Vec<Vec3> = full
            .points
            .iter()
            .zip(&full.normals)
            .zip(&full.labels)
            .filter(|((_, n), &l)| !is_finger_underside(**n, l))
            .map(|((p, _), _)| *p)
            .collect();
        assert_eq!(&miss.points[..kept.len()], &kept[..]);
        // The full hand does have downward finger points, and palm undersides stay.
        assert!(full
            .normals
            .iter()
            .zip(&full.labels)
            .any(|(n, &l)| l > 0 && n[2] < -0.9));
        assert!(miss
            .normals
            .iter()
            .zip(&miss.labels)
            .any(|(n, &l)| l == 0 && n[2] < -0.9));
        // sample_surface gives the complete hand.
        let (pts, nrm) = sample_surface("hand-missing", N, 5);
        assert_eq!(pts, full.points);
        assert_eq!(nrm, full.normals);
    }

    #[test]
    fn plates_are_two_separate_parts_a_gap_apart() {
        let s = builtin("plates", N, 2).unwrap();
        let lower: Vec<_> = s
            .points
            .iter()
            .zip(&s.labels)
            .filter(|(_, &l)| l == 0)
            .collect();
        assert!(!lower.is_empty() && lower.len() < N);
        let half = 0.5 * PLATES_GAP;
        for (p, &l) in s.points.iter().zip(&s.labels) {
            let inner = if l == 0 {
                p[2] <= -half + 1e-12
            } else {
                p[2] >= half - 1e-12
            };
            assert!(inner, "{p:?} label {l}");
        }
        assert!((signed_distance("plates", [0.1, 0.1, 0.0]) - half).abs() < 1e-12);
        assert!(signed_distance("plates", [0.1, 0.1, half + 0.01]) < 0.0);
    }

    /// A fraction estimated from `n` samples must be within 5 standard errors of `expected`.
    fn assert_fraction(hits: usize, n: usize, expected: f64, what: &str) {
        let f = hits as f64 / n as f64;
        let se = (expected * (1.0 - expected) / n as f64).sqrt();
        assert!((f - expected).abs() < 5.0 * se, "{what}: {f} vs {expected}");
    }

    #[test]
    fn samples_are_area_uniform() {
        use std::f64::consts::PI;
        let n = 20_000;
        // Capsule: cylinder share 2πrL / (2πrL + 4πr²).
        let (pts, _) = sample_surface("capsule", n, 9);
        let on_cylinder = pts.iter().filter(|p| p[0].abs() < 0.4).count();
        assert_fraction(on_cylinder, n, 0.8 / (0.8 + 0.4), "capsule cylinder");
        // Torus: outer half (cos φ > 0) has share (πR + 2r) / (2πR).
        let (pts, _) = sample_surface("torus", n, 9);
        let outer = pts.iter().filter(|p| p[0].hypot(p[1]) > 0.5).count();
        assert_fraction(outer, n, (PI * 0.5 + 0.36) / (PI), "torus outer half");
        // Rounded box: faces against edges and corners, through the plates' z-faces.
        let (pts, nrm) = sample_surface("plates", n, 9);
        let rims = nrm.iter().filter(|v| v[2].abs() < 0.5).count();
        let face = 4.0 * 1.0 * 0.7;
        let rim = 2.0 * 2.0 * (1.0 + 0.7) * PLATES_THICKNESS;
        assert_fraction(rims, n, rim / (face + rim), "plate rims");
        assert_eq!(pts.len(), n);
    }

    #[test]
    fn rounded_box_sampler_covers_faces_edges_and_corners() {
        let prim = Primitive::RoundedBox {
            centre: [0.1, -0.2, 0.3],
            half: [0.3, 0.2, 0.1],
            radius: 0.05,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let n = 20_000;
        let mut corner_hits = 0;
        for _ in 0..n {
            let (p, nrm) = prim.sample(&mut rng);
            assert!(prim.sdf(p).abs() < 1e-12);
            assert!((norm(nrm) - 1.0).abs() < 1e-12);
            assert!(prim.sdf(add(p, scale(nrm, 1e-3))) > 0.0);
            if nrm.iter().filter(|v| v.abs() > 1e-9).count() == 3 {
                corner_hits += 1;
            }
        }
        let corners = 4.0 * std::f64::consts::PI * 0.05 * 0.05;
        assert_fraction(corner_hits, n, corners / prim.area(), "rounded box corners");
    }

    /// Kolmogorov–Smirnov distance of `values` from the uniform law on [0, 1].
    fn ks_uniform(mut values: Vec<f64>) -> f64 {
        values.sort_by(f64::total_cmp);
        let m = values.len() as f64;
        values
            .iter()
            .enumerate()
            .map(|(i, &v)| (v - i as f64 / m).abs().max(((i + 1) as f64 / m - v).abs()))
            .fold(0.0, f64::max)
    }

    #[test]
    fn curved_pieces_are_uniform_in_angle() {
        use std::f64::consts::{FRAC_PI_2, TAU};
        // Rounded-box edges: the angle around the edge is uniform on the quarter circle.
        let prim = Primitive::RoundedBox {
            centre: [0.0; 3],
            half: [0.3, 0.2, 0.1],
            radius: 0.05,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut edge_angles = Vec::new();
        for _ in 0..200_000 {
            let (_, n) = prim.sample(&mut rng);
            let nonzero: Vec<f64> = n
                .iter()
                .filter(|v| v.abs() > 0.0)
                .map(|v| v.abs())
                .collect();
            if nonzero.len() == 2 && n[0] == 0.0 {
                // Edge along x: angle from the y axis toward the z axis.
                edge_angles.push(nonzero[1].atan2(nonzero[0]) / FRAC_PI_2);
            }
        }
        let m = edge_angles.len() as f64;
        assert!(m > 10_000.0);
        let d = ks_uniform(edge_angles);
        assert!(d < 1.63 / m.sqrt(), "edge angle KS {d}");
        // Capsule cylinder: the azimuth about the axis is uniform.
        let (pts, _) = sample_surface("capsule", 50_000, 6);
        let azimuths: Vec<f64> = pts
            .iter()
            .filter(|p| p[0].abs() < 0.4)
            .map(|p| (p[2].atan2(p[1]) + TAU) % TAU / TAU)
            .collect();
        let m = azimuths.len() as f64;
        let d = ks_uniform(azimuths);
        assert!(d < 1.63 / m.sqrt(), "capsule azimuth KS {d}");
    }

    #[test]
    fn hand_area_matches_the_documented_spacing() {
        // Acceptance rate of the union sampler times the primitives' total area.
        let parts = hand().parts;
        let total: f64 = parts.iter().map(|p| p.prim.area()).sum();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let sampler = UnionSampler::new(&parts, 0);
        let trials = 20_000;
        let mut kept = 0;
        for _ in 0..trials {
            let i = pick(&sampler.cumulative, rng.random::<f64>() * total);
            let (p, _) = parts[i].prim.sample(&mut rng);
            if parts
                .iter()
                .enumerate()
                .all(|(j, o)| j == i || o.prim.sdf(p) >= 0.0)
            {
                kept += 1;
            }
        }
        let area = total * kept as f64 / trials as f64;
        assert!((area - 3.34).abs() < 0.06, "hand area {area}");
    }
}
