//! The `normals` stage tile by tile, for a cloud whose k-NN graph does not fit the memory
//! budget: the same normals, bit for bit, as the in-core path (tests), holding about five
//! bytes a point plus one tile.
//!
//! The passes, each over the mapped positions or over scratch files in `tiles.tmp` of the
//! stage directory (about 150 bytes of disk a point at their peak; removed at the end, on
//! an error, and when the stage starts again after a crash):
//!
//! 1. **Leaves.** A Morton grid of 2²¹ cells a side over the bounding cube. A count over
//!    its 128³ top cells, then over the children of the cells holding more than a quarter
//!    of a tile (three levels at a time, a pass each), gives *leaves*: aligned cubes in
//!    Morton order holding at most a quarter tile each (a cell at the finest level may hold
//!    more: only near-duplicates get there). Consecutive leaves make a *tile*.
//! 2. **Sorted copy.** Every point goes, with its input index, to its tile's region of a
//!    scratch file; each tile is then sorted by (Morton code, index) and appended to
//!    `pos.bin`/`idx.bin`. A point's place in that order is its *rank*; a leaf is a range
//!    of ranks.
//! 3. **k-NN and PCA, per tile.** The tile is loaded with the points of other tiles
//!    within a halo `h` of each leaf's points (`h` a high quantile of the k-th distance
//!    among the tile, sampled), in batches that load at most two tiles' worth. A point's k
//!    nearest among those, ties broken by input index as the in-core k-d tree breaks them,
//!    are certified when the ball of its k-th distance lies in its leaf's box. That
//!    distance bounds the true one from above, so a point that fails is found again among
//!    the points of the cube of that half-width around it, which holds all of its true
//!    neighbours; one whose cube would load more than a batch (a far outlier) is searched
//!    exactly, leaf by leaf in order of distance. The PCA of each neighbourhood is the
//!    in-core one. Unoriented normals and neighbour rows (as ranks) go to `nrm.bin` and
//!    `nbr.bin`; each normal with its index also goes to the region of its input-index
//!    range in `back.bin`.
//! 4. **Spanning forest, per tile** (MST orientation). The edges of the symmetric k-NN
//!    graph are those of the rows, each listed once (by the row of the smaller index when
//!    both list it), keyed as in-core by weight bits above `index·k + slot`. By the cycle
//!    property an edge between two points of one tile that is not in that tile's own
//!    minimum spanning forest is not in the global one, so each tile sends on its forest
//!    and its edges to other tiles, sorted: runs of `edges.bin`.
//! 5. **Kruskal with parity.** A merge of the runs feeds a union-find that keeps, per point,
//!    whether its orientation is opposite its root's (the sign of `n_i·n_j` along the tree
//!    path): 5 bytes a point. A pass in rank order finds each component's seed (largest z,
//!    lowest index), whose normal is turned to +z.
//! 6. **Back in input order.** Each input-index range of `back.bin` is loaded, oriented (the
//!    seed's sign times the parity, or toward the scanners) and appended to `normals.npy`.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;

use super::{covariance, edge_weight_of, orient_toward, smallest_eigenvector};
use crate::data::point_set::{dist2, dot, Vec3};
use crate::data::scratch::Appender;
use crate::data::{Aabb, Column};
use crate::error::{Error, IoContext, Result};
use crate::pipeline::progress::StageProgress;
use crate::spatial::KnnIndex;

/// Bits per axis of the Morton grid.
const BITS: u32 = 21;
/// Level of the first count (128³ cells).
const TOP: u32 = 7;
/// Levels added by each refining count.
const STEP: u32 = 3;

/// Heap bytes per point of a tile, at its largest phase (k-NN or the spanning forest), for
/// `k` neighbours: the tile's and its halo's positions, indices and ranks, two k-d trees
/// (the tile's and the tile with its halo), the neighbour rows, the normals and the local
/// forest's keys, with room for a halo half the tile's size.
fn tile_bytes_per_point(k: usize) -> u64 {
    192 + 18 * k as u64
}

/// Heap bytes per point outside the tiles: the parity union-find of the MST orientation
/// (a parent, a rank byte and a parity bit).
fn global_bytes_per_point(mst: bool) -> f64 {
    if mst {
        5.125
    } else {
        0.0
    }
}

/// Input-order ranges of the last pass, in tiles: a range holds 56 bytes a point, a tile
/// several hundred.
const BACK_TILES: usize = 4;

/// Fixed heap of the tiled path: the top-level count (8 MiB) and slack.
const FIXED_BYTES: u64 = 16 << 20;

/// Heap bytes of the tiled path for `n` points, `k` neighbours, tiles of `tile_points`:
/// the union-find (MST only), one tile with its halo (a last tile may be 5/4 of the
/// others), the region buffers of the two scattering passes, and [`FIXED_BYTES`].
pub(crate) fn bytes(n: usize, k: usize, mst: bool, tile_points: usize) -> u64 {
    // The seeds' maps: a component has at least k + 1 points; 80 bytes an entry in two maps.
    let seeds = if mst { (n / (k + 1)) as u64 * 80 } else { 0 };
    let regions =
        n.div_ceil(tile_points.max(1)) as u64 + n.div_ceil(BACK_TILES * tile_points.max(1)) as u64;
    (global_bytes_per_point(mst) * n as f64) as u64
        + tile_points as u64 * tile_bytes_per_point(k) * 5 / 4
        + regions * (REGION_BUFFER as u64 + 64)
        + seeds
        + FIXED_BYTES
}

/// What [`estimate`] found, for the report.
pub(crate) struct Tiled {
    pub flipped: usize,
    pub components: usize,
    pub disagree_with_input: Option<usize>,
}

/// How [`estimate`] orients.
pub(crate) enum Orient<'a> {
    Mst,
    Viewpoints {
        viewpoints: &'a [Vec3],
        point_view: Option<&'a [u32]>,
    },
}

/// Estimate and orient normals of `positions` (`k` neighbours) with tiles of about
/// `tile_points` points, writing them, in input order, to `out` (`.npy`). Scratch files
/// live in `scratch` (created, and removed when done or failed).
///
/// # Errors
/// I/O errors naming the file; [`Error::Corrupt`] when the positions change under the
/// passes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn estimate(
    out: &Path,
    scratch: &Path,
    positions: &Column<Vec3>,
    given: Option<&Column<Vec3>>,
    k: usize,
    orient: &Orient<'_>,
    tile_points: usize,
    share: u64,
    prog: &StageProgress,
) -> Result<Tiled> {
    if scratch.exists() {
        std::fs::remove_dir_all(scratch).at(scratch)?;
    }
    std::fs::create_dir_all(scratch).at(scratch)?;
    let result = run(
        out,
        scratch,
        positions,
        given,
        k,
        orient,
        tile_points,
        share,
        prog,
    );
    let cleaned = std::fs::remove_dir_all(scratch).at(scratch);
    let found = result?;
    cleaned?;
    Ok(found)
}

