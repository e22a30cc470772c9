//! Stable radix sort of (64-bit key, u32 value) pairs on the GPU
//! (`shaders/sort.wgsl`), its CPU twin, and the host k-way merge of sorted
//! segments.
//!
//! Keys are 63-bit Morton codes and values triangle ids, ascending in input
//! order; a stable sort by key is therefore the unique order by
//! (key, id), and so is a merge of stably sorted consecutive segments that
//! breaks ties by id. GPU and CPU results are bit-identical.
//!
//! The GPU pass is LSD over 8-bit digits: per 2048-element tile a digit
//! histogram, one exclusive scan over all (digit, tile) counts, then a
//! scatter whose in-tile ranks come from per-digit bit masks, so no
//! subgroup operations are needed and the order never depends on thread
//! timing.

use super::{GpuBuffer, GpuContext, scan};
use crate::error::Result;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Elements per tile (one workgroup): 256 threads x 8 rounds.
pub const TILE: u64 = 2048;
/// Key bits the sort orders by.
pub const KEY_BITS: u32 = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) n: u32,
    pub(crate) shift: u32,
    pub(crate) tiles: u32,
    pub(crate) _pad: u32,
}
const _: () = assert!(std::mem::size_of::<Params>() == 16);

/// GPU bytes a sort of `n` pairs holds at its peak, input included.
pub fn footprint(n: u64) -> u64 {
    let tiles = n.div_ceil(TILE).max(1);
    2 * (n * 12) + tiles * 256 * 4 + scan::scratch_bytes(tiles * 256) + 16 * 8 + 64
}

/// Most pairs one GPU segment may hold: its [`footprint`] fits in `room`
/// bytes and its keys in one binding of `max_binding` bytes.
pub fn segment_capacity(room: u64, max_binding: u64) -> u64 {
    let mut n = (room / 25).min(max_binding / 8);
    while n > TILE && footprint(n) > room {
        n -= TILE;
    }
    n.max(1)
}

/// Sorts the first `n` pairs of `keys`/`vals` on the GPU. Returns the
/// buffers holding the sorted pairs (the inputs or their twins).
pub(crate) fn record_sort(
    ctx: &GpuContext,
    keys: GpuBuffer,
    vals: GpuBuffer,
    n: u64,
) -> Result<(GpuBuffer, GpuBuffer)> {
    record_sort_bits(ctx, keys, vals, n, 0..KEY_BITS)
}

/// [`record_sort`] by the key bits in `bits` only (whole 8-bit digits
/// covering them): stable, so keys already ordered by the lower bits come
/// out ordered by all of them in fewer passes.
pub(crate) fn record_sort_bits(
    ctx: &GpuContext,
    keys: GpuBuffer,
    vals: GpuBuffer,
    n: u64,
    bits: std::ops::Range<u32>,
) -> Result<(GpuBuffer, GpuBuffer)> {
    if n <= 1 || bits.is_empty() {
        return Ok((keys, vals));
    }
    let k = ctx.kernel("sort")?;
    let tiles = n.div_ceil(TILE);
    let mut a = (keys, vals);
    let mut b = (ctx.buffer("sort", n * 8)?, ctx.buffer("sort", n * 4)?);
    let hist = ctx.buffer("sort", tiles * 256 * 4)?;
    let mut keep = Vec::new();
    let mut enc = ctx.encoder();
    for pass in bits.start / 8..bits.end.min(KEY_BITS).div_ceil(8) {
        let params =
            ctx.uniform("sort", &Params { n: n as u32, shift: pass * 8, tiles: tiles as u32, _pad: 0 })?;
        ctx.dispatch(&mut enc, &k, "histogram", &[&params, &a.0, &a.1, &b.0, &b.1, &hist], tiles as u32)?;
        scan::record(ctx, &mut enc, &hist, tiles * 256, &mut keep)?;
        ctx.dispatch(&mut enc, &k, "scatter", &[&params, &a.0, &a.1, &b.0, &b.1, &hist], tiles as u32)?;
        keep.push(params);
        std::mem::swap(&mut a, &mut b);
    }
    ctx.run("sort", enc)?;
    Ok(a)
}

/// Sorts pairs on the GPU in one segment and reads them back.
pub fn gpu(ctx: &GpuContext, keys: &[u64], vals: &[u32]) -> Result<(Vec<u64>, Vec<u32>)> {
    let n = keys.len();
    let kb = ctx.upload("sort", bytemuck::cast_slice(keys))?;
    let vb = ctx.upload("sort", bytemuck::cast_slice(vals))?;
    let (kb, vb) = record_sort(ctx, kb, vb, n as u64)?;
    Ok((ctx.read_pod("sort", &kb, n)?, ctx.read_pod("sort", &vb, n)?))
}

