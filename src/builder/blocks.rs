//! Stage 4 (paper §2.2): cut the Morton-sorted triangles into blocks that
//! each build within the GPU budget.
//!
//! **Levels.** Two neighbours i, i+1 in sorted order share a code prefix
//! of `p_i` bits (63 when equal). At level h (blocks = cells of the top h
//! code bits) they fall in different blocks iff `p_i < h`: a split at bit
//! h is a boundary at every finer level. GPU (`shaders/blocks.wgsl`) and
//! CPU twin compute the same `p_i`, their histogram over the 64 levels,
//! and the compacted list of boundaries `(start, p)` below a level.
//!
//! **Choosing the level.** The smallest h at which no block's working set
//! exceeds the budget (a binary search; block sizes only shrink as h
//! grows). Only boundaries are ever moved to the host: first those below
//! the finest level with at most `max(4096, n/16)` boundaries (known from
//! the histogram), and only if that is not fine enough, all of them.
//! Equal codes cannot be cut by any prefix: a cell at level 63 still over
//! budget is split into equal runs by count (`forced_splits`).
//!
//! **Large triangles apart.** Keys with [`morton::LARGE_BIT`] (a triangle
//! spanning a quarter of the scene on some axis) sort last; the sorted
//! keys are cut there first and each part is blocked on its own, so no
//! block holds both kinds and merging never crosses the cut. The prefix
//! lengths within a part are those of the 63-bit codes (the shared top bit
//! cancels), so GPU and CPU twin run unchanged on each part.
//!
//! **Merging.** Blocks at a global level come out uneven (sparse regions
//! give tiny cells), which would cost one I/O transfer each. So, top down,
//! a Morton cell of any coarser level that fits the budget becomes one
//! block (its bounding box stays compact), and then any block smaller than
//! a quarter of the capacity is merged with an adjacent block when the
//! union fits.
//!
//! **Working set.** [`WorkingSet`] is the GPU memory the next stage, the
//! per-block SBVH (`builder::sbvh::build_gpu`), allocates for a block of n
//! triangles with a split budget of 1.3 (r = 1.3 n references at most).
//! `sbvh.rs` declares those buffers once; the rate here is derived from
//! that declaration ([`sbvh::gpu_bytes_per_triangle`]):
//! - the triangles in leaf-row layout: 48 B each;
//! - references (box + triangle + task, 32 B) double-buffered by level: 64 B
//!   per reference; the references of finished leaves: 32 B;
//! - tasks (16 B) double-buffered and one 144 B decision per task, at most
//!   one task per reference: 176 B;
//! - nodes (32 B, at most 2 per reference): 64 B;
//! - side flags and per-task counts for the prefix sums: 24 B;
//!
//! that is 48 + 1.3 × 360 = 516 B a triangle (520 here, for scan scratch),
//! plus the readback staging buffer (1/16 of the budget, 64 KiB to 4 MiB)
//! and 128 KiB of parameters and of the 256 duplicates any block may hold
//! (`bvh::max_refs`). A 16 MiB budget holds blocks of up to 29,995
//! triangles. Whatever the budget, a block holds at most 716,975 triangles,
//! so that the SBVH's largest buffer fits one 128 MiB binding. The estimate
//! is an upper bound: the build charges what it really allocates to the
//! same budget and fails, rather than overrun it.

use super::morton;
use super::sbvh::{self, SbvhOptions};
use crate::error::Result;
use crate::gpu::shaders::{self, blocks};
use crate::gpu::{GpuBuffer, GpuContext, scan};

/// Bytes of a block's working set that do not grow with it (the SBVH's
/// parameters and counters, and room for the duplicates a small block may
/// hold past its split budget's multiple), beside the readback staging
/// buffer.
const FIXED_BYTES: u64 = 128 << 10;
const _: () = assert!(sbvh::GPU_FIXED_BYTES <= FIXED_BYTES);

/// The storage binding every block's SBVH must fit, whatever the adapter.
const BINDING_BYTES: u64 = 128 << 20;

