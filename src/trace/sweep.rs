//! A sweep: as many rays as the RAM budget holds, their top-level records
//! bucketed by block, then one pass over those blocks for all of them — so
//! a trace reads the file about once a sweep, however many rays it has.
//!
//! Everything a sweep holds is lent from the block cache's ledger
//! ([`BlockCache::lend`]), which evicts cached blocks to make the room:
//! rays and hits ([`RAY_BYTES`] a ray), each block's bucket header
//! ([`BLOCK_BYTES`]), bucket pages ([`PAGE_BYTES`] for [`PAGE`] records of
//! 4 bytes, a ray's index: the entry distance is found again from the ray
//! and the block's box), lent before the records that open them are
//! bucketed. What a sweep may borrow leaves the cache room for the largest
//! block (and a second one for the read-ahead, where the budget has it).

use super::cluster::entry_key;
use super::paging::BlockCache;
use super::ray::{Hit, Ray};
use crate::error::{Error, Result};
use crate::format::MlbvhFile;

/// Records in one page of a block's bucket.
pub(super) const PAGE: usize = 512;
/// RAM a bucket page is charged: its records, its allocation's header and
/// its entry in the bucket's list (with the list's growth).
pub(super) const PAGE_BYTES: u64 = (PAGE * size_of::<u32>()) as u64 + 64;
/// RAM a ray of a sweep is charged: itself and its hit.
pub(super) const RAY_BYTES: u64 = (size_of::<Ray>() + size_of::<Hit>()) as u64;
/// RAM a ray of a GPU-resident sweep is charged: itself and its hit, and
/// its batch's upload and read-back on the host.
pub(super) const RESIDENT_RAY_BYTES: u64 = 2 * RAY_BYTES;
/// RAM a block is charged in a sweep that buckets records: its bucket's
/// list and its nearest entry.
pub(super) const BLOCK_BYTES: u64 = (size_of::<Vec<Vec<u32>>>() + size_of::<u32>()) as u64;
/// Most rays one round of a sweep's top-level pass takes.
pub(super) const ROUND_RAYS: usize = 1 << 16;
/// Rays whose records a tracer counts before its first sweep, to size it.
pub(super) const PROBE_RAYS: usize = 4096;

/// The least a sweep that buckets records needs: one ray, the blocks'
/// headers, and that ray entering every block, each opening a page.
pub(super) fn minimal_sweep(nblocks: u64) -> u64 {
    RAY_BYTES + nblocks * (BLOCK_BYTES + PAGE_BYTES)
}

/// A sweep's records: per block, the indices of its rays in pages of
/// [`PAGE`], and the nearest entry (an [`entry_key`]).
pub(super) struct Buckets {
    pages: Vec<Vec<Vec<u32>>>,
    pub near: Vec<u32>,
    pub records: u64,
    page_count: u64,
}

impl Buckets {
    pub fn new(nblocks: usize) -> Self {
        Buckets { pages: vec![Vec::new(); nblocks], near: vec![u32::MAX; nblocks], records: 0, page_count: 0 }
    }

    /// No buckets (a sweep whose records stay on the GPU).
    pub fn none() -> Self {
        Self::new(0)
    }

    /// Bytes that up to `per_block[b]` more records of each block `b` can
    /// allocate: the pages the blocks would open.
    pub fn growth(&self, per_block: impl Fn(usize) -> usize) -> u64 {
        let mut pages = 0u64;
        for (b, p) in self.pages.iter().enumerate() {
            let n = per_block(b);
            let free = p.last().map_or(0, |l| PAGE - l.len());
            if n > free {
                pages += (n - free).div_ceil(PAGE) as u64;
            }
        }
        pages * PAGE_BYTES
    }

    /// Adds a record: ray `ray` of the sweep enters `block` at `t_entry`.
    pub fn push(&mut self, ray: u32, block: u32, t_entry: f32) {
        self.push_ray(ray, block);
        let b = block as usize;
        self.near[b] = self.near[b].min(entry_key(t_entry));
    }

