//! The block pass (phase 3): block by block, in the batch's beam order,
//! each record's ray traverses its block's tree. One shape for every
//! backend: [`run`] walks the beams (reading ahead, [`paging::walk`]) and
//! hands each to a [`BlockPass`], then finishes it, which counts the
//! batch's hits. Three passes implement it: [`CpuBlockPass`], and on the
//! GPU [`GpuBlockPass`] (the batch's rays, hits and sorted records all on
//! the GPU) and [`ClusteredBlockPass`] (records clustered on the host, each
//! beam's rays sent up in chunks).
//!
//! Hits are counted where the batch's hits are when its last beam is done:
//! on the GPU (the `tally` entry into [`BlockCounters::hits`]) where they
//! stay there ([`GpuBlockPass`]: the caller's buffer may never come to the
//! host), on the host ([`host_hits`]) where they are on the host
//! ([`CpuBlockPass`], and [`ClusteredBlockPass`], whose GPU counter holds
//! only the skipped records and overflows: its chunks' hits are read back,
//! so `tally` never runs over them). Both count a ray whose hit names a
//! triangle ([`Hit::is_hit`]), once.

use super::cluster::{RecordKey, Sorted};
use super::gpu::GpuTracer;
use super::intersect::{RaySlabs, RayTriangles, within};
use super::paging::{self, Beam, BlockCache, Report};
use super::ray::{Hit, Query, Ray};
use super::stats::{IoTimes, TraceStats};
use super::sweep::Buckets;
use crate::error::{Error, Result};
use crate::format::{BlockData, MlbvhFile};
use crate::gpu::shaders::{self, trace_block};
use crate::gpu::{GpuBuffer, GpuContext, Kernel, UNUSED_SLOT_BYTES};
use std::sync::Arc;
use std::time::Instant;

/// One batch's block pass on one backend, driven by [`run`].
pub(super) trait BlockPass {
    /// Traces the beam of `block`: `data` is the block from RAM or the disk,
    /// `None` where it is on the GPU already. Returns the bytes of host
    /// records it freed (repaid to the RAM budget).
    fn beam(&mut self, block: u32, data: Option<&BlockData>, stats: &mut TraceStats) -> Result<u64>;
    /// After the walk over the beams, whether or not it succeeded.
    fn walked(&mut self) {}
    /// After the last beam: completes the batch's hits and returns how many
    /// of its rays hit.
    fn finish(self, stats: &mut TraceStats) -> Result<u64>;
}

/// Phase 3 of a batch: the beams of `beams` (in [`paging::order_beams`]'s
/// order) traced by `pass`, the next block read ahead while one is traced;
/// beams, hits and times added to `stats`.
pub(super) fn run(
    file: &MlbvhFile,
    cache: &mut BlockCache,
    beams: &[Beam],
    report: &Report<'_>,
    stats: &mut TraceStats,
    mut pass: impl BlockPass,
) -> Result<()> {
    let t = Instant::now();
    let mut io = IoTimes::default();
    stats.beams += beams.len() as u64;
    stats.resident_beams += beams.iter().filter(|b| !b.needs_data).count() as u64;
    let walked = paging::walk(file, cache, beams, &mut io, report, &mut |b, data| pass.beam(b, data, stats));
    pass.walked();
    walked?;
    stats.hits += pass.finish(stats)?;
    stats.add_block_pass(t.elapsed().as_secs_f64(), io);
    Ok(())
}

/// The CPU's block pass over a sweep's records bucketed by block, each
/// beam split over the threads a step of pages at a time (so the new hits
/// held before they are written stay a fixed size).
pub(super) struct CpuBlockPass<'p> {
    rays: &'p [Ray],
    hits: &'p mut [Hit],
    query: Query,
    buckets: &'p mut Buckets,
    /// Each block's box in the top tree: a record's entry distance.
    boxes: &'p [([f32; 3], [f32; 3])],
}

impl<'p> CpuBlockPass<'p> {
    /// The pass over `buckets` of `rays`, improving `hits`.
    pub(super) fn new(
        rays: &'p [Ray],
        hits: &'p mut [Hit],
        query: Query,
        buckets: &'p mut Buckets,
        boxes: &'p [([f32; 3], [f32; 3])],
    ) -> Self {
        CpuBlockPass { rays, hits, query, buckets, boxes }
    }
}

