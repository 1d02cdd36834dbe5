//! Stage `sample`: the working set, by farthest point sampling (FPS).
//!
//! The kernel is quadratic in the number of points, so the paper downsamples its scans by
//! farthest point sampling (paper §6: "downsampled through farthest point sampling"), and a
//! job names the working-set size (docs/method.md §2). Results computed on the working
//! set are carried back to every input point through its nearest working point: this stage
//! also computes that map ([`WorkingSet::assign`]).
//!
//! **Exact FPS** ([`farthest_point_sample`]) picks, after a start point, always the point
//! farthest from all picks so far (lowest index on ties), and yields exactly the order of the
//! plain O(n·m) algorithm ([`brute_force_fps`]; proven equal in the tests). It keeps each
//! point's squared distance to its nearest pick. After picking `s`, only points closer to `s`
//! than their current distance change, and those all lie within the current covering radius
//! of `s` (`s` was the farthest point), so one radius query on a kd-tree finds them. The
//! maximum is kept in a tournament tree whose updates stop at the first node the lowered
//! point did not win (a lazy max-heap, the obvious alternative, spent 85% of the time
//! sifting its stale entries at 2M points). Each step touches about the points of the new
//! pick's Voronoi cell: O(n log m) updates in all instead of O(n·m).
//!
//! **Pre-binning** (clouds above `sample.prebin_above` points) is an *approximation*: the
//! cloud is cut into cubic voxels of a size chosen so that about `8·m` voxels are occupied,
//! each voxel is represented by its point nearest the voxel centre (lowest index on ties),
//! and exact FPS runs on the representatives. The picks are input points; every input point
//! lies in the voxel of a representative, so the covering radius over the whole cloud is at
//! most the representatives' FPS covering radius plus a voxel diagonal `√3·h`. In practice it
//! stays close to exact FPS (the tests hold it within 2× on a medium cloud). When binning
//! cannot produce more than `m` representatives, exact FPS runs on the whole cloud.
//!
//! **The carry-back** asks, for every input point in the file's order, for its nearest working
//! point through a [`CellNearest`] cache: cubes of the working spacing, each with the handful
//! of working points that can be nearest within it. It answers as the tree would (lowest index
//! on ties), three times faster on large clouds, and the answers go to `nearest_working.npy`
//! chunk by chunk rather than into an array as long as the cloud.
//!
//! The start point is drawn from the job seed (ChaCha8), so the working set depends only on
//! the points, the size and the seed.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::config::SampleConfig;
use crate::data::point_set::{dist2, Vec3};
use crate::data::{Aabb, Column};
use crate::error::Result;
use crate::spatial::{CellMap, CellNearest, KnnIndex};

/// The result of farthest point sampling.
#[derive(Debug, Clone, PartialEq)]
pub struct Fps {
    /// Picked indices, in pick order.
    pub order: Vec<u32>,
    /// `radii[k]`: the covering radius after `k + 1` picks, i.e. the largest distance from
    /// any point to its nearest pick. Non-increasing.
    pub radii: Vec<f64>,
}

/// A point's squared distance to its nearest pick, as a tournament entry: larger distance
/// wins, then lower index. Picked points and padding hold [`Candidate::OUT`].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    d2: f64,
    index: u32,
}

impl Candidate {
    /// Loses against every real candidate (distances are ≥ 0).
    const OUT: Candidate = Candidate {
        d2: -1.0,
        index: u32::MAX,
    };

    fn beats(self, other: Candidate) -> bool {
        self.d2 > other.d2 || (self.d2 == other.d2 && self.index < other.index)
    }
}

/// A tournament (winner) tree over the unpicked points: every node holds the best candidate
/// of its subtree, the root the farthest point. Distances only decrease, so an update can
/// stop climbing at the first node the point did not win: its ancestors cannot change.
/// Updates mostly end a level or two up, where a heap would sift and leave stale entries.
struct Tournament {
    /// Leaves start at `leaves`; node `v` has children `2v`, `2v + 1`; node 0 is unused.
    nodes: Vec<Candidate>,
    leaves: usize,
}

impl Tournament {
    fn new(dist: &[f64]) -> Tournament {
        let leaves = dist.len().next_power_of_two();
        let mut nodes = vec![Candidate::OUT; 2 * leaves];
        for (i, &d2) in dist.iter().enumerate() {
            nodes[leaves + i] = Candidate {
                d2,
                index: i as u32,
            };
        }
        for v in (1..leaves).rev() {
            nodes[v] = Self::winner(nodes[2 * v], nodes[2 * v + 1]);
        }
        Tournament { nodes, leaves }
    }

    fn winner(a: Candidate, b: Candidate) -> Candidate {
        if b.beats(a) {
            b
        } else {
            a
        }
    }

