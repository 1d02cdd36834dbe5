//! [`PointSet`]: the oriented point cloud every stage reads.
//!
//! Positions are `f64` and stored **relative to `origin`** (the bounding-box centre of the
//! input, subtracted on ingest). Real scans come in georeferenced coordinates 10⁶ m from the
//! origin; the kernel's moment sums square and quarter-power those coordinates, and would lose
//! every significant digit if we did not recentre first. Writers add `origin` back.

use super::column::Column;

/// A 3-vector. Plain arrays keep the hot loops free of abstraction and are what kiddo takes.
pub type Vec3 = [f64; 3];

/// An oriented point cloud in a local frame.
///
/// The per-point arrays are [`Column`]s: shared between clones (the normals stage's cloud is
/// the ingested one with normals added, and a copy of the positions would be held twice until
/// the run ends), and memory-mapped from the run directory once a stage has written them.
/// Code that changes them calls [`Column::make_mut`], which copies only when they are shared
/// or mapped.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointSet {
    /// Positions relative to [`PointSet::origin`].
    pub positions: Column<Vec3>,
    /// Unit outward normals, one per position, when known.
    pub normals: Option<Column<Vec3>>,
    /// Added to every position to get the input's coordinates back.
    pub origin: Vec3,
}

/// An axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Aabb {
    /// Componentwise minimum.
    pub min: Vec3,
    /// Componentwise maximum.
    pub max: Vec3,
}

impl Aabb {
    /// The box of `points`, or `None` when there are none.
    pub fn of(points: &[Vec3]) -> Option<Aabb> {
        let first = *points.first()?;
        let mut b = Aabb {
            min: first,
            max: first,
        };
        for p in points {
            for k in 0..3 {
                b.min[k] = b.min[k].min(p[k]);
                b.max[k] = b.max[k].max(p[k]);
            }
        }
        Some(b)
    }

    /// The box of a column, in one chunked pass ([`Column::for_each_chunk`]), in parallel.
    /// Min and max are exact and order-independent: the same bits as [`Aabb::of`].
    pub fn of_column(points: &Column<Vec3>) -> Option<Aabb> {
        use rayon::prelude::*;
        let mut out: Option<Aabb> = None;
        points.for_each_chunk(|_, chunk| {
            let b = chunk
                .par_chunks(1 << 14)
                .filter_map(Aabb::of)
                .reduce_with(Aabb::union);
            out = match (out, b) {
                (Some(a), Some(b)) => Some(a.union(b)),
                (a, b) => a.or(b),
            };
        });
        out
    }

    /// The smallest box holding both.
    pub fn union(self, b: Aabb) -> Aabb {
        Aabb {
            min: std::array::from_fn(|k| self.min[k].min(b.min[k])),
            max: std::array::from_fn(|k| self.max[k].max(b.max[k])),
        }
    }

    /// Length of the diagonal.
    pub fn diagonal(&self) -> f64 {
        norm(sub(self.max, self.min))
    }

    /// Centre of the box.
    pub fn centre(&self) -> Vec3 {
        [
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
            0.5 * (self.min[2] + self.max[2]),
        ]
    }
}

impl PointSet {
    /// A point set from absolute coordinates, recentred on the bounding-box centre.
    pub fn from_absolute(mut positions: Vec<Vec3>, normals: Option<Vec<Vec3>>) -> PointSet {
        let origin = Aabb::of(&positions).map(|b| b.centre()).unwrap_or([0.0; 3]);
        for p in &mut positions {
            *p = sub(*p, origin);
        }
        PointSet {
            positions: Column::from(positions),
            normals: normals.map(Column::from),
            origin,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Bounding box in the local frame (one chunked pass: [`Aabb::of_column`]).
    pub fn bbox(&self) -> Option<Aabb> {
        Aabb::of_column(&self.positions)
    }

    /// Position `i` in the input's coordinates.
    pub fn absolute(&self, i: usize) -> Vec3 {
        add(self.positions[i], self.origin)
    }

    /// The subset at `indices`, in that order, sharing the origin ([`Column::gather`]).
    pub fn select(&self, indices: &[u32]) -> PointSet {
        PointSet {
            positions: self.positions.gather(indices).into(),
            normals: self.normals.as_ref().map(|n| n.gather(indices).into()),
            origin: self.origin,
        }
    }
}

/// `a + b`.
#[inline]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a − b`.
#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `s·a`.
#[inline]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a·b`.
#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a×b`.
#[inline]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `|a|`.
#[inline]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// `|a − b|²`.
#[inline]
pub fn dist2(a: Vec3, b: Vec3) -> f64 {
    let d = sub(a, b);
    dot(d, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recentres_on_bbox_centre() {
        let ps = PointSet::from_absolute(vec![[1e6, 0.0, 2.0], [1e6 + 2.0, 4.0, 4.0]], None);
        assert_eq!(ps.origin, [1e6 + 1.0, 2.0, 3.0]);
        assert_eq!(ps.positions[0], [-1.0, -2.0, -1.0]);
        assert_eq!(ps.absolute(1), [1e6 + 2.0, 4.0, 4.0]);
    }
}
