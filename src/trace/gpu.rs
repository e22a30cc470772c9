//! The GPU backend: its state between traces and its batch loop. The
//! phases themselves are in their files (`top.rs`, `cluster.rs`,
//! `block.rs`; WGSL in `shaders/trace_top.wgsl`, `trace_block.wgsl`).
//! Blocks stay on the GPU in slots (least recently used freed first, only
//! when the budget needs the room), so resident blocks are traced first and
//! a block is uploaded again only after it had to go.

use super::block::{self, BatchBuffers, BlockCounters, BlockParams, ClusteredBlockPass, GpuBlockPass};
use super::cluster::RecordKey;
use super::paging::{self, Beam, BlockCache, Report};
use super::ray::{Hit, Query, Ray};
use super::source::{Carry, RaySource};
use super::stats::TraceStats;
use super::sweep::{PlanInput, Sweep};
use super::top::{BlockCounts, TopCounts, TopThread};
use super::tracer::{Backend, Rays};
use crate::Progress;
use crate::bvh::Node;
use crate::error::{Error, Result};
use crate::format::{BlockData, MlbvhFile};
use crate::gpu::{GpuBuffer, GpuContext, UNUSED_SLOT_BYTES, bytes_of, sort};
use std::collections::HashMap;
use std::time::Instant;

/// Deepest block tree the GPU traversal's 64-entry stack can walk.
pub const MAX_DEPTH: u32 = 62;

/// A block on the GPU.
pub(super) struct Slot {
    pub nodes: GpuBuffer,
    pub tris: GpuBuffer,
    bytes: u64,
    used: u64,
}

/// GPU state kept between traces: the top tree and the resident blocks.
pub(crate) struct GpuTracer<'a> {
    pub(super) ctx: &'a GpuContext,
    pub(super) file: &'a MlbvhFile,
    /// The threaded top tree.
    pub(super) top: GpuBuffer,
    slots: HashMap<u32, Slot>,
    pub(super) resident_bytes: u64,
    /// Most bytes of blocks kept on the GPU.
    cache_cap: u64,
    clock: u64,
    /// Work submitted and not yet waited for: a slot may be in use.
    pub(super) pending: bool,
    /// Bytes kept free for readback and per-beam parameters.
    pub(super) headroom: u64,
    /// The largest block's slot.
    pub(super) largest: u64,
    /// Records per ray seen so far (sizes the next batch).
    records_per_ray: Option<f64>,
    /// GPU bytes of every block's slot together.
    all_blocks: u64,
    /// The block whose beam is being traced: not to be evicted.
    pinned: Option<u32>,
    /// Blocks a batch's schedule counts on finding on the GPU (resident
    /// beams not yet traced): never evicted to make room for another
    /// beam's buffers before their own beam runs.
    awaiting: std::collections::HashSet<u32>,
    /// Slots freed so far.
    evictions: u64,
    /// Each block's box in the top tree (a clustered record's entry).
    boxes: std::sync::Arc<Vec<([f32; 3], [f32; 3])>>,
}

/// GPU bytes of one block's slot: its nodes and its triangles (the rest
/// of its bytes in the file), each uploaded in 16s.
fn slot_bytes(e: &crate::format::BlockEntry) -> u64 {
    let node_bytes = bytes_of::<Node>(e.nodes as u64);
    let nodes = node_bytes.max(16).next_multiple_of(16);
    let tris = e.length.saturating_sub(node_bytes).max(16).next_multiple_of(16);
    nodes + tris
}

/// Bytes a batch holds for its uniform parameters, with a margin.
const BATCH_UNIFORM_BYTES: u64 = 64;

/// Bytes the headroom keeps beside readback and the beams' parameters.
const HEADROOM_SPARE_BYTES: u64 = 256;

/// GPU bytes a batch of `n` rays with `r` records holds at its peak,
/// besides the top tree, the block slots and the headroom; `host`: the
/// rays and hits are ours (not the caller's buffers). Beside those and the
/// sort: the top pass's counts (one a ray and the total) and per-block
/// counters, the block pass's counters, and three placeholders (the top
/// pass's two, the block pass's one).
fn batch_bytes(n: u64, r: u64, nblocks: u64, host: bool) -> u64 {
    let io = if host { bytes_of::<Ray>(n) + bytes_of::<Hit>(n) } else { 0 };
    io + bytes_of::<u32>(n + 1)
        + TopCounts::bytes(nblocks)
        + sort::footprint(r.max(1))
        + bytes_of::<BlockCounters>(1)
        + 3 * UNUSED_SLOT_BYTES
        + BATCH_UNIFORM_BYTES
}