#[allow(clippy::too_many_arguments)]
fn run(
    out: &Path,
    scratch: &Path,
    positions: &Column<Vec3>,
    given: Option<&Column<Vec3>>,
    k: usize,
    orient: &Orient<'_>,
    tile_points: usize,
    share: u64,
    prog: &StageProgress,
) -> Result<Tiled> {
    let n = positions.len();
    assert!(
        n > k && k > 0,
        "the caller checks that there are more than k points"
    );
    let grid = Grid::new(&Aabb::of_column(positions).expect("a non-empty cloud"));
    let cap = tile_points.max(1) as u64;
    let leaves = build_leaves(positions, &grid, (cap / 4).max(1));
    let tiles = group_tiles(&leaves, cap);
    tracing::debug!(
        leaves = leaves.len(),
        tiles = tiles.len(),
        "tiled normal estimation"
    );
    let mst = matches!(orient, Orient::Mst);
    // A finest cell (2⁻²¹ of the box) is never split: many points there make a tile larger
    // than planned. Far outliers that stretch the box do that; so do many near-duplicates.
    let largest = tiles.iter().map(Tile::len).max().unwrap_or(0);
    if largest > tile_points + tile_points / 4 {
        let requested = bytes(n, k, mst, largest);
        tracing::warn!(
            largest,
            tile_points,
            "a cell of 1/2^21 of the cloud's box holds more points than a tile: far outliers \
             stretching the box, or near-duplicates?"
        );
        if requested > share {
            return Err(Error::Budget {
                stage: "normals".into(),
                requested,
                available: share,
            });
        }
    }
    let store = sort_into_tiles(scratch, positions, &grid, &leaves, &tiles)?;
    let bucket = BACK_TILES * tile_points.max(1);
    let back_path = scratch.join("back.bin");
    let mut back = Regions::create(
        &back_path,
        (0..n.div_ceil(bucket)).map(|b| ((n.min((b + 1) * bucket) - b * bucket) * 32) as u64),
    )?;
    let nrm_path = scratch.join("nrm.bin");
    let nbr_path = scratch.join("nbr.bin");
    {
        let mut nrm = Appender::create(&nrm_path)?;
        let mut nbr = if mst {
            Some(Appender::create(&nbr_path)?)
        } else {
            None
        };
        for t in &tiles {
            let found = neighbours_of_tile(&store, &grid, &leaves, t, k)?;
            let normals = found.normals;
            prog.inc(2 * normals.len() as u64);
            nrm.put(&normals)?;
            if let Some(nbr) = &mut nbr {
                nbr.put(&found.rows)?;
            }
            for (j, (&nv, &idx)) in normals.iter().zip(&found.idx).enumerate() {
                let rec = Back {
                    normal: nv,
                    idx,
                    rank: (t.ranks.start as usize + j) as u32,
                };
                back.push(idx as usize / bucket, bytemuck::bytes_of(&rec))?;
            }
        }
        nrm.finish()?;
        if let Some(nbr) = nbr {
            nbr.finish()?;
        }
    }
    let back = back.finish()?;
    let store = Store {
        nrm: Some(RankFile::open(nrm_path)?),
        nbr: if mst {
            Some(RankFile::open(nbr_path)?)
        } else {
            None
        },
        ..store
    };

    let mut parity = if mst {
        let edges = forest_runs(scratch, &store, &tiles, k, prog)?;
        let mut uf = ParityUnionFind::new(n);
        edges.merge(|e| {
            uf.union(e.a, e.b & !PARITY, e.b & PARITY != 0);
        })?;
        Some(uf)
    } else {
        None
    };
    let seeds = match &mut parity {
        Some(uf) => Some(component_seeds(&store, &tiles, uf)?),
        None => None,
    };

    // 6. Back in input order, a bucket at a time.
    let mut flipped = 0usize;
    let mut disagree = given.map(|_| 0usize);
    Column::<Vec3>::write_npy_with(out, n, |put| {
        for (b, range) in back.ranges.iter().enumerate() {
            let base = b * bucket;
            let len = (range.end - range.start) as usize / 32;
            let mut recs = vec![Back::zeroed(); len];
            read_at(&back.file, &back.path, range.start / 32, &mut recs)?;
            let mut normals = vec![[0.0; 3]; len];
            let mut ranks = vec![u32::MAX; len];
            for r in &recs {
                let at = (r.idx as usize).checked_sub(base).filter(|&a| a < len);
                let Some(at) = at.filter(|&a| ranks[a] == u32::MAX) else {
                    return Err(Error::corrupt(
                        &back.path,
                        format!("point {} out of place", r.idx),
                    ));
                };
                normals[at] = r.normal;
                ranks[at] = r.rank;
            }
            drop(recs);
            match (orient, &mut parity, &seeds) {
                (Orient::Mst, Some(uf), Some(seeds)) => {
                    for (nv, &rank) in normals.iter_mut().zip(&ranks) {
                        let (root, odd) = uf.find(rank);
                        let seed = seeds[&root];
                        if odd != seed.odd_flipped {
                            *nv = [-nv[0], -nv[1], -nv[2]];
                            flipped += 1;
                        }
                    }
                }
                (
                    Orient::Viewpoints {
                        viewpoints,
                        point_view,
                    },
                    _,
                    _,
                ) => {
                    let pts = &positions[base..base + len];
                    let pv = point_view.map(|pv| &pv[base..base + len]);
                    flipped += orient_toward(pts, &mut normals, viewpoints, pv);
                    positions.release(base, len);
                }
                _ => unreachable!("the forest exists under MST orientation"),
            }
            if let (Some(given), Some(count)) = (given, disagree.as_mut()) {
                *count += given[base..base + len]
                    .par_iter()
                    .zip(&normals)
                    .filter(|(g, nv)| dot(**g, **nv) < 0.0)
                    .count();
                given.release(base, len);
            }
            prog.inc(len as u64);
            put(&normals)?;
        }
        Ok(())
    })?;
    Ok(Tiled {
        flipped,
        components: seeds.map_or(0, |s| s.len()),
        disagree_with_input: disagree,
    })
}

// ---------------------------------------------------------------------------------------
// The grid and its leaves.

/// The Morton grid over the cloud's bounding cube.
#[derive(Debug, Clone, Copy)]
struct Grid {
    lo: Vec3,
    /// Finest cells per unit length.
    scale: f64,
    /// How much a cell's cube is widened, so that rounding never puts a point outside the
    /// cube of its own cell.
    pad: f64,
}

impl Grid {
    fn new(b: &Aabb) -> Grid {
        let ext = (0..3).map(|a| b.max[a] - b.min[a]).fold(0.0, f64::max);
        let side = if ext > 0.0 { ext } else { 1.0 };
        Grid {
            lo: b.min,
            scale: (1u64 << BITS) as f64 / side,
            pad: side * 1e-9,
        }
    }