/// Where ray `r` enters the box `b` (a block's, in the top tree): the
/// entry distance of its record, found again as the top-level pass found
/// it (the same test on the same values). A ray that no longer enters it
/// is never skipped.
pub(super) fn entry(r: &Ray, b: &([f32; 3], [f32; 3])) -> f32 {
    RaySlabs::new(r).enter(&b.0, &b.1, r.tmax).unwrap_or(0.0)
}

impl BlockPass for CpuBlockPass<'_> {
    fn beam(&mut self, b: u32, data: Option<&BlockData>, stats: &mut TraceStats) -> Result<u64> {
        if let Some(block) = data {
            let (rays, query) = (self.rays, self.query);
            let bx = self.boxes[b as usize];
            for step in self.buckets.beam(b).chunks(super::cpu::step_pages()) {
                let hits_now: &[Hit] = self.hits;
                let least = super::cpu::CHUNK.div_ceil(super::sweep::PAGE);
                let parts = super::cpu::split_by(step, least, |pages| {
                    let mut stack: Vec<(u32, f32)> = Vec::with_capacity(64);
                    let mut out = Vec::new();
                    let mut skip = 0u64;
                    for &ray in pages.iter().flatten() {
                        let r = &rays[ray as usize];
                        let mut h = hits_now[ray as usize];
                        let done = match query {
                            Query::Closest => !within(entry(r, &bx), h.t),
                            Query::Any => h.is_hit(),
                        };
                        if done {
                            skip += 1;
                            continue;
                        }
                        if intersect_block(block, r, query, &mut h, &mut stack) {
                            out.push((ray, h));
                        }
                    }
                    (out, skip)
                });
                for (out, skip) in parts {
                    stats.records_skipped += skip;
                    for (ray, h) in out {
                        self.hits[ray as usize] = h;
                    }
                }
            }
        }
        Ok(self.buckets.free(b))
    }

    fn finish(self, _: &mut TraceStats) -> Result<u64> {
        Ok(host_hits(self.hits))
    }
}

/// Rays of `hits` that hit, counted on the host (as `tally` counts on the GPU).
fn host_hits(hits: &[Hit]) -> u64 {
    hits.iter().filter(|h| h.is_hit()).count() as u64
}

/// Traverses one block's tree, improving `hit`; true if it did. The nearer
/// child goes first, the farther waits with its entry distance (as
/// trace_block.wgsl). Equal distances keep the smaller triangle id.
fn intersect_block(b: &BlockData, r: &Ray, query: Query, hit: &mut Hit, stack: &mut Vec<(u32, f32)>) -> bool {
    let Some(root) = b.nodes.first() else { return false };
    let slabs = RaySlabs::new(r);
    let bx = |n: &crate::bvh::Node, tmax: f32| slabs.enter(&n.min, &n.max, tmax);
    let tris = RayTriangles::new(r);
    let mut better = false;
    stack.clear();
    let mut at = bx(root, hit.t.min(r.tmax)).map(|_| 0u32);
    while let Some(i) = at {
        let node = &b.nodes[i as usize];
        if !node.is_leaf() {
            let tmax = hit.t.min(r.tmax);
            let (ta, tb) =
                (bx(&b.nodes[node.first as usize], tmax), bx(&b.nodes[node.first as usize + 1], tmax));
            match (ta, tb) {
                (Some(ta), Some(tb)) => {
                    let (near, far) = if tb < ta {
                        ((node.first + 1), (node.first, ta))
                    } else {
                        (node.first, (node.first + 1, tb))
                    };
                    stack.push(far);
                    at = Some(near);
                    continue;
                }
                (Some(_), None) => {
                    at = Some(node.first);
                    continue;
                }
                (None, Some(_)) => {
                    at = Some(node.first + 1);
                    continue;
                }
                (None, None) => {}
            }
        } else {
            for t in &b.tris[node.first as usize..(node.first + node.count) as usize] {
                if let Some(th) = tris.hit(t.vertices())
                    && (th.t < hit.t || (th.t == hit.t && t.id < hit.tri))
                {
                    *hit = Hit { t: th.t, tri: t.id, u: th.u, v: th.v };
                    better = true;
                    if query == Query::Any {
                        return true;
                    }
                }
            }
        }
        // Next: the nearest waiting node the hit has not passed.
        at = None;
        while let Some((n, te)) = stack.pop() {
            if within(te, hit.t.min(r.tmax)) {
                at = Some(n);
                break;
            }
        }
    }
    better
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BlockParams {
    pub(crate) start: u32,
    pub(crate) len: u32,
    pub(crate) any_hit: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<BlockParams>() == 16);

/// The block pass's counters (`Counters` in trace_block.wgsl).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BlockCounters {
    /// Records skipped: the ray's hit was nearer than the block.
    pub(crate) skipped: u32,
    /// Traversals that overflowed the stack: none, as the tracer refuses a
    /// block deeper than the stack ([`Error::BlockTooDeep`]).
    pub(crate) overflows: u32,
    /// Rays that hit (the `tally` entry's count; 0 where it is not run).
    pub(crate) hits: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<BlockCounters>() == 16);