/// A batch whose records would not fit: how many there were.
pub(super) struct TooBig {
    pub records: u64,
}

/// Why a batch was not traced: too big (to be retried smaller), or an error.
pub(super) enum BatchError {
    TooBig(TooBig),
    Other(Error),
}

impl From<Error> for BatchError {
    fn from(e: Error) -> Self {
        BatchError::Other(e)
    }
}

impl<'a> GpuTracer<'a> {
    pub(crate) fn new(
        ctx: &'a GpuContext,
        file: &'a MlbvhFile,
        top: &[TopThread],
        cache_cap: u64,
    ) -> Result<Self> {
        if let Some((i, e)) = file.blocks().iter().enumerate().find(|(_, e)| e.depth > MAX_DEPTH) {
            return Err(Error::BlockTooDeep { block: i as u32, depth: e.depth, max: MAX_DEPTH });
        }
        let nblocks = file.blocks().len() as u64;
        // Readback, and each beam's parameters (held until its batch is done).
        let headroom = ctx.staging_bytes() + bytes_of::<BlockParams>(nblocks) + HEADROOM_SPARE_BYTES;
        let largest = file.blocks().iter().map(slot_bytes).max().unwrap_or(0);
        // The smallest batch: a granule of rays, each entering every block.
        let g = granule(ctx);
        let minimal = bytes_of::<TopThread>(file.top().len().max(1) as u64)
            + headroom
            + batch_bytes(g, g * nblocks, nblocks, true);
        if largest + minimal > ctx.budget().limit() {
            return Err(Error::InvalidOption {
                name: "gpu budget",
                what: format!(
                    "{} bytes cannot hold the largest block ({largest} bytes) plus a minimal ray batch ({minimal} bytes)",
                    ctx.budget().limit()
                ),
            });
        }
        let boxes = std::sync::Arc::new(super::top::leaf_boxes(top, file.blocks().len()));
        let top = ctx.upload("trace", bytemuck::cast_slice(top))?;
        Ok(GpuTracer {
            ctx,
            file,
            top,
            slots: HashMap::new(),
            resident_bytes: 0,
            cache_cap,
            clock: 0,
            pending: false,
            headroom,
            largest,
            records_per_ray: None,
            all_blocks: file.blocks().iter().map(slot_bytes).sum(),
            pinned: None,
            awaiting: Default::default(),
            evictions: 0,
            boxes,
        })
    }

    fn evict_lru(&mut self) -> Result<bool> {
        let pinned = self.pinned;
        let awaiting = &self.awaiting;
        let Some(lru) = self
            .slots
            .iter()
            .filter(|(b, _)| Some(**b) != pinned && !awaiting.contains(*b))
            .min_by_key(|(_, s)| s.used)
            .map(|(&b, _)| b)
        else {
            return Ok(false);
        };
        if self.pending {
            // The freed memory must be free on the device too.
            self.ctx.wait("trace")?;
            self.pending = false;
        }
        if let Some(s) = self.slots.remove(&lru) {
            self.resident_bytes -= s.bytes;
            self.evictions += 1;
        }
        Ok(true)
    }

    /// Frees slots, least recently used first, until `bytes` fit beside the
    /// headroom (or no slot is left: the allocation then reports it).
    pub(super) fn room(&mut self, bytes: u64) -> Result<()> {
        while self.ctx.budget().available() < bytes.saturating_add(self.headroom) && self.evict_lru()? {}
        Ok(())
    }

    /// A buffer of `bytes`, room made for it first.
    pub(super) fn buffer(&mut self, bytes: u64) -> Result<GpuBuffer> {
        // Room for what the context will charge (past u64 it refuses the
        // buffer, so nothing is evicted for it).
        if let Some(charged) = GpuContext::allocated_bytes(bytes) {
            self.room(charged)?;
        }
        self.ctx.buffer("trace", bytes)
    }

