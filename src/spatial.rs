//! k-nearest-neighbour and radius queries over point sets: a thin wrapper over kiddo's
//! [`ImmutableKdTree`], used by the `normals` stage (PCA neighbourhoods, the orientation
//! graph of Hoppe et al. 1992), by `sample` (farthest point sampling, carry-back to the
//! nearest working point) and by later stages.
//!
//! What the wrapper adds to kiddo is a **deterministic order**: every result is sorted by
//! squared distance, then by point index, and a k-NN answer is the first `k` of that order
//! over *all* indexed points, also when several points tie at the k-th distance (kiddo picks
//! among tied points by tree layout). Distances are recomputed here with
//! [`dist2`], so that callers comparing them with their own `dist2` values
//! (farthest point sampling does) see bit-identical numbers.
//!
//! The per-node moments the kernel's emptiness sum needs live in a kd-tree of the kernel stage;
//! kiddo exposes no per-node data (`docs/dependencies.md`).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::data::point_set::{dist2, Vec3};

/// Relative slack added to the squared radius of kiddo radius queries, so that a point whose
/// [`dist2`] is exactly on the boundary is never lost to a different rounding inside kiddo.
/// Results are filtered with our own `dist2` afterwards, so the slack never shows.
const RADIUS_SLACK: f64 = 1e-12;

/// A static kd-tree over a point set, answering queries in a deterministic order.
pub struct KnnIndex {
    /// `None` when there are no points (kiddo does not build empty trees).
    tree: Option<ImmutableKdTree<f64, 3>>,
    /// A copy of the indexed points, for exact distances and tie-breaking.
    points: Vec<Vec3>,
}

impl std::fmt::Debug for KnnIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KnnIndex")
            .field("points", &self.points.len())
            .finish()
    }
}

impl KnnIndex {
    /// Index `points`; result indices are positions in this slice.
    ///
    /// # Panics
    /// When there are more than `u32::MAX` points, or when kiddo rejects the points
    /// (non-finite coordinates: ingest rejects those before any stage runs).
    pub fn build(points: &[Vec3]) -> KnnIndex {
        assert!(
            points.len() <= u32::MAX as usize,
            "KnnIndex holds at most u32::MAX points"
        );
        let tree = if points.is_empty() {
            None
        } else {
            Some(
                ImmutableKdTree::new_from_slice_parallel(points)
                    .expect("kd-tree construction failed (non-finite coordinates?)"),
            )
        };
        KnnIndex {
            tree,
            points: points.to_vec(),
        }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The indexed points.
    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    /// The `k` nearest indexed points to `q` as `(index, squared distance)`, sorted by
    /// distance then index (all points when there are fewer than `k`).
    pub fn knn(&self, q: Vec3, k: usize) -> Vec<(u32, f64)> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        if k == 0 {
            return Vec::new();
        }
        // One extra neighbour tells whether the k-th distance is tied with a point kiddo
        // did not return; only then is a radius query needed to break the tie by index.
        let want = (k + 1).min(self.points.len());
        let mut out: Vec<(u32, f64)> = tree
            .query(&q)
            .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::new(want).expect("want >= 1"))
            .execute()
            .into_iter()
            .map(|r| (r.item, dist2(q, self.points[r.item as usize])))
            .collect();
        sort_hits(&mut out);
        if out.len() > k {
            if out[k].1 == out[k - 1].1 {
                out = self.within(q, out[k - 1].1);
            }
            out.truncate(k);
        }
        out
    }

    /// The nearest indexed point to `q` and its squared distance (lowest index on ties).
    ///
    /// # Panics
    /// When the index is empty.
    pub fn nearest(&self, q: Vec3) -> (u32, f64) {
        *self
            .knn(q, 1)
            .first()
            .expect("nearest() on an empty KnnIndex")
    }

    /// Every indexed point with squared distance `≤ r2` from `q`, sorted by distance then
    /// index.
    pub fn within(&self, q: Vec3, r2: f64) -> Vec<(u32, f64)> {
        let mut out = Vec::new();
        self.for_each_within(q, r2, |i, d2| out.push((i, d2)));
        sort_hits(&mut out);
        out
    }

    /// Call `visit(index, squared distance)` for every indexed point with squared distance
    /// `≤ r2` from `q`, in no particular order (cheaper than [`KnnIndex::within`]).
    pub fn for_each_within(&self, q: Vec3, r2: f64, mut visit: impl FnMut(u32, f64)) {
        let Some(tree) = &self.tree else {
            return;
        };
        if r2.is_nan() || r2 < 0.0 {
            return;
        }
        let slack = r2 * (1.0 + RADIUS_SLACK) + f64::MIN_POSITIVE;
        tree.query(&q)
            .within::<SquaredEuclidean<f64>>(slack)
            .unsorted()
            .visit(|r| {
                let d2 = dist2(q, self.points[r.item as usize]);
                if d2 <= r2 {
                    visit(r.item, d2);
                }
            });
    }

    /// For every indexed point `i`, its `k` nearest *other* indexed points (the order of
    /// [`KnnIndex::knn`] with `i` itself left out), as a flat row-major `n × k` array.
    /// Parallel over points; the result does not depend on the thread count.
    ///
    /// # Panics
    /// When `k ≥ n` (there are not `k` other points).
    pub fn knn_all(&self, k: usize) -> Vec<u32> {
        let n = self.points.len();
        assert!(
            k < n,
            "knn_all: k = {k} needs at least k + 1 points, have {n}"
        );
        let mut out = vec![0u32; n * k];
        if k == 0 {
            return out;
        }
        out.par_chunks_mut(k).enumerate().for_each(|(i, row)| {
            let hits = self.knn(self.points[i], k + 1);
            // `i` is normally among its own k + 1 nearest; it is not when more than k
            // duplicates of it have lower indices, and then the first k are the answer.
            let others = hits.iter().filter(|h| h.0 as usize != i).take(k);
            for (slot, h) in row.iter_mut().zip(others) {
                *slot = h.0;
            }
        });
        out
    }
}

