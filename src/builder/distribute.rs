//! Between blocking and the per-block trees (paper Algorithm 2): each
//! block's triangles, gathered from one pass over the source. Host work on
//! either backend: the source streams from host memory or disk.
//!
//! In memory ([`run`]), or, where a RAM budget cannot hold them, spilled
//! to a scratch file beside the output ([`spill`]): each block a range of
//! the file, written through a small buffer a block as the pass meets its
//! triangles, and read back whole when its SBVH builds.

use super::Blocked;
use crate::error::{Error, Result};
use crate::format::AtomicFile;
use crate::scene::{Triangle, TriangleSource};
use std::io::{Read, Seek, SeekFrom, Write};
use std::sync::Mutex;

/// Each block's triangles and their ids, in id order.
#[derive(Clone, Debug, Default)]
pub struct Distributed {
    /// Block `b`'s triangles; `ids[b][k]` is the id of `tris[b][k]`.
    pub tris: Vec<Vec<Triangle>>,
    pub ids: Vec<Vec<u32>>,
    /// The largest triangle id in any block (0 when there is none).
    pub max_id: u32,
}

/// Each block's block index by triangle id, and the largest id.
fn block_of(blocked: &Blocked) -> (Vec<u32>, u32) {
    let max_id = blocked.ids.iter().copied().max().unwrap_or(0);
    let mut block_of = vec![u32::MAX; max_id as usize + 1];
    for b in 0..blocked.blocks().len() {
        for &id in blocked.block_ids(b) {
            block_of[id as usize] = b as u32;
        }
    }
    (block_of, max_id)
}

/// Gathers every block's triangles of `blocked` from one pass over `source`.
pub fn run(blocked: &Blocked, source: &dyn TriangleSource) -> Result<Distributed> {
    let (block_of, max_id) = block_of(blocked);
    let mut tris: Vec<Vec<Triangle>> =
        blocked.blocks().iter().map(|b| Vec::with_capacity(b.len as usize)).collect();
    let mut ids: Vec<Vec<u32>> =
        blocked.blocks().iter().map(|b| Vec::with_capacity(b.len as usize)).collect();
    source.for_each_chunk(&mut |c| {
        for (t, &id) in c.triangles.iter().zip(c.ids) {
            let b = block_of[id as usize] as usize;
            tris[b].push(*t);
            ids[b].push(id);
        }
        Ok(())
    })?;
    Ok(Distributed { tris, ids, max_id })
}

/// A triangle and its id as a scratch file holds them.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Record {
    v: [[f32; 3]; 3],
    id: u32,
}
/// Bytes a triangle takes between blocking and its SBVH, in memory (a
/// triangle and an id) or spilled.
pub const RECORD_BYTES: u64 = size_of::<Record>() as u64;
const _: () = assert!(RECORD_BYTES == 40);

/// Bytes of write buffers the spilling pass holds for all blocks together.
pub const SPILL_BUFFER_BYTES: u64 = 16 << 20;

/// Every block's triangles in a scratch file ([`spill`]), read back a
/// block at a time. The file is removed when this is dropped.
pub struct Spilled {
    file: Mutex<AtomicFile>,
    /// Each block's first record.
    starts: Vec<u64>,
    lens: Vec<u64>,
    /// The largest triangle id in any block.
    pub max_id: u32,
    /// The records were written in another order than by id, and are
    /// sorted by id when read.
    sort_on_read: bool,
}

impl Spilled {
    /// Bytes of the scratch file.
    pub fn bytes(&self) -> u64 {
        self.lens.iter().sum::<u64>() * RECORD_BYTES
    }
    /// Block `b`'s triangles and ids, in id order.
    pub fn read(&self, b: usize) -> Result<(Vec<Triangle>, Vec<u32>)> {
        let (start, len) = (self.starts[b], self.lens[b] as usize);
        let mut records = vec![Record { v: [[0.0; 3]; 3], id: 0 }; len];
        let mut f = self.file.lock().unwrap_or_else(|e| e.into_inner());
        let path = f.temp_path().to_path_buf();
        f.seek(SeekFrom::Start(start * RECORD_BYTES))
            .and_then(|_| f.read_exact(bytemuck::cast_slice_mut(&mut records)))
            .map_err(|e| Error::io(&path, e))?;
        drop(f);
        if self.sort_on_read {
            records.sort_unstable_by_key(|r| r.id);
        }
        Ok(records.iter().map(|r| (Triangle { v: r.v }, r.id)).unzip())
    }
}

