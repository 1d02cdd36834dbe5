//! Point-cloud input and output: the readers that feed stage `ingest` and the PLY writer every
//! stage uses for its outputs (results as PLY properties that CloudCompare and
//! MeshLab show).
//!
//! [`read_cloud`] picks a reader by file extension (case-insensitive):
//!
//! | extension | reader | normals | extra |
//! |---|---|---|---|
//! | `.ply` | [`ply`]: ascii, binary little/big endian; memory-mapped, parallel decode | `nx ny nz` | other vertex properties as [`Cloud::scalars`] |
//! | `.xyz` `.pts` `.txt` `.csv` | [`text`]: `x y z [nx ny nz]` per line | columns 4–6 | `.pts` intensity |
//! | `.las` `.laz` | [`las`] | none | |
//! | `.e57` | [`e57`]: every scan, transformed by its pose | none | [`Cloud::viewpoints`], [`Cloud::point_view`] |
//!
//! Every reader runs the same checks ([`validate`]): no NaN or infinite coordinates, no NaN or
//! zero-length normals, at least one point, and a body that holds exactly what the header
//! declares. Normals are normalised to unit length; positions are recentred with
//! [`PointSet::from_absolute`] (the medial kernel's moment sums need coordinates near the
//! origin, see `data::point_set`).
//!
//! Stage `ingest` reads binary PLY, LAS/LAZ, text and E57 a block at a time instead
//! (`io::stream`), never holding the cloud.

pub mod atomic;
pub mod e57;
pub mod las;
pub mod mtx;
pub mod npy;
pub mod npz;
pub mod ply;
pub(crate) mod stream;
pub mod text;
pub mod validate;

#[cfg(test)]
mod fuzz;

use std::fs::File;
use std::io::Read;
use std::ops::Deref;
use std::path::Path;

use memmap2::Mmap;
use rayon::prelude::*;

use crate::data::point_set::sub;
use crate::data::{Aabb, PointSet, Vec3};
use crate::error::{Error, IoContext, Result};

pub use ply::{write_ply, PlyData};
pub use validate::find_duplicates;

/// A point cloud as read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct Cloud {
    /// The points, recentred exactly as [`PointSet::from_absolute`] does; normals normalised
    /// to unit length when the file has them.
    pub points: PointSet,
    /// Scanner positions in absolute coordinates (the pose translations of an E57 file's
    /// scans); empty for formats without them.
    pub viewpoints: Vec<Vec3>,
    /// Per point: the index into [`Cloud::viewpoints`] of the scan it came from (E57 only).
    pub point_view: Option<Vec<u32>>,
    /// Extra per-vertex numeric properties (PLY, and `.pts` intensity) by property name, as
    /// `f32`, in file order.
    pub scalars: Vec<(String, Vec<f32>)>,
    /// What the file is and holds.
    pub info: CloudInfo,
}

/// A summary of a point-cloud file, for the `info` subcommand and for run reports.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudInfo {
    /// The format and encoding, e.g. `PLY binary_little_endian`, `LAZ 1.4 point format 3`.
    pub format: String,
    /// Number of points read.
    pub count: usize,
    /// Whether the file carries normals.
    pub has_normals: bool,
    /// Bounding box in the file's (absolute) coordinates.
    pub bbox: Option<Aabb>,
    /// Per-point property names as the file declares them, in file order.
    pub properties: Vec<String>,
    /// The PLY header text, `ply` through `end_header`; `None` for other formats.
    pub header: Option<String>,
}

/// What a reader hands back before the common finishing steps: positions in absolute
/// coordinates, already validated (finite, unit normals, non-empty).
#[derive(Debug, Default)]
pub(crate) struct Loaded {
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub viewpoints: Vec<Vec3>,
    pub point_view: Option<Vec<u32>>,
    pub scalars: Vec<(String, Vec<f32>)>,
    pub format: String,
    pub properties: Vec<String>,
    pub header: Option<String>,
    /// `Some(b)` when the reader has already recentred `positions` on the centre of `b`, the
    /// bounding box of the absolute positions (the PLY fast path); `None`: absolute.
    pub frame: Option<Aabb>,
}

