//! [`Column`]: a read-only per-point array, on the heap or memory-mapped from a `.npy` file.
//!
//! The cloud-level values (positions, normals) grow with the input: 48 bytes a point, 4.8 GB
//! at 100 million. The stage that makes one writes it as a `.npy` file in its directory and
//! hands on a map of that file, so what later stages hold is page cache the system can drop,
//! not heap. A stage that walks a column from end to end does it with
//! [`Column::for_each_chunk`], which gives the mapped pages of each chunk back to the system
//! once the chunk is done: the stage's resident memory stays at one chunk, whatever the size
//! of the file.
//!
//! Files in a run directory are written under a temporary name and renamed, never changed in
//! place (`io::atomic`), and the run directory is locked for the run: a mapped file's bytes
//! cannot change under the map.

use std::fmt;
use std::ops::Deref;
use std::path::Path;
use std::sync::Arc;

use bytemuck::Pod;
use memmap2::Mmap;

use crate::error::{Error, IoContext, Result};
use crate::io::npy;

/// An element a column can hold: `WIDTH` scalars of NumPy type `DESCR`, little-endian.
pub trait Element: Pod + Send + Sync {
    /// The scalar's NumPy `descr` (`<f8`, `<u4`, ...).
    type Scalar: npy::Element + Pod;
    /// Scalars per element: the `.npy` file's second dimension, or 1 for a 1-D array.
    const WIDTH: usize;
}

impl Element for [f64; 3] {
    type Scalar = f64;
    const WIDTH: usize = 3;
}
impl Element for [u32; 2] {
    type Scalar = u32;
    const WIDTH: usize = 2;
}
impl Element for f64 {
    type Scalar = f64;
    const WIDTH: usize = 1;
}
impl Element for f32 {
    type Scalar = f32;
    const WIDTH: usize = 1;
}
impl Element for u32 {
    type Scalar = u32;
    const WIDTH: usize = 1;
}
impl Element for i32 {
    type Scalar = i32;
    const WIDTH: usize = 1;
}

enum Store<T> {
    Heap(Vec<T>),
    /// `len` elements from byte `offset` of the map.
    Mapped {
        map: Mmap,
        offset: usize,
        len: usize,
    },
}

/// A read-only array of `T`, shared: clones share the storage.
pub struct Column<T>(Arc<Store<T>>);

impl<T> Clone for Column<T> {
    fn clone(&self) -> Self {
        Column(Arc::clone(&self.0))
    }
}

impl<T: Element> Default for Column<T> {
    fn default() -> Self {
        Column::from(Vec::new())
    }
}

impl<T> From<Vec<T>> for Column<T> {
    fn from(v: Vec<T>) -> Self {
        Column(Arc::new(Store::Heap(v)))
    }
}

impl<T: Element> FromIterator<T> for Column<T> {
    fn from_iter<I: IntoIterator<Item = T>>(iter: I) -> Self {
        Column::from(iter.into_iter().collect::<Vec<T>>())
    }
}

impl<T: Element> Deref for Column<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match &*self.0 {
            Store::Heap(v) => v,
            Store::Mapped { map, offset, len } => {
                bytemuck::cast_slice(&map[*offset..*offset + len * std::mem::size_of::<T>()])
            }
        }
    }
}

impl<'a, T: Element> IntoIterator for &'a Column<T> {
    type Item = &'a T;
    type IntoIter = std::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

impl<T: Element + PartialEq> PartialEq for Column<T> {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl<T: Element> fmt::Debug for Column<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kind = if self.is_mapped() { "mapped" } else { "heap" };
        write!(f, "Column({} elements, {kind})", self.len())
    }
}

/// Serialised as the sequence of its elements, exactly as a `Vec<T>`: blobs that held a
/// vector read back as a column and the other way round.
impl<T: Element + serde::Serialize> serde::Serialize for Column<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        (**self).serialize(s)
    }
}

impl<'de, T: Element + serde::Deserialize<'de>> serde::Deserialize<'de> for Column<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Vec::<T>::deserialize(d).map(Column::from)
    }
}

/// Bytes in a chunk of [`Column::for_each_chunk`]: large enough that the per-chunk work
/// (a page release, a parallel split) is noise, small enough to be nothing beside a budget.
/// Unit tests use 64 KiB, so that their small clouds span several chunks and every chunked
/// pass is checked across chunk borders.
#[cfg(not(test))]
pub const CHUNK_BYTES: usize = 16 << 20;
/// See above: the unit tests' chunk.
#[cfg(test)]
pub const CHUNK_BYTES: usize = 64 << 10;

