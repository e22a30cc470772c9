//! The CPU backend: the same phases as the GPU's (`top.rs`, `cluster.rs`,
//! `block.rs`), its batch loop here; the oracle for the GPU passes. Each
//! phase is split over the CPU's threads; the results do not depend on how.

use super::block::{self, CpuBlockPass};
use super::cluster::{Record, group_by_block};
use super::paging::{BlockCache, Report};
use super::ray::{Hit, Query, Ray};
use super::stats::TraceStats;
use super::top::{self, TopThread};
use super::tracer::{Backend, Rays};
use crate::Progress;
use crate::error::Result;
use crate::format::MlbvhFile;
use std::time::Instant;

/// Rays a thread takes at once; smaller beams stay on one thread.
const CHUNK: usize = 4096;

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Splits `items` over the CPU's threads in chunks of at least [`CHUNK`];
/// returns each chunk's result in order.
pub(super) fn split<T: Sync, R: Send>(items: &[T], f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    let per = items.len().div_ceil(threads()).max(CHUNK);
    if items.len() <= per {
        return vec![f(items)];
    }
    std::thread::scope(|s| {
        let hs: Vec<_> = items.chunks(per).map(|c| s.spawn(|| f(c))).collect();
        hs.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    })
}

/// The CPU backend of a [`super::Tracer`]: the file, its threaded top
/// tree, and the records a batch may hold.
pub(super) struct CpuTracer<'a> {
    file: &'a MlbvhFile,
    top: Vec<TopThread>,
    /// A batch is cut where its records pass this
    /// ([`super::cluster::record_cap`]).
    record_cap: usize,
}

impl<'a> CpuTracer<'a> {
    /// `top` is the file's top tree threaded ([`super::thread_top`]);
    /// `ram_budget` the tracer's.
    pub(super) fn new(file: &'a MlbvhFile, top: Vec<TopThread>, ram_budget: u64) -> Self {
        CpuTracer { file, top, record_cap: super::cluster::record_cap(ram_budget) }
    }

    /// Traces a prefix of `rays` as one batch: as many as the top-level pass
    /// reaches before its records pass the record cap (at least one round of
    /// rays). Returns how many rays it traced; `report` places the batch in
    /// the call.
    fn batch(
        &self,
        cache: &mut BlockCache,
        rays: &[Ray],
        hits: &mut [Hit],
        query: Query,
        report: Report<'_>,
        stats: &mut TraceStats,
    ) -> Result<usize> {
        let cap = self.record_cap;
        // 1. Top-level pass, in rounds small enough that one round cannot make
        //    more than `cap` records even if every ray entered every block: a
        //    file whose blocks all overlap cannot make a batch blow up memory.
        let t = Instant::now();
        let round = (cap / self.file.blocks().len().max(1)).clamp(1, 1 << 16);
        let mut records: Vec<Record> = Vec::new();
        let mut used = 0usize;
        while used < rays.len() && (used == 0 || records.len() < cap) {
            let end = (used + round).min(rays.len());
            top::cpu_pass(&self.top, rays, used as u32..end as u32, &mut records, stats);
            used = end;
        }
        let (rays, hits) = (&rays[..used], &mut hits[..used]);
        let report = Report { batch: used as u64, ..report };
        stats.records += records.len() as u64;
        stats.batches += 1;
        stats.seconds_top += t.elapsed().as_secs_f64();

        // 2. Clustering: beams of one block, rays in order, in the GPU's
        //    beam order.
        let t = Instant::now();
        let records = group_by_block(records, self.file.blocks().len());
        let pass = CpuBlockPass::new(rays, hits, query, &records);
        let beams = pass.order(cache);
        stats.seconds_cluster += t.elapsed().as_secs_f64();

        // 3. Block pass.
        block::run(self.file, cache, &beams, &report, stats, pass)?;
        Ok(used)
    }
}

impl Backend for CpuTracer<'_> {
    fn name(&self) -> &'static str {
        "cpu"
    }

    /// Traces `rays` in batches of at most `batch` rays whose records (held
    /// at once) stay near the record cap: a batch is cut where its top-level
    /// pass passes it.
    fn trace(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        query: Query,
        batch: usize,
        progress: &dyn Progress,
    ) -> Result<(Vec<Hit>, TraceStats)> {
        let Rays::Host(rays) = rays else { return Err(super::tracer::needs_gpu()) };
        let mut stats = TraceStats::default();
        let mut hits = vec![Hit::MISS; rays.len()];
        let batch = batch.max(1);
        let total = rays.len() as u64;
        let mut at = 0;
        while at < rays.len() {
            let end = (at + batch).min(rays.len());
            let report = Report { progress, done: at as u64, batch: (end - at) as u64, total };
            at += self.batch(cache, &rays[at..end], &mut hits[at..end], query, report, &mut stats)?;
        }
        stats.rays += rays.len() as u64;
        Ok((hits, stats))
    }
}