    /// A buffer of `n` values of `T`, room made for it first.
    pub(super) fn buffer_for<T>(&mut self, n: u64) -> Result<GpuBuffer> {
        let bytes = self.ctx.bytes_for::<T>("trace", n)?;
        self.buffer(bytes)
    }

    /// Notes `records` records from `rays` rays: the next batches are sized
    /// for the most records per ray seen.
    fn note_records(&mut self, records: u64, rays: u64) {
        let rpr = records as f64 / rays.max(1) as f64;
        self.records_per_ray = Some(self.records_per_ray.map_or(rpr, |x| x.max(rpr)));
    }

    /// Rays in the next batch: as many as fit beside the largest block at
    /// the most records per ray seen so far (with a margin), at most `cap`.
    fn batch_size(&self, cap: u64, host: bool) -> u64 {
        let g = granule(self.ctx);
        let cap = cap.next_multiple_of(g);
        // Before the first batch, a guess; a batch it does not fit is
        // retried from the count it measured.
        let rpr = self.records_per_ray.unwrap_or(4.0);
        let nblocks = self.file.blocks().len() as u64;
        // What the budget leaves besides our top tree and anything else on
        // this context (another tracer's blocks, say); our own blocks can go.
        let held = self.ctx.budget().in_use().saturating_sub(self.resident_bytes).max(self.top.size());
        let room = self.ctx.budget().limit().saturating_sub(held + self.headroom + self.largest);
        let fits = |n: u64| {
            let r = (n as f64 * rpr * 1.1).ceil() as u64;
            // The rays and the record keys must each fit one binding.
            batch_bytes(n, r, nblocks, host) <= room
                && bytes_of::<RecordKey>(r) <= self.ctx.max_binding_bytes()
                && bytes_of::<Ray>(n) <= self.ctx.max_binding_bytes()
        };
        let mut n = cap;
        while n > g && !fits(n) {
            n = (n * 7 / 8 / g * g).max(g);
        }
        n
    }

    /// The batch's beams (blocks with `records`), each with whether its
    /// block must come from RAM or disk, in [`paging::order_beams`]'s order
    /// (`near`: per block the nearest entry's key).
    /// The resident ones are held on the GPU until traced (`awaiting`).
    fn schedule(&mut self, cache: &BlockCache, records: &[u32], near: &[u32]) -> Vec<Beam> {
        let mut beams: Vec<Beam> = (0..records.len() as u32)
            .filter(|&b| records[b as usize] > 0)
            .map(|b| Beam { block: b, needs_data: !self.slots.contains_key(&b) })
            .collect();
        paging::order_beams(&mut beams, cache, |b| near[b as usize]);
        self.awaiting = beams.iter().filter(|x| !x.needs_data).map(|x| x.block).collect();
        beams
    }

    /// Puts block `b` in a slot from `data` (making room, within the GPU
    /// cache cap), or finds it there without data; marks it used now.
    fn make_resident(&mut self, b: u32, data: Option<&BlockData>, stats: &mut TraceStats) -> Result<()> {
        self.clock += 1;
        if let Some(d) = data {
            let bytes = slot_bytes(&self.file.blocks()[b as usize]);
            while self.resident_bytes + bytes > self.cache_cap && self.evict_lru()? {}
            self.room(bytes)?;
            let nodes = self.ctx.upload("trace", bytemuck::cast_slice(&d.nodes))?;
            let tris = self.ctx.upload("trace", bytemuck::cast_slice(&d.tris))?;
            stats.block_uploads += 1;
            stats.bytes_uploaded += (size_of_val(d.nodes.as_slice()) + size_of_val(d.tris.as_slice())) as u64;
            self.resident_bytes += bytes;
            self.slots.insert(b, Slot { nodes, tris, bytes, used: 0 });
        }
        let clock = self.clock;
        let slot = self.slots.get_mut(&b).ok_or_else(|| Self::lost(b))?;
        slot.used = clock;
        Ok(())
    }

    /// A block missing from its slot when its beam needs it: a bug.
    fn lost(b: u32) -> Error {
        Error::Internal { stage: "trace", what: format!("block {b} left the GPU before its beam") }
    }

    /// Starts the beam of block `b` (its `data` when it must be uploaded):
    /// the block put in its slot and pinned there until [`Self::leave_beam`].
    pub(super) fn enter_beam(
        &mut self,
        b: u32,
        data: Option<&BlockData>,
        stats: &mut TraceStats,
    ) -> Result<()> {
        self.make_resident(b, data, stats)?;
        self.awaiting.remove(&b);
        self.pinned = Some(b);
        Ok(())
    }

