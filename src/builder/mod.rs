//! The build stages of the paper, one file each, in the order the data
//! flows: [`bounds`] → [`morton`] → [`sort`] → [`blocks`] → [`cut`] →
//! [`distribute`] → [`sbvh`] → [`top`], and [`mod@file`], the whole build
//! into a `.mlbvh`. ([`cut`], by default, recuts the Morton blocks by the
//! SAH on the host; `Cut::Morton` keeps the paper's.)
//! Each stage's file holds its GPU host code, its CPU twin and its
//! parameters; this module sequences the first four, and on the GPU plans
//! how they share the budget ([`GpuPlan`]: the pieces bounds and Morton
//! upload, the segments the sort takes). The plan stays here, not in
//! [`sort`], because three stages read it.
//!
//! [`block_scene`] runs them on the chosen [`Device`] and returns the
//! [`Blocked`] scene: triangle ids in Morton order cut into blocks sized
//! for the device's budget ([`Device::budget`]), the triangles that span a
//! quarter of the scene last and in blocks of their own. On the GPU every buffer
//! stays within that budget: scenes whose keys exceed one binding or the
//! budget are sorted in segments on the GPU and merged on the host.

pub mod blocks;
pub mod bounds;
pub mod cut;
pub mod distribute;
pub mod external;
pub mod file;
pub mod morton;
pub mod sbvh;
pub mod sort;
pub mod top;

use crate::bvh::Aabb;
use crate::device::Device;
use crate::error::Result;
use crate::gpu::GpuContext;
use crate::gpu::budget::check_limit;
use crate::progress::{NoProgress, Progress};
use crate::scene::{Triangle, TriangleSource};
use blocks::{Block, Blocking, WorkingSet};
use morton::Quantizer;
use std::time::Instant;

/// `source`, reporting each pass's progress as `stage` after every chunk
/// (a pass over a streamed file of 100M triangles takes half a minute).
pub(crate) struct Reporting<'a> {
    pub source: &'a dyn TriangleSource,
    pub stage: &'static str,
    pub progress: &'a dyn Progress,
}

impl TriangleSource for Reporting<'_> {
    fn len(&self) -> u64 {
        self.source.len()
    }
    fn input_triangles(&self) -> u64 {
        self.source.input_triangles()
    }
    fn pass_bytes(&self) -> u64 {
        self.source.pass_bytes()
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(crate::scene::Chunk<'_>) -> Result<()>) -> Result<()> {
        let (n, mut done) = (self.source.len(), 0u64);
        self.progress.update(self.stage, 0, n);
        self.source.for_each_chunk(&mut |c| {
            done += c.triangles.len() as u64;
            f(c)?;
            self.progress.update(self.stage, done, n);
            Ok(())
        })
    }
}

/// Options of [`block_scene`]. The budget is the device's
/// ([`Device::budget`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct BlockOptions {
    /// Estimate of a block's build working set.
    pub working_set: WorkingSet,
    /// How blocks are cut: by the SAH (the default) or at Morton cells.
    pub cut: cut::Cut,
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
    pub bounds: Aabb,
    /// Sort keys beside `ids`: Morton codes, with [`morton::LARGE_BIT`] on
    /// the large triangles (sorted last). Sorted for [`cut::Cut::Morton`];
    /// in block order after [`cut::Cut::Sah`] reorders the ids.
    pub keys: Vec<u64>,
    /// Triangle ids in block order (Morton order, or the SAH cut's); block
    /// `b` is `ids[b.start..][..b.len]`.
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

/// Most triangles a block may hold on `device` with working set `ws`, the
/// device's budget checked first (a GPU context checked its own when it
/// was made; the CPU device's is checked here, by the same rule).
pub(crate) fn block_capacity(device: &Device, ws: &WorkingSet) -> Result<u64> {
    check_limit(device.budget())?;
    Ok(ws.capacity(device.budget()))
}