impl Loaded {
    fn into_cloud(self) -> Cloud {
        let bbox = self.frame.or_else(|| par_bbox(&self.positions));
        let info = CloudInfo {
            format: self.format,
            count: self.positions.len(),
            has_normals: self.normals.is_some(),
            bbox,
            properties: self.properties,
            header: self.header,
        };
        let points = match self.frame {
            Some(b) => PointSet {
                positions: self.positions.into(),
                normals: self.normals.map(Into::into),
                origin: b.centre(),
            },
            None => recentre(self.positions, self.normals, bbox),
        };
        Cloud {
            points,
            viewpoints: self.viewpoints,
            point_view: self.point_view,
            scalars: self.scalars,
            info,
        }
    }
}

/// The bytes of an input file: memory-mapped when possible, read into memory otherwise
/// (empty files, pipes, file systems that cannot map).
pub(crate) enum FileBytes {
    /// A read-only map of the whole file.
    Mapped(Mmap),
    /// The file's content, read.
    Owned(Vec<u8>),
}

impl Deref for FileBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            FileBytes::Mapped(m) => m,
            FileBytes::Owned(v) => v,
        }
    }
}

impl FileBytes {
    /// Hand the mapped pages wholly inside bytes `offset..offset + len` back to the system
    /// (no-op when read): a pass over a large file then keeps only what it is working on
    /// resident. The bytes read the same afterwards, from the page cache or the disk.
    pub(crate) fn release(&self, offset: usize, len: usize) {
        #[cfg(not(unix))]
        let _ = (offset, len);
        #[cfg(unix)]
        self.release_unix(offset, len);
    }

    #[cfg(unix)]
    fn release_unix(&self, offset: usize, len: usize) {
        let FileBytes::Mapped(map) = self else {
            return;
        };
        crate::data::column::release_pages(map, offset, len);
    }
}

/// Map (or read) the whole of `path`.
///
/// **Contract of the map**: the file must not be written to or truncated by anyone while the
/// returned value lives. Readers never hold it past `read_cloud`, so the window is the read
/// itself; a file truncated during that window can make the process fault (SIGBUS) instead of
/// returning an error — the one failure mode this module cannot turn into an [`Error`].
pub(crate) fn load(path: &Path) -> Result<FileBytes> {
    let mut file = File::open(path).at(path)?;
    let meta = file.metadata().at(path)?;
    if meta.is_file() && meta.len() > 0 {
        // SAFETY: `Mmap::map` is unsafe because the mapped bytes change (or vanish) if the file
        // is modified while mapped, which would break the `&[u8]` aliasing guarantees. We map
        // read-only, never write through the map, and rely on the documented contract above
        // that input files are not modified while being read.
        if let Ok(map) = unsafe { Mmap::map(&file) } {
            #[cfg(unix)]
            let _ = map.advise(memmap2::Advice::Sequential);
            return Ok(FileBytes::Mapped(map));
        }
    }
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes).at(path)?;
    Ok(FileBytes::Owned(bytes))
}

