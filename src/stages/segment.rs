//! Stage `segment`: volumetric segmentation by k-means on the diffusion map (paper §5.1).
//!
//! k-means++ seeding, Lloyd iterations to a fixed point, `restarts` independent restarts
//! from one seeded stream, the lowest objective wins. Written by hand: the crates that offer
//! k-means clash with `sprs` or need nightly (`docs/dependencies.md`), and it is a hundred lines.
//!
//! Coordinates are optionally normalised first (`segment.normalize`, docs/method.md §7: the paper
//! says "normalise" without saying how; raw coordinates measured best on the hand).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cluster::{owner, Comm, Local};
use crate::config::Normalize;

/// The result of [`kmeans`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clustering {
    /// Cluster of every row.
    pub labels: Vec<u32>,
    /// Sum of squared distances of rows to their centre.
    pub objective: f64,
    /// Lloyd iterations of the winning restart.
    pub iterations: usize,
    /// Rows left out of the last k-means (members of parts too small to keep) and given the
    /// nearest kept part afterwards ([`cluster_map_on`]).
    pub trimmed: usize,
}

/// Normalise `rows × cols` row-major `data` in place.
pub fn normalize(data: &mut [f64], cols: usize, how: Normalize) {
    if cols == 0 {
        return;
    }
    match how {
        Normalize::None => {}
        Normalize::Unit => {
            for row in data.chunks_exact_mut(cols) {
                let n = row.iter().map(|v| v * v).sum::<f64>().sqrt();
                if n > 0.0 {
                    row.iter_mut().for_each(|v| *v /= n);
                }
            }
        }
        Normalize::Standardize => {
            let rows = data.len() / cols;
            for c in 0..cols {
                let mean = (0..rows).map(|r| data[r * cols + c]).sum::<f64>() / rows as f64;
                let var = (0..rows)
                    .map(|r| (data[r * cols + c] - mean).powi(2))
                    .sum::<f64>()
                    / rows as f64;
                let sd = var.sqrt();
                for r in 0..rows {
                    let v = &mut data[r * cols + c];
                    *v = if sd > 0.0 { (*v - mean) / sd } else { 0.0 };
                }
            }
        }
    }
}

/// Version of the segmentation method, part of the stage's fingerprint: a run directory made
/// by another method recomputes its labels. 2: parts below [`ClusterSpec::min_part`] are
/// left out and re-clustered (1 was plain k-means). 3: `segments.ply` coloured with the
/// pictures' palette ([`crate::render::part_colour`]). 4: columns that live on fewer rows
/// than the smallest part are left out ([`spread_columns`]).
pub const METHOD_VERSION: u32 = 4;

/// Rounds of [`cluster_map_on`]'s trimming at most: each round is one full k-means.
pub const MAX_TRIM_ROUNDS: usize = 6;

/// Rows [`cluster_map_on`] may leave out of k-means at most, as a fraction of all rows: past
/// it the last k-means keeps all its parts, small ones included.
pub const MAX_TRIM_FRACTION: f64 = 0.1;

/// How a diffusion map is clustered into parts: the settings of the segment stage, and of the
/// reconstruction's parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClusterSpec {
    /// Parts asked for.
    pub parts: usize,
    /// Normalisation of the coordinates before k-means.
    pub normalize: Normalize,
    /// k-means restarts.
    pub restarts: usize,
    /// Seed of the k-means++ draws.
    pub seed: u64,
    /// Smallest part, as a fraction of the mean part size `rows / parts`; 0 gives plain
    /// k-means.
    pub min_part: f64,
}

impl ClusterSpec {
    /// The smallest part in rows for `rows` rows: `⌈min_part · rows / parts⌉`.
    pub fn min_size(&self, rows: usize) -> usize {
        let k = self.parts.min(rows).max(1);
        (self.min_part * rows as f64 / k as f64).ceil() as usize
    }
}

/// k-means of a diffusion map (`rows × cols` row-major `data`) into `spec.parts` parts, in one
/// process: [`cluster_map_on`] with [`Local`].
///
/// # Panics
/// When `spec.parts == 0`, `cols == 0` or `data` is empty.
pub fn cluster_map(data: &[f64], cols: usize, spec: &ClusterSpec) -> Clustering {
    cluster_map_on(&Local, data, cols, spec)
}

