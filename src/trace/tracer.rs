//! The renderer-facing tracer: one opened `.mlbvh` on one [`Device`], with
//! its caches kept between calls.

use super::cpu::CpuTracer;
use super::gpu::GpuTracer;
use super::paging::{BlockCache, CacheCounts};
use super::ray::{Hit, Query, Ray};
use super::stats::TraceStats;
use super::top::thread_top;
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

/// A tracer's backend ([`CpuTracer`], [`GpuTracer`]): the same call on
/// both, each batch running the same phases (`top.rs`, `cluster.rs`,
/// `block.rs`).
pub(super) trait Backend {
    /// `"gpu"` or `"cpu"`.
    fn name(&self) -> &'static str;
    /// Traces `rays` in batches of at most `batch` rays, blocks paging
    /// through `cache`: the hits of host rays (none for device rays) and
    /// the stats of the call, but for its cache and GPU counts (which the
    /// [`Tracer`] takes around it).
    fn trace(
        &mut self,
        cache: &mut BlockCache,
        rays: Rays<'_>,
        query: Query,
        batch: usize,
        progress: &dyn Progress,
    ) -> Result<(Vec<Hit>, TraceStats)>;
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
    /// Bytes of blocks held in RAM at once: an LRU cache plus the block
    /// being read ahead. At least the largest block.
    pub ram_budget: u64,
    /// Rays traced together (their records are held at once, 16 B each);
    /// the GPU makes its batches smaller where they would not fit its
    /// budget, and a batch whose records would pass the RAM budget (or
    /// 16 MiB, if that is more) is cut there, so rays that each enter
    /// many blocks cannot make one batch blow up memory.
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
}

impl<'a> Tracer<'a> {
    /// A tracer of `file` on `device`. Refuses, naming the sizes, a RAM
    /// budget smaller than the largest block, or a GPU budget that cannot
    /// hold the largest block plus a minimal ray batch.
    pub fn new(file: &'a MlbvhFile, device: &'a Device, options: TraceOptions) -> Result<Self> {
        let largest = file.blocks().iter().map(|e| e.length).max().unwrap_or(0);
        if options.ram_budget < largest {
            return Err(Error::InvalidOption {
                name: "RAM budget",
                what: format!(
                    "{} bytes is smaller than the largest block ({largest} bytes)",
                    options.ram_budget
                ),
            });
        }
        let top = thread_top(file.top());
        let backend: Box<dyn Backend + 'a> = match device {
            Device::Gpu(ctx) => Box::new(GpuTracer::new(ctx, file, &top, options.gpu_cache)?),
            Device::Cpu { .. } => Box::new(CpuTracer::new(file, top, options.ram_budget)),
        };
        Ok(Tracer {
            file,
            options,
            cache: BlockCache::new(options.ram_budget),
            backend,
            progress: &NoProgress,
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
    /// zero direction, bad interval) are misses, counted in the stats.
    pub fn trace(&mut self, rays: &[Ray], query: Query) -> Result<(Vec<Hit>, TraceStats)> {
        self.run(Rays::Host(rays), query)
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
        Ok(self.run(Rays::Device { rays, hits, count }, query)?.1)
    }

    /// One trace call on the backend, with the cache's and the GPU's counts
    /// taken around it.
    fn run(&mut self, rays: Rays<'_>, query: Query) -> Result<(Vec<Hit>, TraceStats)> {
        if let Some(b) = self.backend.gpu_budget() {
            b.reset_peak();
        }
        let before = Before { cache: self.cache.counts(), evictions: self.backend.evictions() };
        let (hits, mut stats) =
            self.backend.trace(&mut self.cache, rays, query, self.options.batch, self.progress)?;
        let now = self.cache.counts();
        stats.block_reads = now.reads - before.cache.reads;
        stats.bytes_read = now.bytes_read - before.cache.bytes_read;
        stats.gpu_evictions = self.backend.evictions() - before.evictions;
        stats.peak_ram_bytes = now.peak;
        stats.peak_gpu_bytes = self.backend.gpu_budget().map_or(0, |b| b.peak());
        Ok((hits, stats))
    }
}