impl<T: Element> Column<T> {
    /// Whether the elements are a map of a file (else on the heap).
    pub fn is_mapped(&self) -> bool {
        matches!(&*self.0, Store::Mapped { .. })
    }

    /// Heap bytes of the elements: 0 for a mapped column.
    pub fn heap_bytes(&self) -> u64 {
        match &*self.0 {
            Store::Heap(v) => std::mem::size_of_val(&v[..]) as u64,
            Store::Mapped { .. } => 0,
        }
    }

    /// Whether `a` and `b` share their storage.
    pub fn ptr_eq(a: &Self, b: &Self) -> bool {
        Arc::ptr_eq(&a.0, &b.0)
    }

    /// The elements to change in place, copied onto the heap first unless this column is the
    /// only owner of a heap vector.
    pub fn make_mut(&mut self) -> &mut Vec<T> {
        let unique_heap = matches!(Arc::get_mut(&mut self.0), Some(Store::Heap(_)));
        if !unique_heap {
            *self = Column::from(self.to_vec());
        }
        match Arc::get_mut(&mut self.0) {
            Some(Store::Heap(v)) => v,
            _ => unreachable!("a fresh heap column has one owner"),
        }
    }

    /// Write `data` to `path` as a `.npy` array (`n` or `n × WIDTH`), atomically.
    ///
    /// # Errors
    /// [`Error::Io`] naming the file.
    pub fn write_npy(path: &Path, data: &[T]) -> Result<()> {
        let scalars: &[T::Scalar] = bytemuck::cast_slice(data);
        npy::write(path, &Self::shape(data.len()), npy::Order::C, scalars)
    }

    /// Write a `.npy` array of `n` elements to `path`, atomically, from the slices `fill`
    /// hands to its `put`, in order: the column need never be whole in memory.
    ///
    /// # Errors
    /// [`Error::Io`]; `fill`'s errors; [`Error::Corrupt`] naming the file when `fill` gives
    /// other than `n` elements (nothing is written then).
    pub fn write_npy_with(
        path: &Path,
        n: usize,
        fill: impl FnOnce(&mut dyn FnMut(&[T]) -> Result<()>) -> Result<()>,
    ) -> Result<()> {
        use std::io::Write;
        let head = npy::header(
            <T::Scalar as npy::Element>::DESCR,
            &Self::shape(n),
            npy::Order::C,
        );
        crate::io::atomic::write_atomic(path, |w| {
            w.write_all(&head).at(path)?;
            let mut written = 0usize;
            let mut buf: Vec<u8> = Vec::new();
            fill(&mut |part: &[T]| {
                written += part.len();
                for chunk in part.chunks(8192) {
                    buf.clear();
                    for v in bytemuck::cast_slice::<T, T::Scalar>(chunk) {
                        npy::Element::put(*v, &mut buf);
                    }
                    w.write_all(&buf).at(path)?;
                }
                Ok(())
            })?;
            if written != n {
                return Err(Error::corrupt(
                    path,
                    format!("{written} elements written for a column of {n}"),
                ));
            }
            Ok(())
        })
    }

    fn shape(n: usize) -> Vec<usize> {
        if T::WIDTH == 1 {
            vec![n]
        } else {
            vec![n, T::WIDTH]
        }
    }

    /// Map a `.npy` file [`Column::write_npy`] wrote. On a big-endian machine, or where the
    /// file cannot be mapped, the elements are read onto the heap instead.
    ///
    /// # Errors
    /// [`Error::Corrupt`] when the file is not a C-order array of `T` (naming what differs);
    /// [`Error::Io`].
    pub fn map_npy(path: &Path) -> Result<Column<T>> {
        let file = std::fs::File::open(path).at(path)?;
        // SAFETY: the map is read-only, and files in a run directory are replaced by rename,
        // never modified in place, while the run holds its lock (module docs): the mapped
        // bytes do not change for as long as the map lives.
        let map = match unsafe { Mmap::map(&file) } {
            Ok(m) if cfg!(target_endian = "little") => m,
            _ => return Self::read_npy(path),
        };
        let (offset, len) = Self::layout(path, &map)?;
        if !offset.is_multiple_of(std::mem::align_of::<T>()) {
            return Self::read_npy(path);
        }
        Ok(Column(Arc::new(Store::Mapped { map, offset, len })))
    }