    /// Adds a record of ray `ray` in `block`, its nearest entry merged
    /// separately ([`Self::merge_near`]).
    pub fn push_ray(&mut self, ray: u32, block: u32) {
        let pages = &mut self.pages[block as usize];
        if pages.last().is_none_or(|p| p.len() == PAGE) {
            pages.push(Vec::with_capacity(PAGE));
            self.page_count += 1;
        }
        if let Some(p) = pages.last_mut() {
            p.push(ray);
        }
        self.records += 1;
    }

    /// Takes each block's nearest entry key from `near` where nearer.
    pub fn merge_near(&mut self, near: &[u32]) {
        for (m, &n) in self.near.iter_mut().zip(near) {
            *m = (*m).min(n);
        }
    }

    /// Bytes of the pages held.
    pub fn bytes(&self) -> u64 {
        self.page_count * PAGE_BYTES
    }

    /// Block `b`'s records, page by page.
    pub fn beam(&self, b: u32) -> &[Vec<u32>] {
        self.pages.get(b as usize).map_or(&[], |p| p.as_slice())
    }

    /// Records of block `b`.
    pub fn len(&self, b: u32) -> usize {
        self.beam(b).iter().map(Vec::len).sum()
    }

    /// Blocks with records.
    pub fn blocks(&self) -> impl Iterator<Item = u32> + '_ {
        (0..self.pages.len() as u32).filter(|&b| !self.pages[b as usize].is_empty())
    }

    /// Frees block `b`'s records (its beam is done); returns their bytes.
    pub fn free(&mut self, b: u32) -> u64 {
        let Some(p) = self.pages.get_mut(b as usize) else { return 0 };
        let n = p.len() as u64;
        *p = Vec::new();
        self.page_count -= n;
        n * PAGE_BYTES
    }
}

/// How big the next sweep may be.
#[derive(Clone, Copy, Debug)]
pub(super) struct Plan {
    /// Most bytes the sweep may borrow from the ledger.
    pub limit: u64,
    /// Most rays it takes (their room is lent when it starts).
    pub cap: usize,
    /// Bytes a ray is charged at the start.
    pub ray_bytes: u64,
    /// Whether records are bucketed in RAM (false: a GPU-resident sweep).
    pub buckets: bool,
    /// Records per ray it expects.
    pub records_per_ray: f64,
}

/// What a plan is made from.
pub(super) struct PlanInput {
    /// [`super::TraceOptions::batch`].
    pub batch: usize,
    /// Records per ray expected; `None`: records stay on the GPU.
    pub records_per_ray: Option<f64>,
    /// The blocks stay on the GPU between sweeps.
    pub gpu_resident: bool,
    /// At most this many rays are left, where known.
    pub left: Option<u64>,
}

/// The largest block's bytes, all blocks' bytes.
fn block_sizes(file: &MlbvhFile) -> (u64, u64) {
    let largest = file.blocks().iter().map(|e| e.length).max().unwrap_or(0);
    (largest, file.blocks().iter().map(|e| e.length).sum())
}

/// Refuses a RAM budget that cannot hold the largest block beside a
/// minimal sweep, naming the sizes.
pub(super) fn check_budget(file: &MlbvhFile, ram_budget: u64) -> Result<()> {
    let (largest, _) = block_sizes(file);
    let minimal = minimal_sweep(file.blocks().len() as u64);
    if ram_budget < largest.saturating_add(minimal) {
        return Err(Error::InvalidOption {
            name: "RAM budget",
            what: format!(
                "{ram_budget} bytes cannot hold the largest block ({largest} bytes) plus a minimal sweep \
                 of rays ({minimal} bytes)"
            ),
        });
    }
    Ok(())
}

