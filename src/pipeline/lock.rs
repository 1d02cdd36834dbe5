//! The run directory's lock: one run at a time in a run directory.
//!
//! Two runs writing one directory would overwrite each other's temporary files and manifest
//! (the loser dies of missing files, or both do). So the run that opens a directory takes an
//! exclusive `flock(2)` on `run_dir/lock` and holds it until it ends, and writes its process
//! id, host and start time into the file for the message the next one prints. An advisory
//! lock, not a PID file, because the kernel drops it with the process however it ends: a run
//! killed with SIGKILL leaves no stale lock to clean up (the file stays, unlocked, and the
//! next run takes it over), and a PID from another host of a cluster need not be judged
//! alive or dead. Under MPI rank 0 holds it for the whole job.
//!
//! On a file system without `flock` (some network mounts) the run goes on unlocked, with a
//! warning: refusing would make such directories unusable.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, IoContext, Result};

/// File name of the lock inside a run directory.
pub const LOCK_FILE: &str = "lock";

/// A held run-directory lock; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct RunLock {
    _file: Option<File>,
}

impl RunLock {
    /// Take the lock of `run_dir` (which exists), or fail naming the run that holds it.
    ///
    /// # Errors
    /// [`Error::RunDir`] when another process holds it; [`Error::Io`].
    pub fn acquire(run_dir: &Path) -> Result<RunLock> {
        let path = run_dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .at(&path)?;
        match try_lock(&file) {
            Ok(true) => {}
            Ok(false) => {
                let mut owner = String::new();
                let _ = file.read_to_string(&mut owner);
                let owner = owner.trim();
                let who = if owner.is_empty() {
                    "another run".to_string()
                } else {
                    format!("another run ({owner})")
                };
                return Err(Error::RunDir {
                    path: run_dir.to_path_buf(),
                    reason: format!(
                        "is in use by {who}: wait for it to end, or choose another job.run_dir \
                         (lock {})",
                        path.display()
                    ),
                });
            }
            Err(e) => {
                tracing::warn!(
                    "{}: cannot lock ({e}); running without protection against a second run \
                     in the same directory",
                    path.display()
                );
                return Ok(RunLock { _file: None });
            }
        }
        let host = hostname();
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let text = format!(
            "pid {} on {host}, since {since} (seconds since 1970)\n",
            std::process::id()
        );
        file.set_len(0).at(&path)?;
        file.rewind().at(&path)?;
        file.write_all(text.as_bytes()).at(&path)?;
        Ok(RunLock { _file: Some(file) })
    }
}

/// The lock file's path in `run_dir`.
pub fn lock_path(run_dir: &Path) -> PathBuf {
    run_dir.join(LOCK_FILE)
}

/// `Ok(true)` when the lock was taken, `Ok(false)` when another process holds it.
#[cfg(unix)]
fn try_lock(file: &File) -> std::io::Result<bool> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a valid open descriptor has no other precondition.
    let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.kind() == std::io::ErrorKind::WouldBlock {
        Ok(false)
    } else {
        Err(e)
    }
}

#[cfg(not(unix))]
fn try_lock(_file: &File) -> std::io::Result<bool> {
    Ok(true)
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "this host".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_naming_the_holder_and_taken_once_released() {
        let dir = tempfile::tempdir().unwrap();
        let held = RunLock::acquire(dir.path()).unwrap();
        // flock locks belong to the open file description: a second open in this process
        // conflicts just as another process would.
        let e = RunLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("in use") && e.contains(&format!("pid {}", std::process::id())),
            "{e}"
        );
        drop(held);
        let again = RunLock::acquire(dir.path());
        assert!(again.is_ok(), "{again:?}");
    }
}