    /// Block `b`'s slot.
    pub(super) fn slot(&self, b: u32) -> Result<&Slot> {
        self.slots.get(&b).ok_or_else(|| Self::lost(b))
    }

    /// Ends a beam: its block may be evicted again.
    pub(super) fn leave_beam(&mut self) {
        self.pinned = None;
    }

    /// After a batch's walk over its beams, finished or not: no block is
    /// held for a beam any more.
    pub(super) fn end_walk(&mut self) {
        self.pinned = None;
        self.awaiting.clear();
    }

    /// One batch, rays `span` of `rays`, with everything on the GPU: the top
    /// pass, the sort, and each beam reading the batch's rays and hits in
    /// place. Returns the hits of host rays (none for device rays).
    fn batch_on_gpu(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        span: std::ops::Range<u64>,
        query: Query,
        report: &Report<'_>,
        stats: &mut TraceStats,
    ) -> std::result::Result<Vec<Hit>, BatchError> {
        let ctx = self.ctx;
        let (at, n) = (span.start, span.end - span.start);
        let t = Instant::now();
        let (ray_buf, hit_buf) = match rays {
            Rays::Host(r) => {
                let r = &r[at as usize..(at + n) as usize];
                self.room(bytes_of::<Ray>(n) + bytes_of::<Hit>(n))?;
                (ctx.upload("trace", bytemuck::cast_slice(r))?, ctx.buffer_for::<Hit>("trace", n)?)
            }
            Rays::Device { rays, hits, .. } => (
                GpuBuffer::view(rays, bytes_of::<Ray>(at), bytes_of::<Ray>(n)),
                GpuBuffer::view(hits, bytes_of::<Hit>(at), bytes_of::<Hit>(n)),
            ),
        };
        let bufs = BatchBuffers::clear(self, ray_buf, hit_buf, n)?;
        let top = self.top_pass(bufs.rays(), n)?;
        stats.records += top.records;
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();

        let t = Instant::now();
        let sorted = self.cluster(top)?;
        stats.invalid_rays += sorted.counts.invalid as u64;
        let beams = self.schedule(cache, &sorted.counts.records, &sorted.counts.near);
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        let mut out = Vec::new();
        let host = matches!(rays, Rays::Host(_));
        let file = self.file;
        let pass = GpuBlockPass::new(self, bufs, sorted, query, host.then_some(&mut out));
        block::run(file, cache, &beams, report, stats, pass)?;
        Ok(out)
    }

    /// Whether a sweep's blocks all stay on the GPU beside a batch of
    /// `batch` rays (then batches run all on the GPU and their records
    /// never come to the host); otherwise sweeps are clustered on the host.
    fn blocks_stay(&self, batch: usize) -> bool {
        let len = self.batch_size((batch.max(1) as u64).min(1 << 30), true);
        let others = self.ctx.budget().in_use().saturating_sub(self.resident_bytes);
        self.all_blocks <= self.cache_cap
            && others + self.all_blocks + self.headroom + batch_bytes(len, len, 1, true)
                <= self.ctx.budget().limit()
    }