    /// The farthest unpicked point, if any.
    fn top(&self) -> Option<Candidate> {
        let c = self.nodes[1];
        (c.d2 >= 0.0).then_some(c)
    }

    /// Lower point `i`'s entry to `c` (its new distance, or [`Candidate::OUT`] when picked).
    fn lower(&mut self, i: u32, c: Candidate) {
        let mut v = self.leaves + i as usize;
        self.nodes[v] = c;
        while v > 1 {
            v /= 2;
            if self.nodes[v].index != i {
                break;
            }
            self.nodes[v] = Self::winner(self.nodes[2 * v], self.nodes[2 * v + 1]);
        }
    }
}

/// Exact farthest point sampling of `min(m, n)` points from `start`, ties broken by lowest
/// index; the same result as [`brute_force_fps`], in O(n log m) distance updates.
///
/// # Panics
/// When `start` is not a point index (and `m > 0`), or there are more than `u32::MAX` points.
pub fn farthest_point_sample(points: &[Vec3], m: usize, start: u32) -> Fps {
    let n = points.len();
    let m = m.min(n);
    if m == 0 {
        return Fps {
            order: Vec::new(),
            radii: Vec::new(),
        };
    }
    assert!(
        (start as usize) < n,
        "FPS start {start} is not one of the {n} points"
    );
    assert!(
        n < u32::MAX as usize,
        "FPS takes fewer than u32::MAX points"
    );
    let prog = crate::pipeline::progress::current();
    prog.set_total(m as u64, "picks");
    let index = KnnIndex::build(points);
    let p0 = points[start as usize];
    let mut dist: Vec<f64> = points.par_iter().map(|&p| dist2(p, p0)).collect();
    dist[start as usize] = 0.0;
    let mut tour = Tournament::new(&dist);
    tour.lower(start, Candidate::OUT);

    let mut order = Vec::with_capacity(m);
    let mut radii = Vec::with_capacity(m);
    order.push(start);
    prog.inc(1);
    loop {
        let top = tour.top();
        radii.push(top.map_or(0.0, |c| c.d2.sqrt()));
        if order.len() == m {
            break;
        }
        let s = top.expect("fewer picks than points leaves a candidate");
        prog.inc(1);
        order.push(s.index);
        dist[s.index as usize] = 0.0;
        tour.lower(s.index, Candidate::OUT);
        // Every point that gets closer lies within the covering radius (s.d2) of s.
        index.for_each_within(points[s.index as usize], s.d2, |j, d2| {
            if d2 < dist[j as usize] {
                dist[j as usize] = d2;
                tour.lower(j, Candidate { d2, index: j });
            }
        });
    }
    Fps { order, radii }
}

/// Plain O(n·m) farthest point sampling, the reference for [`farthest_point_sample`]: same
/// contract, same results.
///
/// # Panics
/// When `start` is not a point index (and `m > 0`).
pub fn brute_force_fps(points: &[Vec3], m: usize, start: u32) -> Fps {
    let n = points.len();
    let m = m.min(n);
    let mut order = Vec::with_capacity(m);
    let mut radii = Vec::with_capacity(m);
    if m == 0 {
        return Fps { order, radii };
    }
    assert!(
        (start as usize) < n,
        "FPS start {start} is not one of the {n} points"
    );
    let mut picked = vec![false; n];
    let mut dist = vec![f64::INFINITY; n];
    let mut s = start as usize;
    loop {
        order.push(s as u32);
        picked[s] = true;
        for (d, p) in dist.iter_mut().zip(points) {
            *d = d.min(dist2(*p, points[s]));
        }
        radii.push(dist.iter().fold(0.0f64, |a, &b| a.max(b)).sqrt());
        if order.len() == m {
            break;
        }
        let mut best: Option<usize> = None;
        for i in 0..n {
            if !picked[i] && best.is_none_or(|b| dist[i] > dist[b]) {
                best = Some(i);
            }
        }
        s = best.expect("fewer picks than points leaves a candidate");
    }
    Fps { order, radii }
}

