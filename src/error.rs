//! The crate's one error type. Every variant carries the context a user needs to act on it
//! (the file, the key, the element, the stage), so that `main` can print it as one line.

use std::path::PathBuf;

/// Everything that can go wrong in medial-stream, with where it went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An operating-system I/O failure on a named file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory being read or written.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A point-cloud or mesh file whose content is wrong (malformed header, truncated body,
    /// NaN coordinates, ...). `location` says where: a line, an element index or a byte offset.
    #[error("{}: {location}: {reason}", path.display())]
    Input {
        /// The input file.
        path: PathBuf,
        /// Where in the file, e.g. `line 7`, `vertex 1203`, `byte 4096`.
        location: String,
        /// What is wrong.
        reason: String,
    },

    /// A file whose format we cannot read at all.
    #[error("{}: unsupported format: {reason}", path.display())]
    UnsupportedFormat {
        /// The file.
        path: PathBuf,
        /// Why (unknown extension, unsupported PLY encoding, ...).
        reason: String,
    },

    /// A job-file or command-line setting that is unknown, of the wrong type or out of range.
    #[error("config: `{key}`: {reason}")]
    Config {
        /// The dotted key, e.g. `kernel.sigma_e`.
        key: String,
        /// What is wrong, including the file and line where known.
        reason: String,
    },

    /// An on-disk artefact of ours (chunk, manifest, map) that fails validation.
    #[error("{}: corrupt: {reason}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What check failed.
        reason: String,
    },

    /// An artefact written by an incompatible version of medial-stream.
    #[error("{}: format version {found} is not supported (this build reads {supported})", path.display())]
    IncompatibleFormat {
        /// The file.
        path: PathBuf,
        /// The version found in the file.
        found: u32,
        /// The versions this build reads, e.g. `1..=1`.
        supported: String,
    },

    /// A stage that cannot run within the job's memory budget.
    #[error(
        "stage `{stage}` needs at least {requested} bytes but the memory budget leaves {available}"
    )]
    Budget {
        /// The stage name.
        stage: String,
        /// The minimum the stage needs.
        requested: u64,
        /// What the budget leaves.
        available: u64,
    },

    /// A numerical failure (no convergence, singular system) in a named stage.
    #[error("stage `{stage}`: {reason}")]
    Numerical {
        /// The stage name.
        stage: String,
        /// What failed.
        reason: String,
    },

    /// A run directory that belongs to another job or input.
    #[error("{}: {reason}", path.display())]
    RunDir {
        /// The run directory.
        path: PathBuf,
        /// Why it cannot be used.
        reason: String,
    },
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`Error::Input`] for `path` at `location`.
    pub fn input(
        path: impl Into<PathBuf>,
        location: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        Error::Input {
            path: path.into(),
            location: location.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Config`] for `key`.
    pub fn config(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config {
            key: key.into(),
            reason: reason.into(),
        }
    }

    /// An [`Error::Corrupt`] for `path`.
    pub fn corrupt(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Corrupt {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

/// Attach a path to an `io::Result`.
pub trait IoContext<T> {
    /// Map an I/O error to [`Error::Io`] naming `path`.
    fn at(self, path: impl Into<PathBuf>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl Into<PathBuf>) -> Result<T> {
        self.map_err(|e| Error::io(path, e))
    }
}