/// `k` nearest other points of every point, flat `n × k` (see [`KnnIndex::knn_all`]).
///
/// # Panics
/// When `k ≥ points.len()`.
pub fn knn_all(points: &[Vec3], k: usize) -> Vec<u32> {
    KnnIndex::build(points).knn_all(k)
}

/// Candidates a thread's [`CellNearest`] cache holds before it starts again: a cap on its
/// memory (4 bytes a candidate, about a dozen a cube, and 16 bytes a cube) for query clouds
/// far larger than the indexed set's neighbourhood. Queries near the indexed points touch
/// about two cubes per indexed point.
#[cfg(not(test))]
const CELL_CACHE_CAP: usize = 1 << 22;
/// Small in tests, so that the tests start caches again.
#[cfg(test)]
const CELL_CACHE_CAP: usize = 256;

/// Cube coordinates are kept within this many cubes of the indexed set's corner, so that a
/// cube packs into 21 bits per axis; queries farther out go to the tree.
const CELL_REACH: f64 = (1u64 << 20) as f64;

/// Nearest-point queries, exact and in [`KnnIndex::nearest`]'s order, for many query points
/// against one indexed set (the carry-back of every input point to its working point).
///
/// Space is cut into cubes of the indexed points' typical spacing. The first query in a
/// cube finds the indexed point nearest the cube's centre `c`, at distance `d`; every point of
/// the cube is then within `d + e` of that point (`e` the cube's half-diagonal), so its nearest
/// indexed point is within `d + 2e` of `c`. Those candidates, about a dozen, are kept for the
/// cube, and each later query in it scans them alone instead of descending the tree. Ties go
/// to the lowest index, as in the scan the candidates are visited in.
///
/// The cube side trades the scan's length against the cache's size: on a 20M-point carry-back
/// to 10k working points, cubes of the spacing made the pass three times faster than the tree,
/// cubes of half the spacing only 1.7 times (four times the cubes, and the cache no longer fits
/// the processor's cache). The queries come in the cloud's order, which is rarely spatial, so
/// what matters is that the cache stays small.
///
/// Each thread keeps its own cache (`rayon`'s thread index picks it), so queries from a
/// parallel iterator never wait on each other; the answers do not depend on which thread asks.
pub struct CellNearest<'a> {
    index: &'a KnnIndex,
    origin: Vec3,
    /// Cube side; `None` when the indexed points give no usable spacing (fewer than two
    /// distinct points): every query then goes to the tree.
    side: Option<f64>,
    caches: Vec<std::sync::Mutex<CellCache>>,
}

/// One thread's cubes: each packed cube key's run of candidates in `arena`.
#[derive(Default)]
struct CellCache {
    runs: CellMap<(u32, u32)>,
    arena: Vec<u32>,
}

/// A hash map from packed cell keys (21 bits an axis) with [`KeyHasher`].
pub(crate) type CellMap<V> =
    std::collections::HashMap<u64, V, std::hash::BuildHasherDefault<KeyHasher>>;

/// A multiplicative hash for packed cell keys (`HashMap`'s default SipHash costs more than
/// the work it guards here); hashbrown takes its control bits from the top and its bucket from
/// the bottom, so the product's halves are folded together. Not for keys an adversary picks.
#[derive(Default)]
pub(crate) struct KeyHasher(u64);

