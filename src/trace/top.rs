//! The top-level pass (phase 1): every ray walks the threaded top tree and
//! emits a [`Record`] for each block box it enters; on the CPU
//! ([`cpu_pass`]) or the GPU (`GpuTracer::top_pass`, `trace_top.wgsl`).

use super::cluster::{Record, RecordKey};
use super::cpu::split;
use super::gpu::{BatchError, GpuTracer, TooBig};
use super::intersect::RaySlabs;
use super::ray::Ray;
use crate::error::Result;
use crate::gpu::shaders::{self, trace_top};
use crate::gpu::{GpuBuffer, GpuContext, UNUSED_SLOT_BYTES, bytes_of, sort};

/// A top-level node in depth-first order with its escape index: the
/// top pass walks these without a stack (`i + 1` into a hit inner node,
/// `escape` past a missed subtree or a leaf), so the tree's depth is not
/// limited. 32 bytes, shared with `trace_top.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TopThread {
    pub min: [f32; 3],
    /// The index after this node's subtree.
    pub escape: u32,
    pub max: [f32; 3],
    /// The block of a leaf; `u32::MAX` for an inner node.
    pub block: u32,
}
const _: () = assert!(std::mem::size_of::<TopThread>() == 32);

/// Threads a top-level tree (children at `first`, `first + 1`; leaves
/// hold a block) into depth-first order with escape indices.
pub fn thread_top(top: &[crate::bvh::Node]) -> Vec<TopThread> {
    let mut out: Vec<TopThread> = Vec::with_capacity(top.len());
    // (node, index of its entry once placed); escapes are filled on the way back.
    let mut open: Vec<usize> = Vec::new();
    let mut todo = if top.is_empty() { vec![] } else { vec![(0usize, 0usize)] };
    while let Some((n, depth)) = todo.pop() {
        // Close the subtrees this node is not inside.
        while open.len() > depth {
            let k = open.pop().unwrap_or_default();
            out[k].escape = out.len() as u32;
        }
        let node = &top[n];
        let leaf = node.is_leaf();
        out.push(TopThread {
            min: node.min,
            escape: out.len() as u32 + 1,
            max: node.max,
            block: if leaf { node.first } else { u32::MAX },
        });
        if !leaf {
            open.push(out.len() - 1);
            todo.push((node.first as usize + 1, depth + 1));
            todo.push((node.first as usize, depth + 1));
        }
    }
    while let Some(k) = open.pop() {
        out[k].escape = out.len() as u32;
    }
    out
}

/// The blocks ray `r` enters, walking the threaded top tree without a stack
/// (as trace_top.wgsl): `record(block, t_entry)` for each, in tree order.
pub(super) fn walk_top(top: &[TopThread], r: &Ray, mut record: impl FnMut(u32, f32)) {
    let slabs = RaySlabs::new(r);
    let mut k = 0usize;
    while let Some(node) = top.get(k) {
        let Some(te) = slabs.enter(&node.min, &node.max, r.tmax) else {
            k = node.escape as usize;
            continue;
        };
        if node.block != u32::MAX {
            record(node.block, te);
            k = node.escape as usize;
        } else {
            k += 1;
        }
    }
}

/// A thread's part of the CPU's top-level pass: the records of rays
/// `rays` in ray order, and how many of them were invalid.
pub(super) struct Part {
    pub records: Vec<Record>,
    pub invalid: u64,
    pub rays: std::ops::Range<u32>,
    /// Whether it walked its whole chunk (false: it stopped at `most`).
    pub whole: bool,
}