/// Sorts any number of pairs: segments that fit the budget and one binding
/// are sorted on the GPU, read back and merged on the host.
pub fn gpu_segmented(ctx: &GpuContext, keys: &[u64], vals: &[u32]) -> Result<(Vec<u64>, Vec<u32>)> {
    // Room for a segment: the budget less readback staging and the two
    // upload buffers (which record_sort takes over as its inputs).
    let room = ctx.budget().available().saturating_sub(ctx.staging_bytes() + (64 << 10));
    let per = segment_capacity(room, ctx.max_binding_bytes()) as usize;
    let mut segments = Vec::with_capacity(keys.len().div_ceil(per.max(1)));
    for (k, v) in keys.chunks(per).zip(vals.chunks(per)) {
        segments.push(gpu(ctx, k, v)?);
    }
    Ok(if segments.is_empty() { (Vec::new(), Vec::new()) } else { merge(segments) })
}

/// CPU twin: the same LSD passes (a pass whose digit is equal for every
/// key is skipped; that changes no output).
pub fn cpu(keys: &mut Vec<u64>, vals: &mut Vec<u32>) {
    let n = keys.len();
    let mut k2 = vec![0u64; n];
    let mut v2 = vec![0u32; n];
    for pass in 0..KEY_BITS / 8 {
        let shift = pass * 8;
        let mut count = [0usize; 256];
        for &k in keys.iter() {
            count[((k >> shift) & 255) as usize] += 1;
        }
        if count.contains(&n) {
            continue;
        }
        let mut offset = [0usize; 256];
        let mut acc = 0;
        for d in 0..256 {
            offset[d] = acc;
            acc += count[d];
        }
        for i in 0..n {
            let d = ((keys[i] >> shift) & 255) as usize;
            k2[offset[d]] = keys[i];
            v2[offset[d]] = vals[i];
            offset[d] += 1;
        }
        std::mem::swap(keys, &mut k2);
        std::mem::swap(vals, &mut v2);
    }
}

/// Merges sorted segments into one sorted sequence, ties broken by value
/// (triangle id). The paper's "merge between segments", on the host.
pub fn merge(segments: Vec<(Vec<u64>, Vec<u32>)>) -> (Vec<u64>, Vec<u32>) {
    if segments.len() == 1 {
        return segments.into_iter().next().expect("one segment");
    }
    let total: usize = segments.iter().map(|s| s.0.len()).sum();
    let mut keys = Vec::with_capacity(total);
    let mut vals = Vec::with_capacity(total);
    let mut heap = BinaryHeap::with_capacity(segments.len());
    let mut pos = vec![0usize; segments.len()];
    for (s, seg) in segments.iter().enumerate() {
        if !seg.0.is_empty() {
            heap.push(Reverse((seg.0[0], seg.1[0], s)));
        }
    }
    while let Some(Reverse((k, v, s))) = heap.pop() {
        keys.push(k);
        vals.push(v);
        pos[s] += 1;
        let seg = &segments[s];
        // Take the run of this segment that stays below the next head.
        let limit = heap.peek().map(|Reverse((k, v, _))| (*k, *v));
        while pos[s] < seg.0.len() {
            let next = (seg.0[pos[s]], seg.1[pos[s]]);
            if limit.is_some_and(|l| next > l) {
                break;
            }
            keys.push(next.0);
            vals.push(next.1);
            pos[s] += 1;
        }
        if pos[s] < seg.0.len() {
            heap.push(Reverse((seg.0[pos[s]], seg.1[pos[s]], s)));
        }
    }
    (keys, vals)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_sort_is_stable_and_merge_equals_whole_sort() {
        let n = 100_000u32;
        let keys: Vec<u64> =
            (0..n as u64).map(|i| (i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 50) << 7).collect();
        let vals: Vec<u32> = (0..n).collect();
        let (mut k, mut v) = (keys.clone(), vals.clone());
        cpu(&mut k, &mut v);
        let mut pairs: Vec<(u64, u32)> = keys.iter().copied().zip(vals.iter().copied()).collect();
        pairs.sort_by_key(|p| p.0);
        assert!(k.iter().copied().zip(v.iter().copied()).eq(pairs.iter().copied()));
        let segs: Vec<(Vec<u64>, Vec<u32>)> = [0usize, 7, 30_000, 30_001, 99_000, 100_000]
            .windows(2)
            .map(|w| {
                let (mut a, mut b) = (keys[w[0]..w[1]].to_vec(), vals[w[0]..w[1]].to_vec());
                cpu(&mut a, &mut b);
                (a, b)
            })
            .collect();
        assert_eq!(merge(segs), (k, v));
    }
}