    fn cell(&self, p: Vec3) -> [u64; 3] {
        let max = ((1u64 << BITS) - 1) as f64;
        let c = |a: usize| ((p[a] - self.lo[a]) * self.scale).floor().clamp(0.0, max) as u64;
        [c(0), c(1), c(2)]
    }

    fn code(&self, p: Vec3) -> u64 {
        let [x, y, z] = self.cell(p);
        spread(x) | spread(y) << 1 | spread(z) << 2
    }

    /// The cube of the cells whose codes share `code`'s first `level` bits per axis,
    /// widened by `pad`.
    fn cube(&self, code: u64, level: u32) -> Aabb {
        let shift = BITS - level;
        let size = (1u64 << shift) as f64 / self.scale;
        let mut b = Aabb {
            min: [0.0; 3],
            max: [0.0; 3],
        };
        for a in 0..3 {
            let c = (compact(code >> a) >> shift << shift) as f64;
            b.min[a] = self.lo[a] + c / self.scale - self.pad;
            b.max[a] = b.min[a] + size + 2.0 * self.pad;
        }
        b
    }

    /// The top-level cells that may hold a point of `b` (one cell of margin each way).
    fn top_cells(&self, b: &Aabb) -> [Range<u64>; 3] {
        let s = self.scale / (1u64 << (BITS - TOP)) as f64;
        let max = ((1u64 << TOP) - 1) as f64;
        let at = |v: f64, a: usize| ((v - self.lo[a]) * s).floor();
        let r = |a: usize| {
            let lo = (at(b.min[a], a) - 1.0).clamp(0.0, max) as u64;
            let hi = (at(b.max[a], a) + 1.0).clamp(0.0, max) as u64;
            lo..hi + 1
        };
        [r(0), r(1), r(2)]
    }
}

/// The low 21 bits of `x` spread to every third bit.
fn spread(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// The inverse of [`spread`]: every third bit of `x`, packed.
fn compact(x: u64) -> u64 {
    let mut x = x & 0x1249_2492_4924_9249;
    x = (x ^ (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x ^ (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x ^ (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x ^ (x >> 16)) & 0x001f_0000_0000_ffff;
    x = (x ^ (x >> 32)) & 0x1f_ffff;
    x
}

fn grow(b: &Aabb, h: f64) -> Aabb {
    Aabb {
        min: [b.min[0] - h, b.min[1] - h, b.min[2] - h],
        max: [b.max[0] + h, b.max[1] + h, b.max[2] + h],
    }
}

fn overlaps(a: &Aabb, b: &Aabb) -> bool {
    (0..3).all(|i| a.min[i] <= b.max[i] && b.min[i] <= a.max[i])
}

fn inside(p: Vec3, b: &Aabb) -> bool {
    (0..3).all(|i| b.min[i] <= p[i] && p[i] <= b.max[i])
}

/// Squared distance from `p` to the box `b` (0 inside).
fn box_dist2(p: Vec3, b: &Aabb) -> f64 {
    (0..3)
        .map(|i| {
            let d = (b.min[i] - p[i]).max(p[i] - b.max[i]).max(0.0);
            d * d
        })
        .sum()
}

/// An aligned cube of the grid, a range of ranks in the sorted copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Leaf {
    /// The code of its first finest cell.
    code: u64,
    level: u32,
    /// Its first rank.
    start: u64,
    count: u64,
}

impl Leaf {
    fn ranks(&self) -> Range<u64> {
        self.start..self.start + self.count
    }
}

/// The leaves of `positions`: cells of at most `cap` points (or of the finest level), in
/// Morton order, with their rank ranges.
fn build_leaves(positions: &Column<Vec3>, grid: &Grid, cap: u64) -> Vec<Leaf> {
    let top_shift = 3 * (BITS - TOP);
    let mut hist = vec![0u32; 1 << (3 * TOP)];
    positions.for_each_chunk(|_, chunk| {
        let cells: Vec<u32> = chunk
            .par_iter()
            .map(|&p| (grid.code(p) >> top_shift) as u32)
            .collect();
        for c in cells {
            hist[c as usize] += 1;
        }
    });
    let mut leaves = Vec::new();
    let mut over: Vec<u64> = Vec::new();
    for (c, &h) in hist.iter().enumerate() {
        if h == 0 {
            continue;
        }
        if u64::from(h) <= cap {
            leaves.push(Leaf {
                code: (c as u64) << top_shift,
                level: TOP,
                start: 0,
                count: u64::from(h),
            });
        } else {
            over.push(c as u64);
        }
    }
    drop(hist);
    let mut level = TOP;
    while !over.is_empty() {
        let next = (level + STEP).min(BITS);
        let fan_bits = 3 * (next - level);
        let fan = 1usize << fan_bits;
        let (shift, next_shift) = (3 * (BITS - level), 3 * (BITS - next));
        let mut counts = vec![0u64; over.len() * fan];
        positions.for_each_chunk(|_, chunk| {
            let hits: Vec<usize> = chunk
                .par_iter()
                .filter_map(|&p| {
                    let code = grid.code(p);
                    let o = over.binary_search(&(code >> shift)).ok()?;
                    Some(o * fan + ((code >> next_shift) as usize & (fan - 1)))
                })
                .collect();
            for h in hits {
                counts[h] += 1;
            }
        });
        let mut still = Vec::new();
        for (o, &prefix) in over.iter().enumerate() {
            for (child, &h) in counts[o * fan..(o + 1) * fan].iter().enumerate() {
                if h == 0 {
                    continue;
                }
                let sub = (prefix << fan_bits) | child as u64;
                if h <= cap || next == BITS {
                    leaves.push(Leaf {
                        code: sub << next_shift,
                        level: next,
                        start: 0,
                        count: h,
                    });
                } else {
                    still.push(sub);
                }
            }
        }
        over = still;
        level = next;
    }
    leaves.sort_unstable_by_key(|l| l.code);
    let mut start = 0;
    for l in &mut leaves {
        l.start = start;
        start += l.count;
    }
    leaves
}

/// A run of consecutive leaves.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Tile {
    leaves: Range<usize>,
    ranks: Range<u64>,
}

impl Tile {
    fn len(&self) -> usize {
        (self.ranks.end - self.ranks.start) as usize
    }
}

/// Consecutive leaves in tiles of at most `cap` points (a leaf above `cap` alone); a last
/// tile under a quarter of `cap` joins the one before.
fn group_tiles(leaves: &[Leaf], cap: u64) -> Vec<Tile> {
    let mut tiles: Vec<Tile> = Vec::new();
    let mut first = 0;
    let mut count = 0;
    for (i, l) in leaves.iter().enumerate() {
        if count > 0 && count + l.count > cap {
            tiles.push(Tile {
                leaves: first..i,
                ranks: leaves[first].start..l.start,
            });
            first = i;
            count = 0;
        }
        count += l.count;
    }
    if count > 0 {
        let end = leaves[first].start + count;
        match tiles.last_mut() {
            Some(last) if count < cap / 4 => {
                last.leaves.end = leaves.len();
                last.ranks.end = end;
            }
            _ => tiles.push(Tile {
                leaves: first..leaves.len(),
                ranks: leaves[first].start..end,
            }),
        }
    }
    tiles
}

/// Call `f` with every leaf whose cube meets `b`.
fn leaves_meeting(grid: &Grid, leaves: &[Leaf], b: &Aabb, mut f: impl FnMut(usize)) {
    let [xs, ys, zs] = grid.top_cells(b);
    let cells = (xs.end - xs.start) * (ys.end - ys.start) * (zs.end - zs.start);
    let mut visit = |range: Range<usize>| {
        for i in range {
            let l = &leaves[i];
            if overlaps(&grid.cube(l.code, l.level), b) {
                f(i);
            }
        }
    };
    if cells as usize > leaves.len() {
        visit(0..leaves.len());
        return;
    }
    let shift = 3 * (BITS - TOP);
    let mut tops: Vec<u64> = Vec::with_capacity(cells as usize);
    for x in xs {
        for y in ys.clone() {
            for z in zs.clone() {
                tops.push(spread(x) | spread(y) << 1 | spread(z) << 2);
            }
        }
    }
    tops.sort_unstable();
    for c in tops {
        let lo = leaves.partition_point(|l| l.code < c << shift);
        let hi = leaves.partition_point(|l| l.code < (c + 1) << shift);
        visit(lo..hi);
    }
}

// ---------------------------------------------------------------------------------------
// Scratch files.

/// A point on its way to its tile.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct Placed {
    code: u64,
    pos: Vec3,
    idx: u32,
    pad: u32,
}
// SAFETY: `repr(C)`, plain numbers, no padding (8 + 24 + 4 + 4 bytes).
unsafe impl Zeroable for Placed {}
unsafe impl Pod for Placed {}

/// A normal on its way back to input order.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct Back {
    normal: Vec3,
    idx: u32,
    rank: u32,
}
// SAFETY: `repr(C)`, plain numbers, no padding (24 + 4 + 4 bytes).
unsafe impl Zeroable for Back {}
unsafe impl Pod for Back {}