    /// Map the elements of `path`, a `.npy` file that must hold exactly an array of `shape`
    /// in `order` (a matrix, which [`Column::map_npy`]'s one-column layout does not describe),
    /// as one column in the file's element order.
    ///
    /// # Errors
    /// [`Error::Corrupt`] when the header or the size is not that of such an array (naming
    /// what differs); [`Error::Io`].
    pub fn map_npy_array(path: &Path, shape: &[usize], order: npy::Order) -> Result<Column<T>> {
        use std::io::Read;
        let want = npy::header(<T::Scalar as npy::Element>::DESCR, shape, order);
        let lanes = std::mem::size_of::<T>() / std::mem::size_of::<T::Scalar>();
        let scalars: usize = shape.iter().product();
        let len = scalars / lanes;
        let mut file = std::fs::File::open(path).at(path)?;
        let have = file.metadata().at(path)?.len();
        let mut head = vec![0u8; want.len()];
        let read = file.read_exact(&mut head);
        let body = (len * std::mem::size_of::<T>()) as u64;
        if read.is_err() || head != want || !scalars.is_multiple_of(lanes) {
            return Err(Error::corrupt(
                path,
                format!("not a .npy array of shape {shape:?} in {order:?} order"),
            ));
        }
        if have != want.len() as u64 + body {
            return Err(Error::corrupt(
                path,
                format!(
                    "{have} bytes, where an array of shape {shape:?} takes {}",
                    want.len() as u64 + body
                ),
            ));
        }
        Self::map_raw(path, want.len(), len)
    }

    /// Map `len` little-endian elements from byte `offset` of `path`, a file of one of our own
    /// layouts whose header the caller has read and checked. On a big-endian machine, where
    /// the file cannot be mapped or the offset is not aligned for `T`, the elements are read
    /// onto the heap instead.
    ///
    /// # Errors
    /// [`Error::Corrupt`] when the file is shorter than `offset` plus the elements;
    /// [`Error::Io`].
    pub fn map_raw(path: &Path, offset: usize, len: usize) -> Result<Column<T>> {
        let size = std::mem::size_of::<T>();
        let end = len.checked_mul(size).and_then(|b| b.checked_add(offset));
        let file = std::fs::File::open(path).at(path)?;
        let have = file.metadata().at(path)?.len();
        if end.is_none_or(|e| e as u64 > have) {
            return Err(Error::corrupt(
                path,
                format!("{have} bytes cannot hold {len} elements from byte {offset}"),
            ));
        }
        // SAFETY: as in `map_npy`, files in a run directory are replaced by rename, never
        // modified in place, while the run holds its lock.
        match unsafe { Mmap::map(&file) } {
            Ok(map)
                if cfg!(target_endian = "little")
                    && offset.is_multiple_of(std::mem::align_of::<T>()) =>
            {
                Ok(Column(Arc::new(Store::Mapped { map, offset, len })))
            }
            _ => {
                use std::io::{Read, Seek};
                let mut bytes = vec![0u8; len * size];
                let mut f = file;
                f.seek(std::io::SeekFrom::Start(offset as u64)).at(path)?;
                f.read_exact(&mut bytes).at(path)?;
                let scalars: Vec<T::Scalar> = bytes
                    .chunks_exact(std::mem::size_of::<T::Scalar>())
                    .map(<T::Scalar as npy::Element>::take)
                    .collect();
                Ok(Column::from(bytemuck::cast_slice(&scalars).to_vec()))
            }
        }
    }

    fn read_npy(path: &Path) -> Result<Column<T>> {
        let a = npy::read::<T::Scalar>(path)?;
        if a.shape != Self::shape(a.shape.first().copied().unwrap_or(0)) || a.order != npy::Order::C
        {
            return Err(Error::corrupt(
                path,
                format!(
                    "shape {:?} is not a C-order column of width {}",
                    a.shape,
                    T::WIDTH
                ),
            ));
        }
        Ok(Column::from(bytemuck::cast_slice(&a.data).to_vec()))
    }

