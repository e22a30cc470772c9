//! The renderer-facing tracer: one opened `.mlbvh` on one [`Device`], with
//! its caches kept between calls.

use super::cpu::CpuTracer;
use super::gpu::GpuTracer;
use super::paging::{BlockCache, CacheCounts, Report};
use super::ray::{Hit, Query, Ray};
use super::source::{Carry, RaySource, SliceRays};
use super::stats::TraceStats;
use super::sweep::{PROBE_RAYS, PlanInput, Sweep};
use super::top::{TopThread, thread_top};
use crate::error::{Error, Result};
use crate::format::MlbvhFile;
use crate::gpu::checked_bytes_of;
use crate::{Device, NoProgress, Progress};

/// Where a trace's rays come from and its hits go.
#[derive(Clone, Copy)]
pub(super) enum Rays<'r> {
    /// Host rays; hits are read back.
    Host(&'r [Ray]),
    /// The caller's GPU buffers (`count` rays from byte 0, hits likewise).
    Device { rays: &'r wgpu::Buffer, hits: &'r wgpu::Buffer, count: u64 },
}

impl Rays<'_> {
    pub(super) fn len(&self) -> u64 {
        match self {
            Rays::Host(r) => r.len() as u64,
            Rays::Device { count, .. } => *count,
        }
    }
}

/// A tracer's backend ([`CpuTracer`], [`GpuTracer`]): the same calls on
/// both, each sweep running the same phases (`top.rs`, `cluster.rs`,
/// `block.rs`).
pub(super) trait Backend {
    /// `"gpu"` or `"cpu"`.
    fn name(&self) -> &'static str;
    /// What the next sweep is planned from ([`super::sweep::plan`]).
    fn plan_input(&self, batch: usize, records_per_ray: f64, left: Option<u64>) -> PlanInput;
    /// Fills `sweep` from `src` (up to its plan) and traces it, blocks
    /// paging through `cache`: its hits in `sweep.hits`, its stats (but
    /// for its rays, cache and GPU counts, which the [`Tracer`] takes) added
    /// to `stats`. A sweep left empty means the source has ended.
    #[allow(clippy::too_many_arguments)]
    fn sweep(
        &mut self,
        cache: &mut BlockCache,
        sweep: &mut Sweep,
        src: &mut Carry<'_>,
        query: Query,
        batch: usize,
        report: Report<'_>,
        stats: &mut TraceStats,
    ) -> Result<()>;
    /// Traces rays in the caller's GPU buffers (the GPU only).
    fn trace_device(
        &mut self,
        _cache: &mut BlockCache,
        _rays: Rays<'_>,
        _query: Query,
        _batch: usize,
        _progress: &dyn Progress,
    ) -> Result<TraceStats> {
        Err(needs_gpu())
    }
    /// Blocks held in GPU memory now.
    fn resident_blocks(&self) -> usize {
        0
    }
    /// Blocks freed from GPU memory so far.
    fn evictions(&self) -> u64 {
        0
    }
    /// The GPU budget it allocates from.
    fn gpu_budget(&self) -> Option<&crate::gpu::Budget> {
        None
    }
}

/// Tracing from GPU buffers on the CPU backend.
pub(super) fn needs_gpu() -> Error {
    Error::InvalidOption {
        name: "trace buffers",
        what: "tracing from GPU buffers needs a GPU device; this tracer runs on the CPU".into(),
    }
}

/// The counts a trace call reports as differences: taken before it.
struct Before {
    cache: CacheCounts,
    evictions: u64,
}