/// GPU bytes of building one block, as a function of its triangle count
/// (see the module doc): `fixed_bytes + staging(budget) + n ×
/// bytes_per_triangle`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkingSet {
    pub fixed_bytes: u64,
    pub bytes_per_triangle: u64,
    /// Most triangles a block may hold whatever the budget: the SBVH's
    /// largest buffer (a 144 B decision per reference, 1.3 references a
    /// triangle) must fit one 128 MiB storage binding, WebGPU's default
    /// and lavapipe's limit. The same on every backend, so blockings stay
    /// comparable.
    pub max_triangles: u64,
}

impl Default for WorkingSet {
    /// The working set of the default SBVH options.
    fn default() -> Self {
        WorkingSet::of_sbvh(&SbvhOptions::default())
    }
}

impl WorkingSet {
    /// The working set of `sbvh::build_gpu` with `opt`, from the SBVH's
    /// own declaration of its buffers.
    pub fn of_sbvh(opt: &SbvhOptions) -> WorkingSet {
        WorkingSet {
            fixed_bytes: FIXED_BYTES,
            bytes_per_triangle: sbvh::gpu_bytes_per_triangle(opt),
            max_triangles: sbvh::max_block_triangles(BINDING_BYTES, opt),
        }
    }
    /// Estimated bytes of building a block of `triangles` under `budget`.
    pub fn bytes(&self, triangles: u64, budget: u64) -> u64 {
        (self.fixed_bytes.saturating_add(crate::gpu::staging_bytes_for(budget)))
            .saturating_add(self.bytes_per_triangle.saturating_mul(triangles))
    }
    /// Most triangles a block may hold within `budget` bytes (at least 1).
    pub fn capacity(&self, budget: u64) -> u64 {
        let fixed = self.fixed_bytes.saturating_add(crate::gpu::staging_bytes_for(budget));
        (budget.saturating_sub(fixed) / self.bytes_per_triangle.max(1)).clamp(1, self.max_triangles.max(1))
    }
}

/// A block: a run of the Morton-sorted triangles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Block {
    pub start: u64,
    pub len: u64,
}

/// A boundary in sorted order: a block starts at `start`, and the keys at
/// `start - 1` and `start` share a prefix of `prefix` bits.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Boundary {
    pub start: u32,
    pub prefix: u32,
}
const _: () = assert!(std::mem::size_of::<Boundary>() == 8);

/// The blocking of a scene.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Blocking {
    /// The level chosen (prefix bits of the finest cells used).
    pub level: u32,
    /// Blocks at that level before merging.
    pub blocks_at_level: u64,
    /// Cells of equal codes split by count because they exceeded the budget.
    pub forced_splits: u64,
    /// Large triangles ([`morton::LARGE_BIT`]): the last `large` in sorted
    /// order, blocked apart from the others.
    pub large: u64,
    pub blocks: Vec<Block>,
}

/// Length of the common prefix of two 63-bit codes; 63 when equal.
pub fn prefix63(a: u64, b: u64) -> u32 {
    let x = a ^ b;
    if x == 0 { 63 } else { x.leading_zeros() - 1 }
}

/// Where the levels and boundaries come from: the GPU or its CPU twin.
pub trait BoundarySource {
    /// Number of adjacent pairs split at each prefix length 0..=63.
    fn histogram(&mut self) -> Result<[u64; 64]>;
    /// Every boundary whose prefix is below `level`, in order.
    fn boundaries(&mut self, level: u32) -> Result<Vec<Boundary>>;
}

/// CPU twin over sorted keys.
pub struct CpuBoundaries<'a>(pub &'a [u64]);

impl BoundarySource for CpuBoundaries<'_> {
    fn histogram(&mut self) -> Result<[u64; 64]> {
        let mut h = [0u64; 64];
        for w in self.0.windows(2) {
            h[prefix63(w[0], w[1]) as usize] += 1;
        }
        Ok(h)
    }
    fn boundaries(&mut self, level: u32) -> Result<Vec<Boundary>> {
        Ok(self
            .0
            .windows(2)
            .enumerate()
            .filter_map(|(i, w)| {
                let p = prefix63(w[0], w[1]);
                (p < level).then_some(Boundary { start: i as u32 + 1, prefix: p })
            })
            .collect())
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) n: u32,
    pub(crate) level: u32,
    pub(crate) base: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<Params>() == 16);

/// GPU stage over sorted keys held on the host, uploaded a chunk at a time
/// within the budget and one binding.
pub struct GpuBoundaries<'a> {
    pub ctx: &'a GpuContext,
    pub keys: &'a [u64],
}