    /// Phase 1 of a sweep clustered on the host: rays pulled from `src`,
    /// the top pass run on them in pieces that fit the GPU, each piece's
    /// records read back (8 bytes each, while they are bucketed) and
    /// bucketed by block, until the sweep is full, out of room or the
    /// source ends. A piece whose records do not fit the sweep's room is
    /// redone smaller; where not even the smallest fits, its rays go back
    /// to `src` for the next sweep.
    fn fill(
        &mut self,
        cache: &mut BlockCache,
        sweep: &mut Sweep,
        src: &mut Carry<'_>,
        stats: &mut TraceStats,
    ) -> Result<()> {
        let ctx = self.ctx;
        let file = self.file;
        let nb = file.blocks().len();
        let g = granule(ctx);
        let mut piece = self.batch_size(sweep.plan.cap as u64, true);
        while sweep.free_rays() > 0 {
            let start = sweep.rays.len();
            let got = src.next_rays((piece as usize).min(sweep.free_rays()), &mut sweep.rays)?;
            if got == 0 {
                break;
            }
            sweep.hits.resize(sweep.rays.len(), Hit::MISS);
            let mut at = start;
            while at < start + got {
                let len = (piece as usize).min(start + got - at);
                self.room(bytes_of::<Ray>(len as u64))?;
                let ray_buf = ctx.upload("trace", bytemuck::cast_slice(&sweep.rays[at..at + len]))?;
                let top = match self.top_pass(&ray_buf, len as u64) {
                    Ok(top) => top,
                    Err(BatchError::TooBig(_) | BatchError::Other(Error::Budget { .. }))
                        if len as u64 > g =>
                    {
                        piece = (len as u64 / 2).next_multiple_of(g);
                        stats.batch_retries += 1;
                        continue;
                    }
                    Err(BatchError::TooBig(t)) => {
                        return Err(Error::Budget {
                            stage: "trace batch",
                            requested: t.records,
                            in_use: ctx.budget().in_use(),
                            budget: ctx.budget().limit(),
                        });
                    }
                    Err(BatchError::Other(e)) => return Err(e),
                };
                drop(ray_buf);
                let r = top.records;
                let per = BlockCounts::read(ctx, &top.per_block, nb)?;
                let need = sweep.buckets.growth(|b| per.records[b] as usize);
                if need > sweep.room() {
                    if len as u64 > g {
                        piece = (len as u64 / 2).next_multiple_of(g);
                        stats.batch_retries += 1;
                        continue;
                    }
                    if at == 0 {
                        return Err(super::cpu::ram_too_small(need, sweep.room()));
                    }
                    // Out of room: the rest waits for the next sweep.
                    src.unread(sweep.rays.drain(at..));
                    sweep.hits.truncate(at);
                    return Ok(());
                }
                sweep.lend(cache, file, need)?;
                // Read back in pieces, so what is held before bucketing
                // stays a fixed size.
                let mut done = 0u64;
                while done < r {
                    let n = (r - done).min(KEYS_READ as u64);
                    let bytes =
                        ctx.read("trace", &top.keys, bytes_of::<RecordKey>(done), bytes_of::<RecordKey>(n))?;
                    for key in bytes.chunks_exact(size_of::<RecordKey>()) {
                        let [ray, block]: RecordKey = bytemuck::pod_read_unaligned(key);
                        if block as usize >= nb || ray as usize >= len {
                            return Err(Error::Internal {
                                stage: "trace",
                                what: format!("the top pass wrote a record of ray {ray} in block {block}"),
                            });
                        }
                        sweep.buckets.push_ray(ray + at as u32, block);
                    }
                    done += n;
                }
                drop(top);
                sweep.buckets.merge_near(&per.near);
                stats.invalid_rays += per.invalid as u64;
                stats.records += r;
                self.note_records(r, len as u64);
                at += len;
            }
        }
        Ok(())
    }

    /// Traces host or device rays in batches of at most `batch` rays, all
    /// on the GPU, each sized to fit the budget (and one binding); one that
    /// still does not fit is retried smaller. `done` rays of the call came
    /// before, of `total`. Returns the hits of host rays (none for device
    /// rays).
    fn batches(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        query: Query,
        batch: usize,
        progress: (&dyn Progress, u64, u64),
        stats: &mut TraceStats,
    ) -> Result<Vec<Hit>> {
        let (progress, done, total) = progress;
        let n = rays.len();
        let g = granule(self.ctx);
        let host = matches!(rays, Rays::Host(_));
        let mut cap = (batch.max(1) as u64).min(1 << 30);
        let mut hits = Vec::with_capacity(if host { n as usize } else { 0 });
        let mut at = 0u64;
        while at < n {
            let len = self.batch_size(cap, host).min(n - at);
            let mut s = TraceStats::default();
            let report = Report { progress, done: done + at, batch: len, total };
            match self.batch_on_gpu(cache, rays, at..at + len, query, &report, &mut s) {
                Ok(h) => {
                    hits.extend(h);
                    self.note_records(s.records, len);
                    stats.add(&s);
                    at += len;
                }
                Err(BatchError::TooBig(t)) if len > g => {
                    // Now the records per ray are known: size from them.
                    self.note_records(t.records, len);
                    cap = cap.min(len / 2).max(g);
                    stats.batch_retries += 1;
                }
                Err(BatchError::Other(Error::Budget { .. })) if len > g => {
                    cap = (len / 2).max(g);
                    stats.batch_retries += 1;
                }
                Err(BatchError::TooBig(t)) => {
                    // Not even the smallest batch fits beside what else holds
                    // this context's budget.
                    let nblocks = self.file.blocks().len() as u64;
                    let requested = batch_bytes(len, t.records, nblocks, host) + self.largest + self.headroom;
                    return Err(Error::Budget {
                        stage: "trace batch",
                        requested,
                        in_use: self.ctx.budget().in_use(),
                        budget: self.ctx.budget().limit(),
                    });
                }
                Err(BatchError::Other(e)) => return Err(e),
            }
        }
        Ok(hits)
    }
}