/// Phase 1 on the CPU for rays `ids` (stackless, as trace_top.wgsl), split
/// over the threads in chunks of rays: each thread stops once it holds
/// `most` records, so what a pass holds stays bounded however many blocks
/// its rays enter. The parts in ray order.
pub(super) fn cpu_pass(top: &[TopThread], rays: &[Ray], ids: std::ops::Range<u32>, most: usize) -> Vec<Part> {
    let idx: Vec<u32> = ids.collect();
    // A ray makes at most a record a leaf.
    let leaves = top.iter().filter(|t| t.block != u32::MAX).count();
    split(&idx, |ids| {
        let mut records = Vec::with_capacity(most + leaves);
        let (mut invalid, mut k) = (0u64, 0usize);
        while k < ids.len() && records.len() < most {
            let i = ids[k];
            k += 1;
            let r = &rays[i as usize];
            if !r.is_valid() {
                invalid += 1;
                continue;
            }
            walk_top(top, r, |block, t_entry| records.push(Record { ray: i, block, t_entry, _pad: 0 }));
        }
        let first = ids.first().copied().unwrap_or(0);
        Part { records, invalid, rays: first..first + k as u32, whole: k == ids.len() }
    })
}

/// Records `rays` make (counted, not kept): sizes sweeps before any is held.
pub(super) fn cpu_count(top: &[TopThread], rays: &[Ray]) -> u64 {
    split(rays, |rays| {
        let mut n = 0u64;
        for r in rays.iter().filter(|r| r.is_valid()) {
            walk_top(top, r, |_, _| n += 1);
        }
        n
    })
    .into_iter()
    .sum()
}

/// Each block's box in the top tree (its leaf's), so a record's entry
/// distance can be found again from its ray instead of being kept.
pub(super) fn leaf_boxes(top: &[TopThread], nblocks: usize) -> Vec<([f32; 3], [f32; 3])> {
    let mut boxes = vec![([0.0; 3], [0.0; 3]); nblocks];
    for t in top.iter().filter(|t| t.block != u32::MAX) {
        if let Some(b) = boxes.get_mut(t.block as usize) {
            *b = (t.min, t.max);
        }
    }
    boxes
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct TopParams {
    pub(crate) n_rays: u32,
    pub(crate) n_top: u32,
    pub(crate) n_blocks: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<TopParams>() == 16);

/// What the GPU's top pass leaves on the GPU: the records as sorted-to-be
/// keys `(ray, block)` with their entry distances' bits beside them, and its
/// counters ([`TopCounts`]).
pub(super) struct TopRecords {
    pub keys: GpuBuffer,
    pub t_entry: GpuBuffer,
    /// Records written.
    pub records: u64,
    pub per_block: GpuBuffer,
}

/// The top pass's counters (`TopCounts` in trace_top.wgsl), followed in
/// their buffer by a [`BlockTally`] for each block: WGSL's runtime-sized
/// `blocks` member, here a zero-length array that only places it.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct TopCounts {
    /// Invalid rays.
    pub(crate) invalid: u32,
    /// The most records of one ray (the host checks that the u32 scan of
    /// the counts cannot have wrapped).
    pub(crate) most: u32,
    pub(crate) blocks: [BlockTally; 0],
}

/// One block's counters in [`TopCounts`] (`BlockTally` in trace_top.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BlockTally {
    /// Records of the block.
    pub(crate) records: u32,
    /// The nearest entry's [`super::cluster::entry_key`]; `u32::MAX` for none.
    pub(crate) near: u32,
}

impl TopCounts {
    /// Bytes of the counters of `nblocks` blocks (a file has at least one;
    /// one is also the least that WGSL binds).
    pub(super) fn bytes(nblocks: u64) -> u64 {
        bytes_of::<TopCounts>(1).saturating_add(bytes_of::<BlockTally>(nblocks.max(1)))
    }
    /// The buffer's starting contents: zero counts, no nearest entry yet.
    fn init(nblocks: usize) -> Vec<u8> {
        let head = TopCounts { invalid: 0, most: 0, blocks: [] };
        let mut init = bytemuck::bytes_of(&head).to_vec();
        let tally = vec![BlockTally { records: 0, near: u32::MAX }; nblocks];
        init.extend_from_slice(bytemuck::cast_slice(&tally));
        init
    }
}

/// The top pass's counters read back to the host: records and nearest
/// entry per block, and the invalid rays.
pub(super) struct BlockCounts {
    pub records: Vec<u32>,
    pub invalid: u32,
    pub near: Vec<u32>,
}