/// The next sweep's size. Where the blocks stay put between sweeps (all of
/// them in the RAM cache beside a `batch`-ray sweep, or on the GPU), a
/// sweep takes `batch` rays: its size does not change what is read.
/// Otherwise it takes all the budget leaves beside the cache's minimum,
/// as one sweep reads the file about once whatever its rays.
pub(super) fn plan(cache: &BlockCache, file: &MlbvhFile, p: &PlanInput) -> Plan {
    let budget = cache.budget();
    let (largest, total) = block_sizes(file);
    let nb = file.blocks().len() as u64;
    let buckets = p.records_per_ray.is_some();
    let minimal = minimal_sweep(nb);
    // Room for the block being traced, and the next one read ahead where
    // the budget has it (check_budget made sure of the first).
    let limit = if budget >= 2 * largest + minimal { budget - 2 * largest } else { budget - largest };
    let ray_bytes = if buckets { RAY_BYTES } else { RESIDENT_RAY_BYTES };
    // Each block's header and a partly filled page (the share of the
    // records per ray below counts whole pages).
    let fixed = if buckets { nb * (BLOCK_BYTES + PAGE_BYTES) } else { 0 };
    // A ray's share of the records it makes, with a margin.
    let per_ray =
        ray_bytes as f64 + p.records_per_ray.map_or(0.0, |r| r * 1.25 * PAGE_BYTES as f64 / PAGE as f64);
    let fits = |bytes: u64| ((bytes as f64 / per_ray) as u64).max(1);
    let by_budget = fits(limit.saturating_sub(fixed));
    let left = p.left.unwrap_or(u64::MAX).max(1);
    let batch = (p.batch.max(1) as u64).min(left);
    let stays = p.gpu_resident
        || total.saturating_add(fixed).saturating_add((batch as f64 * per_ray) as u64) <= budget;
    let cap = if stays { by_budget.min(batch) } else { by_budget.min(left) };
    // Ray indices in the buckets are u32.
    let cap = cap.min(u32::MAX as u64) as usize;
    Plan { limit, cap, ray_bytes, buckets, records_per_ray: p.records_per_ray.unwrap_or(0.0) }
}

/// One sweep's rays, hits and records, and the bytes it has borrowed.
pub(super) struct Sweep {
    pub rays: Vec<Ray>,
    /// One a ray pulled, [`Hit::MISS`] until traced.
    pub hits: Vec<Hit>,
    pub buckets: Buckets,
    pub plan: Plan,
    /// Bytes lent to it now.
    lent: u64,
}

impl Sweep {
    /// Starts a sweep of `plan` on `file` (blocks `nblocks`), lending its
    /// rays' room and its blocks' headers.
    pub fn start(cache: &mut BlockCache, file: &MlbvhFile, plan: Plan) -> Result<Sweep> {
        let nb = file.blocks().len();
        let fixed = if plan.buckets { nb as u64 * BLOCK_BYTES } else { 0 };
        let mut s = Sweep {
            rays: Vec::new(),
            hits: Vec::new(),
            buckets: if plan.buckets { Buckets::new(nb) } else { Buckets::none() },
            plan,
            lent: 0,
        };
        s.lend(cache, file, plan.cap as u64 * plan.ray_bytes + fixed)?;
        s.rays.reserve_exact(plan.cap);
        if plan.buckets {
            s.hits.reserve_exact(plan.cap);
        }
        Ok(s)
    }

    /// Bytes it may still borrow.
    pub fn room(&self) -> u64 {
        self.plan.limit.saturating_sub(self.lent)
    }

    /// Rays it may still take.
    pub fn free_rays(&self) -> usize {
        self.plan.cap - self.rays.len()
    }

    /// Borrows `bytes` (within [`Self::room`]: the plan leaves the cache
    /// the room for its largest block, so the ledger always has them).
    pub fn lend(&mut self, cache: &mut BlockCache, file: &MlbvhFile, bytes: u64) -> Result<()> {
        if bytes > self.room() || !cache.lend(file, bytes) {
            return Err(Error::Internal {
                stage: "trace",
                what: format!("a sweep could not borrow {bytes} bytes of the RAM budget it planned for"),
            });
        }
        self.lent += bytes;
        Ok(())
    }

    /// Gives back `bytes` it no longer holds.
    pub fn repay(&mut self, cache: &mut BlockCache, bytes: u64) {
        let bytes = bytes.min(self.lent);
        self.lent -= bytes;
        cache.repay(bytes);
    }

    /// Notes `bytes` of records freed during its block pass, which the
    /// walk repaid to the cache directly.
    pub fn freed(&mut self, bytes: u64) {
        self.lent -= bytes.min(self.lent);
    }

    /// Ends it: everything it borrowed goes back to the cache.
    pub fn finish(mut self, cache: &mut BlockCache) {
        let all = self.lent;
        self.repay(cache, all);
    }
}