impl std::hash::Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u64(&mut self, x: u64) {
        let h = (self.0 ^ x).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        self.0 = h ^ (h >> 29);
    }
}

impl<'a> CellNearest<'a> {
    /// Bytes the caches of `threads` threads come to for `m` indexed points, at most: measured
    /// on a surface scan, two cubes and 25 candidates per indexed point, 160 bytes with the
    /// hash table's slack; never more than the cap allows.
    pub fn cache_bytes(m: usize, threads: usize) -> u64 {
        let per_thread = (160 * m as u64).min(8 * CELL_CACHE_CAP as u64);
        per_thread * (threads as u64 + 1)
    }

    /// A cell cache over `index`, its cube side the median distance from a sample of the
    /// indexed points to their nearest other indexed point.
    pub fn new(index: &'a KnnIndex) -> CellNearest<'a> {
        let points = index.points();
        let stride = (points.len() / 1024).max(1);
        let mut spacing: Vec<f64> = points
            .iter()
            .step_by(stride)
            .filter_map(|&p| index.knn(p, 2).get(1).map(|h| h.1.sqrt()))
            .collect();
        spacing.sort_unstable_by(f64::total_cmp);
        let side = spacing
            .get(spacing.len() / 2)
            .copied()
            .filter(|h| h.is_finite() && *h > 0.0);
        let mut origin = [f64::INFINITY; 3];
        for p in points {
            for a in 0..3 {
                origin[a] = origin[a].min(p[a]);
            }
        }
        let slots = rayon::current_num_threads() + 1;
        CellNearest {
            index,
            origin,
            side,
            caches: (0..slots).map(|_| Default::default()).collect(),
        }
    }

    /// The nearest indexed point to `q` and its squared distance (lowest index on ties): the
    /// same answer as [`KnnIndex::nearest`].
    ///
    /// # Panics
    /// When the index is empty.
    pub fn nearest(&self, q: Vec3) -> (u32, f64) {
        let Some(h) = self.side else {
            return self.index.nearest(q);
        };
        let mut cube = [0i64; 3];
        let mut key = 0u64;
        for a in 0..3 {
            let t = ((q[a] - self.origin[a]) / h).floor();
            // Far outside the indexed set's box (or not finite): ask the tree.
            if t.is_nan() || t.abs() >= CELL_REACH {
                return self.index.nearest(q);
            }
            cube[a] = t as i64;
            key = (key << 21) | (cube[a] + CELL_REACH as i64) as u64;
        }
        let slot = rayon::current_thread_index()
            .filter(|&t| t + 1 < self.caches.len())
            .unwrap_or(self.caches.len() - 1);
        let mut guard = self.caches[slot]
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let cache = &mut *guard;
        let (start, len) = match cache.runs.get(&key) {
            Some(&run) => run,
            None => {
                if cache.arena.len() >= CELL_CACHE_CAP {
                    cache.runs.clear();
                    cache.arena.clear();
                }
                let start = cache.arena.len();
                self.candidates(cube, h, &mut cache.arena);
                let run = (start as u32, (cache.arena.len() - start) as u32);
                cache.runs.insert(key, run);
                run
            }
        };
        let mut best = (u32::MAX, f64::INFINITY);
        let points = self.index.points();
        for &i in &cache.arena[start as usize..(start + len) as usize] {
            let d2 = dist2(q, points[i as usize]);
            if d2 < best.1 {
                best = (i, d2);
            }
        }
        best
    }

    /// Append every indexed point that can be nearest to a point of `cube`, ascending by
    /// index, to `out`.
    fn candidates(&self, cube: [i64; 3], h: f64, out: &mut Vec<u32>) {
        let c: Vec3 = std::array::from_fn(|a| self.origin[a] + (cube[a] as f64 + 0.5) * h);
        // A query rounded onto a neighbouring cube is still within this reach of `c`; the
        // factor covers the rounding of the cube's corners, and a larger reach only adds
        // candidates.
        let e = 0.5 * 3f64.sqrt() * h * 1.001;
        let d = self.index.nearest(c).1.sqrt();
        let r = (d + 2.0 * e) * (1.0 + 1e-9);
        let start = out.len();
        self.index.for_each_within(c, r * r, |i, _| out.push(i));
        out[start..].sort_unstable();
    }
}

impl std::fmt::Debug for CellNearest<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CellNearest")
            .field("points", &self.index.len())
            .field("side", &self.side)
            .finish()
    }
}