/// An edge of a spanning forest run: its key, its ends as ranks, and in `b`'s top bit
/// whether the ends' unoriented normals point apart.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct Edge {
    key: u64,
    a: u32,
    b: u32,
}
// SAFETY: `repr(C)`, plain numbers, no padding (8 + 4 + 4 bytes).
unsafe impl Zeroable for Edge {}
unsafe impl Pod for Edge {}

const PARITY: u32 = 1 << 31;

fn open(path: &Path) -> Result<File> {
    File::open(path).at(path)
}

/// Read `out.len()` elements of `T` from element `elem` of `f`.
fn read_at<T: Pod>(f: &File, path: &Path, elem: u64, out: &mut [T]) -> Result<()> {
    let mut f = f;
    f.seek(SeekFrom::Start(elem * std::mem::size_of::<T>() as u64))
        .at(path)?;
    f.read_exact(bytemuck::cast_slice_mut(out)).at(path)
}

/// A file cut into regions of known sizes, each filled front to back through its own
/// small buffer, through one file handle.
struct Regions {
    file: File,
    path: PathBuf,
    ranges: Vec<Range<u64>>,
    at: Vec<u64>,
    bufs: Vec<Vec<u8>>,
}

/// Bytes buffered per region before a write.
const REGION_BUFFER: usize = 32 << 10;

/// A filled [`Regions`] file, for reading.
struct Filled {
    file: File,
    path: PathBuf,
    ranges: Vec<Range<u64>>,
}

impl Regions {
    fn create(path: &Path, sizes: impl Iterator<Item = u64>) -> Result<Regions> {
        let mut ranges = Vec::new();
        let mut end = 0;
        for s in sizes {
            ranges.push(end..end + s);
            end += s;
        }
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .at(path)?;
        file.set_len(end).at(path)?;
        Ok(Regions {
            file,
            path: path.to_path_buf(),
            at: ranges.iter().map(|r| r.start).collect(),
            bufs: vec![Vec::new(); ranges.len()],
            ranges,
        })
    }

    fn push(&mut self, region: usize, bytes: &[u8]) -> Result<()> {
        self.bufs[region].extend_from_slice(bytes);
        if self.bufs[region].len() >= REGION_BUFFER {
            self.flush(region)?;
        }
        Ok(())
    }

    fn flush(&mut self, region: usize) -> Result<()> {
        let buf = &mut self.bufs[region];
        if buf.is_empty() {
            return Ok(());
        }
        let at = self.at[region];
        if at + buf.len() as u64 > self.ranges[region].end {
            return Err(Error::corrupt(
                &self.path,
                format!("region {region} overflows (the input changed under the passes?)"),
            ));
        }
        let mut f = &self.file;
        f.seek(SeekFrom::Start(at)).at(&self.path)?;
        f.write_all(buf).at(&self.path)?;
        self.at[region] += buf.len() as u64;
        buf.clear();
        Ok(())
    }

    fn finish(mut self) -> Result<Filled> {
        for r in 0..self.ranges.len() {
            self.flush(r)?;
            if self.at[r] != self.ranges[r].end {
                return Err(Error::corrupt(
                    &self.path,
                    format!("region {r} short of its size (the input changed under the passes?)"),
                ));
            }
        }
        Ok(Filled {
            file: self.file,
            path: self.path,
            ranges: self.ranges,
        })
    }
}

/// The sorted copy and what later passes add to it, all indexed by rank.
struct Store {
    pos: RankFile,
    idx: RankFile,
    nrm: Option<RankFile>,
    nbr: Option<RankFile>,
}

/// A scratch file of fixed-size records in rank order, open for reading.
struct RankFile {
    file: File,
    path: PathBuf,
}

impl RankFile {
    fn open(path: PathBuf) -> Result<RankFile> {
        Ok(RankFile {
            file: open(&path)?,
            path,
        })
    }

    /// Elements `first..first + len` of `T`.
    fn read<T: Pod>(&self, first: u64, len: usize) -> Result<Vec<T>> {
        let mut v = vec![T::zeroed(); len];
        read_at(&self.file, &self.path, first, &mut v)?;
        Ok(v)
    }
}

impl Store {
    fn positions(&self, ranks: Range<u64>) -> Result<Vec<Vec3>> {
        self.pos
            .read(ranks.start, (ranks.end - ranks.start) as usize)
    }

    fn indices(&self, ranks: Range<u64>) -> Result<Vec<u32>> {
        self.idx
            .read(ranks.start, (ranks.end - ranks.start) as usize)
    }

