//! The run directory's manifest: the one commit point of a run.
//!
//! `manifest.json` lists, per stage, the stage's fingerprint (a hash of its parameters, its
//! inputs' fingerprints and the format versions), its output files with sizes and checksums,
//! and its report. A stage counts as done only when the manifest says so *and* its outputs
//! still verify; the manifest is rewritten atomically after each stage, so a crash at any
//! moment leaves either the old or the new manifest, never a torn one.
//!
//! Each stage directory also keeps its own record, `NN-name/stage.json`: the stage's entry
//! and the input it was made from, written when the stage commits, just before the manifest.
//! A manifest that is damaged or deleted from outside (a crash cannot tear it) is rebuilt from
//! these records after a verification pass over their outputs ([`load_or_rebuild`]): it costs
//! the hashing of the outputs, not the run. The records are not listed in the manifest (they
//! hold the reports, timings included) and are never removed as unlisted files.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::io::atomic::write_bytes_atomic;

/// Version of the manifest layout itself.
pub const MANIFEST_FORMAT_VERSION: u32 = 1;

/// File name of the manifest inside a run directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// File name of a stage's own record inside its directory.
pub const STAGE_RECORD_FILE: &str = "stage.json";

/// A stage directory's own record of its committed entry.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageRecord {
    /// [`MANIFEST_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// The stage's name.
    pub stage: String,
    /// The input the run directory was made from, as the manifest names it.
    pub input: String,
    /// Its fingerprint.
    pub input_fingerprint: String,
    /// The stage's entry, as the manifest holds it.
    pub entry: StageEntry,
}

/// Write `stage_dir/stage.json` for the entry of `stage` in `manifest` (atomically).
///
/// # Errors
/// [`Error::Io`].
pub fn write_stage_record(stage_dir: &Path, stage: &str, manifest: &Manifest) -> Result<()> {
    let Some(entry) = manifest.stages.get(stage) else {
        return Ok(());
    };
    let record = StageRecord {
        format_version: MANIFEST_FORMAT_VERSION,
        stage: stage.to_string(),
        input: manifest.input.clone(),
        input_fingerprint: manifest.input_fingerprint.clone(),
        entry: entry.clone(),
    };
    let mut text = serde_json::to_string_pretty(&record).expect("record serialises");
    text.push('\n');
    write_bytes_atomic(&stage_dir.join(STAGE_RECORD_FILE), text.as_bytes())
}

/// How [`load_or_rebuild`] found the manifest.
#[derive(Debug, Clone, PartialEq)]
pub enum Found {
    /// `manifest.json` read as it is.
    Read(Manifest),
    /// `manifest.json` missing or damaged (`why`), rebuilt from the stage records: `stages`
    /// of them verified, `dropped` had outputs that no longer do (their stages rerun).
    Rebuilt {
        /// The manifest made from the records.
        manifest: Manifest,
        /// What was wrong with `manifest.json`.
        why: String,
        /// Records whose outputs all verified.
        stages: usize,
        /// Records left out because an output is missing or differs.
        dropped: usize,
    },
}

impl Found {
    /// The manifest, however it was found.
    pub fn manifest(&self) -> &Manifest {
        match self {
            Found::Read(m) | Found::Rebuilt { manifest: m, .. } => m,
        }
    }

    /// The manifest, however it was found.
    pub fn into_manifest(self) -> Manifest {
        match self {
            Found::Read(m) | Found::Rebuilt { manifest: m, .. } => m,
        }
    }
}

/// The run directory's manifest: `manifest.json`, or when that is missing or does not parse,
/// one rebuilt from the stage directories' records whose outputs all still verify. `Ok(None)`
/// when there is neither (not a run directory, or a new one).
///
/// # Errors
/// [`Error::Corrupt`] when `manifest.json` is damaged and no stage record is left to rebuild
/// it from; [`Error::IncompatibleFormat`] for a newer manifest; [`Error::Io`].
pub fn load_or_rebuild(run_dir: &Path) -> Result<Option<Found>> {
    let why = match Manifest::load(run_dir) {
        Ok(Some(m)) => return Ok(Some(Found::Read(m))),
        Ok(None) => format!("{MANIFEST_FILE} is missing"),
        Err(Error::Corrupt { path, reason }) => {
            let records = stage_records(run_dir)?;
            if records.is_empty() {
                return Err(Error::Corrupt { path, reason });
            }
            reason
        }
        Err(e) => return Err(e),
    };
    let records = stage_records(run_dir)?;
    let Some(first) = records.first() else {
        return Ok(None);
    };
    // Records of one run directory share its input (another input clears the directory);
    // should they not, the most recent commit's input wins and the rest are dropped.
    let latest = records
        .iter()
        .max_by_key(|(t, _)| *t)
        .map_or(&first.1, |(_, r)| r);
    let mut manifest = Manifest::new(&latest.input, &latest.input_fingerprint);
    let mut dropped = 0;
    for (_, r) in &records {
        let fits = r.input_fingerprint == manifest.input_fingerprint
            && r.entry.complete
            && r.entry
                .outputs
                .iter()
                .all(|a| verify_artifact(run_dir, a).is_ok());
        if fits {
            manifest.stages.insert(r.stage.clone(), r.entry.clone());
        } else {
            dropped += 1;
        }
    }
    let stages = manifest.stages.len();
    Ok(Some(Found::Rebuilt {
        manifest,
        why,
        stages,
        dropped,
    }))
}

