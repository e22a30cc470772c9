//! The build stages of the paper, in the order the data flows:
//! [`bounds`] → [`morton`] → sort ([`crate::gpu::sort`]) → [`blocks`].
//!
//! [`block_scene`] runs them on the chosen [`Backend`](crate::Backend) and returns the
//! [`Blocked`] scene: triangle ids in Morton order cut into blocks.
//! On the GPU every buffer stays within [`BlockOptions::gpu_budget`]:
//! scenes whose keys exceed one binding or the budget are sorted in
//! segments on the GPU and merged on the host.

pub mod blocks;
pub mod bounds;
pub mod file;
pub mod morton;
pub mod sbvh;
pub mod top;

use crate::device::Device;
use crate::error::{Error, Result};
use crate::gpu::budget::MIN_BUDGET_BYTES;
use crate::gpu::{GpuContext, sort};
use crate::progress::{NoProgress, Progress};
use crate::scene::TriangleSource;
use blocks::{Block, Blocking, CpuBoundaries, GpuBoundaries, WorkingSet};
use bounds::Bounds;
use morton::Quantizer;
use std::time::Instant;

/// Options of [`block_scene`].
#[derive(Clone, Copy, Debug)]
pub struct BlockOptions {
    /// GPU memory budget in bytes: the cap on what mlbvh allocates at once,
    /// and what each block's build working set must fit.
    pub gpu_budget: u64,
    /// Estimate of a block's build working set.
    pub working_set: WorkingSet,
}

impl Default for BlockOptions {
    fn default() -> Self {
        BlockOptions { gpu_budget: 256 << 20, working_set: WorkingSet::default() }
    }
}

/// Seconds per stage.
#[derive(Clone, Copy, Debug, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct StageSeconds {
    pub bounds: f64,
    pub morton: f64,
    pub sort: f64,
    pub blocking: f64,
}

/// A scene in Morton order, cut into blocks.
#[derive(Clone, Debug)]
pub struct Blocked {
    /// Centroid bounds.
    pub bounds: Bounds,
    /// Morton codes in sorted order.
    pub keys: Vec<u64>,
    /// Triangle ids in sorted order; block `b` is `ids[b.start..][..b.len]`.
    pub ids: Vec<u32>,
    pub blocking: Blocking,
    /// Sort segments used (1 on the CPU, or when everything fit at once).
    pub segments: usize,
    pub seconds: StageSeconds,
    /// Most GPU bytes held at once (0 on the CPU).
    pub peak_gpu_bytes: u64,
}

impl Blocked {
    pub fn blocks(&self) -> &[Block] {
        &self.blocking.blocks
    }
    /// The triangle ids of block `i`, in Morton order.
    pub fn block_ids(&self, i: usize) -> &[u32] {
        let b = self.blocking.blocks[i];
        &self.ids[b.start as usize..(b.start + b.len) as usize]
    }
    /// FNV-1a 64 over every block's length and ordered triangle ids: equal
    /// digests mean equal blockings.
    pub fn digest(&self) -> u64 {
        let mut h = Fnv::default();
        for i in 0..self.blocking.blocks.len() {
            let ids = self.block_ids(i);
            h.write(&(ids.len() as u64).to_le_bytes());
            for id in ids {
                h.write(&id.to_le_bytes());
            }
        }
        h.0
    }
}

struct Fnv(u64);
impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}
impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

/// Runs bounds, Morton codes, sort and blocking on `device`.
///
/// ```
/// use mlbvh::Device; use mlbvh::builder::{block_scene, BlockOptions};
/// let scene = mlbvh::scene::synthetic::Soup::new(10_000, 1);
/// let blocked = block_scene(&Device::Cpu, &scene, &BlockOptions { gpu_budget: 4 << 20, ..Default::default() })?;
/// assert_eq!(blocked.ids.len(), 10_000);
/// assert!(blocked.blocks().len() >= 1);
/// # Ok::<(), mlbvh::Error>(())
/// ```
pub fn block_scene(device: &Device, source: &dyn TriangleSource, options: &BlockOptions) -> Result<Blocked> {
    block_scene_with(device, source, options, &NoProgress)
}

/// [`block_scene`], reporting progress to `progress`.
pub fn block_scene_with(
    device: &Device,
    source: &dyn TriangleSource,
    options: &BlockOptions,
    progress: &dyn Progress,
) -> Result<Blocked> {
    if options.gpu_budget < MIN_BUDGET_BYTES {
        return Err(Error::InvalidOption {
            name: "gpu budget",
            what: format!("{} bytes is below the minimum of {MIN_BUDGET_BYTES} bytes", options.gpu_budget),
        });
    }
    let cap = options.working_set.capacity(options.gpu_budget);
    match device {
        Device::Cpu => block_cpu(source, cap, progress),
        Device::Gpu(ctx) => block_gpu(ctx, source, cap, progress),
    }
}

fn block_cpu(source: &dyn TriangleSource, cap: u64, progress: &dyn Progress) -> Result<Blocked> {
    let mut s = StageSeconds::default();
    let n = source.len();
    let t = Instant::now();
    progress.update("bounds", 0, n);
    let bounds = bounds::cpu(source)?;
    s.bounds = t.elapsed().as_secs_f64();
    let t = Instant::now();
    progress.update("morton", 0, n);
    let (mut keys, mut ids) = morton::cpu(source, &Quantizer::new(&bounds))?;
    s.morton = t.elapsed().as_secs_f64();
    let t = Instant::now();
    progress.update("sort", 0, n);
    sort::cpu(&mut keys, &mut ids);
    s.sort = t.elapsed().as_secs_f64();
    let t = Instant::now();
    progress.update("blocking", 0, n);
    let blocking = blocks::plan(keys.len() as u64, &mut CpuBoundaries(&keys), cap)?;
    progress.update("blocking", n, n);
    s.blocking = t.elapsed().as_secs_f64();
    Ok(Blocked { bounds, keys, ids, blocking, segments: 1, seconds: s, peak_gpu_bytes: 0 })
}

