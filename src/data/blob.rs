//! A small checked container for the binary artefacts that are not kernel chunks (the
//! diffusion map, the DUB sums of paper §5.2, manifest-side data): the same discipline as
//! [`crate::data::chunk`] — a caller-chosen magic and version, a zstd-compressed (or stored,
//! [`Codec`]) payload, a crc32 footer, atomic writes — without a schema of its own. Typed
//! helpers store any serde value with bincode 2.
//!
//! # Byte layout
//!
//! All integers little-endian; `c` is `compressed_len`.
//!
//! | offset  | size | field              | meaning |
//! |---------|------|--------------------|---------|
//! | 0       | 4    | magic              | chosen by the artefact, e.g. `b"MSDM"` |
//! | 4       | 2    | version            | u16, the artefact's own format version (≥ 1) |
//! | 6       | 1    | codec              | u8: 1 = zstd, 0 = stored (the payload as is) |
//! | 7       | 1    | reserved           | zero |
//! | 8       | c    | payload            | zstd frame(s), level [`BLOB_ZSTD_LEVEL`]; or the raw bytes |
//! | 8 + c   | 8    | `uncompressed_len` | u64 |
//! | 16 + c  | 8    | `compressed_len`   | u64, `c` |
//! | 24 + c  | 4    | crc32              | crc32 of bytes `[0, 24 + c)` |
//! | 28 + c  | 4    | end magic          | `b"MSBL"` |
//!
//! The lengths sit in the footer so that a blob can be written streaming (the typed helpers
//! never hold the encoded value in memory). As for chunks, the first six bytes and the
//! crc/end-magic footer are frozen across versions, so a damaged file ([`Error::Corrupt`]) is
//! told apart from a sound one of a newer version ([`Error::IncompatibleFormat`]).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use serde::de::{DeserializeOwned, DeserializeSeed};
use serde::Serialize;

use crate::error::{Error, IoContext, Result};
use crate::io::atomic::{write_atomic_as, Durability};

/// Last four bytes of every blob.
pub const BLOB_END_MAGIC: [u8; 4] = *b"MSBL";
/// The zstd level blobs are written with.
pub const BLOB_ZSTD_LEVEL: i32 = 3;
const HEADER_LEN: usize = 8;
const FOOTER_LEN: usize = 24;
const CODEC_ZSTD: u8 = 1;
const CODEC_STORED: u8 = 0;

/// How a blob's payload is written. Most artefacts compress well (indices, labels, sums of
/// few distinct values); dense floating-point arrays (eigenvectors, a Lanczos basis) do not:
/// zstd saves ~3 % on them at the cost of the whole write, so they are stored as they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codec {
    /// zstd at [`BLOB_ZSTD_LEVEL`].
    Zstd,
    /// The payload bytes as they are.
    Stored,
}

/// A writer that counts and checksums what goes through it.
struct Tally<W: Write> {
    inner: W,
    crc: crc32fast::Hasher,
    len: u64,
}

impl<W: Write> Write for Tally<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let k = self.inner.write(buf)?;
        self.crc.update(&buf[..k]);
        self.len += k as u64;
        Ok(k)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// A writer that counts the uncompressed bytes.
struct Count<W: Write> {
    inner: W,
    len: u64,
}

impl<W: Write> Write for Count<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let k = self.inner.write(buf)?;
        self.len += k as u64;
        Ok(k)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Write a blob at `path` atomically; `fill` writes the uncompressed payload into the
/// compressor.
fn write_blob_with<F>(
    path: &Path,
    magic: [u8; 4],
    version: u16,
    codec: Codec,
    durability: Durability,
    fill: F,
) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
{
    assert!(version >= 1, "blob versions start at 1");
    write_atomic_as(path, durability, |w: &mut BufWriter<File>| {
        let mut t = Tally {
            inner: w,
            crc: crc32fast::Hasher::new(),
            len: 0,
        };
        t.write_all(&magic).at(path)?;
        t.write_all(&version.to_le_bytes()).at(path)?;
        let raw_len = match codec {
            Codec::Zstd => {
                t.write_all(&[CODEC_ZSTD, 0]).at(path)?;
                let enc = zstd::stream::write::Encoder::new(&mut t, BLOB_ZSTD_LEVEL).at(path)?;
                let mut counted = Count { inner: enc, len: 0 };
                fill(&mut counted)?;
                counted.inner.finish().at(path)?;
                counted.len
            }
            Codec::Stored => {
                t.write_all(&[CODEC_STORED, 0]).at(path)?;
                // Buffered before the checksum: encoders write a few bytes at a time, and the
                // crc runs at its speed only on long slices (zstd buffers for itself).
                let mut counted = Count {
                    inner: BufWriter::with_capacity(1 << 16, &mut t),
                    len: 0,
                };
                fill(&mut counted)?;
                counted.inner.flush().at(path)?;
                counted.len
            }
        };
        let packed_len = t.len - HEADER_LEN as u64;
        t.write_all(&raw_len.to_le_bytes()).at(path)?;
        t.write_all(&packed_len.to_le_bytes()).at(path)?;
        let crc = t.crc.clone().finalize();
        t.write_all(&crc.to_le_bytes()).at(path)?;
        t.write_all(&BLOB_END_MAGIC).at(path)?;
        Ok(())
    })
}