/// Options of a [`Tracer`].
#[derive(Clone, Copy, Debug)]
pub struct TraceOptions {
    /// Bytes of host RAM for everything the tracer holds that grows with
    /// rays or blocks: the blocks cached from the file and the one read
    /// ahead, and the sweep being traced — its rays and hits (48 B a ray;
    /// 96 B where the blocks stay on the GPU, for the batches' uploads and
    /// read-backs), each block's bucket (28 B), its records bucketed by
    /// block (4 B each, in pages of 512 charged 2,112 B). A sweep borrows
    /// from the cache, evicting blocks, and leaves it room for the largest
    /// block and one read ahead. Outside it, a fixed overhead: the threaded
    /// top tree and each block's box (64 B a top node), the top-level
    /// pass's records before they are bucketed (on the CPU a part of at
    /// most 65,536 records of 16 B a thread, plus one per block; on the
    /// GPU the record keys read back in 2 MiB pieces), a beam step's new
    /// hits on the CPU (about 1.3 MiB a thread), a clustered beam's chunk
    /// on the GPU (at most 10.5 MiB), a sizing sample of 4,096 rays
    /// (128 KiB), and the rays of [`Tracer::trace`]'s slice and the hits
    /// it returns, which are the caller's. At least the largest block plus
    /// a minimal sweep (one ray entering every block: 2,140 B a block);
    /// a smaller budget is refused when the tracer is made, naming both.
    pub ram_budget: u64,
    /// Rays a sweep takes where the blocks stay put between sweeps (the
    /// RAM budget holds the whole file beside such a sweep, or the GPU
    /// holds every block), which then read each block once whatever the
    /// sweep size. Otherwise a sweep takes as many rays as the RAM budget
    /// leaves beside the cache's minimum, so that the file is read about
    /// once a sweep for as many rays as possible. On the GPU, batches also
    /// hold at most this many rays (and are smaller where they would not
    /// fit its budget).
    pub batch: usize,
    /// Most bytes of blocks kept in GPU memory between beams (within the
    /// GPU budget, which bounds it anyway): leave room on a shared GPU.
    pub gpu_cache: u64,
}

impl Default for TraceOptions {
    fn default() -> Self {
        TraceOptions { ram_budget: 1 << 30, batch: 1 << 20, gpu_cache: u64::MAX }
    }
}

/// Traces rays through an opened `.mlbvh` file on the GPU or the CPU.
///
/// Blocks page from disk through a RAM cache (`ram_budget`) and, on the
/// GPU, stay in GPU memory (the context's budget) until the room is needed;
/// both caches last as long as the tracer, so a renderer tracing many
/// batches keeps one.
///
/// ```
/// use mlbvh::{Device, NoProgress}; use mlbvh::builder::file::{build_file, BuildOptions};
/// use mlbvh::trace::{Query, Ray, TraceOptions, Tracer};
/// let scene = mlbvh::scene::synthetic::Soup::new(5_000, 2);
/// let path = std::env::temp_dir().join(format!("tracer-doc-{}.mlbvh", std::process::id()));
/// build_file(&Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), &scene, &BuildOptions::default(), &path, &NoProgress)?;
/// let file = mlbvh::format::MlbvhFile::open(&path)?;
/// let device = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES); // or Device::open(Backend::Auto, GpuOptions::default())?.0
/// let mut tracer = Tracer::new(&file, &device, TraceOptions::default())?;
/// let ray = Ray::new(glam::Vec3::new(0.5, 0.5, -5.0), glam::Vec3::Z, 0.0, f32::INFINITY);
/// let (hits, stats) = tracer.trace(&[ray], Query::Closest)?;
/// assert_eq!(stats.rays, 1);
/// println!("t = {}, triangle {}", hits[0].t, hits[0].tri);
/// # std::fs::remove_file(path).ok();
/// # Ok::<(), mlbvh::Error>(())
/// ```
pub struct Tracer<'a> {
    file: &'a MlbvhFile,
    options: TraceOptions,
    cache: BlockCache,
    backend: Box<dyn Backend + 'a>,
    progress: &'a dyn Progress,
    /// The threaded top tree (counting a sample's records).
    top: Vec<TopThread>,
    /// Records per ray in the last sweep (sizes the next); `None` before
    /// the first.
    records_per_ray: Option<f64>,
}

