//! The checks every reader applies before a cloud reaches stage `ingest`, and the duplicate
//! search `ingest` runs on the result.
//!
//! The medial kernel (paper §4.1) divides by `|p_j − p_i|` and by `n·u`: one NaN coordinate
//! or a zero normal poisons every pair it takes part in, and coincident points have no
//! bisecting plane at all. So bad values are rejected here with the element that holds them,
//! and coincident points are found once, up front ([`find_duplicates`]).
//!
//! Header/body agreement (truncated bodies, trailing bytes, too few or too many ascii lines)
//! is checked by each reader while it decodes, since only it knows the layout.

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

use crate::data::Vec3;
use crate::error::{Error, Result};

/// An error unless the cloud has at least one point. `location` and `detail` say where and why
/// the reader found none (e.g. `header`, `element vertex 0`).
pub(crate) fn non_empty(path: &Path, count: usize, location: &str, detail: &str) -> Result<()> {
    if count == 0 {
        return Err(Error::input(
            path,
            location,
            format!("the cloud has no points ({detail})"),
        ));
    }
    Ok(())
}

/// Check that every coordinate is finite, and that every normal is finite and non-zero; then
/// normalise the normals to unit length. `locate(i)` names element `i` in error messages
/// (`vertex 17`, `line 12`); it is only called on the first bad element, the lowest index.
pub(crate) fn check_points<F>(
    path: &Path,
    positions: &[Vec3],
    normals: Option<&mut [Vec3]>,
    locate: F,
) -> Result<()>
where
    F: Fn(usize) -> String,
{
    if let Some(i) = first_bad(positions, |p| !all_finite(p)) {
        return Err(Error::input(
            path,
            locate(i),
            describe_bad("coordinate", "", &positions[i]),
        ));
    }
    if let Some(i) = first_bad(positions, |p| p.iter().any(|c| c.abs() > MAX_COORDINATE)) {
        let p = &positions[i];
        let k = p.iter().position(|c| c.abs() > MAX_COORDINATE).unwrap_or(0);
        return Err(Error::input(
            path,
            locate(i),
            format!(
                "coordinate {} is {:e}, beyond ±{MAX_COORDINATE:e}, the largest this tool takes \
                 (the kernel squares distances; rescale the cloud)",
                ["x", "y", "z"][k],
                p[k]
            ),
        ));
    }
    let Some(normals) = normals else {
        return Ok(());
    };
    assert_eq!(normals.len(), positions.len(), "one normal per position");
    // One pass that normalises and finds the first bad normal; on error the half-normalised
    // array is of no use to anyone, so it does not matter that later blocks went on.
    let bad = normals
        .par_chunks_mut(BLOCK)
        .enumerate()
        .filter_map(|(b, chunk)| {
            for (j, n) in chunk.iter_mut().enumerate() {
                if !all_finite(n) || *n == [0.0; 3] {
                    return Some(b * BLOCK + j);
                }
                *n = unit(*n);
            }
            None
        })
        .min();
    if let Some(i) = bad {
        let n = &normals[i];
        let reason = if all_finite(n) {
            "zero-length normal".to_string()
        } else {
            describe_bad("normal", "n", n)
        };
        return Err(Error::input(path, locate(i), reason));
    }
    Ok(())
}

/// The largest coordinate magnitude accepted: squared distances and the bounding box's
/// diagonal of coordinates up to 1e15 stay far inside f64 (1e300 overflowed the diagonal to
/// infinity), and no scan in any unit comes near it.
pub const MAX_COORDINATE: f64 = 1e15;

/// Elements per parallel work item: per-element rayon adaptors cost more than the checks.
const BLOCK: usize = 1 << 14;

/// The lowest index whose element is `bad`.
fn first_bad<T: Sync>(v: &[T], bad: impl Fn(&T) -> bool + Sync) -> Option<usize> {
    v.par_chunks(BLOCK)
        .enumerate()
        .filter_map(|(b, chunk)| chunk.iter().position(&bad).map(|j| b * BLOCK + j))
        .min()
}

fn all_finite(p: &Vec3) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// `coordinate y is NaN`, `normal nz is +inf` for the first non-finite component of `v`.
fn describe_bad(what: &str, prefix: &str, v: &Vec3) -> String {
    let k = v.iter().position(|c| !c.is_finite()).unwrap_or(0);
    let value = if v[k].is_nan() {
        "NaN"
    } else if v[k] > 0.0 {
        "+inf"
    } else {
        "-inf"
    };
    format!("{what} {prefix}{} is {value}", ["x", "y", "z"][k])
}