/// Write `payload` as a blob with `magic` and `version` at `path`, atomically.
///
/// # Errors
/// [`Error::Io`] naming the file.
///
/// # Panics
/// If `version == 0` (versions start at 1).
pub fn write_blob(path: &Path, magic: [u8; 4], version: u16, payload: &[u8]) -> Result<()> {
    write_blob_with(path, magic, version, Codec::Zstd, Durability::Synced, |w| {
        w.write_all(payload).at(path)
    })
}

/// Write a blob at `path` atomically, its payload written by `fill` (through `codec`) as it
/// goes: for writers that stream a value too large to encode in memory first, such as
/// checkpoints (with [`Durability::Cache`]).
///
/// # Errors
/// [`Error::Io`] naming the file; whatever `fill` returns.
///
/// # Panics
/// If `version == 0`.
pub fn write_stream<F>(
    path: &Path,
    magic: [u8; 4],
    version: u16,
    codec: Codec,
    durability: Durability,
    fill: F,
) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
{
    write_blob_with(path, magic, version, codec, durability, fill)
}

/// A checked blob: its version, its codec and where its payload lies in the file bytes.
struct Checked {
    version: u16,
    codec: Codec,
    packed: std::ops::Range<usize>,
    raw_len: u64,
}

fn check_blob(bytes: &[u8], path: &Path, magic: [u8; 4], max_version: u16) -> Result<Checked> {
    let len = bytes.len();
    let min = HEADER_LEN + FOOTER_LEN;
    if len >= 4 && bytes[..4] != magic {
        return Err(Error::corrupt(
            path,
            format!(
                "bad magic {:?}, expected {:?}",
                String::from_utf8_lossy(&bytes[..4]),
                String::from_utf8_lossy(&magic)
            ),
        ));
    }
    if len < min {
        return Err(Error::corrupt(
            path,
            format!("truncated: file has {len} bytes, a blob has at least {min}"),
        ));
    }
    if bytes[len - 4..] != BLOB_END_MAGIC {
        return Err(Error::corrupt(
            path,
            "truncated or damaged: the end marker is missing",
        ));
    }
    let word = |k: usize| u64::from_le_bytes(bytes[k..k + 8].try_into().expect("8 bytes"));
    let stored = u32::from_le_bytes(bytes[len - 8..len - 4].try_into().expect("4 bytes"));
    let computed = crc32fast::hash(&bytes[..len - 8]);
    if stored != computed {
        return Err(Error::corrupt(
            path,
            format!("checksum mismatch: stored {stored:08x}, computed {computed:08x}"),
        ));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version == 0 || version > max_version {
        return Err(Error::IncompatibleFormat {
            path: path.to_path_buf(),
            found: u32::from(version),
            supported: format!("1..={max_version}"),
        });
    }
    let codec = match (bytes[6], bytes[7]) {
        (CODEC_ZSTD, 0) => Codec::Zstd,
        (CODEC_STORED, 0) => Codec::Stored,
        _ => {
            return Err(Error::corrupt(
                path,
                format!("unknown codec {} / reserved byte {}", bytes[6], bytes[7]),
            ))
        }
    };
    let raw_len = word(len - FOOTER_LEN);
    let packed_len = word(len - FOOTER_LEN + 8);
    if packed_len != (len - min) as u64 {
        return Err(Error::corrupt(
            path,
            format!(
                "length mismatch: file has {len} bytes, its footer says {}",
                packed_len.saturating_add(min as u64)
            ),
        ));
    }
    if codec == Codec::Stored && raw_len != packed_len {
        return Err(Error::corrupt(
            path,
            format!("a stored payload of {packed_len} bytes, its footer says {raw_len}"),
        ));
    }
    Ok(Checked {
        version,
        codec,
        packed: HEADER_LEN..len - FOOTER_LEN,
        raw_len,
    })
}

/// Read the blob at `path`: check magic, checksum and version, decompress (if compressed).
///
/// # Errors
/// [`Error::Corrupt`] naming the file ("bad magic", "truncated: …", "checksum mismatch: …",
/// …), [`Error::IncompatibleFormat`] for a sound blob of version 0 or above `max_version`,
/// [`Error::Io`].
pub fn read_blob(path: &Path, magic: [u8; 4], max_version: u16) -> Result<Vec<u8>> {
    Ok(read_blob_with_version(path, magic, max_version)?.1)
}

/// [`read_blob`], also returning the version found (for readers of several versions).
///
/// # Errors
/// As [`read_blob`].
pub fn read_blob_with_version(
    path: &Path,
    magic: [u8; 4],
    max_version: u16,
) -> Result<(u16, Vec<u8>)> {
    let bytes = std::fs::read(path).at(path)?;
    decode_blob(&bytes, path, magic, max_version)
}

/// Check and decompress the bytes of a blob file; `path` names it in errors.
fn decode_blob(
    bytes: &[u8],
    path: &Path,
    magic: [u8; 4],
    max_version: u16,
) -> Result<(u16, Vec<u8>)> {
    let c = check_blob(bytes, path, magic, max_version)?;
    let cap = usize::try_from(c.raw_len)
        .map_err(|_| Error::corrupt(path, "payload does not fit in memory"))?;
    let raw = match c.codec {
        Codec::Zstd => zstd::bulk::decompress(&bytes[c.packed], cap)
            .map_err(|e| Error::corrupt(path, format!("payload does not decompress: {e}")))?,
        Codec::Stored => bytes[c.packed].to_vec(),
    };
    if raw.len() != cap {
        return Err(Error::corrupt(
            path,
            format!(
                "payload decompresses to {} bytes, footer says {cap}",
                raw.len()
            ),
        ));
    }
    Ok((c.version, raw))
}

/// Write `value` with bincode 2 (standard config) as a blob, streaming.
///
/// # Errors
/// [`Error::Io`] naming the file (an encoding failure is reported as one).
///
/// # Panics
/// If `version == 0`.
pub fn write_bincode<T: Serialize>(
    path: &Path,
    magic: [u8; 4],
    version: u16,
    value: &T,
) -> Result<()> {
    write_bincode_as(path, magic, version, Codec::Zstd, value)
}

/// [`write_bincode`] with the payload written by `codec` ([`Codec::Stored`] for values that
/// are mostly dense floating point); [`read_bincode`] reads either.
///
/// # Errors
/// As [`write_bincode`].
///
/// # Panics
/// If `version == 0`.
pub fn write_bincode_as<T: Serialize>(
    path: &Path,
    magic: [u8; 4],
    version: u16,
    codec: Codec,
    value: &T,
) -> Result<()> {
    write_blob_with(path, magic, version, codec, Durability::Synced, |w| {
        encode_into(w, value, path)
    })
}

/// Encode `value` with bincode 2 (standard config, as every blob payload) into `w`: for
/// [`write_stream`] writers that put several values, or raw bytes, one after the other.
///
/// # Errors
/// [`Error::Io`] naming `path` (an encoding failure is reported as one).
pub fn encode_into<T: Serialize + ?Sized>(w: &mut dyn Write, value: &T, path: &Path) -> Result<()> {
    bincode::serde::encode_into_std_write(value, &mut &mut *w, bincode::config::standard())
        .map(|_| ())
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))
}