    /// The data's byte offset and element count in the bytes of a `.npy` file.
    fn layout(path: &Path, bytes: &[u8]) -> Result<(usize, usize)> {
        let bad = |why: String| Error::corrupt(path, format!("not a column .npy file: {why}"));
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" || bytes[6] != 1 {
            return Err(bad("no version 1.0 preamble".into()));
        }
        let head_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        let offset = 10 + head_len;
        let head = bytes
            .get(10..offset)
            .and_then(|h| std::str::from_utf8(h).ok())
            .ok_or_else(|| bad("truncated header".into()))?;
        let body = bytes.len() - offset;
        let size = std::mem::size_of::<T>();
        let n = body / size;
        let want = npy::header(
            <T::Scalar as npy::Element>::DESCR,
            &Self::shape(n),
            npy::Order::C,
        );
        if !body.is_multiple_of(size) || want[10..] != *head.as_bytes() {
            return Err(bad(format!(
                "header {} with {body} bytes of data",
                head.trim()
            )));
        }
        Ok((offset, n))
    }

    /// Call `f(start, chunk)` on consecutive chunks of the column in order, then hand the
    /// chunk's mapped pages back to the system, so that a pass over a mapped column keeps
    /// about one chunk resident (a heap column is simply split). The pages are read again
    /// from the page cache, or the disk, when the column is next touched.
    pub fn for_each_chunk(&self, mut f: impl FnMut(usize, &[T])) {
        let _ = self.try_for_each_chunk(|start, chunk| {
            f(start, chunk);
            Ok::<(), std::convert::Infallible>(())
        });
    }

    /// [`Column::for_each_chunk`] for an `f` that can fail: the pass stops at its first error,
    /// which it returns (the chunk's pages are handed back all the same).
    ///
    /// # Errors
    /// `f`'s first error.
    pub fn try_for_each_chunk<E>(
        &self,
        mut f: impl FnMut(usize, &[T]) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        let per = (CHUNK_BYTES / std::mem::size_of::<T>().max(1)).max(1);
        let all: &[T] = self;
        for (c, chunk) in all.chunks(per).enumerate() {
            let done = f(c * per, chunk);
            self.release(c * per, chunk.len());
            done?;
        }
        Ok(())
    }

    /// The elements at `indices`, in that order. On a mapped column the indices are visited
    /// in ascending order in one chunked pass, so that the pages read for them are handed
    /// back as it goes: picking a few points spread over a large file would otherwise leave
    /// most of its pages resident.
    pub fn gather(&self, indices: &[u32]) -> Vec<T> {
        if !self.is_mapped() {
            return indices.iter().map(|&i| self[i as usize]).collect();
        }
        let mut order: Vec<u32> = (0..indices.len() as u32).collect();
        order.sort_unstable_by_key(|&k| indices[k as usize]);
        let mut out = vec![T::zeroed(); indices.len()];
        let mut next = order.iter().peekable();
        self.for_each_chunk(|start, chunk| {
            while let Some(&&k) = next.peek() {
                let i = indices[k as usize] as usize;
                if i >= start + chunk.len() {
                    break;
                }
                out[k as usize] = chunk[i - start];
                next.next();
            }
        });
        assert!(next.peek().is_none(), "gather index out of range");
        out
    }

    /// Give back the mapped pages wholly inside elements `start..start + len` (no-op on the
    /// heap). Their contents are unchanged: the next read maps the file's bytes again.
    pub fn release(&self, start: usize, len: usize) {
        #[cfg(not(unix))]
        let _ = (start, len);
        #[cfg(unix)]
        self.release_unix(start, len);
    }

    #[cfg(unix)]
    fn release_unix(&self, start: usize, len: usize) {
        let Store::Mapped { map, offset, .. } = &*self.0 else {
            return;
        };
        let size = std::mem::size_of::<T>();
        release_pages(map, offset + start * size, len * size);
    }
}

/// One value per point of the cloud, looked up as a writer reaches the point: held per point,
/// or per working point and carried to every point through the carry-back map (point `k`
/// takes the value of working point `assign[k]`), so that a full-resolution field need not
/// be built as an array as long as the cloud.
#[derive(Debug, Clone, Copy)]
pub enum PerPoint<'a, T> {
    /// The value of every point.
    Each(&'a [T]),
    /// The value of every working point, and each point's working point.
    Carried {
        /// One per working point.
        values: &'a [T],
        /// One per point: its working point (the sample stage's `nearest_working`).
        assign: &'a Column<u32>,
    },
}

