//! Paging blocks from disk into RAM for both tracers: an LRU cache within
//! the RAM budget, and a walk over a batch's beams that reads the next
//! uncached block on an I/O thread while the current one is intersected.
//!
//! The cache is also the RAM budget's ledger: a sweep's rays, hits and
//! records are *lent* from it ([`BlockCache::lend`], evicting blocks to
//! make the room) and repaid as they are freed, so blocks, read-ahead and
//! the sweep together stay within the one budget.

use super::stats::IoTimes;
use crate::Progress;
use crate::error::{Error, Result};
use crate::format::{BlockData, MlbvhFile};
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, mpsc};
use std::time::Instant;

/// An LRU cache of blocks within a byte budget. A read-ahead reserves its
/// bytes before it starts, and a sweep borrows its bytes ([`Self::lend`]),
/// so cached, in-flight and lent bytes together stay within the budget.
pub(crate) struct BlockCache {
    budget: u64,
    held: u64,
    reserved: u64,
    /// Bytes lent to the sweep being traced (rays, hits, records).
    lent: u64,
    peak: u64,
    blocks: HashMap<u32, Arc<BlockData>>,
    order: VecDeque<u32>,
    reads: u64,
    bytes_read: u64,
}

/// What a [`BlockCache`] has done so far.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CacheCounts {
    /// Blocks read from disk.
    pub reads: u64,
    pub bytes_read: u64,
    /// Most bytes held at once (cache, read-ahead and sweep).
    pub peak: u64,
}

impl BlockCache {
    /// The RAM budget it was made with.
    pub(crate) fn budget(&self) -> u64 {
        self.budget
    }
    pub(crate) fn new(budget: u64) -> Self {
        BlockCache {
            budget,
            held: 0,
            reserved: 0,
            lent: 0,
            peak: 0,
            blocks: HashMap::new(),
            order: VecDeque::new(),
            reads: 0,
            bytes_read: 0,
        }
    }

    /// Blocks read from disk so far, their bytes, and the peak bytes held.
    pub(crate) fn counts(&self) -> CacheCounts {
        CacheCounts { reads: self.reads, bytes_read: self.bytes_read, peak: self.peak }
    }

    /// Lends `bytes` of the budget to a sweep, evicting cached blocks to
    /// make the room; false (nothing lent) if even an empty cache has not.
    /// Only between walks: a block in use must not be evicted under it.
    pub(crate) fn lend(&mut self, file: &MlbvhFile, bytes: u64) -> bool {
        if !self.make_room(file, bytes, None) {
            return false;
        }
        self.lent += bytes;
        self.peak = self.peak.max(self.held + self.reserved + self.lent);
        true
    }

    /// Takes back `bytes` lent (freed by the sweep).
    pub(crate) fn repay(&mut self, bytes: u64) {
        self.lent -= bytes.min(self.lent);
    }

    /// Bytes lent now.
    pub(crate) fn lent(&self) -> u64 {
        self.lent
    }

    pub(crate) fn contains(&self, b: u32) -> bool {
        self.blocks.contains_key(&b)
    }

    fn touch(&mut self, b: u32) {
        self.order.retain(|&x| x != b);
        self.order.push_back(b);
    }

    /// Evicts least recently used blocks other than `keep` until `len` more
    /// bytes fit. False if they cannot.
    fn make_room(&mut self, file: &MlbvhFile, len: u64, keep: Option<u32>) -> bool {
        let mut kept = Vec::new();
        while self.held + self.reserved + self.lent + len > self.budget {
            let Some(old) = self.order.pop_front() else { break };
            if Some(old) == keep {
                kept.push(old);
                continue;
            }
            self.blocks.remove(&old);
            self.held -= file.blocks()[old as usize].length;
        }
        for k in kept {
            self.order.push_front(k);
        }
        self.held + self.reserved + self.lent + len <= self.budget
    }

    /// Block `b`, from the cache or read (and checksum-verified) now.
    pub(crate) fn get(&mut self, file: &MlbvhFile, b: u32) -> Result<Arc<BlockData>> {
        if let Some(d) = self.blocks.get(&b).cloned() {
            self.touch(b);
            return Ok(d);
        }
        let len = file.blocks()[b as usize].length;
        self.make_room(file, len, None);
        let d = file.read_block(b)?;
        Ok(self.insert(file, b, d))
    }

    /// Reserves room for a read-ahead of `b`, keeping `keep` (in use).
    fn reserve(&mut self, file: &MlbvhFile, b: u32, keep: u32) -> bool {
        let len = file.blocks()[b as usize].length;
        if !self.make_room(file, len, Some(keep)) {
            return false;
        }
        self.reserved += len;
        true
    }

