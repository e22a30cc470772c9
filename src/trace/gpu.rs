//! The tracer's GPU passes (`shaders/trace_top.wgsl`, `trace_block.wgsl`):
//! the same phases as [`super::cpu`]. Blocks stay on the GPU in slots
//! (least recently used freed first, only when the budget needs the room),
//! so resident blocks are traced first and a block is uploaded again only
//! after it had to go.

use super::paging::{self, BlockCache, Report};
use super::{Hit, Query, Ray, Record, TraceStats};
use crate::Progress;
use crate::error::{Error, Result};
use crate::format::{BlockData, MlbvhFile};
use crate::gpu::{GpuBuffer, GpuContext, sort};
use std::collections::HashMap;
use std::time::Instant;

/// Deepest block tree the GPU traversal's 64-entry stack can walk.
pub const MAX_DEPTH: u32 = 62;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct TopParams {
    pub(crate) n_rays: u32,
    pub(crate) n_top: u32,
    pub(crate) n_blocks: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<TopParams>() == 16);

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BlockParams {
    pub(crate) start: u32,
    pub(crate) len: u32,
    pub(crate) any_hit: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<BlockParams>() == 16);

/// The block pass's counters (`Counters` in `trace_block.wgsl`): records
/// skipped because the ray's hit came nearer (any hit: after one), far
/// children dropped by a full stack, and the batch's hits (`tally`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BlockCounters {
    pub(crate) skipped: u32,
    pub(crate) overflows: u32,
    pub(crate) hits: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<BlockCounters>() == 16);

/// Where a trace's rays come from and its hits go.
#[derive(Clone, Copy)]
pub(crate) enum Rays<'r> {
    /// Host rays; hits are read back.
    Host(&'r [Ray]),
    /// The caller's GPU buffers (`count` rays from byte 0, hits likewise).
    Device { rays: &'r wgpu::Buffer, hits: &'r wgpu::Buffer, count: u64 },
}

impl Rays<'_> {
    fn len(&self) -> u64 {
        match self {
            Rays::Host(r) => r.len() as u64,
            Rays::Device { count, .. } => *count,
        }
    }
}

/// A block on the GPU.
struct Slot {
    nodes: GpuBuffer,
    tris: GpuBuffer,
    bytes: u64,
    used: u64,
}

/// GPU state kept between traces: the top tree and the resident blocks.
pub(crate) struct GpuTracer<'a> {
    ctx: &'a GpuContext,
    file: &'a MlbvhFile,
    top: GpuBuffer,
    slots: HashMap<u32, Slot>,
    resident_bytes: u64,
    /// Most bytes of blocks kept on the GPU.
    cache_cap: u64,
    clock: u64,
    /// Work submitted and not yet waited for: a slot may be in use.
    pending: bool,
    /// Bytes kept free for readback and per-beam parameters.
    headroom: u64,
    /// The largest block's slot.
    largest: u64,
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
}

/// GPU bytes of one block's slot.
fn slot_bytes(e: &crate::format::BlockEntry) -> u64 {
    let nodes = (e.nodes as u64 * 32).max(16).next_multiple_of(16);
    let tris = (e.length - e.nodes as u64 * 32).max(16).next_multiple_of(16);
    nodes + tris
}

/// GPU bytes a batch of `n` rays with `r` records holds at its peak,
/// besides the top tree, the block slots and the headroom; `host`: the
/// rays and hits are ours (not the caller's buffers).
fn batch_bytes(n: u64, r: u64, nblocks: u64, host: bool) -> u64 {
    let io = if host { 48 * n } else { 0 };
    io + 4 * (n + 1) + 4 * (2 * nblocks + 2) + sort::footprint(r.max(1)) + 4 * 16 + 64
}

/// A batch whose records would not fit: how many there were.
struct TooBig {
    records: u64,
}