    fn normals(&self, ranks: Range<u64>) -> Result<Vec<Vec3>> {
        let f = self.nrm.as_ref().expect("normals written");
        f.read(ranks.start, (ranks.end - ranks.start) as usize)
    }

    fn rows(&self, ranks: Range<u64>, k: usize) -> Result<Vec<u32>> {
        let f = self.nbr.as_ref().expect("rows written");
        f.read(
            ranks.start * k as u64,
            (ranks.end - ranks.start) as usize * k,
        )
    }

    /// Call `f(rank, position, index)` on every point of `ranks`, a slice at a time.
    fn for_each(&self, ranks: Range<u64>, mut f: impl FnMut(u64, Vec3, u32)) -> Result<()> {
        const SLICE: u64 = 1 << 16;
        let mut at = ranks.start;
        while at < ranks.end {
            let end = (at + SLICE).min(ranks.end);
            let pos = self.positions(at..end)?;
            let idx = self.indices(at..end)?;
            for (o, (p, i)) in pos.into_iter().zip(idx).enumerate() {
                f(at + o as u64, p, i);
            }
            at = end;
        }
        Ok(())
    }
}

/// Passes 2: every point to its tile's region, then each tile sorted into `pos.bin` and
/// `idx.bin`.
fn sort_into_tiles(
    scratch: &Path,
    positions: &Column<Vec3>,
    grid: &Grid,
    leaves: &[Leaf],
    tiles: &[Tile],
) -> Result<Store> {
    let mut tile_of_leaf = vec![0u32; leaves.len()];
    for (t, tile) in tiles.iter().enumerate() {
        tile_of_leaf[tile.leaves.clone()].fill(t as u32);
    }
    let size = std::mem::size_of::<Placed>() as u64;
    let placed_path = scratch.join("placed.bin");
    let mut placed = Regions::create(&placed_path, tiles.iter().map(|t| t.len() as u64 * size))?;
    let mut err = None;
    positions.for_each_chunk(|start, chunk| {
        if err.is_some() {
            return;
        }
        let recs: Vec<(u32, Placed)> = chunk
            .par_iter()
            .enumerate()
            .map(|(o, &p)| {
                let code = grid.code(p);
                let leaf = leaves.partition_point(|l| l.code <= code) - 1;
                let rec = Placed {
                    code,
                    pos: p,
                    idx: (start + o) as u32,
                    pad: 0,
                };
                (tile_of_leaf[leaf], rec)
            })
            .collect();
        for (t, r) in recs {
            if let Err(e) = placed.push(t as usize, bytemuck::bytes_of(&r)) {
                err = Some(e);
                return;
            }
        }
    });
    if let Some(e) = err {
        return Err(e);
    }
    let placed = placed.finish()?;
    let pos_path = scratch.join("pos.bin");
    let idx_path = scratch.join("idx.bin");
    let mut pos_w = Appender::create(&pos_path)?;
    let mut idx_w = Appender::create(&idx_path)?;
    for t in tiles {
        let mut recs = vec![Placed::zeroed(); t.len()];
        read_at(&placed.file, &placed.path, t.ranks.start, &mut recs)?;
        recs.par_sort_unstable_by_key(|r| (r.code, r.idx));
        let pos: Vec<Vec3> = recs.iter().map(|r| r.pos).collect();
        let idx: Vec<u32> = recs.iter().map(|r| r.idx).collect();
        pos_w.put(&pos)?;
        idx_w.put(&idx)?;
    }
    pos_w.finish()?;
    idx_w.finish()?;
    drop(placed.file);
    std::fs::remove_file(&placed_path).at(&placed_path)?;
    Ok(Store {
        pos: RankFile::open(pos_path)?,
        idx: RankFile::open(idx_path)?,
        nrm: None,
        nbr: None,
    })
}

// ---------------------------------------------------------------------------------------
// Pass 3: neighbours.

/// A tile's points with their neighbours.
struct Found {
    idx: Vec<u32>,
    /// `len × k` neighbour ranks.
    rows: Vec<u32>,
    /// The unoriented PCA normals.
    normals: Vec<Vec3>,
}

/// Every how many points of a tile one is queried to size the halo.
const HALO_SAMPLE: usize = 16;

/// The halo is this quantile of the sampled k-th distances, times [`HALO_GROWTH`]: most
/// points are then certified in the first round.
const HALO_QUANTILE: f64 = 0.95;
const HALO_GROWTH: f64 = 1.25;

/// The exact k nearest other points (by distance, then input index) of every point of `t`,
/// and their PCA normals.
fn neighbours_of_tile(
    store: &Store,
    grid: &Grid,
    leaves: &[Leaf],
    t: &Tile,
    k: usize,
) -> Result<Found> {
    let pos = store.positions(t.ranks.clone())?;
    let idx = store.indices(t.ranks.clone())?;
    let len = pos.len();
    // The halo's width: a high quantile of the k-th distance among the tile, sampled.
    let h = if len > k {
        let own = KnnIndex::build(&pos);
        let mut d: Vec<f64> = (0..len)
            .into_par_iter()
            .step_by(HALO_SAMPLE)
            .filter_map(|j| {
                let hits = own.knn(pos[j], k + 1);
                hits.iter()
                    .filter(|h| h.0 as usize != j)
                    .nth(k - 1)
                    .map(|h| h.1.sqrt())
            })
            .collect();
        d.sort_unstable_by(f64::total_cmp);
        d.get(((d.len() as f64 * HALO_QUANTILE) as usize).min(d.len().saturating_sub(1)))
            .map_or(0.0, |&q| q * HALO_GROWTH)
    } else {
        0.0
    };
    let mut rows = vec![0u32; len * k];
    let mut normals = vec![[0.0; 3]; len];
    let tile = TileData {
        t,
        pos: &pos,
        idx: &idx,
        grid,
    };
    // A solve loads at most about this many points of other tiles (counted as whole leaves,
    // an upper bound).
    let load_cap = 2 * len as u64;
    // Round 1: each leaf's points with the points of other tiles within `h` of their box. A
    // leaf whose grown box would load more than a batch (a sparse leaf beside a dense
    // region) keeps its bare box: its points near the border go to round 2.
    let groups: Vec<(Group, Vec<usize>)> = leaves[t.leaves.clone()]
        .iter()
        .map(|l| {
            let r =
                (l.start - t.ranks.start) as usize..(l.start - t.ranks.start + l.count) as usize;
            let b = Aabb::of(&pos[r.clone()]).expect("leaves are not empty");
            let grown = grow(&b, h + grid.pad);
            let (met, load) = load_of(grid, leaves, t, &grown);
            let (bounds, met) = if load > load_cap {
                (grow(&b, grid.pad), Vec::new())
            } else {
                (grown, met)
            };
            let members = r.collect();
            (Group { bounds, members }, met)
        })
        .collect();
    // Points whose k nearest may reach out of their box, with a bound on their k-th distance.
    let mut alone = solve_in_batches(
        store,
        leaves,
        &tile,
        groups,
        k,
        &mut rows,
        &mut normals,
        load_cap,
    )?;
    // Round 2: those, each in the cube its bound gives, in batches; a point whose cube alone
    // would load more than a batch is searched leaf by leaf.
    alone.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    let mut cubes: Vec<(Group, Vec<usize>)> = Vec::new();
    let mut streamed: Vec<(usize, f64)> = Vec::new();
    for &(j, bound) in &alone {
        if !bound.is_finite() {
            streamed.push((j, bound));
            continue;
        }
        // Widened past the bound so that rounding cannot leave the ball outside the cube.
        let cube = grow(
            &Aabb {
                min: pos[j],
                max: pos[j],
            },
            bound * (1.0 + 1e-9) + grid.pad,
        );
        let (met, load) = load_of(grid, leaves, t, &cube);
        if load > load_cap {
            streamed.push((j, bound));
            continue;
        }
        cubes.push((
            Group {
                bounds: cube,
                members: vec![j],
            },
            met,
        ));
    }
    // The cube holds the ball of the bound, so none is left here; should rounding leave
    // one, the search below is exact too.
    streamed.extend(solve_in_batches(
        store,
        leaves,
        &tile,
        cubes,
        k,
        &mut rows,
        &mut normals,
        load_cap,
    )?);
    for &(j, bound) in &streamed {
        let me = t.ranks.start + j as u64;
        let found = search_alone(store, grid, leaves, pos[j], me, k, bound)?;
        for (s, &(rank, _)) in found.iter().enumerate() {
            rows[j * k + s] = rank;
        }
        normals[j] = smallest_eigenvector(covariance(pos[j], found.iter().map(|f| f.1)));
    }
    Ok(Found { idx, rows, normals })
}