/// The one clustering of the segment stage and of the reconstruction's parts
/// ([`crate::stages::reconstruct::parts::cluster_parts`]): the coordinates normalised as
/// `spec.normalize` says (on a copy), then k-means ([`kmeans_on`], restarts split over the
/// ranks of `comm`) with **trimming**.
///
/// Why trimming: a handful of points tied to the rest by a few weak kernel entries is a
/// nearly disconnected piece of the graph. Its eigenvalue is within 1e-7 of 1, so at t = 160
/// it keeps its whole weight, and its eigenvector lives on those few points, scaled by
/// `D^{-1/2}` of their small degrees: in diffusion coordinates they lie far from every other
/// point, and k-means spends a part on each such speck (on real single-view scans, parts of
/// 2–13 points out of 10 000). So after each k-means, the rows of every part smaller than
/// [`ClusterSpec::min_size`] are left out and k-means runs again on the rest, for at most
/// [`MAX_TRIM_ROUNDS`] rounds and [`MAX_TRIM_FRACTION`] of the rows; past those limits the
/// last k-means keeps all its parts, small ones included (a kernel graph in more pieces than
/// parts asked: merging them away collapsed a hand scan into one part). Every left-out row
/// finally joins the nearest centre of a kept part: a
/// speck's own coordinate adds the same amount to its distance from every centre, so the
/// nearest one is decided by the coordinates it shares with the rest.
///
/// Without a small part the result is [`kmeans_on`]'s, bit for bit. Labels are
/// `0..parts` with the k-means order of the kept parts; there are fewer parts than asked
/// only when k-means itself left one empty. The same clustering on every rank, equal to the
/// one-process result. Every rank must call it.
///
/// # Panics
/// As [`cluster_map`].
pub fn cluster_map_on(
    comm: &dyn Comm,
    data: &[f64],
    cols: usize,
    spec: &ClusterSpec,
) -> Clustering {
    assert!(spec.parts > 0 && cols > 0 && !data.is_empty());
    let rows = data.len() / cols;
    let min_size = spec.min_size(rows);
    // Coordinates that live on fewer rows than the smallest part can only separate a speck:
    // they are left out (below), then the rest normalised, on one copy.
    let spread = spread_columns(data, cols, min_size);
    let copy;
    let (data, cols) = if spread.len() == cols && spec.normalize == Normalize::None {
        (data, cols)
    } else {
        let mut sub: Vec<f64> = if spread.len() == cols {
            data.to_vec()
        } else {
            data.chunks_exact(cols)
                .flat_map(|row| spread.iter().map(move |&c| row[c]))
                .collect()
        };
        self::normalize(&mut sub, spread.len(), spec.normalize);
        copy = sub;
        (&copy[..], spread.len())
    };
    let k = spec.parts.min(rows);
    let max_left_out = (MAX_TRIM_FRACTION * rows as f64).floor() as usize;
    // Rows k-means sees this round, ascending.
    let mut active: Vec<usize> = (0..rows).collect();
    let mut round = 0;
    loop {
        round += 1;
        let c = if active.len() == rows {
            kmeans_on(comm, data, cols, k, spec.restarts, spec.seed)
        } else {
            let sub: Vec<f64> = active
                .iter()
                .flat_map(|&i| data[i * cols..(i + 1) * cols].iter().copied())
                .collect();
            kmeans_on(comm, &sub, cols, k, spec.restarts, spec.seed)
        };
        let mut sizes = vec![0usize; k];
        for &l in &c.labels {
            sizes[l as usize] += 1;
        }
        let small: Vec<bool> = sizes.iter().map(|&s| s < min_size).collect();
        if active.len() == rows && !small.iter().any(|&s| s) {
            return c;
        }
        let in_small: usize = sizes
            .iter()
            .zip(&small)
            .filter(|p| *p.1)
            .map(|p| *p.0)
            .sum();
        let left_out = rows - active.len();
        if in_small == 0 {
            return finish(data, cols, &active, &c, &small);
        }
        if round == MAX_TRIM_ROUNDS || left_out + in_small > max_left_out {
            // Out of budget: more specks than trimming may take (a graph in many pieces).
            // Keep every part rather than merge them away, so there are never fewer parts
            // than plain k-means gives; the stage warns about the small ones.
            return finish(data, cols, &active, &c, &vec![false; k]);
        }
        let keep: Vec<usize> = active
            .iter()
            .zip(&c.labels)
            .filter(|(_, &l)| !small[l as usize])
            .map(|(&i, _)| i)
            .collect();
        active = keep;
    }
}

/// The columns of `rows × cols` `data` spread over at least `min_size` rows: a column's
/// effective support `(Σ x²)² / Σ x⁴` (the number of rows it lives on: `m` for a column
/// equal on `m` rows and 0 elsewhere) is at least `min_size`. Every column when none is (so
/// that there is something to cluster) or when `min_size` ≤ 1.
///
/// Why: the eigenvectors of a nearly disconnected handful of points have eigenvalues within
/// 1e-7 of 1 and keep their whole weight at any diffusion time, and on a scan whose kernel
/// graph falls into more pieces than parts (the two-view hand: 323 pieces, 307 of them single
/// points) they are most of the leading columns; in them each handful lies far from
/// everything, and k-means spends a part on it. Left out, every row keeps the coordinates it
/// shares with the rest.
pub fn spread_columns(data: &[f64], cols: usize, min_size: usize) -> Vec<usize> {
    if min_size <= 1 || cols == 0 {
        return (0..cols).collect();
    }
    let mut s2 = vec![0.0; cols];
    let mut s4 = vec![0.0; cols];
    for row in data.chunks_exact(cols) {
        for (c, &x) in row.iter().enumerate() {
            let x2 = x * x;
            s2[c] += x2;
            s4[c] += x2 * x2;
        }
    }
    let kept: Vec<usize> = (0..cols)
        .filter(|&c| s4[c] > 0.0 && s2[c] * s2[c] / s4[c] >= min_size as f64)
        .collect();
    if kept.is_empty() {
        (0..cols).collect()
    } else {
        kept
    }
}

