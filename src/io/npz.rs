//! NumPy `.npz` archives — what `np.savez` writes: a zip of `.npy` members, stored
//! uncompressed — written streaming, one member after another, so that a member may be
//! larger than memory. Every record carries its ZIP64 form (sizes and offsets as 64-bit
//! numbers), so members and archives may pass 4 GiB; Python's `zipfile`, and so `np.load`,
//! reads it. Timestamps are fixed (1980-01-01): the same content gives the same bytes.
//!
//! [`write_csr`] lays a sparse matrix out as `scipy.sparse.save_npz` does (`format`,
//! `shape`, `data`, `indices`, `indptr`), for `scipy.sparse.load_npz`.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::npy::{self, Element, Order};
use crate::error::{Error, IoContext, Result};

const LOCAL: u32 = 0x0403_4b50;
const CENTRAL: u32 = 0x0201_4b50;
const END64: u32 = 0x0606_4b50;
const END64_LOCATOR: u32 = 0x0706_4b50;
const END: u32 = 0x0605_4b50;
/// "Version needed to extract" for ZIP64.
const VERSION: u16 = 45;
/// 1980-01-01 in MS-DOS date format; time 00:00.
const DOS_DATE: u16 = (1 << 5) | 1;

struct Member {
    name: String,
    crc: u32,
    size: u64,
    offset: u64,
}

/// An `.npz` being written to a file; [`NpzWriter::finish`] writes the directory.
pub struct NpzWriter {
    out: BufWriter<File>,
    path: PathBuf,
    members: Vec<Member>,
    at: u64,
}

/// The body of one member: counts and checksums what passes through.
pub struct MemberWriter<'a> {
    out: &'a mut BufWriter<File>,
    crc: crc32fast::Hasher,
    size: u64,
}

impl Write for MemberWriter<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.crc.update(&buf[..n]);
        self.size += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

impl NpzWriter {
    /// Start an archive in `file` (at its start); `path` names it in errors.
    pub fn new(file: File, path: &Path) -> Self {
        NpzWriter {
            out: BufWriter::with_capacity(1 << 20, file),
            path: path.to_path_buf(),
            members: vec![],
            at: 0,
        }
    }

