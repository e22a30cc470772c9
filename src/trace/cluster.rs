//! Clustering (phase 2): a batch's records grouped by block into beams.
//! On the CPU (and for the GPU's host-clustered sweeps) they are bucketed
//! by block as the top pass makes them (`sweep.rs`); the GPU's own batches
//! sort on the GPU (`GpuTracer::cluster`).

use super::gpu::GpuTracer;
use super::top::{BlockCounts, TopRecords};
use crate::error::Result;
use crate::gpu::{GpuBuffer, bytes_of, sort};

/// A top-level record: ray `ray` enters block `block` at `t_entry`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Record {
    pub ray: u32,
    pub block: u32,
    pub t_entry: f32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<Record>() == 16);

/// A record as the GPU sorts it: the key `(ray, block)`, sorted by block
/// (`vec2<u32>` in WGSL), its entry distance's bits in a `u32` beside it.
pub(crate) type RecordKey = [u32; 2];

/// Where each block's beam starts among records grouped by block, from the
/// records per block; one entry more: the total.
pub(crate) fn beam_starts(counts: &[u32]) -> Vec<usize> {
    let mut at = Vec::with_capacity(counts.len() + 1);
    at.push(0);
    for &c in counts {
        at.push(at[at.len() - 1] + c as usize);
    }
    at
}

/// A beam's entry distance as the beam order compares it: the bits of a
/// non-negative f32 (which order as the values do), with -0 as +0. The
/// GPU's twin is in trace_top.wgsl.
pub(crate) fn entry_key(t: f32) -> u32 {
    if t == 0.0 { 0 } else { t.to_bits() }
}

/// A batch's records clustered on the GPU: keys `(ray, block)` in (block,
/// ray) order with their entry distances' bits, and the top pass's counts.
pub(super) struct Sorted {
    pub keys: GpuBuffer,
    pub t_entry: GpuBuffer,
    pub counts: BlockCounts,
}

impl GpuTracer<'_> {
    /// Phase 2 on the GPU: sorts the (block, ray) keys, t_entry riding
    /// along. They were written in ray order, so a stable sort by the block
    /// bits alone orders them by (block, ray): one pass up to 256 blocks.
    pub(super) fn cluster(&mut self, top: TopRecords) -> Result<Sorted> {
        let ctx = self.ctx;
        let nblocks = self.file.blocks().len() as u64;
        let TopRecords { keys, t_entry: vals, records: r, per_block } = top;
        // The sort's peak, less the keys and entry distances already held.
        self.room(sort::footprint(r).saturating_sub(bytes_of::<RecordKey>(r) + bytes_of::<u32>(r)))?;
        let block_bits = u32::BITS - (nblocks.max(2) as u32 - 1).leading_zeros();
        let (keys, t_entry) = sort::record_sort_bits(ctx, keys, vals, r, 32..32 + block_bits)?;
        let counts = BlockCounts::read(ctx, &per_block, nblocks as usize)?;
        drop(per_block);
        Ok(Sorted { keys, t_entry, counts })
    }
}