/// Reads the block pass's counters and adds the skipped records to
/// `stats`. An overflow breaks an invariant: the tracer refused every
/// block deeper than the traversal stack when it was made.
fn read_counters(ctx: &GpuContext, counters: &GpuBuffer, stats: &mut TraceStats) -> Result<BlockCounters> {
    let c: BlockCounters = ctx.read_value("trace", counters, 0)?;
    if c.overflows != 0 {
        return Err(Error::Internal {
            stage: "trace",
            what: format!(
                "{} traversals overflowed the GPU stack, though every block deeper than it should have \
                 been refused as BlockTooDeep when the tracer was made",
                c.overflows
            ),
        });
    }
    stats.records_skipped += c.skipped as u64;
    Ok(c)
}

/// A batch's buffers for the all-on-GPU block pass, made (hits and
/// counters cleared) before its top pass.
pub(super) struct BatchBuffers {
    kernel: Arc<Kernel>,
    rays: GpuBuffer,
    hits: GpuBuffer,
    counters: GpuBuffer,
    /// Parameters over the whole batch, for `clear` and `tally`.
    all: GpuBuffer,
    /// Bound where `clear` and `tally` use no buffer.
    placeholder: GpuBuffer,
    n: u64,
}

impl BatchBuffers {
    /// The buffers of a batch of `n` rays in `rays`, hits in `hits`; the
    /// clearing of hits and counters is submitted (it runs before the top
    /// pass).
    pub(super) fn clear(gpu: &mut GpuTracer<'_>, rays: GpuBuffer, hits: GpuBuffer, n: u64) -> Result<Self> {
        let ctx = gpu.ctx;
        let kb = ctx.kernel(shaders::TRACE_BLOCK)?;
        let counters = gpu.buffer_for::<BlockCounters>(1)?;
        let ph = gpu.buffer(UNUSED_SLOT_BYTES)?;
        let all = ctx.uniform("trace", &BlockParams { start: 0, len: n as u32, any_hit: 0, _pad: 0 })?;
        let b = BatchBuffers { kernel: kb, rays, hits, counters, all, placeholder: ph, n };
        let mut enc = ctx.encoder();
        ctx.dispatch(&mut enc, &b.kernel, trace_block::CLEAR, &b.whole(), GpuContext::groups(n.max(4), 64))?;
        ctx.submit("trace", enc)?;
        Ok(b)
    }

    /// The bindings of `clear` and `tally`, over the whole batch.
    fn whole(&self) -> [&GpuBuffer; 8] {
        let ph = &self.placeholder;
        [&self.all, &self.rays, ph, ph, ph, ph, &self.hits, &self.counters]
    }

    pub(super) fn rays(&self) -> &GpuBuffer {
        &self.rays
    }
}

/// The block pass of a batch held on the GPU: each beam reads the batch's
/// rays, sorted records and hits in place; the hits are tallied on the GPU
/// (the caller's hit buffer may never come to the host).
pub(super) struct GpuBlockPass<'p, 'a> {
    gpu: &'p mut GpuTracer<'a>,
    bufs: BatchBuffers,
    sorted: Sorted,
    /// Where each block's beam starts among the sorted records.
    start: Vec<usize>,
    any_hit: u32,
    /// Each beam's parameters, held until the batch is done.
    uniforms: Vec<GpuBuffer>,
    /// Where host rays' hits are read back (`None`: the caller's buffer).
    out: Option<&'p mut Vec<Hit>>,
}