/// Ask the kernel to back `v` with transparent huge pages (Linux, THP mode `madvise` or
/// `always`), before it is first written. A fresh output array of a large read is otherwise
/// faulted in 4 KiB at a time, and those faults (zeroing, memcg accounting) took ~40% of a
/// 2M-point PLY read in a profile. Only the 2 MiB-aligned interior is advised; arrays below
/// 4 MiB are left alone. A hint: no effect on the contents, and ignored where unsupported.
pub(crate) fn advise_huge_pages<T>(v: &mut [T]) {
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let bytes = std::mem::size_of_val(v);
        if bytes < 2 * HUGE {
            return;
        }
        let start = v.as_mut_ptr() as usize;
        let (lo, hi) = (start.next_multiple_of(HUGE), (start + bytes) / HUGE * HUGE);
        if hi > lo {
            // SAFETY: `[lo, hi)` lies inside the allocation of `v`, which we borrow mutably;
            // MADV_HUGEPAGE changes only how the kernel backs those pages, never their
            // contents or validity. The result is ignored: it is a hint.
            unsafe {
                libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE);
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = v;
}

/// [`Aabb::of`] in parallel. Min and max are exact and order-independent, so the result is
/// the same bit for bit whatever the thread count.
pub(crate) fn par_bbox(positions: &[Vec3]) -> Option<Aabb> {
    positions
        .par_chunks(1 << 14)
        .filter_map(Aabb::of)
        .reduce_with(Aabb::union)
}

/// Exactly what [`PointSet::from_absolute`] computes (origin = bounding-box centre,
/// subtracted from every position), with the box already known and the subtraction in
/// parallel: on a 2M-point cloud the serial version costs as much as decoding the file.
fn recentre(mut positions: Vec<Vec3>, normals: Option<Vec<Vec3>>, bbox: Option<Aabb>) -> PointSet {
    let origin = bbox.map(|b| b.centre()).unwrap_or([0.0; 3]);
    positions.par_iter_mut().for_each(|p| *p = sub(*p, origin));
    PointSet {
        positions: positions.into(),
        normals: normals.map(Into::into),
        origin,
    }
}

/// The readers [`read_cloud`] dispatches to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Ply,
    Text,
    Las,
    E57,
}

fn kind_of(path: &Path) -> Result<Kind> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "ply" => Ok(Kind::Ply),
        "xyz" | "pts" | "txt" | "csv" => Ok(Kind::Text),
        "las" | "laz" => Ok(Kind::Las),
        "e57" => Ok(Kind::E57),
        _ => Err(Error::UnsupportedFormat {
            path: path.to_path_buf(),
            reason: format!(
                "unknown extension `{ext}`; expected .ply, .xyz, .pts, .txt, .csv, .las, .laz or \
                 .e57"
            ),
        }),
    }
}

/// Read a point cloud, choosing the reader by extension: `.ply`; `.xyz`, `.pts`, `.txt`,
/// `.csv`; `.las`, `.laz`; `.e57` (case-insensitive).
///
/// # Errors
/// [`Error::UnsupportedFormat`] for an unknown extension or PLY encoding, [`Error::Io`] when
/// the file cannot be read, [`Error::Input`] (naming the line, element or byte) when its
/// content is malformed or fails validation.
pub fn read_cloud(path: &Path) -> Result<Cloud> {
    if path.is_dir() {
        return Err(Error::input(
            path,
            "file",
            "is a directory, not a cloud file",
        ));
    }
    let loaded = match kind_of(path)? {
        Kind::Ply => ply::read(path)?,
        Kind::Text => text::read(path)?,
        Kind::Las => las::read(path)?,
        Kind::E57 => e57::read(path)?,
    };
    Ok(loaded.into_cloud())
}

/// Describe a point-cloud file (format, count, normals, bounding box, properties, header).
/// Reads and validates the whole file, so a file `inspect` accepts is one `read_cloud`
/// accepts; a file `io::stream` reads is read block by block, never whole.
///
/// # Errors
/// As [`read_cloud`].
pub fn inspect(path: &Path) -> Result<CloudInfo> {
    if kind_of(path).is_err() || path.is_dir() {
        // The whole-file reader names what is wrong (the format, a directory).
        return read_cloud(path).map(|c| c.info);
    }
    let s = stream::CloudStream::open(path)?;
    let mut count = 0;
    let mut bbox: Option<Aabb> = None;
    s.for_each_block(|_, b| {
        count += b.positions.len();
        if let Some(bb) = par_bbox(&b.positions) {
            bbox = Some(bbox.map_or(bb, |a| a.union(bb)));
        }
        Ok(())
    })?;
    Ok(CloudInfo {
        format: s.format(),
        count,
        has_normals: s.has_normals(),
        bbox,
        properties: s.properties(),
        header: s.header(),
    })
}