impl BlockCounts {
    /// The counters of `nblocks` blocks read back from `per_block` ([`TopCounts`]).
    pub(super) fn read(ctx: &GpuContext, per_block: &GpuBuffer, nblocks: usize) -> Result<Self> {
        let words = TopCounts::bytes(nblocks as u64) / bytes_of::<u32>(1);
        let all: Vec<u32> = ctx.read_pod("trace", per_block, words as usize)?;
        let bytes: &[u8] = bytemuck::cast_slice(&all);
        let (head, tally) = bytes.split_at(size_of::<TopCounts>());
        let head: TopCounts = bytemuck::pod_read_unaligned(head);
        let tally = &bytemuck::cast_slice::<u8, BlockTally>(tally)[..nblocks];
        Ok(BlockCounts {
            records: tally.iter().map(|t| t.records).collect(),
            invalid: head.invalid,
            near: tally.iter().map(|t| t.near).collect(),
        })
    }
}

impl GpuTracer<'_> {
    /// Phase 1 on the GPU over the `n` rays in `ray_buf`: counted, scanned,
    /// then written exactly. A batch whose records might wrap the u32 count,
    /// or whose sort would not fit, is [`BatchError::TooBig`].
    pub(super) fn top_pass(
        &mut self,
        ray_buf: &GpuBuffer,
        n: u64,
    ) -> std::result::Result<TopRecords, BatchError> {
        let ctx = self.ctx;
        let nblocks = self.file.blocks().len() as u64;
        let kt = ctx.kernel(shaders::TRACE_TOP)?;
        let params = ctx.uniform(
            "trace",
            &TopParams {
                n_rays: n as u32,
                n_top: self.file.top().len() as u32,
                n_blocks: nblocks as u32,
                _pad: 0,
            },
        )?;
        let counts = self.buffer_for::<u32>(n + 1)?;
        let per_block = self.buffer(TopCounts::bytes(nblocks))?;
        ctx.write("trace", &per_block, 0, &TopCounts::init(nblocks as usize))?;
        // Count; scan; then the records can be sized exactly.
        let ph = [self.buffer(UNUSED_SLOT_BYTES)?, self.buffer(UNUSED_SLOT_BYTES)?];
        let mut keep = Vec::new();
        let mut enc = ctx.encoder();
        let groups = GpuContext::groups(n, 256);
        ctx.dispatch(
            &mut enc,
            &kt,
            trace_top::COUNT,
            &[&params, &self.top, ray_buf, &counts, &ph[0], &ph[1], &per_block],
            groups,
        )?;
        crate::gpu::scan::record(ctx, &mut enc, &counts, n + 1, &mut keep)?;
        ctx.run("trace", enc)?;
        self.pending = false;
        drop(keep);
        drop(ph);
        let r = self.read_u32(&counts, n)? as u64;
        let most: u32 = ctx.read_value("trace", &per_block, std::mem::offset_of!(TopCounts, most) as u64)?;
        let most = most as u64;
        if n * most > u32::MAX as u64 {
            // The records might have wrapped the u32 count: fewer rays.
            return Err(BatchError::TooBig(TooBig { records: n * most }));
        }
        // The sort's peak beside what is held now and the largest block
        // must fit, and the keys must fit one binding.
        let held = ctx.budget().in_use() - self.resident_bytes;
        if bytes_of::<RecordKey>(r) > ctx.max_binding_bytes()
            || held + sort::footprint(r) + self.largest + self.headroom > ctx.budget().limit()
        {
            return Err(BatchError::TooBig(TooBig { records: r }));
        }
        let keys = self.buffer_for::<RecordKey>(r.max(1))?;
        let vals = self.buffer_for::<u32>(r.max(1))?;
        let mut enc = ctx.encoder();
        ctx.dispatch(
            &mut enc,
            &kt,
            trace_top::WRITE,
            &[&params, &self.top, ray_buf, &counts, &keys, &vals, &per_block],
            groups,
        )?;
        ctx.run("trace", enc)?;
        Ok(TopRecords { keys, t_entry: vals, records: r, per_block })
    }

    /// One u32 of `buf` at index `i`.
    fn read_u32(&self, buf: &GpuBuffer, i: u64) -> Result<u32> {
        self.ctx.read_value("trace", buf, bytes_of::<u32>(i))
    }
}
