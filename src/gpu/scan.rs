//! Exclusive prefix sum of u32 on the GPU (`shaders/scan.wgsl`), with its
//! CPU twin. Used by the radix sort and by blocking's compaction.
//!
//! Arrays of any length up to one binding: blocks of 1024 are reduced,
//! the block sums scanned recursively with the same two entries, and the
//! blocks scanned with their offsets added.

use super::shaders::{self, scan};
use super::{GpuBuffer, GpuContext, bytes_of};
use crate::error::Result;

/// Elements one workgroup scans.
pub const BLOCK: u64 = 1024;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) n: u32,
    pub(crate) add_offsets: u32,
    pub(crate) offset: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<Params>() == 16);

/// Bytes of scratch a scan of `n` elements allocates: per level of the
/// recursion its parameters and its block sums (one u32 a block of
/// [`BLOCK`], counted in 16s: an upper bound of what `buffer` rounds to);
/// the last level has one block.
pub fn scratch_bytes(n: u64) -> u64 {
    let level = |blocks: u64| bytes_of::<u32>(blocks).next_multiple_of(16) + bytes_of::<Params>(1);
    let mut total = 0;
    let mut n = n;
    while n > BLOCK {
        n = n.div_ceil(BLOCK);
        total += level(n);
    }
    total + level(1)
}

/// Records an in-place exclusive scan of the first `n` u32 of `data` into
/// `enc`. Scratch buffers are pushed to `keep`; they must outlive the
/// submission.
pub(crate) fn record(
    ctx: &GpuContext,
    enc: &mut wgpu::CommandEncoder,
    data: &GpuBuffer,
    n: u64,
    keep: &mut Vec<GpuBuffer>,
) -> Result<()> {
    record_at(ctx, enc, data, 0, n, keep)
}

/// [`record`] over `data[offset..offset + n]` (offset in u32 elements).
pub(crate) fn record_at(
    ctx: &GpuContext,
    enc: &mut wgpu::CommandEncoder,
    data: &GpuBuffer,
    offset: u64,
    n: u64,
    keep: &mut Vec<GpuBuffer>,
) -> Result<()> {
    let k = ctx.kernel(shaders::SCAN)?;
    let groups = n.div_ceil(BLOCK);
    if groups == 0 {
        return Ok(());
    }
    let params = ctx.uniform(
        "scan",
        &Params { n: n as u32, add_offsets: (groups > 1) as u32, offset: offset as u32, _pad: 0 },
    )?;
    let sums = ctx.buffer_for::<u32>("scan", groups)?;
    if groups > 1 {
        ctx.dispatch(enc, &k, scan::REDUCE, &[&params, data, &sums], groups as u32)?;
        record(ctx, enc, &sums, groups, keep)?;
    }
    ctx.dispatch(enc, &k, scan::SCAN_BLOCKS, &[&params, data, &sums], groups as u32)?;
    keep.push(params);
    keep.push(sums);
    Ok(())
}

/// Most levels of a scan's recursion: a level scans the block sums of the
/// one before, so four cover any u32 count (`SCAN_LEVELS` in `sbvh.wgsl`).
pub(crate) const MAX_LEVELS: usize = 4;

/// u32 words of one level's slot in a control buffer, for
/// [`IndirectScan`]: its [`Params`], then its workgroup counts (x, y, z)
/// and a pad.
pub(crate) const SLOT_WORDS: u64 = 8;

/// Levels [`record_at`] recurses through for up to `n` elements.
pub(crate) fn depth(n: u64) -> usize {
    let mut levels = 1;
    let mut n = n;
    while n > BLOCK {
        n = n.div_ceil(BLOCK);
        levels += 1;
    }
    levels
}