impl Backend for GpuTracer<'_> {
    fn name(&self) -> &'static str {
        "gpu"
    }

    fn resident_blocks(&self) -> usize {
        self.slots.len()
    }

    fn evictions(&self) -> u64 {
        self.evictions
    }

    fn gpu_budget(&self) -> Option<&crate::gpu::Budget> {
        Some(self.ctx.budget())
    }

    fn plan_input(&self, batch: usize, records_per_ray: f64, left: Option<u64>) -> PlanInput {
        let gpu_resident = self.blocks_stay(batch);
        PlanInput { batch, records_per_ray: (!gpu_resident).then_some(records_per_ray), gpu_resident, left }
    }

    fn sweep(
        &mut self,
        cache: &mut BlockCache,
        sweep: &mut Sweep,
        src: &mut Carry<'_>,
        query: Query,
        batch: usize,
        report: Report<'_>,
        stats: &mut TraceStats,
    ) -> Result<()> {
        if !sweep.plan.buckets {
            // The blocks stay on the GPU: batches all on the GPU.
            while sweep.free_rays() > 0 && src.next_rays(sweep.free_rays(), &mut sweep.rays)? > 0 {}
            if sweep.rays.is_empty() {
                return Ok(());
            }
            let rays = std::mem::take(&mut sweep.rays);
            let progress = (report.progress, report.done, report.total.max(report.done + rays.len() as u64));
            let hits = self.batches(cache, Rays::Host(&rays), query, batch, progress, stats);
            sweep.rays = rays;
            sweep.hits = hits?;
            return Ok(());
        }
        // 1. Top-level pass on the GPU, records bucketed on the host (the
        //    clustering, phase 2).
        let t = Instant::now();
        self.fill(cache, sweep, src, stats)?;
        if sweep.rays.is_empty() {
            return Ok(());
        }
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();
        let report = Report { batch: sweep.rays.len() as u64, ..report };

        // 2. The beams in the GPU-resident batches' order.
        let t = Instant::now();
        let nb = self.file.blocks().len();
        let counts: Vec<u32> = (0..nb as u32).map(|b| sweep.buckets.len(b) as u32).collect();
        let beams = self.schedule(cache, &counts, &sweep.buckets.near);
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        // 3. Block pass, each block paged in once.
        let mut buckets = std::mem::replace(&mut sweep.buckets, super::sweep::Buckets::none());
        let before = buckets.bytes();
        let boxes = self.boxes.clone();
        let file = self.file;
        let done = ClusteredBlockPass::new(self, &sweep.rays, &mut sweep.hits, &mut buckets, &boxes, query)
            .and_then(|pass| block::run(file, cache, &beams, &report, stats, pass));
        sweep.freed(before - buckets.bytes());
        sweep.buckets = buckets;
        done
    }

    fn trace_device(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        query: Query,
        batch: usize,
        progress: &dyn Progress,
    ) -> Result<TraceStats> {
        let mut stats = TraceStats::default();
        let n = rays.len();
        self.batches(cache, rays, query, batch, (progress, 0, n), &mut stats)?;
        stats.rays += n;
        Ok(stats)
    }
}

/// Record keys a clustered sweep reads back at once (2 MiB, twice while
/// they are bucketed).
const KEYS_READ: usize = 1 << 18;

/// Batches start at multiples of this many rays, so a caller's ray and hit
/// buffers can be bound from there (a granule's hits fill an alignment).
fn granule(ctx: &GpuContext) -> u64 {
    (ctx.offset_alignment() / size_of::<Hit>() as u64).max(1)
}
