//! Ray and hit files: a ray file read whole or in batches, a hit file
//! written atomically. Layouts: [`Ray`] (32 bytes) and [`Hit`] (16 bytes).

use super::{Hit, Ray};

/// Bytes of one ray in a ray file: a [`Ray`] as it is in memory.
const RAY_BYTES: usize = size_of::<Ray>();

/// Reads a ray file (32 bytes a ray, see [`Ray`]) whole; [`RayReader`]
/// reads one in batches.
pub fn read_rays(path: &std::path::Path) -> crate::Result<Vec<Ray>> {
    let mut r = RayReader::open(path)?;
    let mut rays = Vec::new();
    while r.read(usize::MAX, &mut rays)? > 0 {}
    Ok(rays)
}

/// A ray file read in batches, so that a file larger than RAM can be
/// traced. A regular file that is not a whole number of rays is refused on
/// open; a pipe, when its end is reached.
pub struct RayReader {
    path: std::path::PathBuf,
    file: std::io::BufReader<std::fs::File>,
    /// Rays in the file, where its length is known.
    len: Option<u64>,
    /// Bytes read so far.
    bytes: u64,
}

impl RayReader {
    pub fn open(path: &std::path::Path) -> crate::Result<RayReader> {
        let io = |e| crate::Error::io(path, e);
        let file = std::fs::File::open(path).map_err(io)?;
        let m = file.metadata().map_err(io)?;
        // A device such as /dev/zero never ends: endless work from a
        // short command line. Files and pipes are read.
        #[cfg(unix)]
        let device = {
            use std::os::unix::fs::FileTypeExt;
            m.file_type().is_char_device() || m.file_type().is_block_device()
        };
        #[cfg(not(unix))]
        let device = false;
        if m.is_dir() || device {
            let kind = crate::format::file_kind(&m);
            return Err(crate::Error::RayFile {
                path: path.to_path_buf(),
                what: format!("is {kind}, not a ray file (give a file, or a pipe)"),
            });
        }
        let len = if m.is_file() {
            if m.len() % RAY_BYTES as u64 != 0 {
                return Err(Self::not_whole(path, m.len()));
            }
            Some(m.len() / RAY_BYTES as u64)
        } else {
            None
        };
        Ok(RayReader {
            path: path.to_path_buf(),
            file: std::io::BufReader::with_capacity(1 << 20, file),
            len,
            bytes: 0,
        })
    }

    fn not_whole(path: &std::path::Path, bytes: u64) -> crate::Error {
        crate::Error::RayFile {
            path: path.to_path_buf(),
            what: format!(
                "ray file is {bytes} bytes, not a multiple of 32 (ox oy oz tmin dx dy dz tmax as f32)"
            ),
        }
    }

    /// Rays in the file, where known (a regular file).
    pub fn rays(&self) -> Option<u64> {
        self.len
    }

    /// Rays not yet read, where known (a regular file).
    pub fn rays_left(&self) -> Option<u64> {
        self.len.map(|n| n - self.bytes / RAY_BYTES as u64)
    }

    /// Appends up to `max` rays to `out`; returns how many (0 at the end).
    pub fn read(&mut self, max: usize, out: &mut Vec<Ray>) -> crate::Result<usize> {
        use std::io::Read;
        const PIECE: usize = 2048;
        let mut buf = vec![0u8; RAY_BYTES * PIECE];
        let mut n = 0;
        while n < max {
            let want = RAY_BYTES * (max - n).min(PIECE);
            let mut have = 0;
            while have < want {
                match self.file.read(&mut buf[have..want]) {
                    Ok(0) => break,
                    Ok(got) => have += got,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(crate::Error::io(&self.path, e)),
                }
            }
            self.bytes += have as u64;
            if have % RAY_BYTES != 0 {
                // Only a pipe gets here: a file's length was checked.
                return Err(Self::not_whole(&self.path, self.bytes));
            }
            out.extend(buf[..have].chunks_exact(RAY_BYTES).map(bytemuck::pod_read_unaligned::<Ray>));
            n += have / RAY_BYTES;
            if have < want {
                break;
            }
        }
        Ok(n)
    }
}

/// Writes a hit file (16 bytes a ray, see [`Hit`]) atomically (see
/// [`crate::format::AtomicFile`]).
pub fn write_hits(path: &std::path::Path, hits: &[Hit]) -> crate::Result<()> {
    use std::io::Write;
    let mut f = crate::format::AtomicFile::create(path)?;
    f.write_all(bytemuck::cast_slice::<Hit, u8>(hits)).map_err(|e| crate::Error::io(path, e))?;
    f.commit()
}
