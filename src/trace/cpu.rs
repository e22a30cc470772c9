//! The CPU twin of the two-phase tracer (see [`super`]): the CPU backend
//! and the oracle for the GPU passes. Each phase is split over the CPU's
//! threads; the results do not depend on how.

use super::paging::{self, BlockCache, Report};
use super::{
    Hit, Query, Ray, RaySlabs, RayTriangles, Record, TopThread, TraceStats, entry_key, group_by_block, within,
};
use crate::Progress;
use crate::error::Result;
use crate::format::{BlockData, MlbvhFile};
use std::time::Instant;

/// Rays a thread takes at once; smaller beams stay on one thread.
const CHUNK: usize = 4096;

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Traces `rays` in batches of at most `batch` rays whose records (held
/// at once) stay near `record_cap` ([`super::record_cap`]): a batch is cut
/// where its top-level pass passes the cap. `top` is the file's top tree
/// threaded ([`super::thread_top`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn trace(
    file: &MlbvhFile,
    top: &[TopThread],
    cache: &mut BlockCache,
    rays: &[Ray],
    query: Query,
    batch: usize,
    record_cap: usize,
    progress: &dyn Progress,
    stats: &mut TraceStats,
) -> Result<Vec<Hit>> {
    let mut hits = vec![Hit::MISS; rays.len()];
    let batch = batch.max(1);
    let mut at = 0;
    while at < rays.len() {
        let end = (at + batch).min(rays.len());
        let total = rays.len() as u64;
        at += trace_batch(
            file,
            top,
            &rays[at..end],
            query,
            cache,
            &mut hits[at..end],
            record_cap,
            (progress, at as u64, total),
            stats,
        )?;
    }
    stats.rays += rays.len() as u64;
    Ok(hits)
}

/// Splits `items` over the CPU's threads in chunks of at least [`CHUNK`];
/// returns each chunk's result in order.
fn split<T: Sync, R: Send>(items: &[T], f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    let per = items.len().div_ceil(threads()).max(CHUNK);
    if items.len() <= per {
        return vec![f(items)];
    }
    std::thread::scope(|s| {
        let hs: Vec<_> = items.chunks(per).map(|c| s.spawn(|| f(c))).collect();
        hs.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    })
}

/// Traces a prefix of `rays` as one batch: as many as the top-level pass
/// reaches before its records pass `cap` (at least one round of rays).
/// Returns how many rays it traced. `(progress, done, total)` place the
/// batch in the call.
#[allow(clippy::too_many_arguments)]
fn trace_batch(
    file: &MlbvhFile,
    top: &[TopThread],
    rays: &[Ray],
    query: Query,
    cache: &mut BlockCache,
    hits: &mut [Hit],
    cap: usize,
    (progress, done, total): (&dyn Progress, u64, u64),
    stats: &mut TraceStats,
) -> Result<usize> {
    // 1. Top-level pass, in rounds small enough that one round cannot make
    //    more than `cap` records even if every ray entered every block: a
    //    file whose blocks all overlap cannot make a batch blow up memory.
    let t = Instant::now();
    let round = (cap / file.blocks().len().max(1)).clamp(1, 1 << 16);
    let mut records: Vec<Record> = Vec::new();
    let mut used = 0usize;
    while used < rays.len() && (used == 0 || records.len() < cap) {
        let end = (used + round).min(rays.len());
        top_pass(top, rays, used as u32..end as u32, &mut records, stats);
        used = end;
    }
    let (rays, hits) = (&rays[..used], &mut hits[..used]);
    let report = Report { progress, done, batch: used as u64, total };
    stats.records += records.len() as u64;
    stats.batches += 1;
    stats.seconds_top += t.elapsed().as_secs_f64();
    block_pass(file, rays, query, cache, hits, records, &report, stats)?;
    Ok(used)
}