/// The end of [`cluster_map_on`]: the parts of `c` (a k-means of the `active` rows) that are
/// not `small` keep their members and are numbered in order; every other row joins the
/// nearest of their centres (ties: the lower part). The objective is recomputed over all
/// rows, in row order.
fn finish(
    data: &[f64],
    cols: usize,
    active: &[usize],
    c: &Clustering,
    small: &[bool],
) -> Clustering {
    let rows = data.len() / cols;
    let k = small.len();
    let mut sizes = vec![0usize; k];
    for &l in &c.labels {
        sizes[l as usize] += 1;
    }
    // Empty parts have no centre. A part must survive: with every part small, the largest
    // (lowest on ties) stays.
    let mut kept: Vec<bool> = (0..k).map(|p| !small[p] && sizes[p] > 0).collect();
    if !kept.iter().any(|&x| x) {
        let big = (0..k).max_by(|&a, &b| sizes[a].cmp(&sizes[b]).then(b.cmp(&a)));
        kept[big.expect("k > 0")] = true;
    }
    let mut new_id = vec![u32::MAX; k];
    let mut next = 0u32;
    for p in 0..k {
        if kept[p] {
            new_id[p] = next;
            next += 1;
        }
    }
    let parts = next as usize;
    let mut labels = vec![u32::MAX; rows];
    for (&i, &l) in active.iter().zip(&c.labels) {
        labels[i] = new_id[l as usize];
    }
    let (centres, _) = part_means(
        data,
        cols,
        parts,
        labels
            .iter()
            .enumerate()
            .filter(|(_, &l)| l != u32::MAX)
            .map(|(i, &l)| (i, l)),
    );
    let centre = |p: usize| &centres[p * cols..(p + 1) * cols];
    let trimmed = labels.iter().filter(|&&l| l == u32::MAX).count();
    labels.par_iter_mut().enumerate().for_each(|(i, l)| {
        if *l == u32::MAX {
            let r = &data[i * cols..(i + 1) * cols];
            let mut best = (0u32, d2(r, centre(0)));
            for p in 1..parts {
                let d = d2_within(r, centre(p), best.1);
                if d < best.1 {
                    best = (p as u32, d);
                }
            }
            *l = best.0;
        }
    });
    // The objective of the final partition: its parts' means over all their rows.
    let (means, _) = part_means(data, cols, parts, labels.iter().copied().enumerate());
    let objective = (0..rows)
        .map(|i| {
            let l = labels[i] as usize;
            d2(
                &data[i * cols..(i + 1) * cols],
                &means[l * cols..(l + 1) * cols],
            )
        })
        .sum();
    Clustering {
        labels,
        objective,
        iterations: c.iterations,
        trimmed,
    }
}

/// Minimum bytes [`cluster_map`] needs for `rows × cols` coordinates into `parts` clusters,
/// beyond the input itself: the copy of the spread columns, normalised (`8·rows·cols`;
/// needed when the map is normalised or a column is left out, which cannot be known before), the
/// copy of the rows a trimming round keeps (at most `8·rows·cols`), the active row list
/// (`8·rows`), the assignment buffer (`16·rows`), the labels of the current and the best
/// restart (`2 · 4·rows`), the k-means++ distances (`8·rows`) and the centres and sums
/// (`2 · 8·parts·cols`).
pub fn min_bytes(rows: usize, cols: usize, parts: usize) -> u64 {
    let (r, c, k) = (rows as u64, cols as u64, parts.min(rows) as u64);
    let copy = 8 * r * c;
    copy + 8 * r * c + 8 * r + 16 * r + 8 * r + 8 * r + 16 * k * c
}

fn d2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// `d2(a, b)` if it is at most `bound`, else some value `> bound` (the partial sum at which
/// the sum stopped). Summed in the same order as [`d2`], and floating-point addition of
/// non-negative terms never decreases a sum, so `d2_within(a, b, bound) <= bound` exactly
/// when `d2(a, b) <= bound`, and then the two are equal bit for bit: pruning with it changes
/// no result. Diffusion coordinates decay fast along the columns, so most far centres stop
/// after a few of them.
fn d2_within(a: &[f64], b: &[f64], bound: f64) -> f64 {
    let mut d = 0.0;
    for (x, y) in a.iter().zip(b) {
        d += (x - y) * (x - y);
        if d > bound {
            return d;
        }
    }
    d
}

/// k-means with k-means++ seeding on `rows × cols` row-major `data`; `restarts` runs from
/// one ChaCha8 stream seeded with `seed`, the lowest objective wins (ties: the earlier run).
///
/// # Panics
/// When `k == 0` or `data` is empty.
pub fn kmeans(data: &[f64], cols: usize, k: usize, restarts: usize, seed: u64) -> Clustering {
    kmeans_on(&Local, data, cols, k, restarts, seed)
}

/// [`kmeans`] with the restarts' Lloyd iterations split over the ranks of `comm` (restart `r`
/// on rank [`owner`]`(r, size)`): every rank draws every restart's k-means++ seeding from the
/// one seeded stream (cheap, and it keeps the stream identical), runs Lloyd on its own
/// restarts, the objectives are gathered and the winner's rank broadcasts its labels. Every
/// rank returns the same clustering, equal to [`kmeans`]'s for any number of ranks. Every
/// rank must call it.
///
/// # Panics
/// When `k == 0` or `data` is empty.
pub fn kmeans_on(
    comm: &dyn Comm,
    data: &[f64],
    cols: usize,
    k: usize,
    restarts: usize,
    seed: u64,
) -> Clustering {
    assert!(k > 0 && cols > 0 && !data.is_empty());
    let rows = data.len() / cols;
    let k = k.min(rows);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let restarts = restarts.max(1);
    let size = comm.size();
    if size == 1 {
        let mut best: Option<Clustering> = None;
        for _ in 0..restarts {
            let centres = seed_plus_plus(data, cols, k, &mut rng);
            let c = lloyd(data, cols, centres);
            if best.as_ref().is_none_or(|b| c.objective < b.objective) {
                best = Some(c);
            }
        }
        return best.expect("at least one restart");
    }
    let mut mine: Vec<(usize, Clustering)> = Vec::new();
    for r in 0..restarts {
        let centres = seed_plus_plus(data, cols, k, &mut rng);
        if owner(r, size) == comm.rank() {
            mine.push((r, lloyd(data, cols, centres)));
        }
    }
    let local: Vec<f64> = mine
        .iter()
        .flat_map(|(_, c)| [c.objective, c.iterations as f64])
        .collect();
    let summaries = crate::cluster::gather_owned(comm, &vec![2; restarts], local);
    // The earliest restart of the lowest objective, as the sequential loop picks it.
    let mut winner = 0;
    for (r, s) in summaries.iter().enumerate() {
        if s[0] < summaries[winner][0] {
            winner = r;
        }
    }
    let root = owner(winner, size);
    let mut bytes = match mine.iter().find(|(r, _)| *r == winner) {
        Some((_, c)) => c.labels.iter().flat_map(|l| l.to_le_bytes()).collect(),
        None => Vec::new(),
    };
    comm.broadcast_bytes(root, &mut bytes);
    Clustering {
        labels: bytes
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect(),
        objective: summaries[winner][0],
        iterations: summaries[winner][1] as usize,
        trimmed: 0,
    }
}