impl<'p, 'a> GpuBlockPass<'p, 'a> {
    pub(super) fn new(
        gpu: &'p mut GpuTracer<'a>,
        bufs: BatchBuffers,
        sorted: Sorted,
        query: Query,
        out: Option<&'p mut Vec<Hit>>,
    ) -> Self {
        let start = super::cluster::beam_starts(&sorted.counts.records);
        let any_hit = (query == Query::Any) as u32;
        GpuBlockPass { gpu, bufs, sorted, start, any_hit, uniforms: Vec::new(), out }
    }
}

impl BlockPass for GpuBlockPass<'_, '_> {
    fn beam(&mut self, b: u32, data: Option<&BlockData>, stats: &mut TraceStats) -> Result<u64> {
        self.gpu.enter_beam(b, data, stats)?;
        let ctx = self.gpu.ctx;
        let slot = self.gpu.slot(b)?;
        let len = self.sorted.counts.records[b as usize];
        let bp = ctx.uniform(
            "trace",
            &BlockParams { start: self.start[b as usize] as u32, len, any_hit: self.any_hit, _pad: 0 },
        )?;
        let (bufs, sorted) = (&self.bufs, &self.sorted);
        let mut enc = ctx.encoder();
        let bind = [
            &bp,
            &bufs.rays,
            &sorted.keys,
            &sorted.t_entry,
            &slot.nodes,
            &slot.tris,
            &bufs.hits,
            &bufs.counters,
        ];
        ctx.dispatch(
            &mut enc,
            &bufs.kernel,
            trace_block::INTERSECT,
            &bind,
            GpuContext::groups(len as u64, 64),
        )?;
        ctx.submit("trace", enc)?;
        self.gpu.pending = true;
        self.gpu.leave_beam();
        self.uniforms.push(bp);
        Ok(0)
    }

    fn walked(&mut self) {
        self.gpu.end_walk();
    }

    fn finish(self, stats: &mut TraceStats) -> Result<u64> {
        let GpuBlockPass { gpu, bufs, sorted, uniforms, out, .. } = self;
        let ctx = gpu.ctx;
        let mut enc = ctx.encoder();
        ctx.dispatch(
            &mut enc,
            &bufs.kernel,
            trace_block::TALLY,
            &bufs.whole(),
            GpuContext::groups(bufs.n, 64),
        )?;
        ctx.run("trace", enc)?;
        gpu.pending = false;
        drop(uniforms);
        drop(sorted);
        let c = read_counters(ctx, &bufs.counters, stats)?;
        if let Some(out) = out {
            *out = ctx.read_pod("trace", &bufs.hits, bufs.n as usize)?;
        }
        Ok(c.hits as u64)
    }
}

/// Records of a clustered beam's chunk that cached blocks are evicted to
/// make room for: a larger chunk takes what the budget has free instead,
/// since past some 64Ki records a launch costs little more than the next
/// chunk's, while a block evicted must be paged in again.
const CHUNK_ROOM_RECORDS: usize = 1 << 16;

/// Bytes a chunk keeps free beside its rays, hits, keys and entries: its
/// parameters (16) and the rounding of its four uploads to 16s (at most
/// 48), with a margin.
const CHUNK_SPARE_BYTES: u64 = 256;

/// Most records of a clustered beam's chunk: its host copies (rays, hits,
/// keys, entries, ray indices and the hits read back, 80 bytes a record)
/// stay a fixed size, outside the sweep's share of the RAM budget.
pub(super) const CHUNK_HOST_RECORDS: usize = 1 << 17;

/// The block pass of a sweep clustered on the host: each block (paged in
/// once) traces its beam's rays and current hits sent up in chunks that fit
/// beside it, the hits read back; they are counted on the host.
pub(super) struct ClusteredBlockPass<'p, 'a> {
    gpu: &'p mut GpuTracer<'a>,
    rays: &'p [Ray],
    hits: &'p mut [Hit],
    /// The sweep's records bucketed by block.
    buckets: &'p mut Buckets,
    /// Each block's box in the top tree: a record's entry distance.
    boxes: &'p [([f32; 3], [f32; 3])],
    any_hit: u32,
    kernel: Arc<Kernel>,
    counters: GpuBuffer,
}

