//! Opening scene files, gzip or not: a gzip stream is recognised by its
//! magic bytes, so `.gz` naming is not required.
//!
//! **Bounds.** Decompression stops with an error once the output passes
//! [`GZIP_RATIO_FLOOR`](super::GZIP_RATIO_FLOOR) bytes and is more than
//! [`LoadOptions::max_gzip_ratio`](super::LoadOptions) times the compressed
//! bytes read so far, so a small gzip bomb cannot fill memory. Lines are
//! read with [`read_line`], which refuses a line longer than
//! [`MAX_LINE_BYTES`](super::MAX_LINE_BYTES) instead of growing without end.

use super::{GZIP_RATIO_FLOOR, MAX_LINE_BYTES};
use crate::error::{Error, Result};
use std::cell::Cell;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;
use std::rc::Rc;

/// Counts the bytes read from the compressed file.
struct Counted<R> {
    inner: R,
    read: Rc<Cell<u64>>,
}

impl<R: Read> Read for Counted<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.read.set(self.read.get() + n as u64);
        Ok(n)
    }
}

/// Refuses decompressed output past the ratio rule (module docs).
struct RatioGuard<R> {
    inner: R,
    compressed: Rc<Cell<u64>>,
    out: u64,
    ratio: u64,
}

impl<R: Read> Read for RatioGuard<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.out += n as u64;
        let allowed = self.compressed.get().saturating_mul(self.ratio);
        if self.out > GZIP_RATIO_FLOOR && self.out > allowed {
            return Err(io::Error::other(format!(
                "gzip stream expands more than {}x ({} compressed bytes gave over {} bytes): refused as a likely gzip bomb (LoadOptions::max_gzip_ratio)",
                self.ratio,
                self.compressed.get(),
                self.out
            )));
        }
        Ok(n)
    }
}

/// Opens `path` as a buffered stream, transparently gunzipping it within
/// `max_ratio` (module docs).
pub(crate) fn open(path: &Path, max_ratio: u64) -> Result<Box<dyn BufRead>> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let compressed = Rc::new(Cell::new(0));
    let counted = Counted { inner: file, read: compressed.clone() };
    let mut buf = BufReader::with_capacity(1 << 20, counted);
    let head = buf.fill_buf().map_err(|e| Error::io(path, e))?;
    if head.starts_with(&[0x1f, 0x8b]) {
        let gz = flate2::bufread::MultiGzDecoder::new(buf);
        let guarded = RatioGuard { inner: gz, compressed, out: 0, ratio: max_ratio };
        Ok(Box::new(BufReader::with_capacity(1 << 20, guarded)))
    } else {
        Ok(Box::new(buf))
    }
}

/// Given a file's first bytes: the most bytes it may have and what sets
/// that number, or why it is not the format.
pub(crate) type SizeLimit = dyn Fn(&[u8]) -> std::result::Result<(u64, &'static str), String>;

/// Reads a whole (possibly gzipped) file into memory. `limit` sees the
/// first (up to) 12 bytes and says how many bytes the file may have in all
/// and what sets that number, or why it cannot be this format; nothing
/// past the limit is read, so a file without end (`/dev/zero`) costs at
/// most that many bytes.
pub(crate) fn read_all(path: &Path, max_ratio: u64, limit: &SizeLimit) -> Result<Vec<u8>> {
    let mut r = open(path, max_ratio)?;
    let mut v = Vec::new();
    (&mut r).take(12).read_to_end(&mut v).map_err(|e| Error::io(path, e))?;
    let (max, why) = limit(&v).map_err(|what| Error::mesh(path, what))?;
    let rest = max.saturating_add(1).saturating_sub(v.len() as u64);
    r.take(rest).read_to_end(&mut v).map_err(|e| Error::io(path, e))?;
    if v.len() as u64 > max {
        return Err(Error::mesh(path, format!("file is longer than {max} bytes ({why})")));
    }
    Ok(v)
}

/// Why [`read_line`] stopped.
#[derive(Debug)]
pub(crate) enum LineError {
    Io(io::Error),
    /// The line has more than [`MAX_LINE_BYTES`] bytes.
    TooLong,
}

impl std::fmt::Display for LineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LineError::Io(e) => write!(f, "{e}"),
            LineError::TooLong => write!(f, "line is longer than {MAX_LINE_BYTES} bytes"),
        }
    }
}

/// Reads the next line into `line` (cleared first, `\n` and a trailing
/// `\r` removed). `Ok(false)` at end of input. Never holds more than
/// [`MAX_LINE_BYTES`] of one line: a longer one is [`LineError::TooLong`].
pub(crate) fn read_line(r: &mut dyn BufRead, line: &mut Vec<u8>) -> std::result::Result<bool, LineError> {
    line.clear();
    let mut any = false;
    loop {
        let buf = match r.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(LineError::Io(e)),
        };
        if buf.is_empty() {
            break;
        }
        any = true;
        let (take, done) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (i, true),
            None => (buf.len(), false),
        };
        if line.len() + take > MAX_LINE_BYTES {
            return Err(LineError::TooLong);
        }
        line.extend_from_slice(&buf[..take]);
        r.consume(if done { take + 1 } else { take });
        if done {
            break;
        }
    }
    if line.last() == Some(&b'\r') {
        line.pop();
    }
    Ok(any)
}