impl<T: Copy> PerPoint<'_, T> {
    /// The value of point `k`.
    pub fn at(&self, k: usize) -> T {
        match self {
            PerPoint::Each(v) => v[k],
            PerPoint::Carried { values, assign } => values[assign[k] as usize],
        }
    }

    /// The points.
    pub fn len(&self) -> usize {
        match self {
            PerPoint::Each(v) => v.len(),
            PerPoint::Carried { assign, .. } => assign.len(),
        }
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every value any point can take (each point's own, or the working points').
    pub fn all(&self) -> &[T] {
        match self {
            PerPoint::Each(v) | PerPoint::Carried { values: v, .. } => v,
        }
    }

    /// The writer is done with points `start..start + len`: hand back the mapped pages
    /// behind them ([`Column::release`]).
    pub fn release(&self, start: usize, len: usize) {
        if let PerPoint::Carried { assign, .. } = self {
            assign.release(start, len);
        }
    }
}

/// Hand back the pages of read-only map `map` wholly inside bytes `offset..offset + len`
/// (`MADV_DONTNEED`): what both the columns and the input readers call after a pass.
#[cfg(unix)]
pub(crate) fn release_pages(map: &Mmap, offset: usize, len: usize) {
    let page = page_size();
    let lo = offset.next_multiple_of(page);
    let hi = (offset + len) / page * page;
    if hi > lo {
        // SAFETY: MADV_DONTNEED on a read-only, file-backed map drops the pages from this
        // process; the next access faults them in again from the file, whose bytes do not
        // change while it is mapped (the callers' contract: run files are replaced by rename,
        // inputs are not modified while read). No byte anyone can observe changes. The
        // result is ignored: the call is an optimisation.
        let _ =
            unsafe { map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, lo, hi - lo) };
    }
}