impl<'a> Tracer<'a> {
    /// A tracer of `file` on `device`. Refuses, naming the sizes, a RAM
    /// budget that cannot hold the largest block plus a minimal sweep, or
    /// a GPU budget that cannot hold the largest block plus a minimal ray
    /// batch.
    pub fn new(file: &'a MlbvhFile, device: &'a Device, options: TraceOptions) -> Result<Self> {
        super::sweep::check_budget(file, options.ram_budget)?;
        let top = thread_top(file.top());
        let backend: Box<dyn Backend + 'a> = match device {
            Device::Gpu(ctx) => Box::new(GpuTracer::new(ctx, file, &top, options.gpu_cache)?),
            Device::Cpu { .. } => Box::new(CpuTracer::new(file, top.clone())),
        };
        Ok(Tracer {
            file,
            options,
            cache: BlockCache::new(options.ram_budget),
            backend,
            progress: &NoProgress,
            top,
            records_per_ray: None,
        })
    }

    /// Reports progress of each trace to `progress` as ("trace", rays done,
    /// rays in all), after every beam.
    pub fn with_progress(mut self, progress: &'a dyn Progress) -> Self {
        self.progress = progress;
        self
    }

    /// `"gpu"` or `"cpu"`.
    pub fn backend(&self) -> &'static str {
        self.backend.name()
    }

    /// Blocks held in GPU memory now (0 on the CPU).
    pub fn resident_blocks(&self) -> usize {
        self.backend.resident_blocks()
    }

    pub fn file(&self) -> &MlbvhFile {
        self.file
    }

    /// Traces host rays; one hit per ray, in order. Invalid rays (non-finite,
    /// zero direction, bad interval) are misses, counted in the stats. The
    /// slice and the hits returned are the caller's, outside the RAM
    /// budget; [`Self::trace_stream`] holds neither.
    pub fn trace(&mut self, rays: &[Ray], query: Query) -> Result<(Vec<Hit>, TraceStats)> {
        let mut hits = Vec::with_capacity(rays.len());
        let stats = self.stream(&mut SliceRays { rays, at: 0 }, query, &mut |_, h| {
            hits.extend_from_slice(h);
            Ok(())
        })?;
        Ok((hits, stats))
    }

    /// Traces the rays of `rays`, as many at a time as the RAM budget holds
    /// (a *sweep*, see [`TraceOptions`]), and hands each sweep's hits to
    /// `hits` in ray order with the index of the first: `hits(offset,
    /// &hits)` covers rays `offset..offset + hits.len()`, every ray once, in
    /// order. So a ray set larger than RAM traces within the budget, and the
    /// file is read about once a sweep. An error from either closure stops
    /// the trace and is returned.
    ///
    /// ```
    /// use mlbvh::{Device, NoProgress}; use mlbvh::builder::file::{build_file, BuildOptions};
    /// use mlbvh::trace::{Query, RayIter, TraceOptions, Tracer, RandomRays};
    /// let scene = mlbvh::scene::synthetic::Soup::new(5_000, 2);
    /// let path = std::env::temp_dir().join(format!("tracer-stream-doc-{}.mlbvh", std::process::id()));
    /// build_file(&Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), &scene, &BuildOptions::default(), &path, &NoProgress)?;
    /// let file = mlbvh::format::MlbvhFile::open(&path)?;
    /// let (lo, hi) = (glam::Vec3::from(file.header().scene_min), glam::Vec3::from(file.header().scene_max));
    /// let device = Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES);
    /// // 8 MiB for blocks, rays, hits and records together.
    /// let mut tracer = Tracer::new(&file, &device, TraceOptions { ram_budget: 8 << 20, ..Default::default() })?;
    /// let rays = RandomRays::new(lo, hi, 7).take(300_000); // made as the tracer takes them
    /// let (mut next, mut hit) = (0u64, 0u64);
    /// let stats = tracer.trace_stream(&mut RayIter(rays), Query::Closest, |offset, hits| {
    ///     assert_eq!(offset, next); // in ray order, each ray once
    ///     next += hits.len() as u64;
    ///     hit += hits.iter().filter(|h| h.is_hit()).count() as u64;
    ///     Ok(()) // e.g. write them to a file
    /// })?;
    /// assert_eq!((stats.rays, stats.hits), (300_000, hit));
    /// assert!(stats.peak_ram_bytes <= 8 << 20);
    /// # std::fs::remove_file(path).ok();
    /// # Ok::<(), mlbvh::Error>(())
    /// ```
    pub fn trace_stream<S: RaySource + ?Sized>(
        &mut self,
        rays: &mut S,
        query: Query,
        mut hits: impl FnMut(u64, &[Hit]) -> Result<()>,
    ) -> Result<TraceStats> {
        let mut src = DynSource(rays);
        self.stream(&mut src, query, &mut hits)
    }

    /// Traces `count` rays from the caller's GPU buffer `rays` (32 bytes a
    /// ray from byte 0, [`Ray`]'s layout) into the caller's `hits` (16 bytes
    /// a ray, [`Hit`]'s layout) on this tracer's device, with no copy of
    /// rays or hits through the host. Both need `STORAGE` usage and may be
    /// larger than one binding; they must belong to the device the tracer
    /// was made on ([`crate::gpu::GpuContext::from_device`] wraps a
    /// renderer's device and queue). Hits are complete when this returns.
    ///
    /// ```
    /// # use mlbvh::{Device, NoProgress};
    /// # use mlbvh::builder::file::{build_file, BuildOptions};
    /// # use mlbvh::gpu::{GpuContext, GpuOptions};
    /// # use mlbvh::trace::{Query, Ray, TraceOptions, Tracer};
    /// # let scene = mlbvh::scene::synthetic::Soup::new(5_000, 2);
    /// # let path = std::env::temp_dir().join(format!("tracer-buf-doc-{}.mlbvh", std::process::id()));
    /// # build_file(&Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES), &scene, &BuildOptions::default(), &path, &NoProgress)?;
    /// # let file = mlbvh::format::MlbvhFile::open(&path)?;
    /// // A renderer's own device; here one mlbvh opens (skipped without an adapter).
    /// let Ok(ctx) = GpuContext::new(GpuOptions::default()) else { return Ok(()) };
    /// let (dev, queue) = (ctx.device().clone(), ctx.queue().clone());
    /// use wgpu::util::DeviceExt;
    /// let ray = Ray::new(glam::Vec3::new(0.5, 0.5, -5.0), glam::Vec3::Z, 0.0, f32::INFINITY);
    /// let rays = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
    ///     label: Some("rays"), contents: bytemuck::bytes_of(&ray), usage: wgpu::BufferUsages::STORAGE,
    /// });
    /// let hits = dev.create_buffer(&wgpu::BufferDescriptor {
    ///     label: Some("hits"), size: 16, usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC, mapped_at_creation: false,
    /// });
    /// let device = Device::Gpu(Box::new(ctx));
    /// let mut tracer = Tracer::new(&file, &device, TraceOptions::default())?;
    /// let stats = tracer.trace_buffers(&rays, &hits, 1, Query::Closest)?;
    /// assert_eq!(stats.rays, 1);
    /// # std::fs::remove_file(path).ok();
    /// # Ok::<(), mlbvh::Error>(())
    /// ```
    pub fn trace_buffers(
        &mut self,
        rays: &wgpu::Buffer,
        hits: &wgpu::Buffer,
        count: u64,
        query: Query,
    ) -> Result<TraceStats> {
        let bad = |what: String| Error::InvalidOption { name: "trace buffers", what };
        if self.backend.gpu_budget().is_none() {
            return Err(needs_gpu());
        }
        let need = [checked_bytes_of::<Ray>(count), checked_bytes_of::<Hit>(count)];
        for ((name, b), need) in [("ray", rays), ("hit", hits)].into_iter().zip(need) {
            if !b.usage().contains(wgpu::BufferUsages::STORAGE) {
                return Err(bad(format!("the {name} buffer lacks STORAGE usage")));
            }
            if need.is_none_or(|need| b.size() < need) {
                let need = need.map_or("more than 2^64".to_string(), |n| n.to_string());
                return Err(bad(format!(
                    "the {name} buffer holds {} bytes; {count} rays need {need}",
                    b.size()
                )));
            }
        }
        if count > u32::MAX as u64 {
            return Err(bad(format!("{count} rays; at most {} a call", u32::MAX)));
        }
        self.counted(|t| {
            let (batch, progress) = (t.options.batch, t.progress);
            t.backend.trace_device(&mut t.cache, Rays::Device { rays, hits, count }, query, batch, progress)
        })
    }

    /// Sweeps over `rays` until it ends, each sweep's hits to `sink`.
    fn stream(
        &mut self,
        rays: &mut dyn RaySource,
        query: Query,
        sink: &mut dyn FnMut(u64, &[Hit]) -> Result<()>,
    ) -> Result<TraceStats> {
        let total = rays.remaining().unwrap_or(0);
        let mut src = Carry { front: Vec::new(), source: rays };
        self.counted(|t| {
            let mut stats = TraceStats::default();
            let mut at = 0u64;
            loop {
                if t.records_per_ray.is_none() {
                    // Before the first sweep: a sample's records size it.
                    let sample = src.peek(PROBE_RAYS)?;
                    let r = super::top::cpu_count(&t.top, sample) as f64 / sample.len().max(1) as f64;
                    t.records_per_ray = Some(r);
                }
                let rpr = t.records_per_ray.unwrap_or(1.0);
                let input = t.backend.plan_input(t.options.batch, rpr, src.remaining());
                let plan = super::sweep::plan(&t.cache, t.file, &input);
                let mut sweep = Sweep::start(&mut t.cache, t.file, plan)?;
                let report = Report { progress: t.progress, done: at, batch: 0, total: total.max(at) };
                let batch = t.options.batch;
                let traced =
                    t.backend.sweep(&mut t.cache, &mut sweep, &mut src, query, batch, report, &mut stats);
                let n = sweep.rays.len() as u64;
                if let Err(e) = traced {
                    sweep.finish(&mut t.cache);
                    return Err(e);
                }
                if n == 0 {
                    sweep.finish(&mut t.cache);
                    break;
                }
                if plan.buckets {
                    t.records_per_ray = Some(sweep.buckets.records as f64 / n as f64);
                }
                stats.rays += n;
                stats.sweeps += 1;
                let sunk = sink(at, &sweep.hits);
                sweep.finish(&mut t.cache);
                sunk?;
                at += n;
            }
            Ok(stats)
        })
    }

    /// One trace call on the backend, with the cache's and the GPU's counts
    /// taken around it; nothing stays lent from the RAM budget after it,
    /// whatever it returns.
    fn counted(&mut self, call: impl FnOnce(&mut Self) -> Result<TraceStats>) -> Result<TraceStats> {
        if let Some(b) = self.backend.gpu_budget() {
            b.reset_peak();
        }
        let before = Before { cache: self.cache.counts(), evictions: self.backend.evictions() };
        let result = call(self);
        let lent = self.cache.lent();
        self.cache.repay(lent);
        let mut stats = result?;
        let now = self.cache.counts();
        stats.block_reads = now.reads - before.cache.reads;
        stats.bytes_read = now.bytes_read - before.cache.bytes_read;
        stats.gpu_evictions = self.backend.evictions() - before.evictions;
        stats.peak_ram_bytes = now.peak;
        stats.peak_gpu_bytes = self.backend.gpu_budget().map_or(0, |b| b.peak());
        Ok(stats)
    }
}

/// A caller's source as the tracer's `dyn` one.
struct DynSource<'s, S: RaySource + ?Sized>(&'s mut S);

impl<S: RaySource + ?Sized> RaySource for DynSource<'_, S> {
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize> {
        self.0.next_rays(max, out)
    }
    fn remaining(&self) -> Option<u64> {
        self.0.remaining()
    }
}