/// For every point, the index of its nearest point of `working` (lowest index on ties),
/// written to `path` as a `.npy` column and mapped. Also returns the covering radius: the
/// largest distance from a point to its working point. One chunked pass over the cloud
/// (`Column::for_each_chunk`) through a [`CellNearest`] cache, each chunk's answers written as
/// they come, so that nothing as long as the cloud is held. Parallel; the result does not
/// depend on the thread count.
///
/// # Errors
/// I/O errors naming the file.
///
/// # Panics
/// When `working` is empty and `points` is not.
pub fn assign_nearest(
    points: &Column<Vec3>,
    working: &[Vec3],
    path: &Path,
) -> Result<(Column<u32>, f64)> {
    let index = KnnIndex::build(working);
    let cells = CellNearest::new(&index);
    let mut worst = 0.0f64;
    let (mut hits, mut nearest) = (Vec::new(), Vec::new());
    Column::<u32>::write_npy_with(path, points.len(), |put| {
        points.try_for_each_chunk(|_, chunk| {
            hits.clear();
            hits.par_extend(chunk.par_iter().map(|&p| cells.nearest(p)));
            nearest.clear();
            nearest.extend(hits.iter().map(|h| h.0));
            worst = hits.iter().fold(worst, |w, h| w.max(h.1));
            put(&nearest)
        })
    })?;
    Ok((Column::map_npy(path)?, worst.sqrt()))
}

/// The identity carry-back map of `n` points (every point is a working point), written to
/// `path` and mapped.
fn identity_map(n: usize, path: &Path) -> Result<Column<u32>> {
    const PART: usize = 1 << 16;
    Column::<u32>::write_npy_with(path, n, |put| {
        let mut part = Vec::with_capacity(PART.min(n));
        for start in (0..n).step_by(PART) {
            part.clear();
            part.extend(start as u32..(start + PART).min(n) as u32);
            put(&part)?;
        }
        Ok(())
    })?;
    Column::map_npy(path)
}

/// What the `sample` stage did, for the run report.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct SampleReport {
    /// Points in the input.
    pub input_points: usize,
    /// Points in the working set.
    pub working_points: usize,
    /// Voxel representatives FPS ran on, when the cloud was pre-binned.
    pub prebinned: Option<usize>,
    /// Largest distance from an input point to its nearest working point.
    pub covering_radius: f64,
}

/// The working set and the carry-back map.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct WorkingSet {
    /// Working points as indices into the input, ascending (input order).
    pub indices: Vec<u32>,
    /// For every input point, the position in `indices` of its nearest working point
    /// (lowest position on ties). Not in `working.bin`: it is `nearest_working.npy`, mapped
    /// once written (a column as long as the cloud).
    #[serde(skip)]
    pub assign: Column<u32>,
    /// What was done.
    pub report: SampleReport,
}

/// Choose the working set of `cfg.size` points (every point when the cloud is no larger)
/// by farthest point sampling from a start drawn from `seed`, pre-binning clouds above
/// `cfg.prebin_above` points, and map every input point to its nearest working point, the
/// map written to `map` (`nearest_working.npy`) and mapped.
///
/// # Errors
/// I/O errors naming the map's file.
pub fn choose(
    cfg: &SampleConfig,
    points: &Column<Vec3>,
    seed: u64,
    map: &Path,
) -> Result<WorkingSet> {
    let n = points.len();
    let m = cfg.size.max(1).min(n);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut indices, prebinned) = if m == n {
        ((0..n as u32).collect::<Vec<_>>(), None)
    } else if n > cfg.prebin_above {
        let reps = voxel_representatives(points, 8 * m);
        if reps.len() > m {
            let rep_points = points.gather(&reps);
            let start = rng.random_range(0..reps.len() as u64) as u32;
            let fps = farthest_point_sample(&rep_points, m, start);
            let picks = fps.order.iter().map(|&r| reps[r as usize]).collect();
            (picks, Some(reps.len()))
        } else {
            tracing::warn!(
                representatives = reps.len(),
                m,
                "voxel pre-binning gave too few representatives; exact FPS on the whole cloud"
            );
            (exact_picks(points, m, &mut rng), None)
        }
    } else {
        (exact_picks(points, m, &mut rng), None)
    };
    indices.sort_unstable();

    let working = points.gather(&indices);
    let (assign, covering_radius) = if m == n {
        (identity_map(n, map)?, 0.0)
    } else {
        assign_nearest(points, &working, map)?
    };
    let report = SampleReport {
        input_points: n,
        working_points: indices.len(),
        prebinned,
        covering_radius,
    };
    tracing::info!(?report, "working set chosen");
    Ok(WorkingSet {
        indices,
        assign,
        report,
    })
}

/// Peak bytes of [`farthest_point_sample`] on `n` points, `m` picks: the k-d tree, the
/// distances (8n), the tournament (two 16-byte entries per leaf, leaves = n rounded up to a
/// power of two) and the order and radii (12m).
fn fps_bytes(n: u64, m: u64) -> u64 {
    crate::stages::normals::KNN_INDEX_BYTES_PER_POINT * n
        + 8 * n
        + 32 * n.next_power_of_two()
        + 12 * m
}