/// The system's page size.
#[cfg(unix)]
pub(crate) fn page_size() -> usize {
    // SAFETY: sysconf has no preconditions.
    let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if p > 0 {
        p as usize
    } else {
        4096
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_matrix_npy_maps_in_its_own_order_and_no_other_shape() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.npy");
        let values: Vec<f64> = (0..15).map(|i| f64::from(i) * 1.5 - 4.0).collect();
        npy::write(&p, &[5, 3], npy::Order::Fortran, &values).unwrap();
        let c = Column::<f64>::map_npy_array(&p, &[5, 3], npy::Order::Fortran).unwrap();
        assert!(c.is_mapped());
        assert_eq!(&c[..], &values[..]);
        for (shape, order) in [
            ([5, 3], npy::Order::C),
            ([3, 5], npy::Order::Fortran),
            ([5, 2], npy::Order::Fortran),
        ] {
            let e = Column::<f64>::map_npy_array(&p, &shape, order)
                .unwrap_err()
                .to_string();
            assert!(e.contains("m.npy") && e.contains("not a .npy array"), "{e}");
        }
        // A body longer or shorter than the header says.
        let mut bytes = std::fs::read(&p).unwrap();
        bytes.extend_from_slice(&[0u8; 8]);
        std::fs::write(&p, &bytes).unwrap();
        let e = Column::<f64>::map_npy_array(&p, &[5, 3], npy::Order::Fortran)
            .unwrap_err()
            .to_string();
        assert!(e.contains("bytes, where an array of shape"), "{e}");
        bytes.truncate(bytes.len() - 16);
        std::fs::write(&p, &bytes).unwrap();
        assert!(Column::<f64>::map_npy_array(&p, &[5, 3], npy::Order::Fortran).is_err());
    }

    #[test]
    fn a_raw_mapping_reads_the_elements_after_a_header() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("raw.bin");
        let values: Vec<f64> = (0..100).map(|i| i as f64 * 0.25 - 3.0).collect();
        let mut bytes = vec![7u8; 16];
        for v in &values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&path, &bytes).unwrap();
        let c = Column::<f64>::map_raw(&path, 16, 100).unwrap();
        assert!(c.is_mapped());
        assert_eq!(&c[..], &values[..]);
        // Another offset; then an offset not aligned for f64, read onto the heap.
        let c = Column::<f64>::map_raw(&path, 24, 99).unwrap();
        assert_eq!(&c[..], &values[1..]);
        let odd = dir.path().join("odd.bin");
        std::fs::write(&odd, &bytes[4..]).unwrap();
        let c = Column::<f64>::map_raw(&odd, 12, 100).unwrap();
        assert!(!c.is_mapped());
        assert_eq!(&c[..], &values[..]);
        let e = Column::<f64>::map_raw(&path, 16, 101)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("raw.bin") && e.contains("cannot hold 101"),
            "{e}"
        );
        assert!(Column::<f64>::map_raw(&path, 0, usize::MAX).is_err());
    }

    #[test]
    fn a_mapped_column_reads_back_what_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [0usize, 1, 7, 1000, 300_000] {
            let v: Vec<[f64; 3]> = (0..n)
                .map(|_| {
                    [
                        rng.random(),
                        rng.random::<f64>() * 1e6,
                        -rng.random::<f64>(),
                    ]
                })
                .collect();
            let p = dir.path().join(format!("p{n}.npy"));
            Column::write_npy(&p, &v).unwrap();
            let c = Column::<[f64; 3]>::map_npy(&p).unwrap();
            assert!(c.is_mapped());
            assert_eq!(c.heap_bytes(), 0);
            assert_eq!(&c[..], &v[..]);
            // NumPy's own reader sees the same array.
            let a = npy::read::<f64>(&p).unwrap();
            assert_eq!(a.shape, vec![n, 3]);
            assert_eq!(a.data, bytemuck::cast_slice::<_, f64>(&v));
            // A chunked pass with page releases sees every element once, in order, and
            // the column reads the same afterwards.
            let mut seen = Vec::new();
            c.for_each_chunk(|start, chunk| {
                assert_eq!(start, seen.len());
                seen.extend_from_slice(chunk);
            });
            assert_eq!(seen, v);
            assert_eq!(&c[..], &v[..]);
        }
        let u: Vec<u32> = (0..5000).map(|_| rng.random()).collect();
        let p = dir.path().join("u.npy");
        Column::write_npy(&p, &u).unwrap();
        assert_eq!(&Column::<u32>::map_npy(&p).unwrap()[..], &u[..]);
    }

    #[test]
    fn a_file_of_another_type_or_length_is_named_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        npy::write(&p, &[4, 2], npy::Order::C, &[0.0f64; 8]).unwrap();
        let e = Column::<[f64; 3]>::map_npy(&p).unwrap_err().to_string();
        assert!(e.contains("x.npy") && e.contains("(4, 2)"), "{e}");
        npy::write(&p, &[4], npy::Order::C, &[0u32; 4]).unwrap();
        let e = Column::<f64>::map_npy(&p).unwrap_err().to_string();
        assert!(e.contains("<u4"), "{e}");
        // A truncated body.
        Column::write_npy(&p, &[[1.0f64; 3]; 10]).unwrap();
        let len = std::fs::metadata(&p).unwrap().len();
        let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        f.set_len(len - 8).unwrap();
        drop(f);
        let e = Column::<[f64; 3]>::map_npy(&p).unwrap_err().to_string();
        assert!(e.contains("x.npy") && e.contains("data"), "{e}");
        std::fs::write(&p, b"not npy").unwrap();
        assert!(Column::<u32>::map_npy(&p).is_err());
    }

    #[test]
    fn gather_picks_the_indices_in_their_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let v: Vec<u32> = (0..100_000).map(|_| rng.random()).collect();
        let p = dir.path().join("g.npy");
        Column::write_npy(&p, &v).unwrap();
        let mapped = Column::<u32>::map_npy(&p).unwrap();
        let heap = Column::from(v.clone());
        for len in [0, 1, 17, 5000] {
            let idx: Vec<u32> = (0..len)
                .map(|_| rng.random_range(0..v.len() as u32))
                .collect();
            let want: Vec<u32> = idx.iter().map(|&i| v[i as usize]).collect();
            assert_eq!(mapped.gather(&idx), want);
            assert_eq!(heap.gather(&idx), want);
        }
    }

    #[test]
    fn make_mut_copies_a_shared_or_mapped_column_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.npy");
        Column::write_npy(&p, &[1.0f64, 2.0, 3.0]).unwrap();
        let mapped = Column::<f64>::map_npy(&p).unwrap();
        let mut c = mapped.clone();
        c.make_mut()[0] = 9.0;
        assert!(!c.is_mapped());
        assert_eq!(
            (&c[..], &mapped[..]),
            (&[9.0, 2.0, 3.0][..], &[1.0, 2.0, 3.0][..])
        );
        let ptr = c.as_ptr();
        c.make_mut()[1] = 8.0;
        assert_eq!(c.as_ptr(), ptr, "a unique heap column changes in place");
        let shared = c.clone();
        c.make_mut()[2] = 7.0;
        assert_eq!(&shared[..], &[9.0, 8.0, 3.0]);
    }
}
