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
