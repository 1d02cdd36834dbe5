//! Scratch files a stage writes front to back and reads back itself: records in the
//! machine's byte order, never outputs (a run's outputs go through `io::atomic`).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use bytemuck::Pod;

use crate::error::{Error, IoContext, Result};

/// A file written front to back.
pub(crate) struct Appender {
    w: BufWriter<File>,
    path: PathBuf,
}

impl Appender {
    pub(crate) fn create(path: &Path) -> Result<Appender> {
        Ok(Appender {
            w: BufWriter::with_capacity(1 << 20, File::create(path).at(path)?),
            path: path.to_path_buf(),
        })
    }

    pub(crate) fn put<T: Pod>(&mut self, v: &[T]) -> Result<()> {
        self.w.write_all(bytemuck::cast_slice(v)).at(&self.path)
    }

    /// Write out the buffer; the file is then whole for any reader of the process.
    pub(crate) fn flush(self) -> Result<File> {
        let path = self.path;
        self.w
            .into_inner()
            .map_err(|e| Error::io(&path, e.into_error()))
    }

    /// [`Appender::flush`], then ask the disk to keep the data.
    pub(crate) fn finish(self) -> Result<()> {
        self.flush()?.sync_data().ok();
        Ok(())
    }
}