/// The stage's label in progress, budget and GPU error messages.
pub(crate) const STAGE: &str = "blocking";

/// Prefix lengths 0..=63: the level histogram's counters.
const LEVELS: u64 = 64;

/// Bytes a pair of a chunk costs: its key, level and offset, and a
/// boundary (worst case); 2 more as a margin.
const PAIR_BYTES: u64 = (size_of::<u64>() + 2 * size_of::<u32>() + size_of::<Boundary>() + 2) as u64;

/// Bytes a chunk keeps free beside the staging buffer: its parameters,
/// histogram, placeholders and the scan's scratch.
const CHUNK_SPARE_BYTES: u64 = 64 << 10;

/// Bytes of a buffer bound in a slot its entry does not use.
const UNUSED_BYTES: u64 = crate::gpu::UNUSED_SLOT_BYTES;

impl GpuBoundaries<'_> {
    /// Pairs per chunk: keys, levels, offsets and boundaries each stay
    /// within one binding and the budget.
    fn chunk_pairs(&self) -> u64 {
        let ctx = self.ctx;
        let free = ctx.budget().available().saturating_sub(ctx.staging_bytes() + CHUNK_SPARE_BYTES);
        (free / PAIR_BYTES).min(ctx.max_binding_bytes() / size_of::<u64>() as u64 - 1).max(1)
    }

    /// Runs `split_levels` over each chunk and hands `f` the result.
    fn for_each_chunk(&self, level: u32, f: &mut dyn FnMut(ChunkLevels<'_>) -> Result<()>) -> Result<()> {
        let ctx = self.ctx;
        let k = ctx.kernel(shaders::BLOCKS)?;
        let pairs = (self.keys.len() as u64).saturating_sub(1);
        let per = self.chunk_pairs();
        let mut base = 0u64;
        while base < pairs {
            let n = per.min(pairs - base);
            let keys =
                ctx.upload(STAGE, bytemuck::cast_slice(&self.keys[base as usize..(base + n + 1) as usize]))?;
            let split = ctx.buffer_for::<u32>(STAGE, n)?;
            let hist = ctx.buffer_for::<u32>(STAGE, LEVELS)?;
            ctx.write(STAGE, &hist, 0, bytemuck::bytes_of(&[0u32; LEVELS as usize]))?;
            let params = ctx.uniform(STAGE, &Params { n: n as u32, level, base: base as u32, _pad: 0 })?;
            // Slots this entry does not use get their own small buffers:
            // a buffer bound writable twice in one dispatch is an alias.
            let (unused_a, unused_b) = (ctx.buffer(STAGE, UNUSED_BYTES)?, ctx.buffer(STAGE, UNUSED_BYTES)?);
            let mut enc = ctx.encoder();
            let bufs = [&params, &keys, &split, &hist, &unused_a, &unused_b];
            ctx.dispatch(&mut enc, &k, blocks::SPLIT_LEVELS, &bufs, GpuContext::groups(n, 256))?;
            ctx.run(STAGE, enc)?;
            let hist = ctx.read_value::<[u32; LEVELS as usize]>(STAGE, &hist, 0)?;
            f(ChunkLevels { keys: &keys, split: &split, base, n, hist })?;
            base += n;
        }
        Ok(())
    }
}

/// One chunk's keys and prefix lengths on the GPU, with their histogram.
struct ChunkLevels<'a> {
    keys: &'a GpuBuffer,
    split: &'a GpuBuffer,
    /// Index of the chunk's first key.
    base: u64,
    /// Pairs in the chunk.
    n: u64,
    hist: [u32; LEVELS as usize],
}