    /// Add member `name` (e.g. `data.npy`), its bytes written by `fill`.
    ///
    /// # Errors
    /// What `fill` returns; [`Error::Io`] naming the archive.
    pub fn member(
        &mut self,
        name: &str,
        fill: impl FnOnce(&mut MemberWriter<'_>) -> Result<()>,
    ) -> Result<()> {
        let path = self.path.clone();
        let offset = self.at;
        // The local header, with the checksum and sizes patched in once the body is written.
        let mut head = Vec::with_capacity(30 + name.len() + 20);
        head.extend_from_slice(&LOCAL.to_le_bytes());
        head.extend_from_slice(&VERSION.to_le_bytes());
        head.extend_from_slice(&0u16.to_le_bytes()); // flags
        head.extend_from_slice(&0u16.to_le_bytes()); // stored
        head.extend_from_slice(&0u16.to_le_bytes()); // time
        head.extend_from_slice(&DOS_DATE.to_le_bytes());
        head.extend_from_slice(&0u32.to_le_bytes()); // crc, patched
        head.extend_from_slice(&u32::MAX.to_le_bytes()); // sizes: in the ZIP64 field
        head.extend_from_slice(&u32::MAX.to_le_bytes());
        head.extend_from_slice(&(name.len() as u16).to_le_bytes());
        head.extend_from_slice(&20u16.to_le_bytes());
        head.extend_from_slice(name.as_bytes());
        head.extend_from_slice(&1u16.to_le_bytes()); // ZIP64 extended information
        head.extend_from_slice(&16u16.to_le_bytes());
        head.extend_from_slice(&[0u8; 16]); // sizes, patched
        self.out.write_all(&head).at(&path)?;
        let mut body = MemberWriter {
            out: &mut self.out,
            crc: crc32fast::Hasher::new(),
            size: 0,
        };
        fill(&mut body)?;
        let (crc, size) = (body.crc.finalize(), body.size);
        let end = offset + head.len() as u64 + size;
        let patch = |out: &mut BufWriter<File>, at: u64, bytes: &[u8]| -> std::io::Result<()> {
            out.seek(SeekFrom::Start(at))?;
            out.write_all(bytes)
        };
        let sizes = [size.to_le_bytes(), size.to_le_bytes()].concat();
        (|| {
            patch(&mut self.out, offset + 14, &crc.to_le_bytes())?;
            patch(&mut self.out, offset + 30 + name.len() as u64 + 4, &sizes)?;
            self.out.seek(SeekFrom::Start(end)).map(|_| ())
        })()
        .at(&path)?;
        self.at = end;
        self.members.push(Member {
            name: name.to_string(),
            crc,
            size,
            offset,
        });
        Ok(())
    }

    /// Add a `.npy` member of `shape` from `elements` (streamed; their count must be the
    /// shape's product).
    ///
    /// # Errors
    /// What `elements` yields as errors; [`Error::Io`]; [`Error::Corrupt`] when the count
    /// differs from the shape.
    pub fn npy<T: Element>(
        &mut self,
        name: &str,
        shape: &[usize],
        elements: impl IntoIterator<Item = Result<T>>,
    ) -> Result<()> {
        let path = self.path.clone();
        let want = shape.iter().product::<usize>();
        self.member(name, |w| {
            w.write_all(&npy::header(T::DESCR, shape, Order::C))
                .at(&path)?;
            let mut buf = Vec::with_capacity(1 << 16);
            let mut count = 0usize;
            for v in elements {
                v?.put(&mut buf);
                count += 1;
                if buf.len() >= 1 << 16 {
                    w.write_all(&buf).at(&path)?;
                    buf.clear();
                }
            }
            w.write_all(&buf).at(&path)?;
            if count != want {
                return Err(Error::corrupt(
                    &path,
                    format!("{name}: {count} elements for shape {shape:?}"),
                ));
            }
            Ok(())
        })
    }

    /// Write the central directory and the ZIP64 end records; the file, flushed.
    ///
    /// # Errors
    /// [`Error::Io`] naming the archive.
    pub fn finish(mut self) -> Result<File> {
        let start = self.at;
        let mut dir = vec![];
        for m in &self.members {
            dir.extend_from_slice(&CENTRAL.to_le_bytes());
            dir.extend_from_slice(&VERSION.to_le_bytes()); // made by
            dir.extend_from_slice(&VERSION.to_le_bytes()); // needed
            dir.extend_from_slice(&0u16.to_le_bytes());
            dir.extend_from_slice(&0u16.to_le_bytes());
            dir.extend_from_slice(&0u16.to_le_bytes());
            dir.extend_from_slice(&DOS_DATE.to_le_bytes());
            dir.extend_from_slice(&m.crc.to_le_bytes());
            dir.extend_from_slice(&u32::MAX.to_le_bytes());
            dir.extend_from_slice(&u32::MAX.to_le_bytes());
            dir.extend_from_slice(&(m.name.len() as u16).to_le_bytes());
            dir.extend_from_slice(&28u16.to_le_bytes()); // extra
            dir.extend_from_slice(&0u16.to_le_bytes()); // comment
            dir.extend_from_slice(&0u16.to_le_bytes()); // disk
            dir.extend_from_slice(&0u16.to_le_bytes()); // internal attributes
            dir.extend_from_slice(&0u32.to_le_bytes()); // external attributes
            dir.extend_from_slice(&u32::MAX.to_le_bytes()); // offset: in the ZIP64 field
            dir.extend_from_slice(m.name.as_bytes());
            dir.extend_from_slice(&1u16.to_le_bytes());
            dir.extend_from_slice(&24u16.to_le_bytes());
            dir.extend_from_slice(&m.size.to_le_bytes());
            dir.extend_from_slice(&m.size.to_le_bytes());
            dir.extend_from_slice(&m.offset.to_le_bytes());
        }
        let n = self.members.len() as u64;
        let end64 = start + dir.len() as u64;
        dir.extend_from_slice(&END64.to_le_bytes());
        dir.extend_from_slice(&44u64.to_le_bytes());
        dir.extend_from_slice(&VERSION.to_le_bytes());
        dir.extend_from_slice(&VERSION.to_le_bytes());
        dir.extend_from_slice(&0u32.to_le_bytes());
        dir.extend_from_slice(&0u32.to_le_bytes());
        dir.extend_from_slice(&n.to_le_bytes());
        dir.extend_from_slice(&n.to_le_bytes());
        dir.extend_from_slice(&(end64 - start).to_le_bytes());
        dir.extend_from_slice(&start.to_le_bytes());
        dir.extend_from_slice(&END64_LOCATOR.to_le_bytes());
        dir.extend_from_slice(&0u32.to_le_bytes());
        dir.extend_from_slice(&end64.to_le_bytes());
        dir.extend_from_slice(&1u32.to_le_bytes());
        dir.extend_from_slice(&END.to_le_bytes());
        dir.extend_from_slice(&0u16.to_le_bytes());
        dir.extend_from_slice(&0u16.to_le_bytes());
        dir.extend_from_slice(&u16::MAX.to_le_bytes());
        dir.extend_from_slice(&u16::MAX.to_le_bytes());
        dir.extend_from_slice(&u32::MAX.to_le_bytes());
        dir.extend_from_slice(&u32::MAX.to_le_bytes());
        dir.extend_from_slice(&0u16.to_le_bytes());
        let path = self.path.clone();
        self.out.write_all(&dir).at(&path)?;
        self.out
            .into_inner()
            .map_err(|e| Error::io(&path, e.into_error()))
    }
}

/// A square sparse matrix of `n` rows, by rows: for each row its column indices (ascending)
/// and values.
pub trait CsrRows {
    /// Rows (and columns).
    fn n(&self) -> usize;
    /// Stored entries.
    fn nnz(&self) -> u64;
    /// Every row in order: `visit(columns, values)`.
    ///
    /// # Errors
    /// The source's read errors.
    fn for_each_row(&self, visit: &mut dyn FnMut(&[u32], &[f32])) -> Result<()>;
}

/// Write `m` to `path` (atomically) as `scipy.sparse.save_npz` lays out a CSR matrix:
/// `data` as `float32` (the kernel's own precision), `indices` and `indptr` as `int32` when
/// the entries fit, else `int64`. The rows are read three times (values, columns, row
/// lengths), one row in memory at a time.
///
/// # Errors
/// The source's read errors; [`Error::Io`] naming `path`.
pub fn write_csr(path: &Path, m: &dyn CsrRows) -> Result<()> {
    let (n, nnz) = (m.n(), m.nnz());
    super::atomic::write_atomic_file(path, |file| {
        let mut z = NpzWriter::new(file, path);
        // NumPy's `np.array("csr")`: a 0-d array of three UTF-32 characters.
        z.member("format.npy", |w| {
            w.write_all(&npy::header("<U3", &[], Order::C)).at(path)?;
            for c in "csr".chars() {
                w.write_all(&(c as u32).to_le_bytes()).at(path)?;
            }
            Ok(())
        })?;
        z.npy::<i64>("shape.npy", &[2], [Ok(n as i64), Ok(n as i64)])?;
        let wide = nnz > i32::MAX as u64;
        stream(&mut z, "data.npy", "<f4", nnz as usize, m, &|_, v, out| {
            v.iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes()))
        })?;
        stream(
            &mut z,
            "indices.npy",
            if wide { "<i8" } else { "<i4" },
            nnz as usize,
            m,
            &|c, _, out| {
                for &j in c {
                    if wide {
                        out.extend_from_slice(&(j as i64).to_le_bytes());
                    } else {
                        out.extend_from_slice(&(j as i32).to_le_bytes());
                    }
                }
            },
        )?;
        let mut lengths = Vec::with_capacity(n);
        m.for_each_row(&mut |c, _| lengths.push(c.len() as u64))?;
        let mut total = 0u64;
        let ptr = std::iter::once(0u64).chain(lengths.iter().map(|&l| {
            total += l;
            total
        }));
        if wide {
            z.npy::<i64>("indptr.npy", &[n + 1], ptr.map(|p| Ok(p as i64)))?;
        } else {
            z.npy::<i32>("indptr.npy", &[n + 1], ptr.map(|p| Ok(p as i32)))?;
        }
        z.finish()
    })
}