/// [`run`] into `scratch` (a temporary beside the output, never
/// committed): one pass over `source`, each block's records buffered and
/// written to its range of the file. A full disk is the write's error,
/// naming the file; the file goes when the result (or the error) drops.
pub fn spill(blocked: &Blocked, source: &dyn TriangleSource, scratch: AtomicFile) -> Result<Spilled> {
    let (block_of, max_id) = block_of(blocked);
    let lens: Vec<u64> = blocked.blocks().iter().map(|b| b.len).collect();
    let mut w = SpillWriter::new(scratch, lens);
    source.for_each_chunk(&mut |c| {
        for (t, &id) in c.triangles.iter().zip(c.ids) {
            w.push(block_of[id as usize] as usize, t, id)?;
        }
        Ok(())
    })?;
    w.finish(max_id, false)
}

/// Writes each block's records to its range of a scratch file, through a
/// small buffer a block; a block's records arrive in their order.
pub(crate) struct SpillWriter {
    file: AtomicFile,
    path: std::path::PathBuf,
    starts: Vec<u64>,
    lens: Vec<u64>,
    buffers: Vec<Vec<Record>>,
    written: Vec<u64>,
}

impl SpillWriter {
    /// A writer of blocks of `lens` records, in order, into `scratch`.
    pub(crate) fn new(scratch: AtomicFile, lens: Vec<u64>) -> SpillWriter {
        let starts: Vec<u64> = lens
            .iter()
            .scan(0u64, |acc, &l| {
                let s = *acc;
                *acc += l;
                Some(s)
            })
            .collect();
        // The buffers stay within SPILL_BUFFER_BYTES however many blocks
        // there are (at 6,553 blocks, 64 records each).
        let per_block = (SPILL_BUFFER_BYTES / RECORD_BYTES / lens.len().max(1) as u64) as usize;
        let cap = per_block.max(1);
        let buffers = lens.iter().map(|&l| Vec::with_capacity(cap.min(l as usize))).collect();
        let path = scratch.temp_path().to_path_buf();
        SpillWriter { written: vec![0; lens.len()], file: scratch, path, starts, lens, buffers }
    }

    /// Appends triangle `t` (id `id`) to block `b`.
    pub(crate) fn push(&mut self, b: usize, t: &Triangle, id: u32) -> Result<()> {
        let buf = &mut self.buffers[b];
        if self.written[b] + buf.len() as u64 >= self.lens[b] {
            return Err(Error::Internal {
                stage: "distribute",
                what: format!("block {b} was given more than its {} triangles", self.lens[b]),
            });
        }
        buf.push(Record { v: t.v, id });
        if buf.len() == buf.capacity() {
            self.flush(b)?;
        }
        Ok(())
    }

    fn flush(&mut self, b: usize) -> Result<()> {
        let buf = &mut self.buffers[b];
        self.file
            .seek(SeekFrom::Start((self.starts[b] + self.written[b]) * RECORD_BYTES))
            .and_then(|_| self.file.write_all(bytemuck::cast_slice(buf)))
            .map_err(|e| Error::io(&self.path, e))?;
        self.written[b] += buf.len() as u64;
        buf.clear();
        Ok(())
    }

    /// Writes what is buffered; every block must be full. `sort_on_read`:
    /// the blocks' records came in another order than by id, and are to
    /// be read back in id order (the order [`run`] gives).
    pub(crate) fn finish(mut self, max_id: u32, sort_on_read: bool) -> Result<Spilled> {
        for b in 0..self.buffers.len() {
            if !self.buffers[b].is_empty() {
                self.flush(b)?;
            }
        }
        self.file.flush().map_err(|e| Error::io(&self.path, e))?;
        if self.written != self.lens {
            return Err(Error::Internal {
                stage: "distribute",
                what: "the source gave other triangles than it was blocked with".into(),
            });
        }
        Ok(Spilled {
            file: Mutex::new(self.file),
            starts: self.starts,
            lens: self.lens,
            max_id,
            sort_on_read,
        })
    }
}