/// A scan whose length the GPU decides: the passes of [`record_at`] for up
/// to `capacity` elements of a buffer, each level's [`Params`] and
/// workgroup counts read from slots a shader wrote into a control buffer
/// ([`GpuContext::control_buffer`]; `SLOT_WORDS` words a level, one
/// after another). A level past the length the shader set scans one
/// block sum, or nothing; the result is [`record_at`]'s.
pub(crate) struct IndirectScan {
    levels: Vec<IndirectLevel>,
}

struct IndirectLevel {
    params: GpuBuffer,
    /// The block sums it writes and the next level scans (one word at the
    /// last level, unused there but bound).
    sums: GpuBuffer,
    bind: wgpu::BindGroup,
}

impl IndirectScan {
    /// The scan of `data`'s first `capacity` u32 at most; its scratch is
    /// [`scratch_bytes`]`(capacity)`.
    pub(crate) fn new(ctx: &GpuContext, data: &GpuBuffer, capacity: u64) -> Result<IndirectScan> {
        let k = ctx.kernel(shaders::SCAN)?;
        let n = depth(capacity);
        if n > MAX_LEVELS {
            return Err(crate::Error::Internal {
                stage: "scan",
                what: format!("a scan of {capacity} elements needs {n} levels, over {MAX_LEVELS}"),
            });
        }
        let mut levels: Vec<IndirectLevel> = Vec::with_capacity(n);
        let mut cap = capacity;
        for l in 0..n {
            let groups = cap.div_ceil(BLOCK).max(1);
            let params = ctx.uniform("scan", &Params { n: 0, add_offsets: 0, offset: 0, _pad: 0 })?;
            let sums = ctx.buffer_for::<u32>("scan", if l + 1 < n { groups } else { 1 })?;
            let input = levels.last().map_or(data, |prev| &prev.sums);
            let bind = ctx.bind(&k, &[&params, input, &sums])?;
            levels.push(IndirectLevel { params, sums, bind });
            cap = groups;
        }
        Ok(IndirectScan { levels })
    }

    /// Levels recorded, as the shader that fills the slots must know.
    pub(crate) fn depth(&self) -> u32 {
        self.levels.len() as u32
    }

    /// Records the scan, its slots at byte `slots` of `ctrl`.
    pub(crate) fn record(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        ctrl: &GpuBuffer,
        slots: u64,
    ) -> Result<()> {
        let k = ctx.kernel(shaders::SCAN)?;
        let slot = |l: usize| slots + bytes_of::<u32>(SLOT_WORDS * l as u64);
        // A slot: the level's Params, then its workgroup counts.
        let params = size_of::<Params>() as u64;
        for (l, level) in self.levels.iter().enumerate() {
            ctx.copy(enc, ctrl, slot(l), &level.params, 0, params);
        }
        let last = self.levels.len() - 1;
        for (l, level) in self.levels[..last].iter().enumerate() {
            ctx.dispatch_indirect(enc, &k, scan::REDUCE, &level.bind, ctrl, slot(l) + params)?;
        }
        for (l, level) in self.levels.iter().enumerate().rev() {
            ctx.dispatch_indirect(enc, &k, scan::SCAN_BLOCKS, &level.bind, ctrl, slot(l) + params)?;
        }
        Ok(())
    }
}

/// CPU twin: in-place exclusive scan (wrapping, like the GPU's u32 adds).
pub fn cpu(data: &mut [u32]) {
    let mut acc = 0u32;
    for v in data {
        let x = *v;
        *v = acc;
        acc = acc.wrapping_add(x);
    }
}

/// Scans `data` on the GPU and reads the result back (tests and tools).
pub fn gpu(ctx: &GpuContext, data: &[u32]) -> Result<Vec<u32>> {
    let buf = ctx.upload("scan", bytemuck::cast_slice(data))?;
    let mut keep = Vec::new();
    let mut enc = ctx.encoder();
    record(ctx, &mut enc, &buf, data.len() as u64, &mut keep)?;
    ctx.run("scan", enc)?;
    ctx.read_pod("scan", &buf, data.len())
}