/// Read a blob written by [`write_bincode`], decoding as it decompresses.
///
/// # Errors
/// As [`read_blob`], plus [`Error::Corrupt`] when the payload is not a `T` (or has bytes
/// left over).
pub fn read_bincode<T: DeserializeOwned>(
    path: &Path,
    magic: [u8; 4],
    max_version: u16,
) -> Result<T> {
    read_bincode_seed(path, magic, max_version, std::marker::PhantomData::<T>)
}

/// [`read_bincode`] through a serde [`DeserializeSeed`]: for readers that decode a large
/// value into a layout of their own (or keep only part of it) as it streams by.
///
/// The file is memory-mapped, not read: its pages are the kernel's page cache, so a blob
/// as large as the value costs no anonymous memory beside the decoded value.
///
/// # Errors
/// As [`read_bincode`]; the seed's own errors are reported as "payload does not decode".
pub fn read_bincode_seed<V, S>(path: &Path, magic: [u8; 4], max_version: u16, seed: S) -> Result<V>
where
    S: for<'de> DeserializeSeed<'de, Value = V>,
{
    let file = File::open(path).at(path)?;
    // SAFETY: blobs are written under a temporary name and renamed into place, never
    // modified in place, so the mapped file does not change while it is read.
    let map = unsafe { memmap2::Mmap::map(&file) }.at(path)?;
    let bytes: &[u8] = &map;
    let c = check_blob(bytes, path, magic, max_version)?;
    let payload = &bytes[c.packed];
    let dec: Box<dyn std::io::Read> = match c.codec {
        Codec::Zstd => Box::new(
            zstd::stream::read::Decoder::new(payload)
                .map_err(|e| Error::corrupt(path, format!("payload does not decompress: {e}")))?,
        ),
        Codec::Stored => Box::new(payload),
    };
    let mut counted = CountRead { inner: dec, len: 0 };
    let mut decoder = bincode::serde::OwnedSerdeDecoder::from_reader(
        ReadAll(&mut counted),
        bincode::config::standard(),
    );
    let value = seed
        .deserialize(decoder.as_deserializer())
        .map_err(|e| Error::corrupt(path, format!("payload does not decode: {e}")))?;
    if counted.len != c.raw_len {
        return Err(Error::corrupt(
            path,
            format!(
                "payload decodes from {} of its {} bytes",
                counted.len, c.raw_len
            ),
        ));
    }
    Ok(value)
}