/// The stage records that parse, with their modification times, in directory order.
fn stage_records(run_dir: &Path) -> Result<Vec<(std::time::SystemTime, StageRecord)>> {
    let entries = match std::fs::read_dir(run_dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(Error::io(run_dir, e)),
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir() && is_stage_dir_name(&p.file_name().unwrap_or_default().to_string_lossy())
        })
        .collect();
    dirs.sort();
    let mut out = vec![];
    for d in dirs {
        let path = d.join(STAGE_RECORD_FILE);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let Ok(record) = serde_json::from_str::<StageRecord>(&text) else {
            tracing::warn!("{}: stage record does not parse; ignored", path.display());
            continue;
        };
        if record.format_version > MANIFEST_FORMAT_VERSION {
            continue;
        }
        let when = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .unwrap_or(std::time::UNIX_EPOCH);
        out.push((when, record));
    }
    Ok(out)
}

/// Whether a directory name has the shape of a stage directory, `NN-name`.
pub fn is_stage_dir_name(name: &str) -> bool {
    name.len() > 3
        && name.as_bytes()[..2].iter().all(u8::is_ascii_digit)
        && name.as_bytes()[2] == b'-'
}

/// One output file of a stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct Artifact {
    /// Path relative to the run directory, with `/` separators.
    pub path: String,
    /// Size in bytes.
    pub bytes: u64,
    /// blake3 of the content, hex.
    pub blake3: String,
}

/// What the manifest records of a finished stage.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageEntry {
    /// Hash of the stage's parameters, upstream fingerprints and format versions.
    pub fingerprint: String,
    /// False while a resumable stage (the kernel) is part-way: its outputs so far are
    /// committed one by one and reused by the next run.
    pub complete: bool,
    /// The stage's outputs.
    pub outputs: Vec<Artifact>,
    /// The stage's report (statistics, timings), as written into `report.json`.
    pub report: serde_json::Value,
}

/// The whole manifest.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Fingerprint of the job's input (file content hash, or the builtin shape's parameters).
    pub input_fingerprint: String,
    /// The input as the job named it, for error messages.
    pub input: String,
    /// Finished stages by name.
    pub stages: BTreeMap<String, StageEntry>,
}

impl Manifest {
    /// A fresh manifest for `input`.
    pub fn new(input: &str, input_fingerprint: &str) -> Manifest {
        Manifest {
            format_version: MANIFEST_FORMAT_VERSION,
            input_fingerprint: input_fingerprint.to_string(),
            input: input.to_string(),
            stages: BTreeMap::new(),
        }
    }

    /// Read `run_dir/manifest.json`; `Ok(None)` when there is none.
    ///
    /// # Errors
    /// [`Error::Corrupt`] when it does not parse, [`Error::IncompatibleFormat`] when newer.
    pub fn load(run_dir: &Path) -> Result<Option<Manifest>> {
        let path = run_dir.join(MANIFEST_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| Error::corrupt(&path, format!("manifest does not parse: {e}")))?;
        if m.format_version > MANIFEST_FORMAT_VERSION {
            return Err(Error::IncompatibleFormat {
                path,
                found: m.format_version,
                supported: format!("1..={MANIFEST_FORMAT_VERSION}"),
            });
        }
        Ok(Some(m))
    }

    /// Atomically write `run_dir/manifest.json`.
    ///
    /// # Errors
    /// [`Error::Io`].
    pub fn save(&self, run_dir: &Path) -> Result<()> {
        let mut text = serde_json::to_string_pretty(self).expect("manifest serialises");
        text.push('\n');
        crate::faults::checkpoint("manifest: before save");
        write_bytes_atomic(&run_dir.join(MANIFEST_FILE), text.as_bytes())?;
        crate::faults::checkpoint("manifest: after save");
        Ok(())
    }