/// k-means++ (Arthur & Vassilvitskii 2007): each next centre drawn with probability
/// proportional to the squared distance to the nearest centre so far.
fn seed_plus_plus(data: &[f64], cols: usize, k: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let rows = data.len() / cols;
    let row = |i: usize| &data[i * cols..(i + 1) * cols];
    let first = rng.random_range(0..rows);
    let mut centres = row(first).to_vec();
    let mut nearest: Vec<f64> = (0..rows).map(|i| d2(row(i), row(first))).collect();
    while centres.len() / cols < k {
        let total: f64 = nearest.iter().sum();
        let pick = if total > 0.0 {
            let mut target = rng.random::<f64>() * total;
            let mut chosen = rows - 1;
            for (i, &w) in nearest.iter().enumerate() {
                if target < w {
                    chosen = i;
                    break;
                }
                target -= w;
            }
            chosen
        } else {
            rng.random_range(0..rows)
        };
        let c = row(pick).to_vec();
        for (i, n) in nearest.iter_mut().enumerate() {
            *n = n.min(d2_within(row(i), &c, *n));
        }
        centres.extend_from_slice(&c);
    }
    centres
}

/// Lloyd iterations until the labels stop changing. Empty clusters keep their centre.
fn lloyd(data: &[f64], cols: usize, mut centres: Vec<f64>) -> Clustering {
    let rows = data.len() / cols;
    let k = centres.len() / cols;
    let mut labels = vec![u32::MAX; rows];
    let mut iterations = 0;
    loop {
        iterations += 1;
        let new: Vec<(u32, f64)> = (0..rows)
            .into_par_iter()
            .map(|i| {
                let r = &data[i * cols..(i + 1) * cols];
                // Start from the previous centre: its distance is usually the smallest, so
                // the others stop early. Ties go to the lower index, as in a plain scan.
                let centre = |c: usize| &centres[c * cols..(c + 1) * cols];
                let start = if labels[i] == u32::MAX {
                    0
                } else {
                    labels[i] as usize
                };
                let mut best = (start as u32, d2(r, centre(start)));
                for c in 0..k {
                    if c == start {
                        continue;
                    }
                    let d = d2_within(r, centre(c), best.1);
                    if d < best.1 || (d == best.1 && (c as u32) < best.0) {
                        best = (c as u32, d);
                    }
                }
                best
            })
            .collect();
        let changed = new.iter().zip(&labels).any(|(n, l)| n.0 != *l);
        labels.iter_mut().zip(&new).for_each(|(l, n)| *l = n.0);
        let objective: f64 = new.iter().map(|n| n.1).sum();
        if !changed || iterations >= 300 {
            return Clustering {
                labels,
                objective,
                iterations,
                trimmed: 0,
            };
        }
        // An emptied part keeps its centre.
        let (means, counts) = part_means(data, cols, k, labels.iter().copied().enumerate());
        for c in 0..k {
            if counts[c] > 0 {
                centres[c * cols..(c + 1) * cols].copy_from_slice(&means[c * cols..(c + 1) * cols]);
            }
        }
    }
}

/// The mean of each of `k` parts over the `(row, part)` pairs given, summed in the order
/// given, and the parts' sizes; an empty part's mean is NaN.
fn part_means(
    data: &[f64],
    cols: usize,
    k: usize,
    members: impl Iterator<Item = (usize, u32)>,
) -> (Vec<f64>, Vec<usize>) {
    let mut sums = vec![0.0; k * cols];
    let mut counts = vec![0usize; k];
    for (i, l) in members {
        counts[l as usize] += 1;
        for j in 0..cols {
            sums[l as usize * cols + j] += data[i * cols + j];
        }
    }
    for p in 0..k {
        for j in 0..cols {
            sums[p * cols + j] /= counts[p] as f64;
        }
    }
    (sums, counts)
}

