//! Stage 3 (paper §2.1, "sort in segments, merge between them"): the
//! (Morton code, triangle id) pairs in code order, within the GPU budget.
//!
//! Keys arrive in consecutive segments small enough that a segment's
//! whole radix sort ([`crate::gpu::sort`], `shaders/sort.wgsl`) fits the
//! budget and its keys one binding; each segment is sorted on the GPU and
//! read back, and the host merges the sorted segments ([`merge`]). Ids
//! ascend in input order and the radix sort is stable, so each segment
//! comes out in (key, id) order, and a merge that breaks ties by id gives
//! the unique (key, id) order of the whole: bit-identical to the CPU twin,
//! one radix sort of everything ([`cpu`]).
//!
//! In the pipeline the Morton stage writes its codes straight into the
//! open segment's buffers (`Segments`); [`gpu_segmented`] does the same
//! for keys held on the host (tests and tools).

use crate::error::Result;
use crate::gpu::sort::{self as radix, TILE, footprint};
use crate::gpu::{GpuBuffer, GpuContext};
use crate::progress::Progress;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::time::Instant;

/// CPU twin of the stage: one radix sort of every pair.
pub use crate::gpu::sort::cpu;

/// Bytes a pair is first guessed to take in a segment's sort: a little
/// over its two key and value buffers' 24 (see [`footprint`]), so the
/// search below starts near the answer.
const FIRST_GUESS_BYTES: u64 = 25;

/// Most pairs one GPU segment may hold: its [`footprint`] fits in `room`
/// bytes and its keys in one binding of `max_binding` bytes.
pub fn segment_capacity(room: u64, max_binding: u64) -> u64 {
    let mut n = (room / FIRST_GUESS_BYTES).min(max_binding / size_of::<u64>() as u64);
    while n > TILE && footprint(n) > room {
        n -= TILE;
    }
    n.max(1)
}

/// The pairs in (key, id) order, as the stage hands them on.
#[derive(Clone, Debug, Default)]
pub(crate) struct Sorted {
    pub keys: Vec<u64>,
    pub ids: Vec<u32>,
    /// Segments sorted (at least 1).
    pub segments: usize,
    /// GPU sorts, readback and the host merge.
    pub seconds: f64,
}

/// One segment being filled: its key and value buffers hold `len` pairs
/// once full.
struct Open {
    keys: GpuBuffer,
    vals: GpuBuffer,
    len: u64,
}

/// The open segment as its writer sees it ([`Segments::open`]): the
/// segment's key and value buffers, the pairs they hold and the pairs they
/// still take. The next pair goes to element `filled`.
pub(crate) struct OpenSegment<'s> {
    pub(crate) keys: &'s GpuBuffer,
    pub(crate) vals: &'s GpuBuffer,
    pub(crate) filled: u64,
    pub(crate) room: u64,
}

/// The GPU stage in the pipeline: `total` pairs arrive in order, written
/// by the caller into the open segment ([`Segments::open`]); a full
/// segment is sorted on the GPU and read back, and [`Segments::finish`]
/// merges them.
pub(crate) struct Segments<'a> {
    ctx: &'a GpuContext,
    /// Pairs a segment holds (the last may hold fewer).
    capacity: u64,
    total: u64,
    /// Pairs written so far.
    written: u64,
    open: Option<Open>,
    sorted: Vec<(Vec<u64>, Vec<u32>)>,
    seconds: f64,
    progress: &'a dyn Progress,
}

impl<'a> Segments<'a> {
    pub(crate) fn new(ctx: &'a GpuContext, capacity: u64, total: u64, progress: &'a dyn Progress) -> Self {
        Segments {
            ctx,
            capacity: capacity.max(1),
            total,
            written: 0,
            open: None,
            sorted: Vec::new(),
            seconds: 0.0,
            progress,
        }
    }

    /// The open segment, allocated when none is.
    pub(crate) fn open(&mut self) -> Result<OpenSegment<'_>> {
        if self.open.is_none() {
            let n = self.capacity.min(self.total - self.written);
            let (keys, vals) =
                (self.ctx.buffer_for::<u64>("sort", n)?, self.ctx.buffer_for::<u32>("sort", n)?);
            self.open = Some(Open { keys, vals, len: n });
        }
        let o = self.open.as_ref().expect("segment allocated");
        let filled = self.written % self.capacity;
        Ok(OpenSegment { keys: &o.keys, vals: &o.vals, filled, room: o.len - filled })
    }

    /// `n` more pairs were written into the open segment; a full segment
    /// is sorted and read back.
    pub(crate) fn wrote(&mut self, n: u64) -> Result<()> {
        let filled = self.written % self.capacity;
        self.written += n;
        if self.open.as_ref().is_some_and(|o| filled + n == o.len) {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        let ctx = self.ctx;
        if let Some(Open { keys, vals, len }) = self.open.take() {
            let t = Instant::now();
            let (kb, vb) = radix::record_sort(ctx, keys, vals, len)?;
            let keys = ctx.read_pod::<u64>("sort", &kb, len as usize)?;
            let vals = ctx.read_pod::<u32>("sort", &vb, len as usize)?;
            self.sorted.push((keys, vals));
            self.seconds += t.elapsed().as_secs_f64();
            self.progress.update("sort", self.sorted.iter().map(|s| s.0.len() as u64).sum(), self.total);
        }
        Ok(())
    }

    /// Sorts what is left open and merges every segment.
    pub(crate) fn finish(mut self) -> Result<Sorted> {
        self.flush()?;
        let t = Instant::now();
        let segments = self.sorted.len().max(1);
        let (keys, ids) = if self.sorted.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            merge(std::mem::take(&mut self.sorted))
        };
        Ok(Sorted { keys, ids, segments, seconds: self.seconds + t.elapsed().as_secs_f64() })
    }
}

/// Bytes [`gpu_segmented`] keeps free beside a segment's sort and the
/// readback staging: a margin.
const SEGMENTED_SPARE_BYTES: u64 = 64 << 10;

/// Sorts any number of pairs held on the host: segments that fit the
/// budget and one binding are sorted on the GPU, read back and merged on
/// the host (tests and tools).
pub fn gpu_segmented(ctx: &GpuContext, keys: &[u64], vals: &[u32]) -> Result<(Vec<u64>, Vec<u32>)> {
    // Room for a segment: the budget less readback staging and a margin
    // (the two uploads are the sort's inputs, counted in its footprint).
    let room = ctx.budget().available().saturating_sub(ctx.staging_bytes() + SEGMENTED_SPARE_BYTES);
    let per = segment_capacity(room, ctx.max_binding_bytes()) as usize;
    let mut segments = Vec::with_capacity(keys.len().div_ceil(per.max(1)));
    for (k, v) in keys.chunks(per).zip(vals.chunks(per)) {
        segments.push(radix::gpu(ctx, k, v)?);
    }
    Ok(if segments.is_empty() { (Vec::new(), Vec::new()) } else { merge(segments) })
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