/// The number of points a cloud file declares and whether it has normals, read from its
/// header alone (PLY, LAS/LAZ, E57's XML section: its scans' record counts), for the memory
/// plan before the body is read; `None` when the format declares no count up front (text)
/// or the header does not parse (the reader
/// then says why). The count is capped by what the file's size can hold, so a lying header
/// does not make a plan refuse a small file.
pub fn declared_points(path: &Path) -> Option<(u64, bool)> {
    let len = std::fs::metadata(path).ok()?.len();
    match kind_of(path).ok()? {
        Kind::Ply => ply::declared_vertices(path)
            .map(|(n, normals, min_record)| (n.min(len / min_record.max(1) as u64), normals)),
        Kind::Las => las::declared_points(path),
        Kind::E57 => e57::E57Stream::open(path)
            .ok()
            .map(|s| (s.len() as u64, false)),
        Kind::Text => None,
    }
}

/// Whether the file names each point's scan (E57, [`Cloud::point_view`]), which ingest holds
/// on the heap (4 bytes a point).
pub fn has_point_views(path: &Path) -> bool {
    matches!(kind_of(path), Ok(Kind::E57))
}

/// Whether stage `ingest` reads `path` block by block (`io::stream::CloudStream`): a PLY whose
/// header parses, LAS, LAZ, text and E57 (a PLY whose header does not parse is left to the
/// whole-file reader, which says why).
pub fn streams(path: &Path) -> bool {
    match kind_of(path) {
        Ok(Kind::Ply) => ply::declared_vertices(path).is_some(),
        Ok(Kind::Las | Kind::Text | Kind::E57) => true,
        Err(_) => false,
    }
}