/// Sort query hits by squared distance, then index.
fn sort_hits(hits: &mut [(u32, f64)]) {
    hits.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_cloud(rng: &mut ChaCha8Rng, n: usize, grid: bool) -> Vec<Vec3> {
        (0..n)
            .map(|_| {
                if grid {
                    // Small integer coordinates: many exact ties and duplicates.
                    [
                        rng.random_range(0..5) as f64,
                        rng.random_range(0..5) as f64,
                        rng.random_range(0..3) as f64,
                    ]
                } else {
                    [rng.random(), rng.random(), rng.random()]
                }
            })
            .collect()
    }

    fn scan(points: &[Vec3], q: Vec3) -> Vec<(u32, f64)> {
        let mut all: Vec<(u32, f64)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (i as u32, dist2(q, *p)))
            .collect();
        sort_hits(&mut all);
        all
    }

    #[test]
    fn cell_nearest_matches_a_linear_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for round in 0..24 {
            let grid = round % 3 == 0;
            let n = rng.random_range(1..300);
            let points = random_cloud(&mut rng, n, grid);
            let index = KnnIndex::build(&points);
            let cells = CellNearest::new(&index);
            // Queries near the points, on them (exact ties on the grid), and far away.
            let queries: Vec<Vec3> = (0..2000)
                .map(|k| match k % 4 {
                    0 => points[rng.random_range(0..n)],
                    1 => {
                        let s = if rng.random_bool(0.1) { 1e6 } else { 3.0 };
                        [
                            rng.random_range(-s..s),
                            rng.random_range(-s..s),
                            rng.random_range(-s..s),
                        ]
                    }
                    _ if grid => [
                        rng.random_range(0..10) as f64 * 0.5,
                        rng.random_range(0..10) as f64 * 0.5,
                        rng.random_range(0..6) as f64 * 0.5,
                    ],
                    _ => [rng.random(), rng.random(), rng.random()],
                })
                .collect();
            let got: Vec<(u32, f64)> = queries.par_iter().map(|&q| cells.nearest(q)).collect();
            for (q, g) in queries.iter().zip(&got) {
                assert_eq!(
                    *g,
                    scan(&points, *q)[0],
                    "round {round}, n {n}, query {q:?}"
                );
            }
        }
        let one = KnnIndex::build(&[[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]);
        assert_eq!(CellNearest::new(&one).nearest([0.0; 3]), (0, 14.0));
    }

    #[test]
    fn knn_within_nearest_match_linear_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for round in 0..40 {
            let grid = round % 2 == 1;
            let n = rng.random_range(1..300);
            let points = random_cloud(&mut rng, n, grid);
            let index = KnnIndex::build(&points);
            for _ in 0..20 {
                let q = if rng.random_bool(0.5) {
                    points[rng.random_range(0..n)]
                } else {
                    let c = random_cloud(&mut rng, 1, grid)[0];
                    [c[0] + 0.5, c[1], c[2] - 0.5]
                };
                let truth = scan(&points, q);
                for k in [1, 2, 5, 16, 40, n + 3] {
                    let want: Vec<_> = truth.iter().copied().take(k).collect();
                    assert_eq!(index.knn(q, k), want, "n {n} k {k} grid {grid}");
                }
                assert_eq!(index.nearest(q), truth[0]);
                let r2 = truth[truth.len() / 2].1;
                let want: Vec<_> = truth.iter().copied().filter(|h| h.1 <= r2).collect();
                assert_eq!(index.within(q, r2), want);
            }
        }
    }

    #[test]
    fn knn_all_excludes_self_and_matches_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for round in 0..10 {
            let points = random_cloud(&mut rng, 200, round % 2 == 0);
            let k = 7;
            let got = knn_all(&points, k);
            for (i, p) in points.iter().enumerate() {
                let want: Vec<u32> = scan(&points, *p)
                    .into_iter()
                    .filter(|h| h.0 as usize != i)
                    .take(k)
                    .map(|h| h.0)
                    .collect();
                assert_eq!(&got[i * k..(i + 1) * k], &want[..], "point {i}");
            }
        }
    }

    #[test]
    fn many_duplicates_and_empty_index() {
        let points = vec![[1.0, 2.0, 3.0]; 100];
        let index = KnnIndex::build(&points);
        let want: Vec<(u32, f64)> = (0..10).map(|i| (i, 0.0)).collect();
        assert_eq!(index.knn([1.0, 2.0, 3.0], 10), want);
        let rows = index.knn_all(3);
        assert_eq!(&rows[0..3], &[1, 2, 3]);
        assert_eq!(&rows[50 * 3..51 * 3], &[0, 1, 2]);
        let empty = KnnIndex::build(&[]);
        assert!(empty.knn([0.0; 3], 3).is_empty());
        assert!(empty.within([0.0; 3], 1.0).is_empty());
    }
}