/// The leaves of other tiles than `t` that meet `b`, and their points in all.
fn load_of(grid: &Grid, leaves: &[Leaf], t: &Tile, b: &Aabb) -> (Vec<usize>, u64) {
    let mut met = Vec::new();
    leaves_meeting(grid, leaves, b, |q| {
        if !t.leaves.contains(&q) {
            met.push(q);
        }
    });
    let load = met.iter().map(|&q| leaves[q].count).sum();
    (met, load)
}

/// [`solve`] the groups in batches whose loads (the points of the other tiles' leaves their
/// boxes meet, `met`) stay under `cap`; the members left, as `solve` returns them.
#[allow(clippy::too_many_arguments)]
fn solve_in_batches(
    store: &Store,
    leaves: &[Leaf],
    tile: &TileData<'_>,
    groups: Vec<(Group, Vec<usize>)>,
    k: usize,
    rows: &mut [u32],
    normals: &mut [Vec3],
    cap: u64,
) -> Result<Vec<(usize, f64)>> {
    let mut left = Vec::new();
    let mut batch: Vec<Group> = Vec::new();
    let mut seen: std::collections::HashSet<usize> = std::collections::HashSet::new();
    let mut load = 0u64;
    for (g, met) in groups {
        let extra: u64 = met
            .iter()
            .filter(|q| !seen.contains(q))
            .map(|&q| leaves[q].count)
            .sum();
        if !batch.is_empty() && load + extra > cap {
            left.extend(solve(store, leaves, tile, &batch, k, rows, normals)?);
            batch.clear();
            seen.clear();
            load = met.iter().map(|&q| leaves[q].count).sum();
        } else {
            load += extra;
        }
        seen.extend(met);
        batch.push(g);
    }
    left.extend(solve(store, leaves, tile, &batch, k, rows, normals)?);
    Ok(left)
}

/// Tile points and a box: every point within a member's k-th distance is, or may be, in it.
struct Group {
    bounds: Aabb,
    members: Vec<usize>,
}

/// A loaded tile.
struct TileData<'a> {
    t: &'a Tile,
    pos: &'a [Vec3],
    idx: &'a [u32],
    grid: &'a Grid,
}

/// Load every point, of the tile or of others, inside a group's box, and find the k
/// nearest of each group member among them. They are its true k nearest when the ball of
/// its k-th distance lies in its group's box: then its row (ranks) and normal are filled.
/// Returns the members for which that does not hold, with their k-th distance there (an
/// upper bound on the true one), or infinity when the box holds fewer than k others.
fn solve(
    store: &Store,
    leaves: &[Leaf],
    tile: &TileData<'_>,
    groups: &[Group],
    k: usize,
    rows: &mut [u32],
    normals: &mut [Vec3],
) -> Result<Vec<(usize, f64)>> {
    if groups.is_empty() {
        return Ok(Vec::new());
    }
    let (t, grid) = (tile.t, tile.grid);
    let mut wanted: HashMap<usize, Vec<usize>> = HashMap::new();
    for (gi, g) in groups.iter().enumerate() {
        leaves_meeting(grid, leaves, &g.bounds, |q| {
            wanted.entry(q).or_default().push(gi);
        });
    }
    let mut wanted: Vec<(usize, Vec<usize>)> = wanted.into_iter().collect();
    wanted.sort_unstable_by_key(|w| w.0);
    // (input index, rank, position) of the points loaded, in index order.
    let mut near: Vec<(u32, u32, Vec3)> = Vec::new();
    for (q, by) in &wanted {
        let keep = |p: &Vec3| by.iter().any(|&gi| inside(*p, &groups[gi].bounds));
        if t.leaves.contains(q) {
            let l = &leaves[*q];
            for r in l.ranks() {
                let j = (r - t.ranks.start) as usize;
                if keep(&tile.pos[j]) {
                    near.push((tile.idx[j], r as u32, tile.pos[j]));
                }
            }
        } else {
            store.for_each(leaves[*q].ranks(), |rank, p, i| {
                if keep(&p) {
                    near.push((i, rank as u32, p));
                }
            })?;
        }
    }
    drop(wanted);
    near.sort_unstable_by_key(|e| e.0);
    #[cfg(test)]
    LARGEST_SOLVE.with(|c| c.set(c.get().max(near.len())));
    let near_pos: Vec<Vec3> = near.iter().map(|e| e.2).collect();
    let mut local: HashMap<usize, u32> = HashMap::new();
    let members: Vec<(usize, usize)> = groups
        .iter()
        .enumerate()
        .flat_map(|(gi, g)| g.members.iter().map(move |&j| (gi, j)))
        .collect();
    let dense = members.len() * 2 > tile.pos.len();
    let mut local_dense = if dense {
        vec![u32::MAX; tile.pos.len()]
    } else {
        Vec::new()
    };
    for (at, e) in near.iter().enumerate() {
        if (t.ranks.start..t.ranks.end).contains(&u64::from(e.1)) {
            let j = e.1 as usize - t.ranks.start as usize;
            if dense {
                local_dense[j] = at as u32;
            } else {
                local.insert(j, at as u32);
            }
        }
    }
    let local_of = |j: usize| if dense { local_dense[j] } else { local[&j] };
    let index = KnnIndex::build(&near_pos);
    let mut got_rows = vec![0u32; members.len() * k];
    let mut got_normals = vec![[0.0; 3]; members.len()];
    let left: Vec<(usize, f64)> = got_rows
        .par_chunks_mut(k)
        .zip(got_normals.par_iter_mut())
        .zip(members.par_iter())
        .filter_map(|((row, normal), &(gi, j))| {
            let me = local_of(j);
            let p = tile.pos[j];
            let hits = index.knn(p, k + 1);
            let others: Vec<&(u32, f64)> = hits.iter().filter(|h| h.0 != me).take(k).collect();
            if others.len() < k {
                return Some((j, f64::INFINITY));
            }
            let reach = others[k - 1].1.sqrt() * (1.0 + 1e-9) + grid.pad;
            let b = &groups[gi].bounds;
            let room = (0..3)
                .map(|a| (p[a] - b.min[a]).min(b.max[a] - p[a]))
                .fold(f64::INFINITY, f64::min);
            if reach > room {
                return Some((j, reach));
            }
            for (slot, h) in row.iter_mut().zip(&others) {
                *slot = near[h.0 as usize].1;
            }
            *normal =
                smallest_eigenvector(covariance(p, others.iter().map(|h| near_pos[h.0 as usize])));
            None
        })
        .collect();
    drop(index);
    let mut is_left = std::collections::HashSet::with_capacity(left.len());
    is_left.extend(left.iter().map(|l| l.0));
    for (m, &(_, j)) in members.iter().enumerate() {
        if !is_left.contains(&j) {
            rows[j * k..(j + 1) * k].copy_from_slice(&got_rows[m * k..(m + 1) * k]);
            normals[j] = got_normals[m];
        }
    }
    Ok(left)
}