/// Adjusted Rand index of two labelings (Hubert & Arabie 1985): 1 for identical partitions,
/// about 0 for independent ones.
pub fn adjusted_rand_index(a: &[u32], b: &[u32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let n = a.len() as f64;
    let mut table = std::collections::HashMap::<(u32, u32), u64>::new();
    let mut ra = std::collections::HashMap::<u32, u64>::new();
    let mut rb = std::collections::HashMap::<u32, u64>::new();
    for (&x, &y) in a.iter().zip(b) {
        *table.entry((x, y)).or_default() += 1;
        *ra.entry(x).or_default() += 1;
        *rb.entry(y).or_default() += 1;
    }
    let c2 = |m: u64| (m as f64) * (m as f64 - 1.0) / 2.0;
    let index: f64 = table.values().map(|&m| c2(m)).sum();
    let sa: f64 = ra.values().map(|&m| c2(m)).sum();
    let sb: f64 = rb.values().map(|&m| c2(m)).sum();
    let expected = sa * sb / c2(n as u64);
    let max = 0.5 * (sa + sb);
    if (max - expected).abs() < f64::EPSILON {
        return 1.0;
    }
    (index - expected) / (max - expected)
}

/// The plain reference k-means, shared by the tests of the modules that cluster.
#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// The plain k-means the pruned one must equal: k-means++ and Lloyd with every distance
    /// in full, centres scanned in index order.
    pub(crate) fn kmeans_plain(
        data: &[f64],
        cols: usize,
        k: usize,
        restarts: usize,
        seed: u64,
    ) -> Clustering {
        let rows = data.len() / cols;
        let k = k.min(rows);
        let row = |i: usize| &data[i * cols..(i + 1) * cols];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut best: Option<Clustering> = None;
        for _ in 0..restarts.max(1) {
            let first = rng.random_range(0..rows);
            let mut centres = row(first).to_vec();
            let mut nearest: Vec<f64> = (0..rows).map(|i| d2(row(i), row(first))).collect();
            while centres.len() / cols < k {
                let total: f64 = nearest.iter().sum();
                let pick = if total > 0.0 {
                    let mut target = rng.random::<f64>() * total;
                    let mut chosen = rows - 1;
                    for (i, &w) in nearest.iter().enumerate() {
                        if target < w {
                            chosen = i;
                            break;
                        }
                        target -= w;
                    }
                    chosen
                } else {
                    rng.random_range(0..rows)
                };
                let c = row(pick).to_vec();
                for (i, n) in nearest.iter_mut().enumerate() {
                    *n = n.min(d2(row(i), &c));
                }
                centres.extend_from_slice(&c);
            }
            let mut labels = vec![u32::MAX; rows];
            let mut iterations = 0;
            let c = loop {
                iterations += 1;
                let new: Vec<(u32, f64)> = (0..rows)
                    .map(|i| {
                        let mut b = (0u32, f64::INFINITY);
                        for c in 0..k {
                            let d = d2(row(i), &centres[c * cols..(c + 1) * cols]);
                            if d < b.1 {
                                b = (c as u32, d);
                            }
                        }
                        b
                    })
                    .collect();
                let changed = new.iter().zip(&labels).any(|(n, l)| n.0 != *l);
                labels = new.iter().map(|n| n.0).collect();
                if !changed || iterations >= 300 {
                    break Clustering {
                        labels,
                        objective: new.iter().map(|n| n.1).sum(),
                        iterations,
                        trimmed: 0,
                    };
                }
                let mut sums = vec![0.0; k * cols];
                let mut counts = vec![0usize; k];
                for (i, &l) in labels.iter().enumerate() {
                    counts[l as usize] += 1;
                    for c in 0..cols {
                        sums[l as usize * cols + c] += data[i * cols + c];
                    }
                }
                for c in 0..k {
                    if counts[c] > 0 {
                        for j in 0..cols {
                            centres[c * cols + j] = sums[c * cols + j] / counts[c] as f64;
                        }
                    }
                }
            };
            if best.as_ref().is_none_or(|b| c.objective < b.objective) {
                best = Some(c);
            }
        }
        best.unwrap()
    }
}

/// Magic of the stage's blob, `labels.bin`.
const SEGMENT_MAGIC: [u8; 4] = *b"MSSG";

/// What the stage reads.
pub struct Inputs<'a> {
    /// The ingested cloud (its ground-truth parts, for built-in shapes).
    pub ing: &'a crate::stages::ingest::Ingested,
    /// The full cloud with its oriented normals.
    pub cloud: &'a crate::data::PointSet,
    /// The working set and its carry-back map.
    pub working: &'a crate::stages::sample::WorkingSet,
    /// The working points, in working order.
    pub working_points: &'a crate::data::PointSet,
    /// The diffusion map.
    pub map: &'a crate::stages::diffusion::DiffusionMap,
    /// `[segment]`.
    pub cfg: &'a crate::config::SegmentConfig,
    /// `job.seed`.
    pub seed: u64,
}

/// The parts: k-means of the diffusion map with its restarts split over the ranks of the
/// context (a collective: every rank calls it), then, on the root rank, the files: the labels
/// (`labels.bin`, per input point `labels.npy`, per working point `labels_working.npy`), the
/// cloud coloured by part (`segments.ply`) and its picture. The report gives the part sizes
/// and warns when a part is tiny.
///
/// # Errors
/// I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> crate::error::Result<(Clustering, crate::pipeline::StageOutput)> {
    let spec = ClusterSpec {
        parts: x.cfg.parts,
        normalize: x.cfg.normalize,
        restarts: x.cfg.restarts,
        seed: x.seed,
        min_part: x.cfg.min_part,
    };
    let c = cluster_map_on(ctx.comm().as_ref(), &x.map.data, x.map.cols, &spec);
    let out = if ctx.is_root() {
        write(ctx, x, &c)?
    } else {
        crate::pipeline::StageOutput::default()
    };
    Ok((c, out))
}