    /// The entry of `stage` if its fingerprint matches and every output verifies.
    pub fn valid_entry(
        &self,
        run_dir: &Path,
        stage: &str,
        fingerprint: &str,
    ) -> Option<&StageEntry> {
        let e = self.stages.get(stage)?;
        if e.fingerprint != fingerprint || !e.complete {
            return None;
        }
        e.outputs
            .iter()
            .all(|a| verify_artifact(run_dir, a).is_ok())
            .then_some(e)
    }

    /// Every file path the manifest lists, relative to the run directory.
    pub fn listed_files(&self) -> impl Iterator<Item = &str> {
        self.stages
            .values()
            .flat_map(|e| e.outputs.iter().map(|a| a.path.as_str()))
    }
}

/// Describe `path` (inside `run_dir`) as an [`Artifact`], hashing its content.
///
/// # Errors
/// [`Error::Io`].
pub fn artifact(run_dir: &Path, path: &Path) -> Result<Artifact> {
    let rel = path.strip_prefix(run_dir).unwrap_or(path);
    let (bytes, hash) = hash_file(path)?;
    Ok(Artifact {
        path: rel.to_string_lossy().replace('\\', "/"),
        bytes,
        blake3: hash,
    })
}

/// Check that an artifact's file exists with the recorded size and hash.
///
/// # Errors
/// [`Error::Corrupt`] naming the file and what differs.
pub fn verify_artifact(run_dir: &Path, a: &Artifact) -> Result<()> {
    let path = run_dir.join(&a.path);
    let meta = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
    if meta.len() != a.bytes {
        return Err(Error::corrupt(
            &path,
            format!(
                "size {} differs from the manifest's {}",
                meta.len(),
                a.bytes
            ),
        ));
    }
    let (_, hash) = hash_file(&path)?;
    if hash != a.blake3 {
        return Err(Error::corrupt(
            &path,
            "content differs from the manifest's checksum",
        ));
    }
    Ok(())
}

/// Size and blake3 (hex) of a file, streamed.
///
/// # Errors
/// [`Error::Io`].
pub fn hash_file(path: &Path) -> Result<(u64, String)> {
    let mut f = std::fs::File::open(path).at(path)?;
    let mut hasher = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).at(path)?;
        if n == 0 {
            break;
        }
        total += n as u64;
        hasher.update(&buf[..n]);
    }
    Ok((total, hasher.finalize().to_hex().to_string()))
}

/// A stage fingerprint: blake3 over the stage name, its parameters (as JSON), the format
/// versions it writes and the fingerprints of the stages it reads.
pub fn fingerprint<P: Serialize>(
    stage: &str,
    params: &P,
    versions: &[u32],
    upstream: &[&str],
) -> String {
    let mut h = blake3::Hasher::new();
    h.update(b"medial-stream stage\0");
    h.update(stage.as_bytes());
    h.update(b"\0");
    h.update(
        serde_json::to_string(params)
            .expect("params serialise")
            .as_bytes(),
    );
    for v in versions {
        h.update(&v.to_le_bytes());
    }
    for u in upstream {
        h.update(b"\0");
        h.update(u.as_bytes());
    }
    h.finalize().to_hex()[..32].to_string()
}

/// Remove files under `run_dir` that the manifest does not list and that no stage of this
/// run is about to rewrite: leftovers of a crash (`.*.tmp`) and outputs of stale stages.
/// Only files inside stage directories (`NN-name/`) are touched, never anything else.
///
/// # Errors
/// [`Error::Io`].
pub fn remove_unlisted(
    run_dir: &Path,
    manifest: &Manifest,
    keep_dirs: &[&str],
) -> Result<Vec<PathBuf>> {
    let listed: std::collections::HashSet<&str> = manifest.listed_files().collect();
    let mut removed = Vec::new();
    let entries = match std::fs::read_dir(run_dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(removed),
        Err(e) => return Err(Error::io(run_dir, e)),
    };
    for entry in entries {
        let entry = entry.at(run_dir)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let is_stage_dir = entry.file_type().at(entry.path())?.is_dir() && is_stage_dir_name(&name);
        if is_stage_dir && !keep_dirs.contains(&name.as_str()) {
            remove_unlisted_in(run_dir, &entry.path(), &listed, &mut removed)?;
        } else if name.starts_with('.') && name.ends_with(".tmp") {
            std::fs::remove_file(entry.path()).at(entry.path())?;
            removed.push(entry.path());
        }
    }
    Ok(removed)
}