/// [`unit`] of `n`, and whether `n` is a valid normal (finite and non-zero), without
/// branches: for the decoders that check and normalise in one pass and fall back to
/// [`check_points`] for the error when some normal is bad (the unit is garbage then).
#[inline(always)]
pub(crate) fn unit_checked(n: Vec3) -> (Vec3, bool) {
    let ok = n[0].is_finite() & n[1].is_finite() & n[2].is_finite() & (n != [0.0; 3]);
    (unit(n), ok)
}

/// `n / |n|` for finite non-zero `n`, scaled first by the largest component so that neither
/// tiny (subnormal) nor huge components overflow or underflow the squared length.
#[inline(always)]
fn unit(n: Vec3) -> Vec3 {
    let m = n[0].abs().max(n[1].abs()).max(n[2].abs());
    let s = [n[0] / m, n[1] / m, n[2] / m];
    let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
    [s[0] / len, s[1] / len, s[2] / len]
}

/// Exactly coincident positions: every `(first, dup)` where `dup` repeats the position of the
/// earlier index `first` (the lowest index holding that position), ordered by `dup`. `-0.0`
/// and `0.0` count as equal. Positions are expected to be finite (the readers guarantee it).
///
/// O(n log n): an index array sorted by the coordinates' bit patterns, then one scan.
///
/// # Panics
/// When there are more than `u32::MAX` positions (point indices are `u32` throughout).
pub fn find_duplicates(positions: &[Vec3]) -> Vec<(u32, u32)> {
    assert!(
        positions.len() <= u32::MAX as usize,
        "point indices must fit in u32"
    );
    // `+ 0.0` turns -0.0 into +0.0, so that the bit patterns agree exactly when `==` does.
    let key = |i: u32| {
        let p = positions[i as usize];
        (
            (p[0] + 0.0).to_bits(),
            (p[1] + 0.0).to_bits(),
            (p[2] + 0.0).to_bits(),
        )
    };
    let mut order: Vec<u32> = (0..positions.len() as u32).collect();
    // The index is part of the key: a total order, so the result does not depend on rayon.
    order.par_sort_unstable_by_key(|&i| (key(i), i));
    let mut out = Vec::new();
    let mut group = 0;
    for j in 1..order.len() {
        if key(order[j]) == key(order[group]) {
            out.push((order[group], order[j]));
        } else {
            group = j;
        }
    }
    out.par_sort_unstable_by_key(|&(_, dup)| dup);
    out
}

/// For each point of an input read in order, the index of the point that stands for it once
/// the duplicates `dups` ([`find_duplicates`]'s pairs `[first, dup]`, ordered by `dup`) are
/// dropped: the point itself, shifted down by the duplicates before it, or for a duplicate,
/// its first's. Holds nothing per point, so an output written record by record from the
/// input (the LAS write-back) maps every record without a table as long as the cloud.
#[derive(Debug, Clone)]
pub struct StandIns<'a> {
    dups: &'a [[u32; 2]],
    /// Duplicates below the next index asked for.
    passed: usize,
    /// The next index [`StandIns::of`] expects.
    next: usize,
}

impl<'a> StandIns<'a> {
    /// The cursor at input point 0.
    pub fn new(dups: &'a [[u32; 2]]) -> Self {
        debug_assert!(dups.windows(2).all(|w| w[0][1] < w[1][1]));
        StandIns {
            dups,
            passed: 0,
            next: 0,
        }
    }

    /// Duplicates among the points asked for so far.
    pub fn dropped(&self) -> usize {
        self.passed
    }

    /// The stand-in of input point `i`; `i` must be the point after the last one asked for.
    ///
    /// # Panics
    /// When `i` is not the next point (a programming error).
    pub fn of(&mut self, i: usize) -> usize {
        assert_eq!(i, self.next, "stand-ins are asked for in input order");
        self.next += 1;
        match self.dups.get(self.passed) {
            Some(&[first, dup]) if dup as usize == i => {
                self.passed += 1;
                // `first` is no duplicate (it is the lowest index at its position): it is
                // shifted down by the duplicates below it, all of them already passed.
                let first = first as usize;
                first - self.dups[..self.passed].partition_point(|d| (d[1] as usize) < first)
            }
            _ => i - self.passed,
        }
    }
}

