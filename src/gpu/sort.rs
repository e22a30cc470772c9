//! Stable radix sort of (64-bit key, u32 value) pairs in one pair of GPU
//! buffers (`shaders/sort.wgsl`), and its CPU twin: a primitive shared by
//! the build's sort stage (`builder::sort`, which sorts segments within
//! the budget and merges them on the host), the top-level tree and the
//! tracer's ray sort.
//!
//! Keys are sorted stably, so for values ascending in input order (the
//! build's triangle ids) the result is the unique order by (key, value).
//! GPU and CPU results are bit-identical.
//!
//! The GPU pass is LSD over 8-bit digits: per 2048-element tile a digit
//! histogram, one exclusive scan over all (digit, tile) counts, then a
//! scatter whose in-tile ranks come from per-digit bit masks, so no
//! subgroup operations are needed and the order never depends on thread
//! timing.

use super::shaders::{self, sort};
use super::{GpuBuffer, GpuContext, bytes_of, scan};
use crate::error::Result;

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

/// Values of one 8-bit digit: each tile has a histogram count per value.
const DIGITS: u64 = 256;
/// Passes over a whole key, one uniform block of [`Params`] each.
const PASSES: u64 = (KEY_BITS / 8) as u64;
/// Bytes counted beside the buffers [`footprint`] names: a margin.
const MARGIN_BYTES: u64 = 64;

/// GPU bytes a sort of `n` pairs holds at its peak, input included: two
/// pairs of key (u64) and value (u32) buffers, the digit histograms and
/// their scan's scratch, and every pass's parameters.
pub fn footprint(n: u64) -> u64 {
    let tiles = n.div_ceil(TILE).max(1);
    let pairs = bytes_of::<u64>(n) + bytes_of::<u32>(n);
    2 * pairs
        + bytes_of::<u32>(tiles * DIGITS)
        + scan::scratch_bytes(tiles * DIGITS)
        + bytes_of::<Params>(PASSES)
        + MARGIN_BYTES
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
    let k = ctx.kernel(shaders::SORT)?;
    let tiles = n.div_ceil(TILE);
    let mut a = (keys, vals);
    let mut b = (ctx.buffer_for::<u64>("sort", n)?, ctx.buffer_for::<u32>("sort", n)?);
    let hist = ctx.buffer_for::<u32>("sort", tiles * DIGITS)?;
    let mut keep = Vec::new();
    let mut enc = ctx.encoder();
    for pass in bits.start / 8..bits.end.min(KEY_BITS).div_ceil(8) {
        let params =
            ctx.uniform("sort", &Params { n: n as u32, shift: pass * 8, tiles: tiles as u32, _pad: 0 })?;
        ctx.dispatch(&mut enc, &k, sort::HISTOGRAM, &[&params, &a.0, &a.1, &b.0, &b.1, &hist], tiles as u32)?;
        scan::record(ctx, &mut enc, &hist, tiles * DIGITS, &mut keep)?;
        ctx.dispatch(&mut enc, &k, sort::SCATTER, &[&params, &a.0, &a.1, &b.0, &b.1, &hist], tiles as u32)?;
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

/// CPU twin: the same LSD passes (a pass whose digit is equal for every
/// key is skipped; that changes no output). Each pass runs on rayon's pool
/// over one slice of the keys per thread: per-slice digit counts, offsets
/// in (digit, slice) order, and each slice scattered to its own offsets,
/// which is the serial stable pass's placement exactly.
pub fn cpu(keys: &mut Vec<u64>, vals: &mut Vec<u32>) {
    use rayon::prelude::*;
    let n = keys.len();
    let slices = if n < 1 << 16 { 1 } else { rayon::current_num_threads().max(1) };
    let per = n.div_ceil(slices).max(1);
    let mut k2 = vec![0u64; n];
    let mut v2 = vec![0u32; n];
    for pass in 0..KEY_BITS / 8 {
        let shift = pass * 8;
        let digit = move |k: u64| ((k >> shift) & 255) as usize;
        let counts: Vec<[usize; 256]> = keys
            .par_chunks(per)
            .map(|c| {
                let mut count = [0usize; 256];
                for &k in c {
                    count[digit(k)] += 1;
                }
                count
            })
            .collect();
        let mut total = [0usize; 256];
        for c in &counts {
            for d in 0..256 {
                total[d] += c[d];
            }
        }
        if total.contains(&n) {
            continue;
        }
        // Slice `s` writes digit `d` from offsets[s][d]: after every smaller
        // digit, and after this digit's keys in the slices before it.
        let mut offsets = vec![[0usize; 256]; counts.len()];
        let mut acc = 0;
        for d in 0..256 {
            for (s, c) in counts.iter().enumerate() {
                offsets[s][d] = acc;
                acc += c[d];
            }
        }
        let (kout, vout) = (SharedOut(k2.as_mut_ptr()), SharedOut(v2.as_mut_ptr()));
        keys.par_chunks(per).zip(vals.par_chunks(per)).zip(offsets).for_each(|((ks, vs), mut off)| {
            for (&k, &v) in ks.iter().zip(vs) {
                let d = digit(k);
                // SAFETY: the offsets give every (slice, digit) its own
                // range of 0..n, so each index is written by one slice once.
                unsafe {
                    kout.write(off[d], k);
                    vout.write(off[d], v);
                }
                off[d] += 1;
            }
        });
        std::mem::swap(keys, &mut k2);
        std::mem::swap(vals, &mut v2);
    }
}

/// An output array the radix pass's slices write at disjoint indices.
#[derive(Clone, Copy)]
struct SharedOut<T>(*mut T);
// SAFETY: only used by `cpu` above, whose slices write disjoint indices.
unsafe impl<T: Send> Send for SharedOut<T> {}
unsafe impl<T: Send> Sync for SharedOut<T> {}
impl<T> SharedOut<T> {
    /// # Safety
    /// `i` is in bounds and no other thread touches it during the pass.
    unsafe fn write(self, i: usize, v: T) {
        unsafe { self.0.add(i).write(v) }
    }
}