impl BoundarySource for GpuBoundaries<'_> {
    fn histogram(&mut self) -> Result<[u64; 64]> {
        let mut total = [0u64; 64];
        self.for_each_chunk(0, &mut |c| {
            for (t, c) in total.iter_mut().zip(c.hist) {
                *t += c as u64;
            }
            Ok(())
        })?;
        Ok(total)
    }

    fn boundaries(&mut self, level: u32) -> Result<Vec<Boundary>> {
        let ctx = self.ctx;
        let k = ctx.kernel(shaders::BLOCKS)?;
        let mut out = Vec::new();
        self.for_each_chunk(level, &mut |c| {
            let ChunkLevels { keys, split, base, n, hist } = c;
            let count: u64 = hist[..level as usize].iter().map(|&c| c as u64).sum();
            if count == 0 {
                return Ok(());
            }
            let offsets = ctx.buffer_for::<u32>(STAGE, n)?;
            let found = ctx.buffer_for::<Boundary>(STAGE, count)?;
            let params = ctx.uniform(STAGE, &Params { n: n as u32, level, base: base as u32, _pad: 0 })?;
            // In the level histogram's slot, which these entries do not use.
            let unused = ctx.buffer_for::<u32>(STAGE, LEVELS)?;
            let mut keep = Vec::new();
            let mut enc = ctx.encoder();
            let groups = GpuContext::groups(n, 256);
            let bufs = [&params, keys, split, &unused, &offsets, &found];
            ctx.dispatch(&mut enc, &k, blocks::FLAG, &bufs, groups)?;
            scan::record(ctx, &mut enc, &offsets, n, &mut keep)?;
            ctx.dispatch(&mut enc, &k, blocks::COMPACT, &bufs, groups)?;
            ctx.run(STAGE, enc)?;
            out.extend(ctx.read_pod::<Boundary>(STAGE, &found, count as usize)?);
            Ok(())
        })?;
        Ok(out)
    }
}

/// Block sizes at `level` from a boundary list that holds at least every
/// boundary below `level`.
fn starts_at(boundaries: &[Boundary], level: u32) -> impl Iterator<Item = u64> + '_ {
    std::iter::once(0).chain(boundaries.iter().filter(move |b| b.prefix < level).map(|b| b.start as u64))
}

fn fits(n: u64, boundaries: &[Boundary], level: u32, cap: u64) -> bool {
    let mut prev = 0;
    for s in starts_at(boundaries, level).skip(1) {
        if s - prev > cap {
            return false;
        }
        prev = s;
    }
    n - prev <= cap
}

/// CPU twin of the stage: cuts the sorted `keys` into blocks of at most
/// `cap` triangles, the large triangles apart.
pub fn cpu(keys: &[u64], cap: u64) -> Result<Blocking> {
    plan_apart(keys, cap, &mut |part| plan(part.len() as u64, &mut CpuBoundaries(part), cap))
}

/// GPU stage: the same blocking, its levels and boundaries from
/// `shaders/blocks.wgsl`.
pub fn gpu(ctx: &GpuContext, keys: &[u64], cap: u64) -> Result<Blocking> {
    plan_apart(keys, cap, &mut |part| plan(part.len() as u64, &mut GpuBoundaries { ctx, keys: part }, cap))
}

/// Blocks the small triangles' keys and the large ones' (module doc) with
/// `plan_part` each, the large ones' blocks after the others. The level
/// reported is the finer of the two. A scene that fits one block stays
/// one: apart, the large triangles would only add a block over the whole
/// scene (`architecture:60000` at 64 MiB: SAH 34.76 in one block, 36.18
/// in two).
fn plan_apart(
    keys: &[u64],
    cap: u64,
    plan_part: &mut dyn FnMut(&[u64]) -> Result<Blocking>,
) -> Result<Blocking> {
    let split = keys.partition_point(|&k| k & morton::LARGE_BIT == 0);
    if split == keys.len() {
        return plan_part(keys);
    }
    if keys.len() as u64 <= cap.max(1) {
        // What `plan` gives a scene that fits, without running the passes
        // over keys whose flag differs (their 63-bit prefixes are not).
        let blocks = vec![Block { start: 0, len: keys.len() as u64 }];
        return Ok(Blocking { level: 0, blocks_at_level: 1, forced_splits: 0, large: 0, blocks });
    }
    let small = plan_part(&keys[..split])?;
    let large = plan_part(&keys[split..])?;
    let mut blocks = small.blocks;
    blocks.extend(large.blocks.iter().map(|b| Block { start: b.start + split as u64, len: b.len }));
    Ok(Blocking {
        level: small.level.max(large.level),
        blocks_at_level: small.blocks_at_level + large.blocks_at_level,
        forced_splits: small.forced_splits + large.forced_splits,
        large: (keys.len() - split) as u64,
        blocks,
    })
}