/// One `.npy` member of `count` elements of `descr`, encoded row by row by `encode`.
fn stream(
    z: &mut NpzWriter,
    name: &str,
    descr: &str,
    count: usize,
    m: &dyn CsrRows,
    encode: &dyn Fn(&[u32], &[f32], &mut Vec<u8>),
) -> Result<()> {
    let path = z.path.clone();
    z.member(name, |w| {
        w.write_all(&npy::header(descr, &[count], Order::C))
            .at(&path)?;
        let mut buf = Vec::with_capacity(1 << 16);
        let mut failed = None;
        let mut seen = 0usize;
        m.for_each_row(&mut |c, v| {
            if failed.is_some() {
                return;
            }
            seen += c.len();
            encode(c, v, &mut buf);
            if buf.len() >= 1 << 16 {
                if let Err(e) = w.write_all(&buf) {
                    failed = Some(e);
                }
                buf.clear();
            }
        })?;
        if let Some(e) = failed {
            return Err(Error::io(&path, e));
        }
        if seen != count {
            // Only possible when the source changed between the passes.
            return Err(Error::corrupt(
                &path,
                format!("{name}: the matrix changed while exporting ({seen} entries, not {count})"),
            ));
        }
        w.write_all(&buf).at(&path)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    struct Dense(Vec<Vec<(u32, f32)>>);

    impl CsrRows for Dense {
        fn n(&self) -> usize {
            self.0.len()
        }
        fn nnz(&self) -> u64 {
            self.0.iter().map(|r| r.len() as u64).sum()
        }
        fn for_each_row(&self, visit: &mut dyn FnMut(&[u32], &[f32])) -> Result<()> {
            for r in &self.0 {
                let (c, v): (Vec<u32>, Vec<f32>) = r.iter().copied().unzip();
                visit(&c, &v);
            }
            Ok(())
        }
    }

    fn u16_at(b: &[u8], at: usize) -> usize {
        u16::from_le_bytes([b[at], b[at + 1]]) as usize
    }
    fn u32_at(b: &[u8], at: usize) -> u32 {
        u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
    }
    fn u64_at(b: &[u8], at: usize) -> u64 {
        u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
    }

    /// The members of an archive, read the way `zipfile` does: the end record, the ZIP64
    /// locator and end record, the central directory, each member's local header; the
    /// checksum of every body verified.
    fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
        let end = bytes.len() - 22;
        assert_eq!(u32_at(bytes, end), END);
        let locator = end - 20;
        assert_eq!(u32_at(bytes, locator), END64_LOCATOR);
        let end64 = u64_at(bytes, locator + 8) as usize;
        assert_eq!(u32_at(bytes, end64), END64);
        let count = u64_at(bytes, end64 + 32) as usize;
        let mut at = u64_at(bytes, end64 + 48) as usize;
        let mut out = vec![];
        for _ in 0..count {
            assert_eq!(u32_at(bytes, at), CENTRAL);
            let crc = u32_at(bytes, at + 16);
            let name_len = u16_at(bytes, at + 28);
            let extra_len = u16_at(bytes, at + 30);
            let name = String::from_utf8(bytes[at + 46..at + 46 + name_len].to_vec()).unwrap();
            let extra = at + 46 + name_len;
            assert_eq!(u16_at(bytes, extra), 1, "ZIP64 field");
            let size = u64_at(bytes, extra + 4) as usize;
            assert_eq!(u64_at(bytes, extra + 12) as usize, size, "stored");
            let offset = u64_at(bytes, extra + 20) as usize;
            assert_eq!(u32_at(bytes, offset), LOCAL);
            assert_eq!(u32_at(bytes, offset + 14), crc);
            let local_extra = offset + 30 + u16_at(bytes, offset + 26);
            assert_eq!(u64_at(bytes, local_extra + 4) as usize, size);
            let body_at = local_extra + u16_at(bytes, offset + 28);
            let body = bytes[body_at..body_at + size].to_vec();
            assert_eq!(crc32fast::hash(&body), crc, "{name}");
            out.push((name, body));
            at += 46 + name_len + extra_len;
        }
        out
    }

    #[test]
    fn csr_archives_hold_the_matrix_as_scipy_lays_it_out() {
        let dir = tempfile::tempdir().unwrap();
        for seed in 0..8 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = rng.random_range(1..60);
            let m = Dense(
                (0..n)
                    .map(|_| {
                        let mut row = vec![];
                        for j in 0..n as u32 {
                            if rng.random_bool(0.3) {
                                row.push((j, rng.random::<f32>()));
                            }
                        }
                        row
                    })
                    .collect(),
            );
            let path = dir.path().join(format!("k{seed}.npz"));
            write_csr(&path, &m).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let members = unzip(&bytes);
            let names: Vec<&str> = members.iter().map(|(n, _)| n.as_str()).collect();
            assert_eq!(
                names,
                [
                    "format.npy",
                    "shape.npy",
                    "data.npy",
                    "indices.npy",
                    "indptr.npy"
                ]
            );
            let load = |name: &str| {
                let f = dir.path().join(name);
                let body = &members.iter().find(|(n, _)| n == name).unwrap().1;
                std::fs::write(&f, body).unwrap();
                f
            };
            assert!(members[0]
                .1
                .ends_with(&[b'c', 0, 0, 0, b's', 0, 0, 0, b'r', 0, 0, 0]));
            assert_eq!(
                npy::read::<i64>(&load("shape.npy")).unwrap().data,
                [n as i64; 2]
            );
            let data = npy::read::<f32>(&load("data.npy")).unwrap().data;
            let indices = npy::read::<i32>(&load("indices.npy")).unwrap().data;
            let indptr = npy::read::<i32>(&load("indptr.npy")).unwrap().data;
            assert_eq!(indptr.len(), n + 1);
            for (i, row) in m.0.iter().enumerate() {
                let (a, b) = (indptr[i] as usize, indptr[i + 1] as usize);
                let got: Vec<(u32, f32)> = (a..b).map(|k| (indices[k] as u32, data[k])).collect();
                assert_eq!(&got, row, "seed {seed} row {i}");
            }
            // The same matrix, the same bytes.
            write_csr(&path, &m).unwrap();
            assert_eq!(std::fs::read(&path).unwrap(), bytes);
        }
    }
}