/// [`find_duplicates`] over a column too large to sort whole: the points are split by a hash
/// of their position into buckets of about `bucket` points, and each bucket is found in one
/// chunked pass over the column (`Column::for_each_chunk`): each point of a chunk's share of
/// the bucket, in index order, is looked up in a table of the bucket's distinct positions
/// seen so far. Equal positions hash alike, so every group of duplicates lies in one bucket,
/// and the pairs are those of [`find_duplicates`]. Memory: a chunk's keys, the bucket's
/// distinct positions (many copies of one position cost one entry), and the pairs; time: one
/// pass per bucket, each reported to `progress` as the column's length.
///
/// # Panics
/// As [`find_duplicates`].
pub fn find_duplicates_bucketed(
    positions: &crate::data::Column<Vec3>,
    bucket: usize,
    progress: &dyn Fn(u64),
) -> Vec<(u32, u32)> {
    let n = positions.len();
    assert!(n <= u32::MAX as usize, "point indices must fit in u32");
    let buckets = n.div_ceil(bucket.max(1)).max(1) as u64;
    let key = |p: Vec3| {
        [
            (p[0] + 0.0).to_bits(),
            (p[1] + 0.0).to_bits(),
            (p[2] + 0.0).to_bits(),
        ]
    };
    // A fixed multiplicative mix: deterministic, and spreads grid-like bit patterns.
    let hash = |k: [u64; 3]| {
        let mut h = 0x9e37_79b9_7f4a_7c15u64;
        for v in k {
            h = (h ^ v).wrapping_mul(0xff51_afd7_ed55_8ccd);
            h ^= h >> 33;
        }
        h % buckets
    };
    let mut out = Vec::new();
    let mut keyed: Vec<([u64; 3], u32)> = Vec::new();
    // Per bucket, the first index of every distinct position seen so far. Chunks come in
    // index order, so the first time a position is seen is at its lowest index; the table
    // grows with the distinct positions, not with the copies of one. Sized once for a
    // bucket (`table_capacity`): grown by doubling, a table just past a power of two held
    // twice the slots it needed, and three times while it moved.
    let per = n.div_ceil(buckets as usize);
    let mut first: HashMap<[u64; 3], u32, MixState> =
        HashMap::with_capacity_and_hasher(table_capacity(per), MixState);
    for b in 0..buckets {
        first.clear();
        positions.for_each_chunk(|start, chunk| {
            keyed.clear();
            keyed.par_extend(chunk.par_iter().enumerate().filter_map(|(i, &p)| {
                let k = key(p);
                (hash(k) == b).then_some((k, (start + i) as u32))
            }));
            // In index order (an ordered `par_extend`), so a position's first entry is its
            // lowest index.
            for &(k, i) in &keyed {
                match first.entry(k) {
                    std::collections::hash_map::Entry::Occupied(e) => out.push((*e.get(), i)),
                    std::collections::hash_map::Entry::Vacant(e) => {
                        e.insert(i);
                    }
                }
            }
        });
        progress(n as u64);
    }
    out.par_sort_unstable_by_key(|&(_, dup)| dup);
    out
}

/// The table's hasher: a multiplicative mix of the key's words. The keys are a cloud's own
/// coordinates, not an adversary's, and the default SipHash took most of the search's time.
#[derive(Clone, Copy, Default)]
struct MixState;

impl std::hash::BuildHasher for MixState {
    type Hasher = Mix;
    fn build_hasher(&self) -> Mix {
        Mix(0x9e37_79b9_7f4a_7c15)
    }
}

/// The state of [`MixState`]'s hasher.
struct Mix(u64);

