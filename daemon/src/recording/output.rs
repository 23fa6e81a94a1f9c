//! The streams under the MCAP writer: the [`Output`] a segment is written to (a file in the
//! daemon, an in-memory fake in tests), the [`Opener`] that creates them, and the byte count
//! that rotation reads. Depends only on [`super::config`] (for its error type).

use std::fs::File;
use std::io::{self, BufWriter, Seek, Write};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use super::config::RecorderError;

/// Buffer between the MCAP writer and the file.
const FILE_BUFFER_BYTES: usize = 64 * 1024;

/// The stream under the MCAP writer: a file in the daemon, an in-memory fake in tests.
pub(super) trait Output: Write + Seek + Send + 'static {
    /// Makes everything written durable.
    fn close(&mut self) -> io::Result<()> {
        self.flush()
    }
    /// Like [`Output::close`], but the wait for the disk may happen on another thread: used at
    /// rotation, where an fsync of a full segment can take longer than the ring holds records.
    fn close_soon(&mut self) -> io::Result<()> {
        self.close()
    }
}

impl Output for BufWriter<File> {
    fn close(&mut self) -> io::Result<()> {
        self.flush()?;
        self.get_ref().sync_all()
    }
    fn close_soon(&mut self) -> io::Result<()> {
        self.flush()?;
        let file = self.get_ref().try_clone()?;
        let spawned = std::thread::Builder::new().name("tandem-rec-sync".into()).spawn(move || {
            if let Err(e) = file.sync_all() {
                tracing::warn!("recorder: fsync of a finished segment failed: {e}");
            }
        });
        match spawned {
            Ok(_) => Ok(()),
            // No thread to spare: wait here instead.
            Err(_) => self.get_ref().sync_all(),
        }
    }
}

/// Opens segment files.
pub(super) trait Opener: Send + 'static {
    type Out: Output;
    /// Creates `path`; an existing file is replaced only if `replace` (the first segment, whose
    /// name was asked for), otherwise it is an `AlreadyExists` error and is left alone.
    fn open(&mut self, path: &Path, replace: bool) -> Result<Self::Out, RecorderError>;
    /// Bytes free for an unprivileged writer on the file system of `path`, if known.
    fn free_bytes(&self, _path: &Path) -> Option<u64> {
        None
    }
    /// Deletes a finished segment (retention).
    fn remove(&mut self, path: &Path) -> io::Result<()> {
        std::fs::remove_file(path)
    }
}

/// Real files, with missing folders created.
pub(super) struct FileOpener;

impl Opener for FileOpener {
    type Out = BufWriter<File>;

    fn open(&mut self, path: &Path, replace: bool) -> Result<Self::Out, RecorderError> {
        open_file(path, replace)
    }

    fn free_bytes(&self, path: &Path) -> Option<u64> {
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let s = nix::sys::statvfs::statvfs(dir).ok()?;
        Some(s.blocks_available().saturating_mul(s.fragment_size()))
    }
}

pub(super) fn open_file(path: &Path, replace: bool) -> Result<BufWriter<File>, RecorderError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::CreateDir { path: path.to_owned(), source })?;
    }
    let file = if replace { File::create(path) } else { File::create_new(path) }
        .map_err(|source| RecorderError::Create { path: path.to_owned(), source })?;
    Ok(BufWriter::with_capacity(FILE_BUFFER_BYTES, file))
}

/// Counts the bytes that reached the stream under the MCAP writer.
pub(super) struct Counted<W> {
    pub(super) inner: W,
    pub(super) pos: u64,
    pub(super) len: Arc<AtomicU64>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counted<W> {
    fn seek(&mut self, pos: io::SeekFrom) -> io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}