/// The k nearest other points of `p` (rank `me`), by distance then index, visiting leaves
/// in order of their distance from `p`; none farther than `bound` can be among them.
fn search_alone(
    store: &Store,
    grid: &Grid,
    leaves: &[Leaf],
    p: Vec3,
    me: u64,
    k: usize,
    bound: f64,
) -> Result<Vec<(u32, Vec3)>> {
    let mut order: Vec<(f64, usize)> = leaves
        .iter()
        .enumerate()
        .map(|(i, l)| (box_dist2(p, &grid.cube(l.code, l.level)), i))
        .filter(|(d, _)| !bound.is_finite() || *d <= bound * bound)
        .collect();
    order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    // (squared distance, input index, rank, position), sorted, at most k.
    let mut best: Vec<(f64, u32, u32, Vec3)> = Vec::with_capacity(k + 1);
    for (d, li) in order {
        if best.len() == k && d > best[k - 1].0 {
            break;
        }
        store.for_each(leaves[li].ranks(), |rank, q, i| {
            if rank == me {
                return;
            }
            let d2 = dist2(p, q);
            if best.len() == k && (d2, i) >= (best[k - 1].0, best[k - 1].1) {
                return;
            }
            let at = best.partition_point(|b| (b.0, b.1) < (d2, i));
            best.insert(at, (d2, i, rank as u32, q));
            best.truncate(k);
        })?;
    }
    assert_eq!(best.len(), k, "the cloud has more than k points");
    Ok(best.into_iter().map(|b| (b.2, b.3)).collect())
}

// ---------------------------------------------------------------------------------------
// Passes 4 and 5: the spanning forest, with parity.

/// The sorted runs of `edges.bin`.
struct Runs {
    file: File,
    path: PathBuf,
    runs: Vec<Range<u64>>,
}

impl Runs {
    /// Call `f` on every edge in key order.
    fn merge(&self, mut f: impl FnMut(&Edge)) -> Result<()> {
        use std::cmp::Reverse;
        use std::collections::BinaryHeap;
        const BLOCK: u64 = 4096;
        let mut bufs: Vec<(Vec<Edge>, usize, u64)> =
            self.runs.iter().map(|r| (Vec::new(), 0, r.start)).collect();
        let refill = |r: usize, bufs: &mut Vec<(Vec<Edge>, usize, u64)>| -> Result<bool> {
            let (buf, at, next) = &mut bufs[r];
            if *at < buf.len() {
                return Ok(true);
            }
            let end = (*next + BLOCK).min(self.runs[r].end);
            if *next >= end {
                return Ok(false);
            }
            buf.resize((end - *next) as usize, Edge::zeroed());
            read_at(&self.file, &self.path, *next, buf)?;
            *next = end;
            *at = 0;
            Ok(true)
        };
        let mut heap = BinaryHeap::new();
        for r in 0..self.runs.len() {
            if refill(r, &mut bufs)? {
                heap.push(Reverse((bufs[r].0[0].key, r)));
            }
        }
        while let Some(Reverse((_, r))) = heap.pop() {
            let e = bufs[r].0[bufs[r].1];
            f(&e);
            bufs[r].1 += 1;
            if refill(r, &mut bufs)? {
                heap.push(Reverse((bufs[r].0[bufs[r].1].key, r)));
            }
        }
        Ok(())
    }
}

/// Pass 4: per tile, its own minimum spanning forest and its edges to other tiles, sorted
/// by key, as runs of `edges.bin`.
fn forest_runs(
    scratch: &Path,
    store: &Store,
    tiles: &[Tile],
    k: usize,
    prog: &StageProgress,
) -> Result<Runs> {
    let path = scratch.join("edges.bin");
    let mut w = Appender::create(&path)?;
    let mut runs = Vec::new();
    let mut at = 0u64;
    for t in tiles {
        let edges = tile_edges(store, t, k)?;
        prog.inc(t.len() as u64);
        w.put(&edges)?;
        runs.push(at..at + edges.len() as u64);
        at += edges.len() as u64;
    }
    w.finish()?;
    Ok(Runs {
        file: open(&path)?,
        path,
        runs,
    })
}