/// Phase 1 for rays `ids` (stackless, as trace_top.wgsl): their records,
/// in ray order, appended to `records`.
fn top_pass(
    top: &[TopThread],
    rays: &[Ray],
    ids: std::ops::Range<u32>,
    records: &mut Vec<Record>,
    stats: &mut TraceStats,
) {
    let idx: Vec<u32> = ids.collect();
    let parts = split(&idx, |ids| {
        let mut records = Vec::new();
        let mut invalid = 0u64;
        for &i in ids {
            let r = &rays[i as usize];
            if !r.is_valid() {
                invalid += 1;
                continue;
            }
            let slabs = RaySlabs::new(r);
            let mut k = 0usize;
            while let Some(node) = top.get(k) {
                let Some(te) = slabs.enter(&node.min, &node.max, r.tmax) else {
                    k = node.escape as usize;
                    continue;
                };
                if node.block != u32::MAX {
                    records.push(Record { ray: i, block: node.block, t_entry: te, _pad: 0 });
                    k = node.escape as usize;
                } else {
                    k += 1;
                }
            }
        }
        (records, invalid)
    });
    records.reserve(parts.iter().map(|p| p.0.len()).sum());
    for (r, invalid) in parts {
        records.extend(r);
        stats.invalid_rays += invalid;
    }
}

/// Phases 2 and 3 of a batch: its records clustered by block, then block
/// by block.
#[allow(clippy::too_many_arguments)]
fn block_pass(
    file: &MlbvhFile,
    rays: &[Ray],
    query: Query,
    cache: &mut BlockCache,
    hits: &mut [Hit],
    records: Vec<Record>,
    report: &Report<'_>,
    stats: &mut TraceStats,
) -> Result<()> {
    // 2. Clustering: beams of one block, rays in order.
    let t = Instant::now();
    let records = group_by_block(records, file.blocks().len());
    stats.seconds_cluster += t.elapsed().as_secs_f64();

    // 3. Block pass, in the order of `paging::order_beams` (as the GPU's);
    // the next block is read ahead while this one is traced.
    let t = Instant::now();
    let mut io = (0.0, 0.0);
    let beams: Vec<&[Record]> = records.chunk_by(|a, b| a.block == b.block).collect();
    let at: std::collections::HashMap<u32, usize> =
        beams.iter().enumerate().map(|(k, b)| (b[0].block, k)).collect();
    let near = |b: u32| beams[at[&b]].iter().map(|r| entry_key(r.t_entry)).min().unwrap_or(u32::MAX);
    let mut order: Vec<(u32, bool)> = beams.iter().map(|b| (b[0].block, true)).collect();
    paging::order_beams(&mut order, cache, near);
    stats.beams += beams.len() as u64;
    let mut skipped = 0u64;
    paging::walk(file, cache, &order, &mut io, report, &mut |b, data| {
        let Some(block) = data else { return Ok(()) };
        let beam = beams[at[&b]];
        let hits_now: &[Hit] = hits;
        let parts = split(beam, |recs| {
            let mut stack: Vec<(u32, f32)> = Vec::with_capacity(64);
            let mut out = Vec::with_capacity(recs.len());
            let mut skip = 0u64;
            for rec in recs {
                let mut h = hits_now[rec.ray as usize];
                let done = match query {
                    Query::Closest => !within(rec.t_entry, h.t),
                    Query::Any => h.is_hit(),
                };
                if done {
                    skip += 1;
                    continue;
                }
                if intersect_block(block, &rays[rec.ray as usize], query, &mut h, &mut stack) {
                    out.push((rec.ray, h));
                }
            }
            (out, skip)
        });
        for (out, skip) in parts {
            skipped += skip;
            for (ray, h) in out {
                hits[ray as usize] = h;
            }
        }
        Ok(())
    })?;
    stats.records_skipped += skipped;
    stats.add_block_pass(t.elapsed().as_secs_f64(), io);
    Ok(())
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
                if let Some((d, u, v)) = tris.hit(t.vertices())
                    && (d < hit.t || (d == hit.t && t.id < hit.tri))
                {
                    *hit = Hit { t: d, tri: t.id, u, v };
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