/// The root rank's files and report of [`run`].
fn write(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
    c: &Clustering,
) -> crate::error::Result<crate::pipeline::StageOutput> {
    use crate::io::npy;
    use crate::render;
    use crate::stages::files;
    let working_labels: Vec<i32> = c.labels.iter().map(|&l| l as i32).collect();
    let assign = &x.working.assign;
    // Every input point takes its working point's part: looked up as the files are written.
    let full = crate::data::PerPoint::Carried {
        values: &working_labels,
        assign,
    };
    let f = ctx.dir.join("labels.bin");
    crate::data::blob::write_bincode(
        &f,
        SEGMENT_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
        c,
    )?;
    let labels_full = ctx.dir.join("labels.npy");
    files::write_full_npy(&labels_full, &working_labels, assign)?;
    let labels_working = ctx.dir.join("labels_working.npy");
    npy::write(&labels_working, &[c.labels.len()], npy::Order::C, &c.labels)?;
    let img = render::points_sheet(
        &x.working_points.positions,
        x.working_points.normals.as_deref(),
        &render::label_colors(&c.labels),
        files::PREVIEW_PIXELS,
    );
    let png = ctx.dir.join("preview.png");
    render::write_png(&png, &img)?;
    let ply = ctx.dir.join("segments.ply");
    files::write_full_ply(
        &ply,
        x.cloud,
        vec![],
        vec![("label", full)],
        Some(|l| render::part_colour(l as u32)),
    )?;
    let ari = x.ing.truth.as_ref().map(|t| {
        let t_work: Vec<u32> = x.working.indices.iter().map(|&i| t[i as usize]).collect();
        adjusted_rand_index(&c.labels, &t_work)
    });
    // Part sizes over the working set and over the full cloud: what a user checks first, and
    // the smallest part is named when it is tiny.
    let count = c.labels.iter().map(|&l| l as usize + 1).max().unwrap_or(0);
    let mut sizes = vec![0usize; count];
    c.labels.iter().for_each(|&l| sizes[l as usize] += 1);
    let mut full_sizes = vec![0usize; count];
    assign.for_each_chunk(|_, chunk| {
        chunk
            .iter()
            .for_each(|&w| full_sizes[c.labels[w as usize] as usize] += 1)
    });
    if count < x.cfg.parts {
        tracing::warn!(
            "segment: {count} parts instead of {}: the others were too small \
             (segment.min_part = {})",
            x.cfg.parts,
            x.cfg.min_part
        );
    }
    let smallest = sizes.iter().copied().min().unwrap_or(0);
    if smallest * 50 < c.labels.len() {
        tracing::warn!(
            "segment: the smallest part holds {smallest} of {} working points (below 2%)",
            c.labels.len()
        );
    }
    let report = serde_json::json!({
        "parts": count,
        "parts_requested": x.cfg.parts,
        "part_sizes": sizes,
        "part_sizes_full": full_sizes,
        "trimmed": c.trimmed,
        "objective": c.objective,
        "iterations": c.iterations,
        "ari_vs_truth": ari,
    });
    Ok(files::outputs(
        vec![f, ply, png, labels_full, labels_working],
        report,
    ))
}

/// The parts of a finished run.
///
/// # Errors
/// Blob errors naming the file.
pub fn load(run: &std::path::Path) -> crate::error::Result<Clustering> {
    crate::data::blob::read_bincode(
        &crate::pipeline::graph::Stage::Segment.path(run, "labels.bin"),
        SEGMENT_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
    )
}

#[cfg(test)]
mod tests {
    use super::tests_support::kmeans_plain;
    use super::*;

    fn blobs(seed: u64, per: usize, centres: &[[f64; 2]], spread: f64) -> (Vec<f64>, Vec<u32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut data = vec![];
        let mut truth = vec![];
        for (c, ctr) in centres.iter().enumerate() {
            for _ in 0..per {
                data.push(ctr[0] + spread * (rng.random::<f64>() - 0.5));
                data.push(ctr[1] + spread * (rng.random::<f64>() - 0.5));
                truth.push(c as u32);
            }
        }
        (data, truth)
    }

