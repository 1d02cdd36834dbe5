//! Atomic file writes: write a temporary file in the same directory, fsync it, rename it over
//! the target, fsync the directory. A reader (or a resumed run) sees either the old file or the
//! complete new one, never a half-written file — the rule every output of a run follows.
//! Checkpoints may skip the fsyncs ([`Durability::Cache`]): whole after a crash of the
//! process, possibly torn after a power cut, which their readers detect.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};

/// The temporary name used while `path` is being written: `.NAME.tmp` in the same directory.
/// Files with this shape are garbage after a crash and a run removes them.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Whether an atomic write also survives a power cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// fsync the file before the rename and the directory after it: outputs.
    Synced,
    /// Rename only: the file survives the process (a crash, a kill), not a power cut. For
    /// checkpoints that a reader checks (crc, hash) and can do without: a torn one is
    /// detected and the work it saved is redone, and not waiting for the disk makes them
    /// cheap enough to write often.
    Cache,
}

/// Write `path` atomically: `fill` writes the content into a buffered writer; if it or any
/// step fails, the temporary file is removed and `path` is untouched.
///
/// # Errors
/// Whatever `fill` returns, or [`Error::Io`] naming the file.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    write_atomic_as(path, Durability::Synced, fill)
}

/// [`write_atomic`] with the given [`Durability`].
///
/// # Errors
/// Whatever `fill` returns, or [`Error::Io`] naming the file.
pub fn write_atomic_as<F>(path: &Path, durability: Durability, fill: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    write_atomic_file_as(path, durability, |file| {
        let mut w = BufWriter::with_capacity(1 << 20, file);
        fill(&mut w)?;
        w.into_inner()
            .map_err(|e| Error::io(temp_path(path), e.into_error()))
    })
}

/// [`write_atomic`] for writers that must own their file (the `las` crate's): `fill` takes
/// the temporary file and hands it back, flushed, when it is complete.
///
/// # Errors
/// Whatever `fill` returns, or [`Error::Io`] naming the file.
pub fn write_atomic_file<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(File) -> Result<File>,
{
    write_atomic_file_as(path, Durability::Synced, fill)
}

fn write_atomic_file_as<F>(path: &Path, durability: Durability, fill: F) -> Result<()>
where
    F: FnOnce(File) -> Result<File>,
{
    let tmp = temp_path(path);
    let result = (|| {
        let file = File::create(&tmp).at(&tmp)?;
        let file = fill(file)?;
        commit(path, file, durability)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Make the complete temporary file of `path` ([`temp_path`], open as `file`) the file at
/// `path`: fsync it (with [`Durability::Synced`]), rename it over `path`, fsync the
/// directory. For a writer that fills the temporary file over many calls
/// ([`crate::io::ply::PlyMeshWriter`]); on an error the caller removes the temporary file.
///
/// # Errors
/// [`Error::Io`] naming the file.
pub fn commit(path: &Path, file: File, durability: Durability) -> Result<()> {
    let tmp = temp_path(path);
    let synced = durability == Durability::Synced;
    if synced {
        file.sync_all().at(&tmp)?;
    }
    drop(file);
    crate::faults::checkpoint_file("write_atomic: before rename", path);
    fs::rename(&tmp, path).at(path)?;
    if synced {
        sync_dir(path)?;
    }
    crate::faults::checkpoint_file("write_atomic: after rename", path);
    Ok(())
}

/// Write `bytes` to `path` atomically.
///
/// # Errors
/// [`Error::Io`] naming the file.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).at(path))
}

/// fsync the directory holding `path`, so that a rename survives a power cut.
fn sync_dir(path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    // Directories cannot be opened for syncing on every platform; where they cannot, the
    // rename is still atomic, only its durability across a power cut is weaker.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cache_write_replaces_the_file_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ckpt.bin");
        write_bytes_atomic(&p, b"old").unwrap();
        write_atomic_as(&p, Durability::Cache, |w| w.write_all(b"new").at(&p)).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"new");
        let r = write_atomic_as(&p, Durability::Cache, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::corrupt(&p, "simulated failure"))
        });
        assert!(r.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"new");
        assert!(!temp_path(&p).exists());
    }

    #[test]
    fn failed_fill_leaves_target_untouched_and_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.bin");
        write_bytes_atomic(&p, b"old").unwrap();
        let r = write_atomic(&p, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::corrupt(&p, "simulated failure"))
        });
        assert!(r.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert!(!temp_path(&p).exists());
        write_bytes_atomic(&p, b"new").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"new");
    }
}
