//! The tracer's GPU passes (`shaders/trace_top.wgsl`, `trace_block.wgsl`):
//! the same phases as [`super::cpu`]. Blocks page from the file through
//! the RAM cache and are uploaded one beam at a time.

use super::cpu::{BlockCache, TraceOptions};
use super::{Hit, Query, Ray, TraceStats};
use crate::error::{Error, Result};
use crate::format::MlbvhFile;
use crate::gpu::{GpuContext, sort};
use std::time::Instant;

/// Deepest block tree the GPU traversal's 64-entry stack can walk.
pub const MAX_DEPTH: u32 = 62;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TopParams {
    n_rays: u32,
    n_top: u32,
    _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BlockParams {
    start: u32,
    len: u32,
    any_hit: u32,
    _pad: u32,
}

/// Traces `rays` through `file` on the GPU. Same results as
/// [`super::cpu::trace`] up to f32 rounding of the intersection.
pub fn trace(ctx: &GpuContext, file: &MlbvhFile, rays: &[Ray], options: &TraceOptions) -> Result<(Vec<Hit>, TraceStats)> {
    if let Some((i, e)) = file.blocks().iter().enumerate().find(|(_, e)| e.depth > MAX_DEPTH) {
        return Err(Error::InvalidOption {
            name: "block depth",
            what: format!("block {i} is {} levels deep; the GPU traversal walks at most {MAX_DEPTH}", e.depth),
        });
    }
    let mut cache = BlockCache::new(file, options.ram_budget);
    let mut stats = TraceStats { rays: rays.len() as u64, ..Default::default() };
    let mut hits = Vec::with_capacity(rays.len());
    let largest = file.blocks().iter().map(|e| e.length).max().unwrap_or(0);
    // The smallest batch: one ray, a record a block, and the largest block.
    let minimal = 32 * file.top().len() as u64 + largest + 64 * 1024 + 200 + 48 * file.blocks().len() as u64 + ctx.staging_bytes();
    if minimal > ctx.budget().limit() {
        return Err(Error::InvalidOption {
            name: "gpu budget",
            what: format!(
                "{} bytes cannot hold the largest block ({largest} bytes) plus a minimal ray batch ({} bytes)",
                ctx.budget().limit(),
                minimal - largest
            ),
        });
    }
    let top = ctx.upload("trace", bytemuck::cast_slice(file.top()))?;
    // Batches shrink until their rays, records and block fit the budget.
    let mut batch = options.batch.max(1);
    let mut at = 0;
    while at < rays.len() {
        let chunk = &rays[at..(at + batch).min(rays.len())];
        match trace_batch(ctx, file, &top, chunk, options.query, &mut cache, &mut stats) {
            Ok(h) => {
                hits.extend(h);
                at += chunk.len();
            }
            Err(Error::Budget { .. }) if batch > 1 => {
                batch /= 2;
                stats.batch_retries += 1;
            }
            Err(e) => return Err(e),
        }
    }
    stats.invalid_rays = rays.iter().filter(|r| !r.is_valid()).count() as u64;
    stats.hits = hits.iter().filter(|h| h.is_hit()).count() as u64;
    (stats.block_reads, stats.bytes_read) = cache.stats();
    Ok((hits, stats))
}

fn trace_batch(
    ctx: &GpuContext,
    file: &MlbvhFile,
    top: &crate::gpu::GpuBuffer,
    rays: &[Ray],
    query: Query,
    cache: &mut BlockCache<'_>,
    stats: &mut TraceStats,
) -> Result<Vec<Hit>> {
    let n = rays.len() as u64;
    let nblocks = file.blocks().len() as u64;
    let t = Instant::now();
    // Counted only for the batch that completes.
    let mut s = TraceStats::default();
    let stats_out = stats;
    let stats = &mut s;
    let kt = ctx.kernel("trace_top")?;
    let params = ctx.uniform("trace", &TopParams { n_rays: n as u32, n_top: file.top().len() as u32, _pad: [0; 2] })?;
    let ray_buf = ctx.upload("trace", bytemuck::cast_slice(rays))?;
    let counts = ctx.buffer("trace", 4 * (n + 1))?;
    let per_block = ctx.buffer("trace", 4 * nblocks.max(1))?;
    // Pass 1: count; scan; then the records can be sized exactly.
    let placeholder = [ctx.buffer("trace", 16)?, ctx.buffer("trace", 16)?, ctx.buffer("trace", 16)?];
    let mut keep = Vec::new();
    let mut enc = ctx.encoder();
    let groups = GpuContext::groups(n, 256);
    let b = [&params, top, &ray_buf, &counts, &placeholder[0], &placeholder[1], &placeholder[2], &per_block];
    ctx.dispatch(&mut enc, &kt, "count", &b, groups)?;
    crate::gpu::scan::record(ctx, &mut enc, &counts, n + 1, &mut keep)?;
    ctx.run("trace", enc)?;
    let total: u32 = ctx.read_pod::<u32>("trace", &counts, (n + 1) as usize)?.last().copied().unwrap_or(0);
    drop(placeholder);
    let r = total as u64;
    let records = ctx.buffer("trace", 16 * r.max(1))?;
    let keys = ctx.buffer("trace", 8 * r.max(1))?;
    let vals = ctx.buffer("trace", 4 * r.max(1))?;
    let mut enc = ctx.encoder();
    let b = [&params, top, &ray_buf, &counts, &records, &keys, &vals, &per_block];
    ctx.dispatch(&mut enc, &kt, "write", &b, groups)?;
    ctx.run("trace", enc)?;
    stats.records += r;
    stats.seconds_top += t.elapsed().as_secs_f64();

    // Clustering: sort (block, ray) keys; the values are record indices.
    let t = Instant::now();
    let (keys, order) = sort::record_sort(ctx, keys, vals, r)?;
    drop(keys);
    let per: Vec<u32> = ctx.read_pod("trace", &per_block, nblocks as usize)?;
    stats.seconds_cluster += t.elapsed().as_secs_f64();

    // Block pass, one beam (block) at a time.
    let t = Instant::now();
    let kb = ctx.kernel("trace_block")?;
    let hits = ctx.upload("trace", bytemuck::cast_slice(&vec![Hit::MISS; rays.len()]))?;
    let counters = ctx.buffer("trace", 16)?;
    ctx.write("trace", &counters, 0, &[0u8; 16])?;
    let mut start = 0u32;
    for (block, &len) in per.iter().enumerate() {
        if len == 0 {
            continue;
        }
        let data = cache.get(block as u32)?;
        let nodes = ctx.upload("trace", bytemuck::cast_slice(&data.nodes))?;
        let tris = ctx.upload("trace", bytemuck::cast_slice(&data.tris))?;
        stats.block_uploads += 1;
        stats.bytes_uploaded += nodes.size() + tris.size();
        let bp = ctx.uniform("trace", &BlockParams { start, len, any_hit: (query == Query::Any) as u32, _pad: 0 })?;
        let mut enc = ctx.encoder();
        let b = [&bp, &ray_buf, &records, &order, &nodes, &tris, &hits, &counters];
        ctx.dispatch(&mut enc, &kb, "intersect", &b, GpuContext::groups(len as u64, 64))?;
        ctx.run("trace", enc)?;
        start += len;
    }
    let c: Vec<u32> = ctx.read_pod("trace", &counters, 2)?;
    if c[1] != 0 {
        return Err(Error::Gpu { stage: "trace", what: format!("{} traversals overflowed the stack", c[1]) });
    }
    stats.records_skipped += c[0] as u64;
    let out = ctx.read_pod("trace", &hits, rays.len())?;
    stats.seconds_blocks += t.elapsed().as_secs_f64();
    stats_out.records += s.records;
    stats_out.records_skipped += s.records_skipped;
    stats_out.block_uploads += s.block_uploads;
    stats_out.bytes_uploaded += s.bytes_uploaded;
    stats_out.seconds_top += s.seconds_top;
    stats_out.seconds_cluster += s.seconds_cluster;
    stats_out.seconds_blocks += s.seconds_blocks;
    Ok(out)
}