/// A lower bound on the peak memory of [`run`] on `n` points (bytes), for the runner to
/// refuse a job whose memory budget is smaller. The input positions are a mapped column
/// (`data::column`), read chunk by chunk where the whole cloud is walked, so they count only
/// where a phase reads them at random. With `m = min(max(cfg.size, 1), n)`, the largest phase
/// of:
///
/// * `m = n`: the identity working set and map, `8n`;
/// * exact FPS: [`farthest_point_sample`] on the n points (`fps_bytes`:
///   `72n + 32·pow2(n) + 12m`), which reads the positions at random (`24n`);
/// * pre-binned (`n > cfg.prebin_above`): one chunk of voxel keys
///   ([`CHUNK_BYTES`](crate::data::column::CHUNK_BYTES) of positions make 16-byte keyed
///   entries) and the voxel tables, up to `VOXEL_CAP_FACTOR · 8m` keys at 48 bytes each
///   (a hash table's slack included), then FPS on `r` representatives and their copy
///   (`28r`), where `r` is taken as `min(n, 9m)` (the binning aims at `8m` within 10%);
/// * then the carry-back: the working points (24m), their k-d tree, each thread's cube cache
///   ([`CellNearest::cache_bytes`]) and one chunk's answers (16 bytes and 4 a point; the map
///   itself goes to its file chunk by chunk).
pub fn min_bytes(n: usize, cfg: &SampleConfig) -> u64 {
    let n = n as u64;
    let m = (cfg.size.max(1) as u64).min(n);
    if m == n {
        return 8 * n + 24 * n;
    }
    let picks = if n > cfg.prebin_above as u64 {
        let r = n.min(9 * m);
        let chunk = crate::data::column::CHUNK_BYTES as u64;
        let keys = n.min(VOXEL_CAP_FACTOR as u64 * 8 * m);
        (chunk + 48 * keys + 4 * r).max(28 * r + fps_bytes(r, m))
    } else {
        24 * n + fps_bytes(n, m)
    };
    let chunk_points = (crate::data::column::CHUNK_BYTES / 24) as u64;
    let carry = 4 * m
        + 24 * m
        + crate::stages::normals::KNN_INDEX_BYTES_PER_POINT * m
        + CellNearest::cache_bytes(m as usize, rayon::current_num_threads())
        + 20 * n.min(chunk_points);
    picks.max(carry)
}

/// Exact FPS of `m` points of the whole cloud from a seeded start.
fn exact_picks(points: &[Vec3], m: usize, rng: &mut ChaCha8Rng) -> Vec<u32> {
    let start = rng.random_range(0..points.len() as u64) as u32;
    farthest_point_sample(points, m, start).order
}

/// Cells per axis are capped so that a voxel key packs into 21 bits per axis.
const MAX_CELLS_PER_AXIS: u64 = (1 << 21) - 1;

/// One representative per occupied voxel (the point nearest the voxel centre, lowest index
/// on ties), ascending, for a voxel size chosen so that about `target` voxels are occupied.
///
/// One chunked pass: each chunk's points are keyed in parallel, then merged one by one into a
/// table of the voxels seen so far, keeping the smaller (distance, index). The smaller of two
/// does not depend on the order they come in, so the table ends as the whole cloud sorted by
/// (voxel, distance, index) would give, without holding the whole cloud's keys.
fn voxel_representatives(points: &Column<Vec3>, target: usize) -> Vec<u32> {
    let Some(bbox) = Aabb::of_column(points) else {
        return Vec::new();
    };
    let h = voxel_size(points, &bbox, target);
    let mut best: CellMap<(f64, u32)> = CellMap::default();
    let mut keyed: Vec<(u64, f64)> = Vec::new();
    points.for_each_chunk(|start, chunk| {
        chunk
            .par_iter()
            .map(|&p| {
                let (key, centre) = voxel_of(p, &bbox, h);
                (key, dist2(p, centre))
            })
            .collect_into_vec(&mut keyed);
        for (i, &(key, d)) in keyed.iter().enumerate() {
            let i = (start + i) as u32;
            best.entry(key)
                .and_modify(|b| {
                    if d.total_cmp(&b.0).then(i.cmp(&b.1)).is_lt() {
                        *b = (d, i);
                    }
                })
                .or_insert((d, i));
        }
    });
    let mut reps: Vec<u32> = best.into_values().map(|(_, i)| i).collect();
    reps.sort_unstable();
    reps
}

/// The voxel key of `p` and the voxel's centre, for cubic voxels of side `h` from the box
/// corner.
fn voxel_of(p: Vec3, bbox: &Aabb, h: f64) -> (u64, Vec3) {
    let mut key = 0u64;
    let mut centre = [0.0; 3];
    for a in 0..3 {
        let cell = (((p[a] - bbox.min[a]) / h).floor().max(0.0) as u64).min(MAX_CELLS_PER_AXIS);
        key = (key << 21) | cell;
        centre[a] = bbox.min[a] + (cell as f64 + 0.5) * h;
    }
    (key, centre)
}