enum BatchError {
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
        top: &[super::TopThread],
        cache_cap: u64,
    ) -> Result<Self> {
        if let Some((i, e)) = file.blocks().iter().enumerate().find(|(_, e)| e.depth > MAX_DEPTH) {
            return Err(Error::InvalidOption {
                name: "block depth",
                what: format!(
                    "block {i} is {} levels deep; the GPU traversal walks at most {MAX_DEPTH}",
                    e.depth
                ),
            });
        }
        let nblocks = file.blocks().len() as u64;
        let headroom = ctx.staging_bytes() + 16 * nblocks + 256;
        let largest = file.blocks().iter().map(slot_bytes).max().unwrap_or(0);
        // The smallest batch: a granule of rays, each entering every block.
        let g = granule(ctx);
        let minimal =
            32 * file.top().len().max(1) as u64 + headroom + batch_bytes(g, g * nblocks, nblocks, true);
        if largest + minimal > ctx.budget().limit() {
            return Err(Error::InvalidOption {
                name: "gpu budget",
                what: format!(
                    "{} bytes cannot hold the largest block ({largest} bytes) plus a minimal ray batch ({minimal} bytes)",
                    ctx.budget().limit()
                ),
            });
        }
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
        })
    }

    pub(crate) fn budget(&self) -> &crate::gpu::Budget {
        self.ctx.budget()
    }

    /// Blocks on the GPU now.
    pub(crate) fn resident(&self) -> usize {
        self.slots.len()
    }

    /// Blocks freed from the GPU so far.
    pub(crate) fn evictions(&self) -> u64 {
        self.evictions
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
    fn room(&mut self, bytes: u64) -> Result<()> {
        while self.ctx.budget().available() < bytes + self.headroom && self.evict_lru()? {}
        Ok(())
    }

    fn buffer(&mut self, bytes: u64) -> Result<GpuBuffer> {
        self.room(bytes.max(4).next_multiple_of(4))?;
        self.ctx.buffer("trace", bytes)
    }

    /// Reads the block pass's counters (skipped records, stack overflows,
    /// and the `tally` of hits, which it returns); overflows are an error.
    fn block_counters(&self, counters: &GpuBuffer, stats: &mut TraceStats) -> Result<u32> {
        let c: Vec<u32> = self.ctx.read_pod("trace", counters, 3)?;
        if c[1] != 0 {
            return Err(Error::Gpu {
                stage: "trace",
                what: format!("{} traversals overflowed the stack", c[1]),
            });
        }
        stats.records_skipped += c[0] as u64;
        Ok(c[2])
    }

    /// Notes `records` records from `rays` rays: the next batches are sized
    /// for the most records per ray seen.
    fn note_records(&mut self, records: u64, rays: u64) {
        let rpr = records as f64 / rays.max(1) as f64;
        self.records_per_ray = Some(self.records_per_ray.map_or(rpr, |x| x.max(rpr)));
    }

    /// One u32 of `buf` at index `i`.
    fn read_u32(&self, buf: &GpuBuffer, i: u64) -> Result<u32> {
        let b = self.ctx.read("trace", buf, 4 * i, 4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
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
            // The rays (32 B each) and the keys must each fit one binding.
            batch_bytes(n, r, nblocks, host) <= room
                && 8 * r <= self.ctx.max_binding_bytes()
                && 32 * n <= self.ctx.max_binding_bytes()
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
    fn schedule(
        &mut self,
        cache: &BlockCache,
        records: &[u32],
        near: &[u32],
        stats: &mut TraceStats,
    ) -> Vec<(u32, bool)> {
        let mut beams: Vec<(u32, bool)> = (0..records.len() as u32)
            .filter(|&b| records[b as usize] > 0)
            .map(|b| (b, !self.slots.contains_key(&b)))
            .collect();
        paging::order_beams(&mut beams, cache, |b| near[b as usize]);
        self.awaiting = beams.iter().filter(|x| !x.1).map(|x| x.0).collect();
        stats.beams += beams.len() as u64;
        stats.resident_beams += beams.iter().filter(|x| !x.1).count() as u64;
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
            stats.bytes_uploaded += (d.nodes.len() * 32 + d.tris.len() * 48) as u64;
            self.resident_bytes += bytes;
            self.slots.insert(b, Slot { nodes, tris, bytes, used: 0 });
        }
        let clock = self.clock;
        let slot = self.slots.get_mut(&b).ok_or_else(|| Error::Gpu {
            stage: "trace",
            what: format!("block {b} left the GPU before its beam"),
        })?;
        slot.used = clock;
        Ok(())
    }

    /// Traces `rays` in batches of at most `batch` rays, each sized to fit
    /// the budget (and one binding); one that still does not fit is retried
    /// smaller. Returns the hits of host rays (none for device rays).
    pub(crate) fn trace(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        query: Query,
        batch: usize,
        progress: &dyn Progress,
        stats: &mut TraceStats,
    ) -> Result<Vec<Hit>> {
        let n = rays.len();
        let g = granule(self.ctx);
        let host = matches!(rays, Rays::Host(_));
        let mut cap = (batch.max(1) as u64).min(1 << 30);
        let mut hits = Vec::new();
        let mut at = 0u64;
        while at < n {
            let mut len = self.batch_size(cap, host).min(n - at);
            let mut s = TraceStats::default();
            // Host rays that would need several batches while the blocks
            // do not all stay on the GPU beside one: one batch clustered on
            // the host instead, so each block is paged in once for it.
            let outer = cap.min(n - at);
            let others = self.ctx.budget().in_use().saturating_sub(self.resident_bytes);
            let clustered = len < outer
                && others + self.all_blocks + self.headroom + batch_bytes(len, len, 1, true)
                    > self.ctx.budget().limit();
            if clustered {
                len = outer;
            }
            let report = Report { progress, done: at, batch: len, total: n };
            let result = match rays {
                Rays::Host(r) if clustered => {
                    self.batch_clustered(cache, &r[at as usize..(at + len) as usize], query, &report, &mut s)
                }
                _ => self.batch(cache, rays, at, len, query, &report, &mut s),
            };
            match result {
                Ok(h) => {
                    // A clustered batch may stop short at its record cap.
                    let len = if clustered { h.len() as u64 } else { len };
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
        stats.rays += n;
        Ok(hits)
    }

    /// The top-level pass over the `n` rays in `ray_buf`: sorted-to-be keys
    /// (ray, block) and t_entry bits, their number, and the per-block
    /// counters (records, then invalid rays, nearest entries, most records
    /// of one ray).
    fn top_pass(
        &mut self,
        ray_buf: &GpuBuffer,
        n: u64,
    ) -> std::result::Result<(GpuBuffer, GpuBuffer, u64, GpuBuffer), BatchError> {
        let ctx = self.ctx;
        let nblocks = self.file.blocks().len() as u64;
        let kt = ctx.kernel("trace_top")?;
        let params = ctx.uniform(
            "trace",
            &TopParams {
                n_rays: n as u32,
                n_top: self.file.top().len() as u32,
                n_blocks: nblocks as u32,
                _pad: 0,
            },
        )?;
        let counts = self.buffer(4 * (n + 1))?;
        let per_block = self.buffer(4 * (2 * nblocks + 2))?;
        let mut init = vec![0u32; 2 * nblocks as usize + 2];
        init[nblocks as usize + 1..2 * nblocks as usize + 1].fill(u32::MAX);
        ctx.write("trace", &per_block, 0, bytemuck::cast_slice(&init))?;
        // Count; scan; then the records can be sized exactly.
        let ph = [self.buffer(16)?, self.buffer(16)?];
        let mut keep = Vec::new();
        let mut enc = ctx.encoder();
        let groups = GpuContext::groups(n, 256);
        ctx.dispatch(
            &mut enc,
            &kt,
            "count",
            &[&params, &self.top, ray_buf, &counts, &ph[0], &ph[1], &per_block],
            groups,
        )?;
        crate::gpu::scan::record(ctx, &mut enc, &counts, n + 1, &mut keep)?;
        ctx.run("trace", enc)?;
        self.pending = false;
        drop(keep);
        drop(ph);
        let r = self.read_u32(&counts, n)? as u64;
        let most = self.read_u32(&per_block, 2 * nblocks + 1)? as u64;
        if n * most > u32::MAX as u64 {
            // The records might have wrapped the u32 count: fewer rays.
            return Err(BatchError::TooBig(TooBig { records: n * most }));
        }
        // The sort's peak beside what is held now and the largest block
        // must fit, and the keys must fit one binding.
        let held = ctx.budget().in_use() - self.resident_bytes;
        if 8 * r > ctx.max_binding_bytes()
            || held + sort::footprint(r) + self.largest + self.headroom > ctx.budget().limit()
        {
            return Err(BatchError::TooBig(TooBig { records: r }));
        }
        let keys = self.buffer(8 * r.max(1))?;
        let vals = self.buffer(4 * r.max(1))?;
        let mut enc = ctx.encoder();
        ctx.dispatch(
            &mut enc,
            &kt,
            "write",
            &[&params, &self.top, ray_buf, &counts, &keys, &vals, &per_block],
            groups,
        )?;
        ctx.run("trace", enc)?;
        Ok((keys, vals, r, per_block))
    }

    #[allow(clippy::too_many_arguments)]
    fn batch(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        at: u64,
        n: u64,
        query: Query,
        report: &Report<'_>,
        stats: &mut TraceStats,
    ) -> std::result::Result<Vec<Hit>, BatchError> {
        let ctx = self.ctx;
        let file = self.file;
        let nblocks = file.blocks().len() as u64;
        let t = Instant::now();
        let (ray_buf, hit_buf) = match rays {
            Rays::Host(r) => {
                let r = &r[at as usize..(at + n) as usize];
                self.room(32 * n + 16 * n)?;
                (ctx.upload("trace", bytemuck::cast_slice(r))?, ctx.buffer("trace", 16 * n)?)
            }
            Rays::Device { rays, hits, .. } => {
                (GpuBuffer::view(rays, 32 * at, 32 * n), GpuBuffer::view(hits, 16 * at, 16 * n))
            }
        };
        let kb = ctx.kernel("trace_block")?;
        let counters = self.buffer(16)?;
        // Clear the hits and counters (runs before the top pass).
        let ph = self.buffer(16)?;
        let all = ctx.uniform("trace", &BlockParams { start: 0, len: n as u32, any_hit: 0, _pad: 0 })?;
        let clear = [&all, &ray_buf, &ph, &ph, &ph, &ph, &hit_buf, &counters];
        let mut enc = ctx.encoder();
        ctx.dispatch(&mut enc, &kb, "clear", &clear, GpuContext::groups(n.max(4), 64))?;
        ctx.submit("trace", enc)?;
        let (keys, vals, r, per_block) = self.top_pass(&ray_buf, n)?;
        stats.records += r;
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();

        // Clustering: sort the (block, ray) keys, t_entry riding along.
        // They were written in ray order, so a stable sort by the block
        // bits alone orders them by (block, ray): one pass up to 256 blocks.
        let t = Instant::now();
        self.room(sort::footprint(r).saturating_sub(12 * r))?;
        let block_bits = u32::BITS - (nblocks.max(2) as u32 - 1).leading_zeros();
        let (keys, t_entry) = sort::record_sort_bits(ctx, keys, vals, r, 32..32 + block_bits)?;
        let per: Vec<u32> = ctx.read_pod("trace", &per_block, 2 * nblocks as usize + 2)?;
        drop(per_block);
        stats.invalid_rays += per[nblocks as usize] as u64;
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        // Block pass, one beam a block, in the order of `schedule`.
        let t = Instant::now();
        let mut io = (0.0, 0.0);
        let start = super::beam_starts(&per[..nblocks as usize]);
        let beams = self.schedule(cache, &per[..nblocks as usize], &per[nblocks as usize + 1..], stats);
        let any_hit = (query == Query::Any) as u32;
        let mut uniforms = Vec::with_capacity(beams.len());
        let walked =
            paging::walk(file, cache, &beams, &mut io, report, &mut |b, data: Option<&BlockData>| {
                self.make_resident(b, data, stats)?;
                self.awaiting.remove(&b);
                let slot = &self.slots[&b];
                let len = per[b as usize];
                let bp = ctx.uniform(
                    "trace",
                    &BlockParams { start: start[b as usize] as u32, len, any_hit, _pad: 0 },
                )?;
                let mut enc = ctx.encoder();
                let bind = [&bp, &ray_buf, &keys, &t_entry, &slot.nodes, &slot.tris, &hit_buf, &counters];
                ctx.dispatch(&mut enc, &kb, "intersect", &bind, GpuContext::groups(len as u64, 64))?;
                ctx.submit("trace", enc)?;
                self.pending = true;
                uniforms.push(bp);
                Ok(())
            });
        self.awaiting.clear();
        walked?;
        let mut enc = ctx.encoder();
        ctx.dispatch(&mut enc, &kb, "tally", &clear, GpuContext::groups(n, 64))?;
        ctx.run("trace", enc)?;
        self.pending = false;
        drop(uniforms);
        drop((keys, t_entry));
        stats.hits += self.block_counters(&counters, stats)? as u64;
        let out = match rays {
            Rays::Host(_) => ctx.read_pod("trace", &hit_buf, n as usize)?,
            Rays::Device { .. } => Vec::new(),
        };
        stats.add_block_pass(t.elapsed().as_secs_f64(), io);
        Ok(out)
    }
}

impl GpuTracer<'_> {
    /// One batch of host rays clustered on the host: the top pass in pieces
    /// that fit the GPU, records back to RAM (12 bytes each), grouped by
    /// block (a stable counting sort: pieces and their records are in ray
    /// order), then block by block — each paged in once — its beam's rays
    /// and hits sent up in chunks that fit beside it and the hits read back.
    fn batch_clustered(
        &mut self,
        cache: &mut BlockCache,
        rays: &[Ray],
        query: Query,
        report: &Report<'_>,
        stats: &mut TraceStats,
    ) -> std::result::Result<Vec<Hit>, BatchError> {
        let ctx = self.ctx;
        let file = self.file;
        let nb = file.blocks().len();
        let t = Instant::now();
        let mut records: Vec<Record> = Vec::new();
        let mut count = vec![0u32; nb];
        let mut near = vec![u32::MAX; nb];
        let g = granule(ctx);
        let mut piece = self.batch_size(rays.len() as u64, true);
        let mut at = 0usize;
        // Records come back to RAM: the batch ends where they pass the
        // cap (by at most one piece, which the GPU budget bounds).
        let cap = super::record_cap(cache.budget());
        while at < rays.len() && (at == 0 || records.len() < cap) {
            let len = (piece as usize).min(rays.len() - at);
            self.room(32 * len as u64)?;
            let ray_buf = ctx.upload("trace", bytemuck::cast_slice(&rays[at..at + len]))?;
            match self.top_pass(&ray_buf, len as u64) {
                Ok((kb, vb, r, per_block)) => {
                    let k: Vec<[u32; 2]> = ctx.read_pod("trace", &kb, r as usize)?;
                    let v: Vec<u32> = ctx.read_pod("trace", &vb, r as usize)?;
                    records.extend(k.iter().zip(v).map(|(&[ray, block], t)| Record {
                        ray: ray + at as u32,
                        block,
                        t_entry: f32::from_bits(t),
                        _pad: 0,
                    }));
                    let per: Vec<u32> = ctx.read_pod("trace", &per_block, 2 * nb + 2)?;
                    for b in 0..nb {
                        count[b] += per[b];
                        near[b] = near[b].min(per[nb + 1 + b]);
                    }
                    stats.invalid_rays += per[nb] as u64;
                    self.note_records(r, len as u64);
                    at += len;
                }
                Err(BatchError::TooBig(_) | BatchError::Other(Error::Budget { .. })) if len as u64 > g => {
                    piece = (len as u64 / 2).next_multiple_of(g);
                    stats.batch_retries += 1;
                }
                Err(e) => return Err(e),
            }
        }
        let rays = &rays[..at];
        stats.records += records.len() as u64;
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();

        // Clustering on the host, as the CPU tracer's: pieces and their
        // records are in ray order.
        let t = Instant::now();
        let records = super::group_by_block(records, nb);
        let start = super::beam_starts(&count);
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        // Block pass: the same order as the GPU-resident batches.
        let t = Instant::now();
        let mut io = (0.0, 0.0);
        let mut hits = vec![Hit::MISS; rays.len()];
        let beams = self.schedule(cache, &count, &near, stats);
        let any_hit = (query == Query::Any) as u32;
        let kb = ctx.kernel("trace_block")?;
        let counters = self.buffer(16)?;
        ctx.write("trace", &counters, 0, &[0u8; 16])?;
        let max_chunk = (ctx.max_binding_bytes() / 32) as usize;
        let walked =
            paging::walk(file, cache, &beams, &mut io, report, &mut |b, data: Option<&BlockData>| {
                self.make_resident(b, data, stats)?;
                self.awaiting.remove(&b);
                self.pinned = Some(b);
                let (lo, hi) = (start[b as usize], start[b as usize + 1]);
                let mut i = lo;
                while i < hi {
                    // A chunk of the beam: its rays, hits, keys and t_entry
                    // (60 bytes a record) in what the budget has left.
                    let per = 60u64;
                    let want = (hi - i).min(max_chunk);
                    self.room(per * want.min(1 << 16) as u64)?;
                    let len = ((ctx.budget().available().saturating_sub(self.headroom + 256) / per) as usize)
                        .min(want);
                    if len == 0 {
                        return Err(Error::Budget {
                            stage: "trace beam",
                            requested: per,
                            in_use: ctx.budget().in_use(),
                            budget: ctx.budget().limit(),
                        });
                    }
                    let recs = &records[i..i + len];
                    let chunk_rays: Vec<Ray> = recs.iter().map(|r| rays[r.ray as usize]).collect();
                    let chunk_hits: Vec<Hit> = recs.iter().map(|r| hits[r.ray as usize]).collect();
                    let chunk_keys: Vec<[u32; 2]> = (0..len as u32).map(|k| [k, b]).collect();
                    let chunk_t: Vec<u32> = recs.iter().map(|r| r.t_entry.to_bits()).collect();
                    let ray_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_rays))?;
                    let hit_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_hits))?;
                    let key_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_keys))?;
                    let t_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_t))?;
                    let bp =
                        ctx.uniform("trace", &BlockParams { start: 0, len: len as u32, any_hit, _pad: 0 })?;
                    let slot = &self.slots[&b];
                    let mut enc = ctx.encoder();
                    let bind =
                        [&bp, &ray_buf, &key_buf, &t_buf, &slot.nodes, &slot.tris, &hit_buf, &counters];
                    ctx.dispatch(&mut enc, &kb, "intersect", &bind, GpuContext::groups(len as u64, 64))?;
                    ctx.run("trace", enc)?;
                    drop((ray_buf, key_buf, t_buf));
                    let back: Vec<Hit> = ctx.read_pod("trace", &hit_buf, len)?;
                    for (r, h) in recs.iter().zip(back) {
                        hits[r.ray as usize] = h;
                    }
                    i += len;
                }
                self.pinned = None;
                Ok(())
            });
        self.pinned = None;
        self.awaiting.clear();
        walked?;
        self.block_counters(&counters, stats)?;
        stats.hits += hits.iter().filter(|h| h.is_hit()).count() as u64;
        stats.add_block_pass(t.elapsed().as_secs_f64(), io);
        Ok(hits)
    }
}

/// Batches start at multiples of this many rays, so a caller's ray and hit
/// buffers can be bound from there.
fn granule(ctx: &GpuContext) -> u64 {
    (ctx.offset_alignment() / 16).max(1)
}