    fn unreserve(&mut self, file: &MlbvhFile, b: u32) {
        self.reserved -= file.blocks()[b as usize].length;
    }

    fn insert(&mut self, file: &MlbvhFile, b: u32, d: BlockData) -> Arc<BlockData> {
        let len = file.blocks()[b as usize].length;
        let d = Arc::new(d);
        self.reads += 1;
        self.bytes_read += len;
        self.held += len;
        self.peak = self.peak.max(self.held + self.reserved + self.lent);
        self.blocks.insert(b, d.clone());
        self.touch(b);
        d
    }
}

/// A beam of a batch to visit: the records of one block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Beam {
    pub block: u32,
    /// Its block must come from RAM or the disk (false: it is on the GPU).
    pub needs_data: bool,
}

/// Orders a batch's beams: blocks already on the GPU first, then those in
/// RAM, then the rest; in each group the nearest entry first
/// (`near(block)`, an [`super::cluster::entry_key`]), so hits found early
/// let farther records be skipped; then by block. Both tracers use this
/// order.
pub(crate) fn order_beams(beams: &mut [Beam], cache: &BlockCache, near: impl Fn(u32) -> u32) {
    beams.sort_by_key(|b| (b.needs_data, b.needs_data && !cache.contains(b.block), near(b.block), b.block));
}

/// Where one batch stands in a trace call, for progress reports ("trace",
/// rays done, rays in all) after each beam.
#[derive(Clone, Copy)]
pub(crate) struct Report<'p> {
    pub progress: &'p dyn Progress,
    /// Rays of the call before this batch.
    pub done: u64,
    /// Rays in this batch.
    pub batch: u64,
    pub total: u64,
}

impl Report<'_> {
    fn beam(&self, k: usize, of: usize) {
        self.progress.update("trace", self.done + self.batch * k as u64 / of.max(1) as u64, self.total);
    }
}

/// Visits the blocks of `order` in turn. A beam that needs its block's
/// data gets it from `cache`, or from the file; while `visit` runs on one
/// block, the next block that needs reading is read on an I/O thread (when
/// the RAM budget has room for both). Blocks already on the GPU are visited
/// without data. Seconds spent waiting for reads and reading (on either
/// thread) are added to `io`. `visit` returns the bytes of the sweep it
/// freed (a beam's records), repaid to the cache's ledger, so later blocks
/// may stay cached for the next sweep.
pub(crate) fn walk(
    file: &MlbvhFile,
    cache: &mut BlockCache,
    order: &[Beam],
    io: &mut IoTimes,
    report: &Report<'_>,
    visit: &mut dyn FnMut(u32, Option<&BlockData>) -> Result<u64>,
) -> Result<()> {
    std::thread::scope(|s| {
        let (want_tx, want_rx) = mpsc::channel::<u32>();
        let (got_tx, got_rx) = mpsc::sync_channel::<(Result<BlockData>, f64)>(1);
        s.spawn(move || {
            for b in want_rx {
                let t = Instant::now();
                let d = file.read_block(b);
                if got_tx.send((d, t.elapsed().as_secs_f64())).is_err() {
                    break;
                }
            }
        });
        let lost = || Error::Internal { stage: "trace", what: "the block reader thread stopped".into() };
        let mut ahead: Option<u32> = None;
        let result = (|| {
            for (k, &Beam { block: b, needs_data }) in order.iter().enumerate() {
                let t = Instant::now();
                let data = match (needs_data, ahead) {
                    (false, _) => None,
                    (true, Some(a)) if a == b => {
                        ahead = None;
                        let (d, secs) = got_rx.recv().map_err(|_| lost())?;
                        io.read += secs;
                        cache.unreserve(file, b);
                        Some(cache.insert(file, b, d?))
                    }
                    (true, _) => {
                        let reading = !cache.contains(b);
                        let d = cache.get(file, b)?;
                        if reading {
                            io.read += t.elapsed().as_secs_f64();
                        }
                        Some(d)
                    }
                };
                io.wait += t.elapsed().as_secs_f64();
                // Read ahead: the next block that needs data, if not cached.
                if ahead.is_none()
                    && let Some(&Beam { block: next, .. }) = order[k + 1..].iter().find(|x| x.needs_data)
                    && !cache.contains(next)
                    && cache.reserve(file, next, b)
                {
                    want_tx.send(next).map_err(|_| lost())?;
                    ahead = Some(next);
                }
                let freed = visit(b, data.as_deref())?;
                cache.repay(freed);
                report.beam(k + 1, order.len());
            }
            Ok(())
        })();
        if let Some(a) = ahead.take() {
            // A read-ahead left over after an error: wait for it, then let
            // its bytes go.
            let _ = got_rx.recv();
            cache.unreserve(file, a);
        }
        drop(want_tx);
        result
    })
}
