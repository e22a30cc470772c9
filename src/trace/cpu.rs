//! The CPU backend: the same phases as the GPU's (`top.rs`, `cluster.rs`,
//! `block.rs`), its batch loop here; the oracle for the GPU passes. Each
//! phase is split over the CPU's threads; the results do not depend on how.

use super::block::{self, CpuBlockPass};
use super::paging::{self, Beam, BlockCache, Report};
use super::ray::{Hit, Query};
use super::source::{Carry, RaySource};
use super::stats::TraceStats;
use super::sweep::{PlanInput, ROUND_RAYS, Sweep};
use super::top::{self, TopThread};
use super::tracer::Backend;
use crate::error::Result;
use crate::format::MlbvhFile;
use std::time::Instant;

/// Rays a thread takes at once; smaller beams stay on one thread.
pub(super) const CHUNK: usize = 4096;

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Splits `items` over the CPU's threads in chunks of at least [`CHUNK`];
/// returns each chunk's result in order.
pub(super) fn split<T: Sync, R: Send>(items: &[T], f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    split_by(items, CHUNK, f)
}

/// [`split`] in chunks of at least `least` items.
pub(super) fn split_by<T: Sync, R: Send>(items: &[T], least: usize, f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    let per = items.len().div_ceil(threads()).max(least.max(1));
    if items.len() <= per {
        return vec![f(items)];
    }
    std::thread::scope(|s| {
        let hs: Vec<_> = items.chunks(per).map(|c| s.spawn(|| f(c))).collect();
        hs.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    })
}

/// Threads a beam's pages are split over at once: a step of the beam
/// holds each thread's new hits (20 bytes a record) for this many pages.
pub(super) fn step_pages() -> usize {
    threads() * 128
}

/// The CPU backend of a [`super::Tracer`]: the file, its threaded top
/// tree and its blocks' boxes.
pub(super) struct CpuTracer<'a> {
    file: &'a MlbvhFile,
    top: Vec<TopThread>,
    boxes: Vec<([f32; 3], [f32; 3])>,
}

impl<'a> CpuTracer<'a> {
    /// `top` is the file's top tree threaded ([`super::thread_top`]).
    pub(super) fn new(file: &'a MlbvhFile, top: Vec<TopThread>) -> Self {
        let boxes = top::leaf_boxes(&top, file.blocks().len());
        CpuTracer { file, top, boxes }
    }
}

/// Records one thread's part of a round of the CPU's top-level pass may
/// hold before they are bucketed (16 bytes each, outside the sweep's share
/// of the RAM budget: 1 MiB a thread, and a record more a block).
pub(super) const PART_RECORDS: usize = 1 << 16;

/// Phase 1 of a sweep on the CPU: rays pulled from `src` in rounds, each
/// round's records bucketed by block (the bucket pages they open lent from
/// the budget first), until the sweep is full or the source ends, or the
/// records do not fit: then the rays from the first part that does not fit
/// go back to `src` for the next sweep.
pub(super) fn fill(
    file: &MlbvhFile,
    top: &[TopThread],
    cache: &mut BlockCache,
    sweep: &mut Sweep,
    src: &mut Carry<'_>,
    stats: &mut TraceStats,
) -> Result<()> {
    let mut counts = vec![0u32; file.blocks().len()];
    // Rounds whose parts are expected to stay under PART_RECORDS.
    let expect = (threads() * PART_RECORDS) as f64 / (sweep.plan.records_per_ray.max(1e-3) * 1.5);
    let round = (expect as usize).clamp(1, ROUND_RAYS);
    let mut most = PART_RECORDS;
    while sweep.free_rays() > 0 {
        let start = sweep.rays.len();
        let got = src.next_rays(round.min(sweep.free_rays()), &mut sweep.rays)?;
        if got == 0 {
            break;
        }
        sweep.hits.resize(sweep.rays.len(), Hit::MISS);
        let (end, mut pos) = (start + got, start);
        while pos < end {
            for part in top::cpu_pass(top, &sweep.rays, pos as u32..end as u32, most) {
                counts.fill(0);
                for r in &part.records {
                    counts[r.block as usize] += 1;
                }
                let grow = sweep.buckets.growth(|b| counts[b] as usize);
                if grow > sweep.room() {
                    let first = part.rays.start as usize;
                    let fewer = (part.records.len() / 2).min(most - 1);
                    if part.rays.len() > 1 && fewer > 0 {
                        // Fewer rays from here may fit: walked again.
                        most = fewer;
                        pos = first;
                        break;
                    }
                    if first == 0 {
                        return Err(ram_too_small(grow, sweep.room()));
                    }
                    // Out of room: these rays and the rest wait for the next sweep.
                    src.unread(sweep.rays.drain(first..));
                    sweep.hits.truncate(first);
                    return Ok(());
                }
                sweep.lend(cache, file, grow)?;
                for r in part.records {
                    sweep.buckets.push(r.ray, r.block, r.t_entry);
                }
                stats.invalid_rays += part.invalid;
                pos = part.rays.end as usize;
                if !part.whole {
                    // Later parts are walked again from here.
                    break;
                }
            }
        }
    }
    Ok(())
}

/// A sweep that cannot take one ray: the plan should have prevented it.
pub(super) fn ram_too_small(need: u64, room: u64) -> crate::Error {
    crate::Error::InvalidOption {
        name: "RAM budget",
        what: format!(
            "a sweep needs {need} bytes for its first ray's records and has {room} left of the budget"
        ),
    }
}

impl Backend for CpuTracer<'_> {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn plan_input(&self, batch: usize, records_per_ray: f64, left: Option<u64>) -> PlanInput {
        PlanInput { batch, records_per_ray: Some(records_per_ray), gpu_resident: false, left }
    }

    fn sweep(
        &mut self,
        cache: &mut BlockCache,
        sweep: &mut Sweep,
        src: &mut Carry<'_>,
        query: Query,
        _batch: usize,
        report: Report<'_>,
        stats: &mut TraceStats,
    ) -> Result<()> {
        // 1. Top-level pass, bucketed by block: the clustering (phase 2).
        let t = Instant::now();
        fill(self.file, &self.top, cache, sweep, src, stats)?;
        if sweep.rays.is_empty() {
            return Ok(());
        }
        stats.records += sweep.buckets.records;
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();
        let report = Report { batch: sweep.rays.len() as u64, ..report };

        // 2. The beams in the GPU's order.
        let t = Instant::now();
        let mut beams: Vec<Beam> =
            sweep.buckets.blocks().map(|block| Beam { block, needs_data: true }).collect();
        let near = &sweep.buckets.near;
        paging::order_beams(&mut beams, cache, |b| near[b as usize]);
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        // 3. Block pass.
        let mut buckets = std::mem::replace(&mut sweep.buckets, super::sweep::Buckets::none());
        let before = buckets.bytes();
        let pass = CpuBlockPass::new(&sweep.rays, &mut sweep.hits, query, &mut buckets, &self.boxes);
        let done = block::run(self.file, cache, &beams, &report, stats, pass);
        sweep.freed(before - buckets.bytes());
        sweep.buckets = buckets;
        done
    }
}