/// Remove the files under `dir` (a stage directory of `run_dir`) that the manifest does not
/// list, and the subdirectories that this leaves empty: what a stage leaves behind once its
/// outputs are committed (the kernel's upper chunks).
///
/// # Errors
/// [`Error::Io`].
pub fn remove_unlisted_under(
    run_dir: &Path,
    manifest: &Manifest,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    let listed: std::collections::HashSet<&str> = manifest.listed_files().collect();
    let mut removed = Vec::new();
    if dir.is_dir() {
        remove_unlisted_in(run_dir, dir, &listed, &mut removed)?;
    }
    Ok(removed)
}

fn remove_unlisted_in(
    run_dir: &Path,
    dir: &Path,
    listed: &std::collections::HashSet<&str>,
    removed: &mut Vec<PathBuf>,
) -> Result<()> {
    for entry in std::fs::read_dir(dir).at(dir)? {
        let entry = entry.at(dir)?;
        let path = entry.path();
        if entry.file_type().at(&path)?.is_dir() {
            remove_unlisted_in(run_dir, &path, listed, removed)?;
            if std::fs::read_dir(&path).at(&path)?.next().is_none() {
                std::fs::remove_dir(&path).at(&path)?;
            }
            continue;
        }
        let rel = path
            .strip_prefix(run_dir)
            .unwrap_or(&path)
            .to_string_lossy()
            .replace('\\', "/");
        // A stage directory's record sits at its top and outlives the manifest's listing.
        let record = path.file_name().is_some_and(|n| n == STAGE_RECORD_FILE)
            && path.parent().and_then(Path::parent) == Some(run_dir);
        if !listed.contains(rel.as_str()) && !record {
            std::fs::remove_file(&path).at(&path)?;
            removed.push(path);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_verification() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path();
        std::fs::create_dir_all(run.join("01-ingest")).unwrap();
        let f = run.join("01-ingest/points.bin");
        std::fs::write(&f, b"hello").unwrap();
        let mut m = Manifest::new("builtin:hand", "abc");
        m.stages.insert(
            "ingest".into(),
            StageEntry {
                fingerprint: "fp".into(),
                complete: true,
                outputs: vec![artifact(run, &f).unwrap()],
                report: serde_json::json!({"points": 5}),
            },
        );
        m.save(run).unwrap();
        let back = Manifest::load(run).unwrap().unwrap();
        assert_eq!(back, m);
        assert!(back.valid_entry(run, "ingest", "fp").is_some());
        assert!(back.valid_entry(run, "ingest", "other").is_none());
        std::fs::write(&f, b"hellp").unwrap(); // same size, flipped byte
        assert!(back.valid_entry(run, "ingest", "fp").is_none());
        let e = verify_artifact(run, &back.stages["ingest"].outputs[0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("points.bin") && e.contains("checksum"), "{e}");
    }

    #[test]
    fn unlisted_files_in_stage_dirs_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path();
        std::fs::create_dir_all(run.join("04-kernel")).unwrap();
        let kept = run.join("04-kernel/chunk-0000.msch");
        let stray = run.join("04-kernel/.chunk-0001.msch.tmp");
        std::fs::write(&kept, b"a").unwrap();
        std::fs::write(&stray, b"b").unwrap();
        std::fs::write(run.join("notes.txt"), b"user file").unwrap();
        let mut m = Manifest::new("x", "y");
        m.stages.insert(
            "kernel".into(),
            StageEntry {
                fingerprint: "f".into(),
                complete: true,
                outputs: vec![artifact(run, &kept).unwrap()],
                report: serde_json::Value::Null,
            },
        );
        let removed = remove_unlisted(run, &m, &[]).unwrap();
        assert_eq!(removed, vec![stray.clone()]);
        assert!(kept.exists() && !stray.exists() && run.join("notes.txt").exists());
    }

    #[test]
    fn fingerprint_depends_on_everything() {
        let a = fingerprint("kernel", &serde_json::json!({"s": 2.0}), &[1], &["up"]);
        assert_eq!(
            a,
            fingerprint("kernel", &serde_json::json!({"s": 2.0}), &[1], &["up"])
        );
        assert_ne!(
            a,
            fingerprint("kernel", &serde_json::json!({"s": 2.5}), &[1], &["up"])
        );
        assert_ne!(
            a,
            fingerprint("kernel", &serde_json::json!({"s": 2.0}), &[2], &["up"])
        );
        assert_ne!(
            a,
            fingerprint("kernel", &serde_json::json!({"s": 2.0}), &[1], &["up2"])
        );
        assert_ne!(
            a,
            fingerprint("eigen", &serde_json::json!({"s": 2.0}), &[1], &["up"])
        );
    }

    #[test]
    fn garbage_manifest_is_reported_as_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(MANIFEST_FILE), b"{ not json").unwrap();
        let e = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("manifest.json") && e.contains("corrupt"), "{e}");
    }
}