/// The voxel search stops counting at this many times its target: a count that high only
/// says the voxels are far too small, and an exact one would hold a table as large as the
/// cloud. Where a guess overshoots that far (a cloud filling a volume rather than a
/// surface), the search steps from the capped count, so it can settle on another voxel size
/// than an uncapped count would: the one place the chunked sampling is not the whole-cloud
/// sort's bits. On surface scans the first guess lands near the target.
const VOXEL_CAP_FACTOR: usize = 16;

/// Number of occupied voxels of side `h`, counted up to `cap` (a count of `cap` means at
/// least `cap`). One chunked pass; each chunk's keys are computed in parallel, then added to
/// the set of keys seen.
fn occupied_voxels(points: &Column<Vec3>, bbox: &Aabb, h: f64, cap: usize) -> usize {
    let mut seen: CellMap<()> = CellMap::default();
    let mut keys: Vec<u64> = Vec::new();
    points.for_each_chunk(|_, chunk| {
        if seen.len() >= cap {
            return;
        }
        chunk
            .par_iter()
            .map(|&p| voxel_of(p, bbox, h).0)
            .collect_into_vec(&mut keys);
        seen.extend(keys.iter().map(|&k| (k, ())));
    });
    seen.len().min(cap)
}

/// A voxel side giving about `target` occupied voxels (within 10% when the cloud allows),
/// never fewer than `target / 8` when a finer grid reaches them. The count falls off with
/// the voxel size like `h^−D`, D the cloud's dimension (2 for a surface scan), so the search
/// steps in log h with a measured slope, starting from the box's surface area.
fn voxel_size(points: &Column<Vec3>, bbox: &Aabb, target: usize) -> f64 {
    let e = [
        bbox.max[0] - bbox.min[0],
        bbox.max[1] - bbox.min[1],
        bbox.max[2] - bbox.min[2],
    ];
    let extent = e[0].max(e[1]).max(e[2]);
    if extent <= 0.0 {
        return 1.0;
    }
    let min_h = extent / MAX_CELLS_PER_AXIS as f64;
    let area = 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0]);
    let target_f = target as f64;
    let mut h = (area.max(extent * extent) / target_f).sqrt().max(min_h);
    let cap = VOXEL_CAP_FACTOR.saturating_mul(target).max(1);
    let mut count = occupied_voxels(points, bbox, h, cap);
    let mut best = (h, count);
    let mut slope = 2.0;
    let is_better = |c: usize, b: usize| {
        // Prefer counts of at least the target over those below it, then closeness.
        let (cf, bf) = (c as f64, b as f64);
        let score = |x: f64| {
            if x >= target_f {
                x / target_f
            } else {
                4.0 * target_f / x.max(1.0)
            }
        };
        score(cf) < score(bf)
    };
    for _ in 0..16 {
        if (count as f64 - target_f).abs() <= 0.1 * target_f {
            break;
        }
        let next_h = (h * (count as f64 / target_f).powf(1.0 / slope)).max(min_h);
        if next_h == h {
            break;
        }
        let next = occupied_voxels(points, bbox, next_h, cap);
        let measured =
            -((next.max(1) as f64).ln() - (count.max(1) as f64).ln()) / (next_h.ln() - h.ln());
        if measured.is_finite() {
            slope = measured.clamp(0.5, 3.0);
        }
        h = next_h;
        count = next;
        if is_better(count, best.1) {
            best = (h, count);
        }
    }
    best.0
}

/// Magic of the stage's blob, `working.bin`.
const WORKING_MAGIC: [u8; 4] = *b"MSWS";

/// What the stage reads.
pub struct Inputs<'a> {
    /// The full cloud with its oriented normals.
    pub cloud: &'a crate::data::PointSet,
    /// The ground-truth part of every input point, for built-in shapes.
    pub truth: Option<&'a [u32]>,
    /// `[sample]`.
    pub cfg: &'a SampleConfig,
    /// `job.seed`.
    pub seed: u64,
}

/// [`choose`] the working set and write it: `working.bin`, the working cloud as
/// `working.ply`, and for NumPy each working point's input index and each input point's
/// working point (the carry-back map).
///
/// # Errors
/// I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> crate::error::Result<(WorkingSet, crate::pipeline::StageOutput)> {
    use crate::io::npy;
    let nearest = ctx.dir.join("nearest_working.npy");
    let ws = choose(x.cfg, &x.cloud.positions, x.seed, &nearest)?;
    let f = ctx.dir.join("working.bin");
    crate::data::blob::write_bincode(
        &f,
        WORKING_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
        &ws,
    )?;
    let ply = ctx.dir.join("working.ply");
    write_working_ply(&ply, x.cloud, &ws, x.truth)?;
    let index = ctx.dir.join("input_index.npy");
    npy::write(&index, &[ws.indices.len()], npy::Order::C, &ws.indices)?;
    let report = serde_json::to_value(&ws.report).expect("reports serialise");
    Ok((
        ws,
        crate::stages::files::outputs(vec![f, ply, index, nearest], report),
    ))
}