/// Runs bounds, Morton codes, sort and blocking on `device`, with blocks
/// sized for its budget.
///
/// ```
/// use mlbvh::Device; use mlbvh::builder::{block_scene, BlockOptions};
/// let scene = mlbvh::scene::synthetic::Soup::new(10_000, 1);
/// let blocked = block_scene(&Device::cpu(4 << 20), &scene, &BlockOptions::default())?;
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
    let cap = block_capacity(device, &options.working_set)?;
    let mut blocked = match device {
        Device::Cpu { .. } => block_cpu(source, cap, progress)?,
        Device::Gpu(ctx) => block_gpu(ctx, source, cap, progress)?,
    };
    if options.cut == cut::Cut::Sah && !blocked.ids.is_empty() {
        // A host stage on either backend (see `cut`), after the Morton
        // blocking, whose level and counts stay in `blocking` as found.
        let t = Instant::now();
        let n = source.len();
        let source = Reporting { source, stage: blocks::STAGE, progress };
        blocked.blocking.blocks = cut::sah(&source, &mut blocked.ids, &mut blocked.keys, cap)?;
        blocked.blocking.large = 0;
        progress.update(blocks::STAGE, n, n);
        blocked.seconds.blocking += t.elapsed().as_secs_f64();
    }
    Ok(blocked)
}

fn block_cpu(source: &dyn TriangleSource, cap: u64, progress: &dyn Progress) -> Result<Blocked> {
    let mut s = StageSeconds::default();
    let n = source.len();
    let t = Instant::now();
    let bounds = bounds::cpu(&Reporting { source, stage: "bounds", progress })?;
    s.bounds = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (mut keys, mut ids) =
        morton::cpu(&Reporting { source, stage: "morton", progress }, &Quantizer::new(&bounds))?;
    s.morton = t.elapsed().as_secs_f64();
    let t = Instant::now();
    progress.update("sort", 0, n);
    sort::cpu(&mut keys, &mut ids);
    s.sort = t.elapsed().as_secs_f64();
    let t = Instant::now();
    progress.update(blocks::STAGE, 0, n);
    let blocking = blocks::cpu(&keys, cap)?;
    progress.update(blocks::STAGE, n, n);
    s.blocking = t.elapsed().as_secs_f64();
    Ok(Blocked { bounds, keys, ids, blocking, segments: 1, seconds: s, peak_gpu_bytes: 0 })
}

/// How the GPU budget is shared by bounds, Morton and the sort: triangles
/// are uploaded in pieces of `upload` triangles, and their keys sorted in
/// segments of `segment` keys, the rest of the budget.
#[derive(Clone, Copy, Debug)]
pub struct GpuPlan {
    /// Triangles of one upload (bounds and Morton).
    pub upload: u64,
    /// Keys of one sort segment ([`sort`]).
    pub segment: u64,
}

/// Bytes of one uploaded triangle: its vertices and its id.
const UPLOAD_BYTES_PER_TRIANGLE: u64 = (size_of::<Triangle>() + size_of::<u32>()) as u64;

/// Bytes the plan keeps free beside the staging buffer, the bounds'
/// accumulator and the uploads: room for the passes' parameters and other
/// small buffers.
const PLAN_SPARE_BYTES: u64 = 64 << 10;

impl GpuPlan {
    /// The plan for `ctx`'s budget and bindings.
    pub fn new(ctx: &GpuContext) -> GpuPlan {
        let budget = ctx.budget().limit();
        let fixed = ctx.staging_bytes() + bounds::GPU_BYTES + PLAN_SPARE_BYTES;
        // The triangles and ids of one upload: an eighth of the budget.
        let upload = (budget / 8 / UPLOAD_BYTES_PER_TRIANGLE)
            .min(ctx.max_binding_bytes() / size_of::<Triangle>() as u64)
            .clamp(1, crate::scene::CHUNK_TRIANGLES as u64);
        let room = budget.saturating_sub(fixed + upload * UPLOAD_BYTES_PER_TRIANGLE);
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
    let bounds = bounds::gpu(ctx, source, &plan, progress)?;
    s.bounds = t.elapsed().as_secs_f64();
    let mut segments = sort::Segments::new(ctx, plan.segment, source.len(), progress);
    s.morton = morton::gpu_into(ctx, source, &Quantizer::new(&bounds), &plan, &mut segments, progress)?;
    let sorted = segments.finish()?;
    s.sort = sorted.seconds;
    let (keys, ids) = (sorted.keys, sorted.ids);
    let t = Instant::now();
    let total = source.len();
    progress.update(blocks::STAGE, 0, total);
    let blocking = blocks::gpu(ctx, &keys, cap)?;
    progress.update(blocks::STAGE, total, total);
    s.blocking = t.elapsed().as_secs_f64();
    Ok(Blocked {
        bounds,
        keys,
        ids,
        blocking,
        segments: sorted.segments,
        seconds: s,
        peak_gpu_bytes: budget.peak(),
    })
}
