//! Checked binary containers for the run's other artefacts (stage data passed between stages,
//! DUB sums, eigenvectors): a small header, a zstd payload, a crc32 footer.
//!
//! | bytes | content |
//! |---|---|
//! | 0..4 | magic, per artefact kind (e.g. `MSPC`) |
//! | 4..6 | content version `u16` LE |
//! | 6..14 | uncompressed payload length `u64` LE |
//! | 14..22 | compressed payload length `u64` LE |
//! | 22..22+c | zstd payload (level 3, single-threaded: deterministic bytes) |
//! | last 4 | crc32 of everything before it, `u32` LE |
//!
//! Typed helpers serialise with bincode 2 (serde, standard config).

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Error, IoContext, Result};
use crate::io::atomic::write_bytes_atomic;

const HEADER_BYTES: usize = 22;
const ZSTD_LEVEL: i32 = 3;

/// Encode a blob.
pub fn encode_blob(magic: [u8; 4], version: u16, payload: &[u8]) -> Vec<u8> {
    let compressed = zstd::bulk::compress(payload, ZSTD_LEVEL).expect("zstd compresses in memory");
    let mut out = Vec::with_capacity(HEADER_BYTES + compressed.len() + 4);
    out.extend_from_slice(&magic);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
    out.extend_from_slice(&compressed);
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// Decode a blob, checking magic, version (≤ `max_version`), lengths and checksum; `path`
/// only names the file in errors.
///
/// # Errors
/// [`Error::Corrupt`] or [`Error::IncompatibleFormat`] naming `path`.
pub fn decode_blob(bytes: &[u8], path: &Path, magic: [u8; 4], max_version: u16) -> Result<Vec<u8>> {
    if bytes.len() < HEADER_BYTES + 4 {
        return Err(Error::corrupt(path, format!("truncated: {} bytes is shorter than any blob", bytes.len())));
    }
    if bytes[..4] != magic {
        return Err(Error::corrupt(
            path,
            format!("bad magic {:?}, expected {:?}", String::from_utf8_lossy(&bytes[..4]), String::from_utf8_lossy(&magic)),
        ));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version > max_version || version == 0 {
        return Err(Error::IncompatibleFormat {
            path: path.to_path_buf(),
            found: version as u32,
            supported: format!("1..={max_version}"),
        });
    }
    let raw_len = u64::from_le_bytes(bytes[6..14].try_into().unwrap());
    let comp_len = u64::from_le_bytes(bytes[14..22].try_into().unwrap());
    let expected = (HEADER_BYTES as u64).checked_add(comp_len).and_then(|v| v.checked_add(4));
    if expected != Some(bytes.len() as u64) {
        return Err(Error::corrupt(
            path,
            format!("truncated or padded: header promises {comp_len} payload bytes, file holds {}", bytes.len()),
        ));
    }
    let body = &bytes[..bytes.len() - 4];
    let stored = u32::from_le_bytes(bytes[bytes.len() - 4..].try_into().unwrap());
    if crc32fast::hash(body) != stored {
        return Err(Error::corrupt(path, "checksum mismatch"));
    }
    let raw = zstd::bulk::decompress(&body[HEADER_BYTES..], raw_len as usize)
        .map_err(|e| Error::corrupt(path, format!("payload does not decompress: {e}")))?;
    if raw.len() as u64 != raw_len {
        return Err(Error::corrupt(path, "payload length differs from the header"));
    }
    Ok(raw)
}

/// Write a blob atomically.
///
/// # Errors
/// [`Error::Io`].
pub fn write_blob(path: &Path, magic: [u8; 4], version: u16, payload: &[u8]) -> Result<()> {
    write_bytes_atomic(path, &encode_blob(magic, version, payload))
}

/// Read and check a blob.
///
/// # Errors
/// [`Error::Io`], [`Error::Corrupt`], [`Error::IncompatibleFormat`], naming the file.
pub fn read_blob(path: &Path, magic: [u8; 4], max_version: u16) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).at(path)?;
    decode_blob(&bytes, path, magic, max_version)
}

/// Serialise `value` with bincode into a blob.
///
/// # Errors
/// [`Error::Io`].
pub fn write_bincode<T: Serialize + ?Sized>(path: &Path, magic: [u8; 4], version: u16, value: &T) -> Result<()> {
    let payload = bincode::serde::encode_to_vec(value, bincode::config::standard())
        .expect("in-memory values serialise");
    write_blob(path, magic, version, &payload)
}

/// Read a blob written by [`write_bincode`].
///
/// # Errors
/// As [`read_blob`], and [`Error::Corrupt`] when the payload does not decode as `T`.
pub fn read_bincode<T: DeserializeOwned>(path: &Path, magic: [u8; 4], max_version: u16) -> Result<T> {
    let payload = read_blob(path, magic, max_version)?;
    let (value, used) = bincode::serde::decode_from_slice(&payload, bincode::config::standard())
        .map_err(|e| Error::corrupt(path, format!("payload does not decode: {e}")))?;
    if used != payload.len() {
        return Err(Error::corrupt(path, "trailing bytes after the payload"));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: [u8; 4] = *b"TEST";

    #[test]
    fn round_trip_and_every_corruption_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        let value: Vec<(u32, f64)> = (0..500).map(|i| (i, i as f64 * 0.5)).collect();
        write_bincode(&p, M, 1, &value).unwrap();
        assert_eq!(read_bincode::<Vec<(u32, f64)>>(&p, M, 1).unwrap(), value);
        let good = std::fs::read(&p).unwrap();
        assert_eq!(good, encode_blob(M, 1, &bincode::serde::encode_to_vec(&value, bincode::config::standard()).unwrap()));
        for i in 0..good.len() {
            let mut bad = good.clone();
            bad[i] ^= 0x10;
            let e = decode_blob(&bad, &p, M, 1);
            assert!(e.is_err(), "flipped byte {i} not detected");
            assert!(e.unwrap_err().to_string().contains("x.bin"));
        }
        for cut in [0, 3, 21, good.len() / 2, good.len() - 1] {
            let e = decode_blob(&good[..cut], &p, M, 1).unwrap_err().to_string();
            assert!(e.contains("x.bin") && e.contains("truncated"), "{e}");
        }
        let e = read_bincode::<Vec<(u32, f64)>>(&p, *b"ELSE", 1).unwrap_err().to_string();
        assert!(e.contains("bad magic"), "{e}");
        write_bincode(&p, M, 2, &value).unwrap();
        let e = read_bincode::<Vec<(u32, f64)>>(&p, M, 1).unwrap_err();
        assert!(matches!(e, Error::IncompatibleFormat { found: 2, .. }), "{e}");
    }
}