/// The edges tile `t` sends on (see [`forest_runs`]), sorted by key.
fn tile_edges(store: &Store, t: &Tile, k: usize) -> Result<Vec<Edge>> {
    let ranks = t.ranks.clone();
    let len = t.len();
    let pos = store.positions(ranks.clone())?;
    let idx = store.indices(ranks.clone())?;
    let nrm = store.normals(ranks.clone())?;
    let rows = store.rows(ranks.clone(), k)?;
    // The other tiles' points the rows name, read in runs of consecutive ranks.
    let mut outer: Vec<u32> = rows
        .iter()
        .copied()
        .filter(|&r| !ranks.contains(&u64::from(r)))
        .collect();
    outer.par_sort_unstable();
    outer.dedup();
    let mut o_pos = Vec::with_capacity(outer.len());
    let mut o_idx = Vec::with_capacity(outer.len());
    let mut o_nrm = Vec::with_capacity(outer.len());
    let mut o_rows = Vec::with_capacity(outer.len() * k);
    // Ranks close together are read in one span (fewer, larger reads), keeping those named.
    const GAP: u32 = 64;
    let mut s = 0;
    while s < outer.len() {
        let mut e = s + 1;
        while e < outer.len() && outer[e] - outer[e - 1] <= GAP {
            e += 1;
        }
        let first = outer[s];
        let r = u64::from(first)..u64::from(outer[e - 1]) + 1;
        let (sp, si, sn, sr) = (
            store.positions(r.clone())?,
            store.indices(r.clone())?,
            store.normals(r.clone())?,
            store.rows(r, k)?,
        );
        for &rank in &outer[s..e] {
            let j = (rank - first) as usize;
            o_pos.push(sp[j]);
            o_idx.push(si[j]);
            o_nrm.push(sn[j]);
            o_rows.extend_from_slice(&sr[j * k..(j + 1) * k]);
        }
        s = e;
    }
    let at = |rank: u32| -> (Vec3, u32, Vec3, &[u32]) {
        if ranks.contains(&u64::from(rank)) {
            let j = rank as usize - ranks.start as usize;
            (pos[j], idx[j], nrm[j], &rows[j * k..(j + 1) * k])
        } else {
            let j = outer.binary_search(&rank).expect("read above");
            (o_pos[j], o_idx[j], o_nrm[j], &o_rows[j * k..(j + 1) * k])
        }
    };
    let mut listed: Vec<Edge> = (0..len)
        .into_par_iter()
        .flat_map_iter(|j| {
            let me = (ranks.start as usize + j) as u32;
            let i = idx[j];
            let row = &rows[j * k..(j + 1) * k];
            let at = &at;
            let (pos, nrm) = (&pos, &nrm);
            row.iter().enumerate().filter_map(move |(slot, &other)| {
                let (qp, qi, qn, qrow) = at(other);
                if qi < i && qrow.contains(&me) {
                    return None;
                }
                let w = edge_weight_of(pos[j], qp, nrm[j], qn);
                let w = if w > 0.0 { w as f32 } else { 0.0 };
                let key = (u64::from(w.to_bits()) << 32) | (u64::from(i) * k as u64 + slot as u64);
                let apart = if dot(nrm[j], qn) < 0.0 { PARITY } else { 0 };
                Some(Edge {
                    key,
                    a: me,
                    b: other | apart,
                })
            })
        })
        .collect();
    listed.par_sort_unstable_by_key(|e| e.key);
    // Kruskal inside the tile; edges to other tiles all go on.
    let base = ranks.start as u32;
    let mut uf = super::UnionFind::new(len);
    listed.retain(|e| {
        let b = e.b & !PARITY;
        !ranks.contains(&u64::from(b)) || uf.union(e.a - base, b - base)
    });
    Ok(listed)
}

/// Disjoint sets with union by rank and path halving that also keep whether each element's
/// orientation is opposite its root's.
struct ParityUnionFind {
    parent: Vec<u32>,
    rank: Vec<u8>,
    odd: Vec<u64>,
}

impl ParityUnionFind {
    fn new(n: usize) -> Self {
        ParityUnionFind {
            parent: (0..n as u32).collect(),
            rank: vec![0; n],
            odd: vec![0; n.div_ceil(64)],
        }
    }

    fn is_odd(&self, x: u32) -> bool {
        self.odd[x as usize / 64] >> (x % 64) & 1 == 1
    }

    fn set_odd(&mut self, x: u32, v: bool) {
        let (w, b) = (x as usize / 64, x % 64);
        self.odd[w] = (self.odd[w] & !(1 << b)) | (u64::from(v) << b);
    }

    /// The root of `x` and whether `x` is opposite it.
    fn find(&mut self, mut x: u32) -> (u32, bool) {
        let mut acc = false;
        loop {
            let p = self.parent[x as usize];
            if p == x {
                return (x, acc);
            }
            let g = self.parent[p as usize];
            if g != p {
                let v = self.is_odd(x) ^ self.is_odd(p);
                self.set_odd(x, v);
                self.parent[x as usize] = g;
            }
            acc ^= self.is_odd(x);
            x = self.parent[x as usize];
        }
    }

    /// Join the sets of `a` and `b`, `b` opposite `a` when `apart`; false when they were
    /// one set already.
    fn union(&mut self, a: u32, b: u32, apart: bool) -> bool {
        let ((ra, pa), (rb, pb)) = (self.find(a), self.find(b));
        if ra == rb {
            return false;
        }
        let rel = pa ^ pb ^ apart;
        let (hi, lo) = if self.rank[ra as usize] >= self.rank[rb as usize] {
            (ra, rb)
        } else {
            (rb, ra)
        };
        self.parent[lo as usize] = hi;
        self.set_odd(lo, rel);
        if self.rank[hi as usize] == self.rank[lo as usize] {
            self.rank[hi as usize] += 1;
        }
        true
    }
}

/// A component's seed.
#[derive(Debug, Clone, Copy)]
struct Seed {
    /// Whether a point opposite the root is flipped: the seed's parity, xor whether the
    /// seed's own normal is turned (it points down).
    odd_flipped: bool,
}

/// Pass 5b: each component's seed (largest z, lowest index on ties), keyed by its root.
fn component_seeds(
    store: &Store,
    tiles: &[Tile],
    uf: &mut ParityUnionFind,
) -> Result<HashMap<u32, Seed>> {
    let mut best: HashMap<u32, (f64, u32, u32)> = HashMap::new();
    for t in tiles {
        store.for_each(t.ranks.clone(), |rank, p, i| {
            let (root, _) = uf.find(rank as u32);
            let e = best.entry(root).or_insert((p[2], i, rank as u32));
            if p[2] > e.0 || (p[2] == e.0 && i < e.1) {
                *e = (p[2], i, rank as u32);
            }
        })?;
    }
    let mut seeds = HashMap::with_capacity(best.len());
    for (root, (_, _, rank)) in best {
        let (_, odd) = uf.find(rank);
        let down = store.normals(u64::from(rank)..u64::from(rank) + 1)?[0][2] < 0.0;
        seeds.insert(
            root,
            Seed {
                odd_flipped: odd ^ down,
            },
        );
    }
    Ok(seeds)
}

#[cfg(test)]
thread_local! {
    /// The most points one [`solve`] on this thread has loaded (tests).
    pub(super) static LARGEST_SOLVE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_and_compact_interleave_bits() {
        let slow = |x: u64| (0..21).fold(0u64, |acc, b| acc | ((x >> b) & 1) << (3 * b));
        for x in [0u64, 1, 2, 3, 0x1f_ffff, 0x15_5555, 123_456, 1 << 20] {
            assert_eq!(spread(x), slow(x), "{x:#x}");
            assert_eq!(compact(spread(x)), x);
            assert_eq!(compact(spread(x) << 1 >> 1), x);
        }
    }
}