impl std::hash::Hasher for Mix {
    fn finish(&self) -> u64 {
        let h = self.0;
        (h ^ (h >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ (h >> 32)
    }

    fn write(&mut self, bytes: &[u8]) {
        for c in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(w));
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0 ^ v)
            .wrapping_mul(0xff51_afd7_ed55_8ccd)
            .rotate_left(29);
    }

    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

/// Bytes of a slot of the bucketed search's table: a key and an index (32 bytes) and a
/// control byte.
const TABLE_SLOT: u64 = 33;

/// What the table of a bucket of `per` points reserves: the points and a twentieth more, for
/// a hash that does not split the points quite evenly.
fn table_capacity(per: usize) -> usize {
    per.saturating_add(per / 19 + 1)
}

/// The slots of a `HashMap` made with capacity `c` (hashbrown: the next power of two of
/// `c · 8/7`, at least 4).
fn table_slots(c: usize) -> u64 {
    if c < 8 {
        return if c < 4 { 4 } else { 8 };
    }
    (c as u64).saturating_mul(8).div_ceil(7).next_power_of_two()
}

/// The largest bucket (points) of [`find_duplicates_bucketed`] whose table fits in `bytes`:
/// its table then fills most of a power of two of slots.
pub fn bucket_fitting(bytes: u64) -> usize {
    let slots = (bytes / TABLE_SLOT).max(8);
    let slots = 1u64 << (63 - slots.leading_zeros());
    let capacity = slots / 8 * 7;
    // `table_capacity` of the result is at most `capacity`.
    (capacity * 19 / 20).max(1) as usize
}

/// The peak bytes of [`find_duplicates_bucketed`] over `n` points in buckets of `bucket`,
/// besides the pairs it finds (8 bytes each): a bucket's table, and the keys of a chunk's
/// share of the bucket (`Column::for_each_chunk`, 32 bytes each).
pub fn bucketed_bytes(n: usize, bucket: usize) -> u64 {
    let buckets = n.div_ceil(bucket.max(1)).max(1);
    let per = n.div_ceil(buckets);
    let chunk = crate::data::column::CHUNK_BYTES / std::mem::size_of::<Vec3>();
    TABLE_SLOT * table_slots(table_capacity(per)) + 32 * per.min(chunk) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute_duplicates(p: &[Vec3]) -> Vec<(u32, u32)> {
        let mut out = Vec::new();
        for j in 0..p.len() {
            if let Some(i) = (0..j).find(|&i| p[i] == p[j]) {
                out.push((i as u32, j as u32));
            }
        }
        out
    }

    #[test]
    fn stand_ins_map_every_input_point_to_its_kept_copy() {
        // Random clouds on a coarse grid, so that many points coincide (and whole runs of
        // duplicates, and duplicates of duplicates' firsts, occur).
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for round in 0..60 {
            let n = rng.random_range(1..400);
            let side = rng.random_range(1..6);
            let pts: Vec<Vec3> = (0..n)
                .map(|_| [0, 1, 2].map(|_| rng.random_range(0..side) as f64))
                .collect();
            let dups: Vec<[u32; 2]> = brute_duplicates(&pts)
                .into_iter()
                .map(|(a, b)| [a, b])
                .collect();
            let dropped: Vec<u32> = dups.iter().map(|d| d[1]).collect();
            let kept: Vec<Vec3> = (0..n as u32)
                .filter(|i| !dropped.contains(i))
                .map(|i| pts[i as usize])
                .collect();
            let mut s = StandIns::new(&dups);
            let mut last = None;
            for (i, p) in pts.iter().enumerate() {
                let k = s.of(i);
                assert_eq!(kept[k], *p, "round {round} point {i}");
                if !dropped.contains(&(i as u32)) {
                    // A kept point stands for itself: the next kept index.
                    assert_eq!(Some(k), last.map_or(Some(0), |l: usize| Some(l + 1)));
                    last = Some(k);
                }
            }
        }
    }

    #[test]
    fn duplicates_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for round in 0..50 {
            let n = rng.random_range(0..200);
            // Few distinct values per coordinate so that exact coincidences are common; signed
            // zeros to check that -0.0 == 0.0 is honoured.
            let vals = [0.0, -0.0, 1.0, 2.5, -1e300];
            let p: Vec<Vec3> = (0..n)
                .map(|_| {
                    let mut c = [0.0; 3];
                    for v in &mut c {
                        *v = vals[rng.random_range(0..if round % 2 == 0 { 2 } else { 5 })];
                    }
                    c
                })
                .collect();
            assert_eq!(find_duplicates(&p), brute_duplicates(&p), "round {round}");
        }
    }

    #[test]
    fn no_duplicates_in_distinct_points() {
        let p: Vec<Vec3> = (0..100).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert!(find_duplicates(&p).is_empty());
        assert!(find_duplicates(&[]).is_empty());
    }

    #[test]
    fn nan_coordinate_names_element_and_axis() {
        let mut p = vec![[0.0; 3]; 20];
        p[17][1] = f64::NAN;
        p[18][0] = f64::INFINITY;
        let err =
            check_points(Path::new("a.ply"), &p, None, |i| format!("vertex {i}")).unwrap_err();
        assert_eq!(err.to_string(), "a.ply: vertex 17: coordinate y is NaN");
        p[17][1] = 0.0;
        let err =
            check_points(Path::new("a.ply"), &p, None, |i| format!("vertex {i}")).unwrap_err();
        assert_eq!(err.to_string(), "a.ply: vertex 18: coordinate x is +inf");
    }