/// Describe a job input: a file as [`inspect`] does, or a `builtin:` demo shape generated as
/// a run with `ingest.builtin_points = builtin_points` and `seed` would make it.
///
/// # Errors
/// As [`inspect`]; [`Error::Config`] for an unknown shape.
pub fn inspect_input(input: &Path, builtin_points: usize, seed: u64) -> Result<CloudInfo> {
    let text = input.to_string_lossy();
    let Some(name) = text.strip_prefix("builtin:") else {
        return inspect(input);
    };
    let shape = crate::demo::builtin(name, builtin_points, seed)?;
    Ok(CloudInfo {
        format: format!(
            "built-in shape `{name}` ({} parts: {})",
            shape.part_names.len(),
            shape.part_names.join(", ")
        ),
        count: shape.points.len(),
        has_normals: true,
        bbox: Aabb::of(&shape.points),
        properties: ["x", "y", "z", "nx", "ny", "nz"].map(String::from).to_vec(),
        header: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_extension_is_unsupported() {
        for name in ["cloud.obj", "cloud", "cloud.ply.gz"] {
            let err = read_cloud(Path::new(name)).unwrap_err();
            assert!(
                matches!(err, Error::UnsupportedFormat { .. }),
                "{name}: {err}"
            );
            assert!(err.to_string().contains(name), "{err}");
        }
    }

    #[test]
    fn extension_is_case_insensitive() {
        assert_eq!(kind_of(Path::new("a.PLY")).unwrap(), Kind::Ply);
        assert_eq!(kind_of(Path::new("a.Xyz")).unwrap(), Kind::Text);
        assert_eq!(kind_of(Path::new("a.LAZ")).unwrap(), Kind::Las);
        assert_eq!(kind_of(Path::new("a.E57")).unwrap(), Kind::E57);
    }

    #[test]
    fn inspect_describes_a_ply_file() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("i.ply");
        let p = [[1.0, -2.0, 3.0], [5.0, 0.0, 3.5]];
        let n = [[0.0, 0.0, 3.0]; 2];
        write_ply(
            &f,
            &PlyData {
                normals: Some(&n),
                double: true,
                ..PlyData::new(&p)
            },
        )
        .unwrap();
        let info = inspect(&f).unwrap();
        assert_eq!(info.format, "PLY binary_little_endian");
        assert_eq!(info.count, 2);
        assert!(info.has_normals);
        assert_eq!(
            info.bbox,
            Some(Aabb {
                min: [1.0, -2.0, 3.0],
                max: [5.0, 0.0, 3.5]
            })
        );
        assert_eq!(info.properties, ["x", "y", "z", "nx", "ny", "nz"]);
        assert!(info
            .header
            .unwrap()
            .starts_with("ply\nformat binary_little_endian 1.0\n"));
    }

    #[test]
    fn missing_file_is_io_error() {
        let err = read_cloud(Path::new("/nonexistent/dir/x.ply")).unwrap_err();
        assert!(matches!(err, Error::Io { .. }), "{err}");
    }

    #[test]
    fn recentring_equals_from_absolute() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for n in [1, 2, 100, 40_000] {
            let p: Vec<Vec3> = (0..n)
                .map(|_| {
                    [
                        rng.random_range(-1e6..1e6),
                        rng.random(),
                        rng.random_range(3e6..4e6),
                    ]
                })
                .collect();
            let want = PointSet::from_absolute(p.clone(), None);
            assert_eq!(par_bbox(&p), Aabb::of(&p));
            assert_eq!(recentre(p.clone(), None, par_bbox(&p)), want, "n = {n}");
        }
        assert_eq!(par_bbox(&[]), None);
    }

    #[test]
    fn cloud_is_recentred_with_absolute_bbox() {
        let loaded = Loaded {
            positions: vec![[1e6, 0.0, 2.0], [1e6 + 2.0, 4.0, 4.0]],
            format: "test".into(),
            ..Default::default()
        };
        let c = loaded.into_cloud();
        assert_eq!(c.points.origin, [1e6 + 1.0, 2.0, 3.0]);
        let b = c.info.bbox.unwrap();
        assert_eq!(b.min, [1e6, 0.0, 2.0]);
        assert_eq!(b.max, [1e6 + 2.0, 4.0, 4.0]);
        assert_eq!(c.info.count, 2);
    }

    /// `inspect` reads streamed formats block by block and says what the whole read says:
    /// binary PLY (with an extra property), text with and without normals, LAS and LAZ, over
    /// several blocks (unit tests use small ones); and the same error for a bad file.
    #[test]
    fn streamed_inspect_equals_the_whole_read() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let pts: Vec<Vec3> = (0..3500)
            .map(|_| {
                [
                    rng.random::<f64>() * 10.0 - 3.0,
                    rng.random(),
                    rng.random::<f64>() + 40.0,
                ]
            })
            .collect();
        let nrm: Vec<Vec3> = (0..pts.len()).map(|i| [1.0, i as f64, 0.5]).collect();
        let extra: Vec<f32> = (0..pts.len()).map(|i| i as f32).collect();
        let ply = dir.path().join("a.ply");
        write_ply(
            &ply,
            &PlyData {
                normals: Some(&nrm),
                scalars: vec![("quality", crate::data::PerPoint::Each(&extra))],
                ..PlyData::new(&pts)
            },
        )
        .unwrap();
        let xyz = dir.path().join("a.xyz");
        let lines: String = pts
            .iter()
            .map(|p| format!("{:?} {:?} {:?}\n", p[0], p[1], p[2]))
            .collect();
        std::fs::write(&xyz, lines).unwrap();
        let nxyz = dir.path().join("n.txt");
        let lines: String = pts
            .iter()
            .zip(&nrm)
            .map(|(p, n)| format!("{} {} {} {} {} {}\n", p[0], p[1], p[2], n[0], n[1], n[2]))
            .collect();
        std::fs::write(&nxyz, lines).unwrap();
        let las = dir.path().join("a.las");
        las::tests::write(&las, &pts, 1e-3, [0.0; 3]);
        let laz = dir.path().join("a.laz");
        las::tests::write(&laz, &pts, 1e-3, [0.0; 3]);
        let bad = dir.path().join("bad.xyz");
        std::fs::write(&bad, "1 2 3\n".repeat(40) + "1 2\n").unwrap();
        for f in [&ply, &xyz, &nxyz, &las, &laz] {
            stream::CloudStream::open(f).unwrap();
            assert_eq!(
                inspect(f).unwrap(),
                read_cloud(f).unwrap().info,
                "{}",
                f.display()
            );
        }
        assert_eq!(
            inspect(&bad).unwrap_err().to_string(),
            read_cloud(&bad).unwrap_err().to_string()
        );
    }
}