/// Cuts `n` sorted triangles into blocks of at most `cap` triangles.
pub fn plan(n: u64, src: &mut dyn BoundarySource, cap: u64) -> Result<Blocking> {
    let cap = cap.max(1);
    if n == 0 {
        return Ok(Blocking { level: 0, blocks_at_level: 0, forced_splits: 0, large: 0, blocks: Vec::new() });
    }
    let hist = src.histogram()?;
    let below = |h: u32| hist[..h as usize].iter().sum::<u64>();
    let max_records = (n / 16).max(4096);
    let first = (0..=63u32).rev().find(|&h| below(h) <= max_records).unwrap_or(0);
    // Too few blocks at `first` to possibly fit: go straight to every boundary.
    let mut top = if (below(first) + 1).saturating_mul(cap) < n { 63 } else { first };
    let mut list = src.boundaries(top)?;
    let level = loop {
        if fits(n, &list, top, cap) {
            let (mut lo, mut hi) = (0u32, top);
            while lo < hi {
                let mid = (lo + hi) / 2;
                if fits(n, &list, mid, cap) { hi = mid } else { lo = mid + 1 }
            }
            break lo;
        }
        if top == 63 {
            break 63;
        }
        top = 63;
        list = src.boundaries(63)?;
    };
    list.retain(|b| b.prefix < level);
    let mut starts: Vec<u64> = starts_at(&list, level).collect();
    let blocks_at_level = starts.len() as u64;
    starts.push(n);
    let prefix: Vec<u32> = std::iter::once(0).chain(list.iter().map(|b| b.prefix)).collect();
    let mut cells = Vec::new();
    let mut forced = 0;
    cut(&starts, &prefix, 0, starts.len() - 1, cap, &mut cells, &mut forced);
    Ok(Blocking { level, blocks_at_level, forced_splits: forced, large: 0, blocks: merge_small(cells, cap) })
}

/// Top-down: the cell over fine blocks a..b becomes one block if it fits,
/// else it splits at its coarsest internal boundaries.
fn cut(starts: &[u64], prefix: &[u32], a: usize, b: usize, cap: u64, out: &mut Vec<Block>, forced: &mut u64) {
    let len = starts[b] - starts[a];
    if len <= cap {
        out.push(Block { start: starts[a], len });
        return;
    }
    if b - a == 1 {
        // Equal codes over budget: equal runs by count.
        *forced += 1;
        let pieces = len.div_ceil(cap);
        for p in 0..pieces {
            let s = starts[a] + len * p / pieces;
            let e = starts[a] + len * (p + 1) / pieces;
            out.push(Block { start: s, len: e - s });
        }
        return;
    }
    let m = (a + 1..b).map(|j| prefix[j]).min().expect("two or more fine blocks");
    let mut s = a;
    for j in a + 1..b {
        if prefix[j] == m {
            cut(starts, prefix, s, j, cap, out, forced);
            s = j;
        }
    }
    cut(starts, prefix, s, b, cap, out, forced);
}