    #[test]
    fn bad_normals_are_rejected_and_good_ones_normalised() {
        let p = vec![[0.0; 3]; 5];
        let mut n = vec![[0.0, 0.0, 2.0]; 5];
        n[3] = [0.0, 0.0, 0.0];
        let loc = |i: usize| format!("vertex {i}");
        let err = check_points(Path::new("a.ply"), &p, Some(&mut n), loc).unwrap_err();
        assert_eq!(err.to_string(), "a.ply: vertex 3: zero-length normal");
        n[3] = [0.0, f64::NAN, 0.0];
        let err = check_points(Path::new("a.ply"), &p, Some(&mut n), loc).unwrap_err();
        assert_eq!(err.to_string(), "a.ply: vertex 3: normal ny is NaN");
        n[3] = [1e-310, 0.0, -1e-310];
        n[4] = [1e300, 1e300, 0.0];
        check_points(Path::new("a.ply"), &p, Some(&mut n), loc).unwrap();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert_eq!(n[0], [0.0, 0.0, 1.0]);
        assert!(
            (n[3][0] - h).abs() < 1e-15 && (n[3][2] + h).abs() < 1e-15,
            "{:?}",
            n[3]
        );
        assert!(
            (n[4][0] - h).abs() < 1e-15 && (n[4][1] - h).abs() < 1e-15,
            "{:?}",
            n[4]
        );
    }

    #[test]
    fn empty_cloud_is_rejected() {
        let err = non_empty(Path::new("e.xyz"), 0, "end of file", "only comments").unwrap_err();
        assert_eq!(
            err.to_string(),
            "e.xyz: end of file: the cloud has no points (only comments)"
        );
        non_empty(Path::new("e.xyz"), 1, "x", "y").unwrap();
    }

    /// The table sizes the memory plan counts are those of the `HashMap` the search makes,
    /// filling a bucket never grows it, and the bucket that fits a size fits it and fills at
    /// least two fifths of it.
    #[test]
    fn the_bucketed_search_table_is_the_size_it_is_planned_at() {
        for per in [
            0usize,
            1,
            5,
            7,
            100,
            1000,
            56_000,
            917_503,
            1 << 20,
            3_000_001,
        ] {
            let mut t: HashMap<[u64; 3], u32, MixState> =
                HashMap::with_capacity_and_hasher(table_capacity(per), MixState);
            let slots = table_slots(table_capacity(per));
            let usable = if slots <= 8 {
                slots - 1
            } else {
                slots - slots / 8
            };
            assert_eq!(t.capacity() as u64, usable, "per {per}");
            if per <= 100_000 {
                for i in 0..per as u64 {
                    t.insert([i, 0, 0], 0);
                }
                assert_eq!(t.capacity() as u64, usable, "per {per}: it grew");
            }
        }
        for bytes in [
            1u64 << 10,
            33 << 20,
            (33 << 20) + 1,
            50 << 20,
            100 << 20,
            33 << 25,
        ] {
            let b = bucket_fitting(bytes);
            let used = TABLE_SLOT * table_slots(table_capacity(b));
            assert!(used <= bytes.max(TABLE_SLOT * 8), "{bytes}: {used}");
            assert!(used * 5 >= bytes * 2 || bytes < 1 << 12, "{bytes}: {used}");
            // Exactly `b` points in one bucket, or n points in buckets of at most `b`.
            assert!(bucketed_bytes(b, b) >= used, "{bytes}");
            assert!(bucketed_bytes(5 * b + 1, b) >= used / 2, "{bytes}");
        }
    }

    #[test]
    fn bucketed_duplicates_equal_the_whole_sort() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for case in 0..8 {
            let n = [0, 1, 50, 3000, 9000, 20_000, 5, 7000][case];
            let step = if case % 2 == 0 { 0.5 } else { 1e-3 };
            let p: Vec<Vec3> = (0..n)
                .map(|_| {
                    let q = [0, 1, 2].map(|_| rng.random_range(-3..4) as f64 * step);
                    // Some zeros negative: -0.0 and 0.0 are the same position.
                    let neg = rng.random_bool(0.1);
                    q.map(|c| if neg && c == 0.0 { -0.0 } else { c })
                })
                .collect();
            let col = crate::data::Column::from(p.clone());
            let want = find_duplicates(&p);
            for bucket in [1, 37, 2048, 1 << 30]
                .into_iter()
                .filter(|&b| b > 1 || n < 100)
            {
                assert_eq!(
                    find_duplicates_bucketed(&col, bucket, &|_| ()),
                    want,
                    "case {case}, {bucket}"
                );
            }
        }
    }
}