    /// Plain reference objective: recompute from labels.
    fn objective(data: &[f64], cols: usize, labels: &[u32], k: usize) -> f64 {
        let mut total = 0.0;
        for c in 0..k as u32 {
            let members: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] == c).collect();
            if members.is_empty() {
                continue;
            }
            let mean: Vec<f64> = (0..cols)
                .map(|j| {
                    members.iter().map(|&i| data[i * cols + j]).sum::<f64>() / members.len() as f64
                })
                .collect();
            total += members
                .iter()
                .map(|&i| d2(&data[i * cols..(i + 1) * cols], &mean))
                .sum::<f64>();
        }
        total
    }

    /// Rows like a diffusion map's (column c scaled by 0.7^c), from `distinct` prototypes so
    /// that exact ties occur, with small grid-valued noise (more ties) or none.
    fn decaying(seed: u64, rows: usize, cols: usize, distinct: usize) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let protos: Vec<Vec<f64>> = (0..distinct)
            .map(|_| {
                (0..cols)
                    .map(|c| rng.random_range(-1.0..1.0) * 0.7f64.powi(c as i32))
                    .collect()
            })
            .collect();
        (0..rows)
            .flat_map(|_| {
                let p = &protos[rng.random_range(0..distinct)];
                let noisy = rng.random_bool(0.5);
                p.iter()
                    .map(|v| {
                        if noisy {
                            v + rng.random_range(-4..=4) as f64 / 64.0
                        } else {
                            *v
                        }
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        #[test]
        fn pruned_kmeans_equals_plain_kmeans_bit_for_bit(
            seed in 0u64..10_000, rows in 1usize..120, cols in 1usize..16, k in 1usize..12,
            distinct in 1usize..30, restarts in 1usize..4,
        ) {
            let data = decaying(seed, rows, cols, distinct);
            let got = kmeans(&data, cols, k, restarts, seed);
            let want = kmeans_plain(&data, cols, k, restarts, seed);
            proptest::prop_assert_eq!(&got.labels, &want.labels);
            proptest::prop_assert_eq!(got.objective.to_bits(), want.objective.to_bits());
            proptest::prop_assert_eq!(got.iterations, want.iterations);
        }
    }

    #[test]
    fn min_bytes_counts_the_copy_and_the_per_row_buffers() {
        let raw = min_bytes(10_000, 60, 24);
        assert!(raw >= 10_000 * (16 + 8 + 8) + 8 * 10_000 * 60);
        assert!(
            raw >= 2 * 8 * 10_000 * 60,
            "the column copy and the trimming copy"
        );
    }

    #[test]
    fn kmeans_split_over_ranks_equals_one_process() {
        let data = decaying(8, 200, 7, 25);
        for restarts in [1, 2, 5] {
            let want = kmeans(&data, 7, 6, restarts, 21);
            for size in 1..=3 {
                let runs = crate::cluster::threads::run_ranks(size, |c| {
                    let spec = ClusterSpec {
                        parts: 6,
                        normalize: Normalize::None,
                        restarts,
                        seed: 21,
                        min_part: 0.0,
                    };
                    cluster_map_on(c.as_ref(), &data, 7, &spec)
                });
                for got in runs {
                    assert_eq!(got.labels, want.labels);
                    assert_eq!(got.objective.to_bits(), want.objective.to_bits());
                    assert_eq!(got.iterations, want.iterations);
                }
            }
        }
    }

    #[test]
    fn cluster_map_is_normalise_then_kmeans() {
        let data = decaying(4, 90, 6, 20);
        for how in [Normalize::None, Normalize::Unit, Normalize::Standardize] {
            let mut copy = data.clone();
            normalize(&mut copy, 6, how);
            let spec = ClusterSpec {
                parts: 5,
                normalize: how,
                restarts: 3,
                seed: 9,
                min_part: 0.0,
            };
            assert_eq!(cluster_map(&data, 6, &spec), kmeans(&copy, 6, 5, 3, 9));
        }
    }

    #[test]
    fn separated_blobs_are_recovered_exactly() {
        let (data, truth) = blobs(
            3,
            50,
            &[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]],
            1.0,
        );
        let c = kmeans(&data, 2, 4, 5, 7);
        assert_eq!(adjusted_rand_index(&c.labels, &truth), 1.0);
        assert!((c.objective - objective(&data, 2, &c.labels, 4)).abs() < 1e-9);
    }

    #[test]
    fn more_restarts_never_worsen_the_objective_and_seed_fixes_result() {
        let (data, _) = blobs(
            5,
            40,
            &[[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0], [1.5, 1.5]],
            2.5,
        );
        let one = kmeans(&data, 2, 5, 1, 11);
        let many = kmeans(&data, 2, 5, 8, 11);
        assert!(many.objective <= one.objective + 1e-12);
        assert_eq!(kmeans(&data, 2, 5, 8, 11), many);
    }

    /// `blobs` plus `specks` groups of `speck` rows each, far from everything and from each
    /// other, as nearly disconnected rows lie in diffusion space.
    /// Four blobs of 60 rows in two coordinates and `specks` specks of `speck` rows, each
    /// speck next to blob `s % 4`. With `own_columns` every speck sits off in a coordinate of
    /// its own (as a nearly disconnected handful does in its eigenvector), equally far from
    /// every blob; else it sits far out in the shared coordinates, beyond its blob.
    fn blobs_with_specks(
        seed: u64,
        specks: usize,
        speck: usize,
        own_columns: bool,
    ) -> (Vec<f64>, Vec<u32>, usize) {
        let near = [[0.0, 0.0], [6.0, 0.0], [0.0, 6.0], [6.0, 6.0]];
        let (data, truth) = blobs(seed, 60, &near, 1.0);
        let blob_rows = truth.len();
        let extra = if own_columns { specks } else { 0 };
        let cols = 2 + extra;
        let mut out = vec![];
        for r in 0..blob_rows {
            out.extend_from_slice(&data[2 * r..2 * r + 2]);
            out.extend(std::iter::repeat_n(0.0, extra));
        }
        let mut truth = truth;
        for s in 0..specks {
            let c = near[s % 4];
            // Outward from the square's centre (3, 3), each speck at its own distance.
            let reach = if own_columns {
                0.0
            } else {
                (30.0 + 10.0 * (s / 4) as f64) / 18f64.sqrt()
            };
            for j in 0..speck {
                out.push(c[0] + (c[0] - 3.0) * reach + 0.01 * j as f64);
                out.push(c[1] + (c[1] - 3.0) * reach);
                out.extend((0..extra).map(|t| if t == s { 40.0 } else { 0.0 }));
                truth.push((s % 4) as u32);
            }
        }
        (out, truth, cols)
    }

    /// Rows per part of `labels` (parts `0..k`).
    fn part_sizes(labels: &[u32], k: usize) -> Vec<usize> {
        let mut sizes = vec![0; k];
        labels.iter().for_each(|&l| sizes[l as usize] += 1);
        sizes
    }

    /// The speck tests' plain k-means into four parts (no trimming), checked to spend two of
    /// them on the two 3-row specks of `data`; returns its spec.
    fn plain_spends_parts_on_specks(data: &[f64], cols: usize) -> ClusterSpec {
        let plain = ClusterSpec {
            parts: 4,
            normalize: Normalize::None,
            restarts: 5,
            seed: 7,
            min_part: 0.0,
        };
        let c = cluster_map(data, cols, &plain);
        let sizes = part_sizes(&c.labels, 4);
        assert!(sizes.contains(&3), "sizes {sizes:?}");
        plain
    }

    #[test]
    fn columns_on_a_speck_alone_are_left_out_and_the_speck_joins_its_neighbours() {
        let (data, truth, cols) = blobs_with_specks(3, 2, 3, true);
        assert_eq!(spread_columns(&data, cols, 61), vec![0, 1]);
        assert_eq!(spread_columns(&data, cols, 3), vec![0, 1, 2, 3]);
        assert_eq!(spread_columns(&data, cols, 1), vec![0, 1, 2, 3]);
        // Nothing spread that far: every column stays.
        assert_eq!(spread_columns(&data, cols, 10_000), vec![0, 1, 2, 3]);
        let plain = plain_spends_parts_on_specks(&data, cols);
        // Without their own columns the specks lie by their blobs: nothing to trim.
        let spec = ClusterSpec {
            min_part: 0.25,
            ..plain
        };
        let t = cluster_map(&data, cols, &spec);
        assert_eq!(t.trimmed, 0);
        assert_eq!(adjusted_rand_index(&t.labels, &truth), 1.0);
        let shared: Vec<f64> = data.chunks_exact(cols).flat_map(|r| [r[0], r[1]]).collect();
        assert_eq!(t, cluster_map(&shared, 2, &spec));
    }

    #[test]
    fn spread_columns_equal_a_plain_support_count() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..50 {
            let rows = rng.random_range(1..60);
            let cols = rng.random_range(1..8);
            // Columns that are 0 except on a random share of the rows.
            let data: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    if rng.random_bool(0.3) {
                        rng.random_range(-2.0..2.0)
                    } else {
                        0.0
                    }
                })
                .collect();
            let min_size = rng.random_range(0..30);
            let support = |c: usize| {
                let col: Vec<f64> = (0..rows).map(|r| data[r * cols + c]).collect();
                let s2: f64 = col.iter().map(|x| x * x).sum();
                let s4: f64 = col.iter().map(|x| x.powi(4)).sum();
                if s4 > 0.0 {
                    s2 * s2 / s4
                } else {
                    0.0
                }
            };
            let mut want: Vec<usize> = (0..cols)
                .filter(|&c| min_size <= 1 || support(c) >= min_size as f64)
                .collect();
            if want.is_empty() {
                want = (0..cols).collect();
            }
            assert_eq!(spread_columns(&data, cols, min_size), want);
        }
    }

    #[test]
    fn specks_get_no_part_of_their_own_and_join_their_nearest_part() {
        let (data, truth, cols) = blobs_with_specks(3, 2, 3, false);
        let rows = truth.len();
        let plain = plain_spends_parts_on_specks(&data, cols);
        let trimmed = ClusterSpec {
            min_part: 0.25,
            ..plain
        };
        let t = cluster_map(&data, cols, &trimmed);
        assert_eq!(t.trimmed, 6);
        assert_eq!(adjusted_rand_index(&t.labels, &truth), 1.0);
        let sizes = part_sizes(&t.labels, 4);
        assert!(
            sizes.iter().all(|&s| s >= trimmed.min_size(rows)),
            "{sizes:?}"
        );
        // The objective is that of the labels, over every row.
        assert!((t.objective - objective(&data, cols, &t.labels, 4)).abs() < 1e-9 * t.objective);
        // Same on several ranks.
        for size in 2..=3 {
            for got in crate::cluster::threads::run_ranks(size, |c| {
                cluster_map_on(c.as_ref(), &data, cols, &trimmed)
            }) {
                assert_eq!(got, t);
            }
        }
    }

    #[test]
    fn without_small_parts_trimming_changes_nothing() {
        let (data, _) = blobs(
            5,
            40,
            &[[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]],
            1.0,
        );
        let spec = ClusterSpec {
            parts: 4,
            normalize: Normalize::None,
            restarts: 4,
            seed: 2,
            min_part: 0.5,
        };
        assert_eq!(cluster_map(&data, 2, &spec), kmeans(&data, 2, 4, 4, 2));
    }

    #[test]
    fn past_the_trim_limit_every_part_is_kept() {
        // Twelve specks of 3 rows in 276: leaving all out would exceed MAX_TRIM_FRACTION
        // (36 > 27), so the last k-means keeps its parts, small ones too: never fewer parts
        // than plain k-means.
        let (data, _, cols) = blobs_with_specks(9, 12, 3, false);
        let rows = data.len() / cols;
        let spec = ClusterSpec {
            parts: 8,
            normalize: Normalize::None,
            restarts: 3,
            seed: 4,
            min_part: 0.5,
        };
        let c = cluster_map(&data, cols, &spec);
        let plain = cluster_map(
            &data,
            cols,
            &ClusterSpec {
                min_part: 0.0,
                ..spec
            },
        );
        let count = |l: &[u32]| l.iter().collect::<std::collections::BTreeSet<_>>().len();
        assert_eq!(count(&c.labels), count(&plain.labels));
        assert_eq!(count(&c.labels), 8);
        assert!(c.trimmed as f64 <= MAX_TRIM_FRACTION * rows as f64);
        let sizes = part_sizes(&c.labels, 8);
        assert!(sizes.iter().any(|&s| s < spec.min_size(rows)), "{sizes:?}");
    }

    #[test]
    fn ari_reference_values() {
        assert_eq!(adjusted_rand_index(&[0, 0, 1, 1], &[5, 5, 9, 9]), 1.0);
        // Classic example: ARI of these two partitions is 0.24242424...
        let a = [0, 0, 0, 1, 1, 1];
        let b = [0, 0, 1, 1, 2, 2];
        assert!((adjusted_rand_index(&a, &b) - 0.242_424_242_424_242_4).abs() < 1e-12);
    }

    #[test]
    fn normalisations() {
        let mut d = vec![3.0, 4.0, 0.0, 2.0];
        normalize(&mut d, 2, Normalize::Unit);
        assert_eq!(d, vec![0.6, 0.8, 0.0, 1.0]);
        let mut d = vec![1.0, 5.0, 3.0, 5.0];
        normalize(&mut d, 2, Normalize::Standardize);
        assert_eq!(d, vec![-1.0, 0.0, 1.0, 0.0]);
    }
}