/// Merges a block smaller than a quarter of `cap` into its neighbour when
/// the union fits.
fn merge_small(blocks: Vec<Block>, cap: u64) -> Vec<Block> {
    let small = cap / 4;
    let mut out: Vec<Block> = Vec::with_capacity(blocks.len());
    for b in blocks {
        if let Some(last) = out.last_mut()
            && last.len + b.len <= cap
            && (last.len < small || b.len < small)
        {
            last.len += b.len;
            continue;
        }
        out.push(b);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan_cpu(keys: &[u64], cap: u64) -> Blocking {
        plan(keys.len() as u64, &mut CpuBoundaries(keys), cap).unwrap()
    }

    #[test]
    fn prefix_lengths() {
        assert_eq!(prefix63(0, 0), 63);
        assert_eq!(prefix63(0, 1 << 62), 0);
        assert_eq!(prefix63(0, 1), 62);
        assert_eq!(prefix63(5 << 40, 5 << 40 | 1 << 39), 23);
    }

    #[test]
    fn blocks_respect_capacity_and_cover_everything() {
        let mut keys: Vec<u64> = (0..50_000u64).map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 1).collect();
        keys.sort_unstable();
        for cap in [1, 7, 100, 4096, 49_999, 50_000, 1 << 30] {
            let b = plan_cpu(&keys, cap);
            assert_eq!(b.blocks.iter().map(|b| b.len).sum::<u64>(), 50_000);
            assert!(b.blocks.iter().all(|x| x.len <= cap && x.len > 0));
            assert!(b.blocks.windows(2).all(|w| w[0].start + w[0].len == w[1].start));
            if cap >= 50_000 {
                assert_eq!(b.blocks.len(), 1);
                assert_eq!(b.level, 0);
            }
        }
    }

    #[test]
    fn level_is_the_smallest_that_fits() {
        // Two far clusters of 10 keys each: level 1 separates them.
        let keys: Vec<u64> = (0..10).chain((0..10).map(|i| (1 << 62) + i)).collect();
        let b = plan_cpu(&keys, 10);
        assert_eq!(b.level, 1);
        assert_eq!(b.blocks, vec![Block { start: 0, len: 10 }, Block { start: 10, len: 10 }]);
    }

    #[test]
    fn equal_keys_are_split_by_count() {
        let keys = vec![42u64; 1000];
        let b = plan_cpu(&keys, 300);
        assert_eq!(b.forced_splits, 1);
        assert_eq!(b.blocks.iter().map(|b| b.len).collect::<Vec<_>>(), vec![250; 4]);
    }

    #[test]
    fn large_triangles_are_blocked_apart() {
        // Keys 0..90 and, large, 10 keys between them in code order: the
        // ten form a block of their own, last, when all 100 do not fit one.
        let mut keys: Vec<u64> = (0..90).collect();
        keys.extend((0..10u64).map(|i| morton::LARGE_BIT | (i * 9)));
        let b = cpu(&keys, 99).unwrap();
        assert_eq!(b.blocks, vec![Block { start: 0, len: 90 }, Block { start: 90, len: 10 }]);
        assert_eq!(b.large, 10);
        // A scene that fits one block stays one.
        let b = cpu(&keys, 100).unwrap();
        assert_eq!((b.blocks, b.large), (vec![Block { start: 0, len: 100 }], 0));
        // Each part cut by its own prefixes, at most `cap` a block.
        let b = cpu(&keys, 8).unwrap();
        assert!(b.blocks.iter().all(|x| x.len <= 8 && (x.start + x.len <= 90 || x.start >= 90)));
        assert_eq!(b.blocks.iter().map(|x| x.len).sum::<u64>(), 100);
        // All large: one part, as without the flag.
        let all: Vec<u64> = keys[90..].to_vec();
        let unflagged: Vec<u64> = all.iter().map(|k| k & !morton::LARGE_BIT).collect();
        assert_eq!(cpu(&all, 3).unwrap().blocks, cpu(&unflagged, 3).unwrap().blocks);
        assert_eq!(cpu(&unflagged, 3).unwrap().large, 0);
    }

    #[test]
    fn small_cells_merge_within_capacity() {
        // One dense cell and many single far keys: the singles merge.
        let mut keys: Vec<u64> = (0..90).collect();
        keys.extend((1..=20u64).map(|i| i << 57));
        let b = plan_cpu(&keys, 100);
        assert!(b.blocks.len() < b.blocks_at_level as usize);
        assert!(b.blocks.iter().all(|x| x.len <= 100));
    }

    #[test]
    fn working_set_capacity() {
        let w = WorkingSet::default();
        assert_eq!(w.capacity(16 << 20), 29_995);
        assert!(w.bytes(29_995, 16 << 20) <= 16 << 20);
        assert!(w.bytes(29_996, 16 << 20) > 16 << 20);
        assert_eq!((w.fixed_bytes, w.bytes_per_triangle), (128 << 10, 520));
        // The estimate covers what the SBVH really allocates, at any size.
        let o = SbvhOptions::default();
        for n in (0..=w.max_triangles).step_by(997).chain([29_995, w.max_triangles]) {
            assert!(
                sbvh::gpu_bytes(n, &o) + crate::gpu::staging_bytes_for(16 << 20) <= w.bytes(n, 16 << 20),
                "n = {n}"
            );
        }
        // Large budgets: blocks stop where the SBVH's buffers reach one binding.
        let big = w.capacity(4 << 30);
        assert_eq!(big, w.max_triangles);
        assert!(big as f64 * 1.3 * 144.0 <= (128u64 << 20) as f64);
        assert!((big + 1) as f64 * 1.3 * 144.0 > (128u64 << 20) as f64 - 144.0);
    }
}