impl<'p, 'a> ClusteredBlockPass<'p, 'a> {
    /// The pass over `buckets` of `rays`, improving `hits`; its counters
    /// are made (and cleared) now.
    pub(super) fn new(
        gpu: &'p mut GpuTracer<'a>,
        rays: &'p [Ray],
        hits: &'p mut [Hit],
        buckets: &'p mut Buckets,
        boxes: &'p [([f32; 3], [f32; 3])],
        query: Query,
    ) -> Result<Self> {
        let any_hit = (query == Query::Any) as u32;
        let ctx = gpu.ctx;
        let kb = ctx.kernel(shaders::TRACE_BLOCK)?;
        let counters = gpu.buffer_for::<BlockCounters>(1)?;
        let zero: BlockCounters = bytemuck::Zeroable::zeroed();
        ctx.write("trace", &counters, 0, bytemuck::bytes_of(&zero))?;
        Ok(ClusteredBlockPass { gpu, rays, hits, buckets, boxes, any_hit, kernel: kb, counters })
    }
}

impl BlockPass for ClusteredBlockPass<'_, '_> {
    fn beam(&mut self, b: u32, data: Option<&BlockData>, stats: &mut TraceStats) -> Result<u64> {
        self.gpu.enter_beam(b, data, stats)?;
        let ctx = self.gpu.ctx;
        let max_chunk = (ctx.max_binding_bytes() / size_of::<Ray>() as u64) as usize;
        let bx = self.boxes[b as usize];
        let mut left = self.buckets.len(b);
        let mut ids = self.buckets.beam(b).iter().flatten().copied();
        while left > 0 {
            // A chunk of the beam: its rays, hits, keys and t_entry in what
            // the budget has left.
            let per =
                (size_of::<Ray>() + size_of::<Hit>() + size_of::<RecordKey>() + size_of::<u32>()) as u64;
            let want = left.min(max_chunk).min(CHUNK_HOST_RECORDS);
            self.gpu.room(per * want.min(CHUNK_ROOM_RECORDS) as u64)?;
            let spare = self.gpu.headroom + CHUNK_SPARE_BYTES;
            let len = ((ctx.budget().available().saturating_sub(spare) / per) as usize).min(want);
            if len == 0 {
                return Err(Error::Budget {
                    stage: "trace beam",
                    requested: per,
                    in_use: ctx.budget().in_use(),
                    budget: ctx.budget().limit(),
                });
            }
            let recs: Vec<u32> = ids.by_ref().take(len).collect();
            let chunk_rays: Vec<Ray> = recs.iter().map(|&r| self.rays[r as usize]).collect();
            let chunk_hits: Vec<Hit> = recs.iter().map(|&r| self.hits[r as usize]).collect();
            let chunk_keys: Vec<RecordKey> = (0..len as u32).map(|k| [k, b]).collect();
            let chunk_t: Vec<u32> = chunk_rays.iter().map(|r| entry(r, &bx).to_bits()).collect();
            let ray_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_rays))?;
            let hit_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_hits))?;
            let key_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_keys))?;
            let t_buf = ctx.upload("trace", bytemuck::cast_slice(&chunk_t))?;
            drop((chunk_rays, chunk_hits, chunk_keys, chunk_t));
            let bp = ctx.uniform(
                "trace",
                &BlockParams { start: 0, len: len as u32, any_hit: self.any_hit, _pad: 0 },
            )?;
            let slot = self.gpu.slot(b)?;
            let mut enc = ctx.encoder();
            let bind = [&bp, &ray_buf, &key_buf, &t_buf, &slot.nodes, &slot.tris, &hit_buf, &self.counters];
            ctx.dispatch(
                &mut enc,
                &self.kernel,
                trace_block::INTERSECT,
                &bind,
                GpuContext::groups(len as u64, 64),
            )?;
            ctx.run("trace", enc)?;
            drop((ray_buf, key_buf, t_buf));
            let back: Vec<Hit> = ctx.read_pod("trace", &hit_buf, len)?;
            for (&r, h) in recs.iter().zip(back) {
                self.hits[r as usize] = h;
            }
            left -= len;
        }
        self.gpu.leave_beam();
        Ok(self.buckets.free(b))
    }

    fn walked(&mut self) {
        self.gpu.end_walk();
    }

    fn finish(self, stats: &mut TraceStats) -> Result<u64> {
        // The hits are on the host, so counted there (see the module doc).
        read_counters(self.gpu.ctx, &self.counters, stats)?;
        Ok(host_hits(self.hits))
    }
}