/// The working set of a finished run.
///
/// # Errors
/// Blob errors naming the file.
pub fn load(run: &std::path::Path) -> crate::error::Result<WorkingSet> {
    use crate::pipeline::graph::Stage;
    let mut ws: WorkingSet = crate::data::blob::read_bincode(
        &Stage::Sample.path(run, "working.bin"),
        WORKING_MAGIC,
        crate::pipeline::graph::STAGE_DATA_VERSION,
    )?;
    let f = Stage::Sample.path(run, "nearest_working.npy");
    ws.assign = Column::map_npy(&f)?;
    let (n, m) = (ws.report.input_points, ws.indices.len());
    let mut in_range = true;
    ws.assign
        .for_each_chunk(|_, c| in_range &= c.iter().all(|&a| (a as usize) < m));
    if ws.assign.len() != n || !in_range {
        return Err(crate::error::Error::corrupt(
            &f,
            format!("not a map of {n} input points to {m} working points"),
        ));
    }
    Ok(ws)
}

/// The working cloud with its normals (and ground-truth parts for demo shapes) as PLY.
fn write_working_ply(
    path: &std::path::Path,
    points: &crate::data::PointSet,
    ws: &WorkingSet,
    truth: Option<&[u32]>,
) -> crate::error::Result<()> {
    use crate::io::ply::{write_ply, PlyData};
    let sel = points.select(&ws.indices);
    let abs: Vec<_> = (0..sel.len()).map(|i| sel.absolute(i)).collect();
    let labels: Option<Vec<i32>> =
        truth.map(|t| ws.indices.iter().map(|&i| t[i as usize] as i32).collect());
    let mut data = PlyData {
        positions: &abs,
        double: crate::stages::files::needs_double(&sel),
        normals: sel.normals.as_deref(),
        scalars: vec![],
        ints: vec![],
        colors: None,
        faces: None,
        comments: vec!["medial-stream working set".to_string()],
        colors_of_first_int: None,
        origin: None,
        written: None,
    };
    // Each working point's index in the input cloud, to join the map's rows to the scan.
    let input_index: Vec<i32> = ws.indices.iter().map(|&i| i as i32).collect();
    data.ints
        .push(("input_index", crate::data::PerPoint::Each(&input_index)));
    if let Some(l) = labels.as_deref() {
        data.ints
            .push(("truth_part", crate::data::PerPoint::Each(l)));
    }
    write_ply(path, &data)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`choose`] with its carry-back map in a temporary file (mapped, so it outlives the
    /// directory).
    fn pick(cfg: &SampleConfig, points: &Column<Vec3>, seed: u64) -> WorkingSet {
        let dir = tempfile::tempdir().unwrap();
        choose(cfg, points, seed, &dir.path().join("nearest_working.npy")).unwrap()
    }
    use proptest::prelude::*;
    use rand::Rng;

    fn cloud(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|_| [rng.random(), rng.random(), rng.random::<f64>() * 0.1])
            .collect()
    }

    /// A surface-like cloud: points on a torus (R = 1, r = 0.3), unevenly dense.
    fn torus(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|_| {
                let u: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let v: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let w = 1.0 + 0.3 * v.cos();
                [w * u.cos(), w * u.sin(), 0.3 * v.sin()]
            })
            .collect()
    }

    /// The bound covers the arrays the stage builds on small clouds: FPS's distances and
    /// tournament, the pre-binning keys, and the representatives, whose count the bound
    /// assumes to be at most 9m.
    #[test]
    fn min_bytes_covers_the_main_allocations() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let pts = torus(&mut rng, 5000);
        let n = pts.len() as u64;
        let input = 24 * n;
        let tournament = Tournament::new(&vec![0.0; pts.len()]);
        let tour = std::mem::size_of_val(&tournament.nodes[..]) as u64;
        let dist = 8 * n;
        let exact = SampleConfig {
            size: 300,
            prebin_above: usize::MAX,
        };
        let got = min_bytes(pts.len(), &exact);
        assert!(got >= input + tour + dist, "{got}");
        assert!(got <= 3 * (input + tour + dist), "{got}");

        let binned = SampleConfig {
            size: 100,
            prebin_above: 1000,
        };
        let reps = voxel_representatives(&pts.clone().into(), 8 * binned.size).len() as u64;
        assert!(reps <= 9 * binned.size as u64, "{reps} representatives");
        // A chunk of keys, and a table entry per voxel (the table is smaller than the
        // cloud's keys here, so the whole cloud's keys bound it).
        let keyed = std::mem::size_of::<(u64, f64, u32)>() as u64 * n;
        let got = min_bytes(pts.len(), &binned);
        assert!(got >= keyed + 4 * reps, "{got}");
        let rep_tour = 32 * reps.next_power_of_two();
        assert!(got >= 28 * reps + rep_tour + 8 * reps, "{got}");

        let all = SampleConfig {
            size: 10_000,
            ..SampleConfig::default()
        };
        assert!(min_bytes(pts.len(), &all) >= input + 8 * n);
    }

    fn point_strategy() -> impl Strategy<Value = Vec<Vec3>> {
        prop_oneof![
            // Small integer grid: many exact ties and duplicates.
            prop::collection::vec(
                (0..4i32, 0..4i32, 0..2i32).prop_map(|(x, y, z)| [x as f64, y as f64, z as f64]),
                1..120
            ),
            prop::collection::vec(
                (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64).prop_map(|(x, y, z)| [x, y, z]),
                1..160
            ),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(160))]
        #[test]
        fn fast_fps_equals_brute_force(
            points in point_strategy(),
            m_frac in 0.0..1.2f64,
            start_frac in 0.0..1.0f64,
        ) {
            let n = points.len();
            let m = ((n as f64 * m_frac) as usize).max(1);
            let start = ((n as f64 * start_frac) as usize).min(n - 1) as u32;
            let fast = farthest_point_sample(&points, m, start);
            let slow = brute_force_fps(&points, m, start);
            prop_assert_eq!(&fast, &slow);
            prop_assert_eq!(fast.order.len(), m.min(n));
            prop_assert!(fast.radii.windows(2).all(|w| w[1] <= w[0]));
            let mut distinct = fast.order.clone();
            distinct.sort_unstable();
            distinct.dedup();
            prop_assert_eq!(distinct.len(), fast.order.len());
        }
    }

    #[test]
    fn fps_on_a_larger_cloud_equals_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let points = torus(&mut rng, 5000);
        let fast = farthest_point_sample(&points, 400, 17);
        let slow = brute_force_fps(&points, 400, 17);
        assert_eq!(fast, slow);
    }

    #[test]
    fn assign_nearest_matches_a_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let points: Vec<Vec3> = (0..500)
            .map(|_| {
                [
                    rng.random_range(0..6) as f64,
                    rng.random_range(0..6) as f64,
                    0.0,
                ]
            })
            .collect();
        let working: Vec<Vec3> = points.iter().step_by(7).copied().collect();
        let (got, radius) = {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("map.npy");
            assign_nearest(&points.clone().into(), &working, &path).unwrap()
        };
        let mut worst = 0.0f64;
        for (p, &a) in points.iter().zip(&got) {
            worst = worst.max(dist2(*p, working[a as usize]));
            let mut best = 0;
            for (j, w) in working.iter().enumerate() {
                if dist2(*p, *w) < dist2(*p, working[best]) {
                    best = j;
                }
            }
            assert_eq!(a as usize, best);
        }
        assert_eq!(radius, worst.sqrt());
    }

    fn check_working_set(ws: &WorkingSet, points: &[Vec3], m: usize) {
        assert_eq!(ws.indices.len(), m);
        assert!(
            ws.indices.windows(2).all(|w| w[0] < w[1]),
            "ascending, distinct"
        );
        assert_eq!(ws.assign.len(), points.len());
        let mut worst = 0.0f64;
        for (p, &a) in points.iter().zip(&ws.assign) {
            let d = dist2(*p, points[ws.indices[a as usize] as usize]);
            for &w in &ws.indices {
                assert!(d <= dist2(*p, points[w as usize]));
            }
            worst = worst.max(d);
        }
        assert_eq!(ws.report.covering_radius, worst.sqrt());
        assert_eq!(ws.report.working_points, m);
        assert_eq!(ws.report.input_points, points.len());
    }

    #[test]
    fn run_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let points: Column<Vec3> = cloud(&mut rng, 1500).into();
        let cfg = SampleConfig {
            size: 120,
            prebin_above: 1_000_000,
        };
        let ws = pick(&cfg, &points, 42);
        check_working_set(&ws, &points, 120);
        assert_eq!(ws.report.prebinned, None);
        // The covering radius is the FPS one, from the seeded start.
        let start = ChaCha8Rng::seed_from_u64(42).random_range(0..1500u64) as u32;
        let fps = brute_force_fps(&points, 120, start);
        let mut order = fps.order.clone();
        order.sort_unstable();
        assert_eq!(ws.indices, order);
        assert_eq!(ws.report.covering_radius, fps.radii[119]);
        // Same seed, same set; another seed, another start.
        assert_eq!(pick(&cfg, &points, 42), ws);
        assert_ne!(pick(&cfg, &points, 43).indices, ws.indices);
    }

    #[test]
    fn run_takes_everything_when_small() {
        let points = Column::from(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
        let ws = pick(&SampleConfig::default(), &points, 1);
        assert_eq!(ws.indices, vec![0, 1, 2]);
        assert_eq!(&ws.assign[..], &[0, 1, 2]);
        assert_eq!(ws.report.covering_radius, 0.0);
        let ws = pick(&SampleConfig::default(), &Column::default(), 1);
        assert!(ws.indices.is_empty() && ws.assign.is_empty());
    }

    #[test]
    fn prebinned_fps_covers_nearly_as_well_as_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let points: Column<Vec3> = torus(&mut rng, 30_000).into();
        let m = 300;
        let binned = pick(
            &SampleConfig {
                size: m,
                prebin_above: 10_000,
            },
            &points,
            5,
        );
        let exact = pick(
            &SampleConfig {
                size: m,
                prebin_above: usize::MAX,
            },
            &points,
            5,
        );
        let reps = binned.report.prebinned.expect("pre-binned");
        assert!(
            reps > m && (reps as f64) < 8.0 * m as f64 * 1.5,
            "{reps} representatives"
        );
        check_working_set(&binned, &points, m);
        let (rb, re) = (binned.report.covering_radius, exact.report.covering_radius);
        assert!(rb <= 2.0 * re, "prebinned {rb} vs exact {re}");
    }

    #[test]
    fn voxel_size_hits_the_target() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let points: Column<Vec3> = torus(&mut rng, 50_000).into();
        let bbox = Aabb::of(&points).unwrap();
        for target in [500, 4000, 20_000] {
            let h = voxel_size(&points, &bbox, target);
            let count = occupied_voxels(&points, &bbox, h, usize::MAX);
            let ratio = count as f64 / target as f64;
            assert!((0.9..=1.1).contains(&ratio), "target {target}: {count}");
        }
    }

    #[test]
    fn independent_of_thread_count() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let points: Column<Vec3> = torus(&mut rng, 20_000).into();
        let cfg = SampleConfig {
            size: 200,
            prebin_above: 5_000,
        };
        let go = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| pick(&cfg, &points, 9))
        };
        assert_eq!(go(1), go(3));
    }

    /// The whole cloud's voxel keys sorted at once: the plain version of the chunked passes.
    fn plain_representatives(points: &[Vec3], bbox: &Aabb, h: f64) -> Vec<u32> {
        let mut keyed: Vec<(u64, f64, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let (key, centre) = voxel_of(p, bbox, h);
                (key, dist2(p, centre), i as u32)
            })
            .collect();
        keyed.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut reps: Vec<u32> = keyed.chunk_by(|a, b| a.0 == b.0).map(|v| v[0].2).collect();
        reps.sort_unstable();
        reps
    }

    /// The chunked voxel passes (several chunks at these sizes: unit tests use 64 KiB
    /// chunks) against the whole cloud sorted at once, on clouds with many ties: points on a
    /// grid coincide, and grid points sit exactly on voxel borders and centres.
    #[test]
    fn chunked_voxel_passes_equal_a_whole_cloud_sort() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..6 {
            let n = [500, 2731, 9000, 12_000, 20_000, 7][case];
            let pts: Vec<Vec3> = (0..n)
                .map(|_| {
                    if case % 2 == 0 {
                        [0, 1, 2].map(|_| rng.random_range(0..9) as f64 * 0.25)
                    } else {
                        [rng.random(), rng.random(), rng.random::<f64>() * 0.2]
                    }
                })
                .collect();
            let col = Column::from(pts.clone());
            let bbox = Aabb::of(&pts).unwrap();
            assert_eq!(Aabb::of_column(&col), Some(bbox));
            for target in [20, 300, 4000] {
                let h = voxel_size(&col, &bbox, target);
                let plain = plain_representatives(&pts, &bbox, h);
                assert_eq!(
                    voxel_representatives(&col, target),
                    plain,
                    "case {case} {target}"
                );
                assert_eq!(occupied_voxels(&col, &bbox, h, usize::MAX), plain.len());
                let cap = plain.len() / 2;
                if cap > 0 {
                    assert_eq!(occupied_voxels(&col, &bbox, h, cap), cap);
                }
            }
        }
    }
}