/// How the GPU budget is shared while sorting: triangles are uploaded in
/// pieces of `upload` triangles, and sorted in segments of `segment` keys.
#[derive(Clone, Copy, Debug)]
pub struct GpuPlan {
    pub upload: u64,
    pub segment: u64,
}

impl GpuPlan {
    pub fn new(ctx: &GpuContext) -> GpuPlan {
        let budget = ctx.budget().limit();
        let fixed = ctx.staging_bytes() + bounds::GpuBounds::BYTES + (64 << 10);
        // Triangles (36 B) and ids (4 B) of one upload: an eighth of the budget.
        let upload = (budget / 8 / 40)
            .min(ctx.max_binding_bytes() / 36)
            .clamp(1, crate::scene::CHUNK_TRIANGLES as u64);
        let room = budget.saturating_sub(fixed + upload * 40);
        GpuPlan { upload, segment: sort::segment_capacity(room, ctx.max_binding_bytes()) }
    }
}

fn block_gpu(
    ctx: &GpuContext,
    source: &dyn TriangleSource,
    cap: u64,
    progress: &dyn Progress,
) -> Result<Blocked> {
    let budget = ctx.budget();
    budget.reset_peak();
    let plan = GpuPlan::new(ctx);
    let mut s = StageSeconds::default();

    let t = Instant::now();
    let acc = bounds::GpuBounds::new(ctx)?;
    let total = source.len();
    let mut done = 0u64;
    source.for_each_chunk(&mut |chunk| {
        for part in chunk.triangles.chunks(plan.upload as usize) {
            let buf = ctx.upload("bounds", bytemuck::cast_slice(part))?;
            acc.add(ctx, &buf, part.len() as u64)?;
            done += part.len() as u64;
            progress.update("bounds", done, total);
        }
        Ok(())
    })?;
    let bounds = acc.finish(ctx)?;
    s.bounds = t.elapsed().as_secs_f64();
    let q = Quantizer::new(&bounds);

    // Segments: codes for `plan.segment` triangles at a time go straight
    // into the segment's key buffers, are sorted there and read back.
    let mut segments: Vec<(Vec<u64>, Vec<u32>)> = Vec::new();
    let mut seg: Option<(crate::gpu::GpuBuffer, crate::gpu::GpuBuffer, u64)> = None;
    let mut flush = |seg: &mut Option<(crate::gpu::GpuBuffer, crate::gpu::GpuBuffer, u64)>,
                     s: &mut StageSeconds|
     -> Result<()> {
        if let Some((kb, vb, n)) = seg.take() {
            let t = Instant::now();
            let (kb, vb) = sort::record_sort(ctx, kb, vb, n)?;
            let keys = ctx.read_pod::<u64>("sort", &kb, n as usize)?;
            let vals = ctx.read_pod::<u32>("sort", &vb, n as usize)?;
            segments.push((keys, vals));
            s.sort += t.elapsed().as_secs_f64();
            progress.update("sort", segments.iter().map(|s| s.0.len() as u64).sum(), total);
        }
        Ok(())
    };
    let mut done = 0u64;
    progress.update("morton", 0, total);
    source.for_each_chunk(&mut |chunk| {
        let mut off = 0usize;
        while off < chunk.triangles.len() {
            if seg.is_none() {
                let n = plan.segment.min(total - done);
                seg = Some((ctx.buffer("sort", n * 8)?, ctx.buffer("sort", n * 4)?, n));
            }
            let (kb, vb, n) = seg.as_ref().expect("segment allocated");
            let filled = done % plan.segment;
            let take = (chunk.triangles.len() - off).min((n - filled) as usize).min(plan.upload as usize);
            let t = Instant::now();
            let tb = ctx.upload("morton", bytemuck::cast_slice(&chunk.triangles[off..off + take]))?;
            let ib = ctx.upload("morton", bytemuck::cast_slice(&chunk.ids[off..off + take]))?;
            let mut keep = Vec::new();
            let mut enc = ctx.encoder();
            morton::record(ctx, &mut enc, &q, &tb, &ib, take as u64, kb, vb, filled, &mut keep)?;
            ctx.run("morton", enc)?;
            s.morton += t.elapsed().as_secs_f64();
            off += take;
            done += take as u64;
            progress.update("morton", done, total);
            if filled + take as u64 == *n {
                flush(&mut seg, &mut s)?;
            }
        }
        Ok(())
    })?;
    flush(&mut seg, &mut s)?;
    let t = Instant::now();
    let nseg = segments.len().max(1);
    let (keys, ids) = if segments.is_empty() { (Vec::new(), Vec::new()) } else { sort::merge(segments) };
    s.sort += t.elapsed().as_secs_f64();

    let t = Instant::now();
    progress.update("blocking", 0, total);
    let blocking = blocks::plan(keys.len() as u64, &mut GpuBoundaries { ctx, keys: &keys }, cap)?;
    progress.update("blocking", total, total);
    s.blocking = t.elapsed().as_secs_f64();
    Ok(Blocked { bounds, keys, ids, blocking, segments: nseg, seconds: s, peak_gpu_bytes: budget.peak() })
}