/// A `std::io::Read` as bincode's [`bincode::de::read::Reader`] (bincode's own adapter is
/// private to it).
struct ReadAll<R>(R);

impl<R: std::io::Read> bincode::de::read::Reader for ReadAll<R> {
    fn read(&mut self, bytes: &mut [u8]) -> std::result::Result<(), bincode::error::DecodeError> {
        self.0
            .read_exact(bytes)
            .map_err(|inner| bincode::error::DecodeError::Io {
                inner,
                additional: bytes.len(),
            })
    }
}

/// A reader that counts the bytes read through it.
struct CountRead<R: std::io::Read> {
    inner: R,
    len: u64,
}

impl<R: std::io::Read> std::io::Read for CountRead<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let k = self.inner.read(buf)?;
        self.len += k as u64;
        Ok(k)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const MAGIC: [u8; 4] = *b"MSTS";

    fn assert_corrupt(err: Error, needle: &str) {
        let msg = err.to_string();
        assert!(
            msg.contains("b.blob"),
            "message does not name the file: {msg}"
        );
        assert!(
            matches!(err, Error::Corrupt { .. }),
            "expected Corrupt: {msg}"
        );
        assert!(msg.contains(needle), "expected {needle:?} in: {msg}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn blob_round_trip(payload in proptest::collection::vec(any::<u8>(), 0..3000), v in 1u16..5) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("b.blob");
            write_blob(&p, MAGIC, v, &payload).unwrap();
            prop_assert_eq!(read_blob_with_version(&p, MAGIC, 5).unwrap(), (v, payload));
        }
    }

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct Sums {
        weights: Vec<f64>,
        name: String,
        k: Option<u32>,
    }

    #[test]
    fn bincode_round_trip_and_type_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.blob");
        let x = Sums {
            weights: (0..1000).map(|i| (i as f64).sin()).collect(),
            name: "dub".into(),
            k: Some(7),
        };
        write_bincode(&p, MAGIC, 2, &x).unwrap();
        assert_eq!(read_bincode::<Sums>(&p, MAGIC, 2).unwrap(), x);
        // Same bytes as the raw path would give (lengths in the footer are right).
        let raw = read_blob(&p, MAGIC, 2).unwrap();
        let direct = bincode::serde::encode_to_vec(&x, bincode::config::standard()).unwrap();
        assert_eq!(raw, direct);
        // A value that does not use all bytes is rejected.
        assert_corrupt(
            read_bincode::<u8>(&p, MAGIC, 2).unwrap_err(),
            "payload decodes",
        );
    }

    /// Each byte at `at` flipped by `mask` is refused with the error its place calls for.
    fn flips_are_named(bytes: &[u8], p: &Path, at: impl IntoIterator<Item = usize>, mask: u8) {
        let n = bytes.len();
        for k in at {
            let mut bad = bytes.to_vec();
            bad[k] ^= mask;
            let needle = match k {
                0..4 => "bad magic",
                _ if k >= n - 4 => "end marker",
                _ => "checksum mismatch",
            };
            assert_corrupt(decode_blob(&bad, p, MAGIC, 1).unwrap_err(), needle);
        }
    }

    /// `bytes` with its crc recomputed: damage a sound checksum does not catch.
    fn resealed(mut bytes: Vec<u8>) -> Vec<u8> {
        let n = bytes.len();
        let crc = crc32fast::hash(&bytes[..n - 8]);
        bytes[n - 8..n - 4].copy_from_slice(&crc.to_le_bytes());
        bytes
    }

    fn sample(dir: &Path) -> (std::path::PathBuf, Vec<u8>) {
        let p = dir.join("b.blob");
        let payload: Vec<u8> = (0..500u32).flat_map(|i| (i * i).to_le_bytes()).collect();
        write_blob(&p, MAGIC, 1, &payload).unwrap();
        (p.clone(), std::fs::read(&p).unwrap())
    }

    #[test]
    fn blob_corruption_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let (p, bytes) = sample(dir.path());
        let n = bytes.len();
        // Wrong magic (a file of another artefact).
        assert_corrupt(read_blob(&p, *b"MSXX", 1).unwrap_err(), "bad magic");
        // Truncation at several offsets.
        for cut in [0, 3, 4, 10, 31, n / 2, n - 4, n - 1] {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            assert_corrupt(read_blob(&p, MAGIC, 1).unwrap_err(), "truncated");
        }
        // Any flipped byte.
        flips_are_named(&bytes, &p, 0..n, 0x04);
    }

    #[test]
    fn stored_blobs_read_as_zstd_ones_and_their_damage_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.blob");
        let x = Sums {
            weights: (0..1000).map(|i| (i as f64).cos()).collect(),
            name: "basis".into(),
            k: None,
        };
        let zstd = dir.path().join("z.blob");
        write_bincode(&zstd, MAGIC, 1, &x).unwrap();
        for durability in [Durability::Synced, Durability::Cache] {
            write_stream(&p, MAGIC, 1, Codec::Stored, durability, |w| {
                encode_into(w, &x, &p)
            })
            .unwrap();
            assert_eq!(read_bincode::<Sums>(&p, MAGIC, 1).unwrap(), x);
            // The payload is the encoding itself, and the zstd blob holds the same value.
            assert_eq!(
                read_blob(&p, MAGIC, 1).unwrap(),
                read_blob(&zstd, MAGIC, 1).unwrap()
            );
            let bytes = std::fs::read(&p).unwrap();
            assert_eq!(bytes[6], CODEC_STORED);
            assert_eq!(
                bytes.len(),
                HEADER_LEN + FOOTER_LEN + 8000 + 1 + 2 + 5 + 1 + 1
            );
        }
        let bytes = std::fs::read(&p).unwrap();
        let n = bytes.len();
        flips_are_named(
            &bytes,
            &p,
            [0, 7, 8, 100, n / 2, n - 30, n - 9, n - 1],
            0x10,
        );
        // A sound checksum over a footer whose lengths disagree (a writer's bug) is refused.
        let mut bad = bytes.clone();
        bad[n - FOOTER_LEN] ^= 1;
        let bad = resealed(bad);
        assert_corrupt(
            decode_blob(&bad, &p, MAGIC, 1).unwrap_err(),
            "stored payload",
        );
        // An unknown codec is named.
        let mut bad = bytes;
        bad[6] = 7;
        let bad = resealed(bad);
        assert_corrupt(
            decode_blob(&bad, &p, MAGIC, 1).unwrap_err(),
            "unknown codec 7",
        );
    }

    #[test]
    fn newer_blob_version_is_incompatible() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.blob");
        write_blob(&p, MAGIC, 3, b"payload").unwrap();
        assert_eq!(read_blob(&p, MAGIC, 3).unwrap(), b"payload");
        let err = read_blob(&p, MAGIC, 2).unwrap_err();
        assert!(err.to_string().contains("b.blob"), "{err}");
        assert!(
            matches!(err, Error::IncompatibleFormat { found: 3, .. }),
            "{err}"
        );
    }
}
