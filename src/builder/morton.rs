//! Stage 2 (paper §2.1): Morton codes of triangle centroids.
//! GPU: `shaders/morton.wgsl`; CPU twin below, bit-identical.
//!
//! **Key width: 63 bits, 21 an axis.** The codes serve the blocking, whose
//! finest possible cut is one Morton cell. Scenes too large for one GPU
//! have a wide range of densities (a detailed statue in a city): 30-bit
//! codes give cells of 1/1024 of the scene's extent, which can easily hold
//! more triangles than a 16 MiB block; 21 bits an axis gives 1/2,097,152,
//! so a prefix cut can isolate any cluster but exact duplicates. The cost
//! is a 64-bit sort key (eight 8-bit radix passes instead of four).
//!
//! **Quantisation.** `q = clamp((c * pre - lo) * scale, 0, 2^21 - 1)`,
//! truncated, with `lo = min * pre` and `scale = 2^21 / extent` computed
//! once on the host (in f64, rounded to f32) and shared by both backends.
//! `pre` is 0.5 when an axis's extent overflows f32, so the difference
//! cannot overflow; a flat axis gets `scale = 0`. Written as `(a - b) * s`,
//! the expression leaves no room for an FMA contraction to change bits.
//!
//! **Large triangles: key bit 63.** A triangle whose box, clamped to the
//! centroid bounds and quantised the same way, spans at least
//! [`LARGE_CELLS`] cells (a quarter of the grid) on some axis gets the free
//! top bit set ([`LARGE_BIT`]): it sorts after every other triangle, in
//! Morton order among the large ones, and the blocking cuts there
//! ([`super::blocks`]), so no such triangle stretches a block of small
//! ones over a quarter of the scene. The SAH top level then places the
//! large triangles' blocks near its root. Measured on
//! `architecture:1000000` (CPU backend, SAH against obvhs `medium_build()`;
//! README, "Top level"): without the flag 1.075× at 4 MiB and 0.975× at
//! 64 MiB; with it 1.011× and 0.940× (180 triangles, the plaza's and the
//! roof's fans, in a block of their own). A quarter is the measured best:
//! at a half the flag takes 152 triangles (1.022×, 0.950×); at an eighth
//! it takes the 60k walls and slabs that span a floor, which then form
//! blocks spanning the building among themselves (1.117×, 1.013×). Scans
//! have no such triangle (5 dragons: none flagged, SAH unchanged).

use super::GpuPlan;
use super::bounds::centroid;
use super::sort::{OpenSegment, Segments};
use crate::bvh::Aabb;
use crate::error::Result;
use crate::gpu::shaders::{self, morton};
use crate::gpu::{GpuBuffer, GpuContext};
use crate::progress::Progress;
use crate::scene::{Triangle, TriangleSource};
use glam::Vec3;
use std::time::Instant;

/// Bits of a code per axis.
pub const AXIS_BITS: u32 = 21;
/// Bits of a code.
pub const CODE_BITS: u32 = 3 * AXIS_BITS;
/// The key bit that marks a large triangle (above the code's bits).
pub const LARGE_BIT: u64 = 1 << CODE_BITS;
/// A triangle whose quantised box spans at least this many cells on some
/// axis (a quarter of the grid) is large.
pub const LARGE_CELLS: u32 = 1 << (AXIS_BITS - 2);

/// Maps centroids to integer grid coordinates in the scene bounds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quantizer {
    pub pre: f32,
    pub lo: Vec3,
    /// The bounds' maximum times `pre`: triangle boxes are clamped to
    /// `lo..=hi` before they are quantised, so their extent stays finite.
    pub hi: Vec3,
    pub scale: Vec3,
}

impl Quantizer {
    pub fn new(b: &Aabb) -> Quantizer {
        if b.is_empty() {
            return Quantizer { pre: 1.0, lo: Vec3::ZERO, hi: Vec3::ZERO, scale: Vec3::ZERO };
        }
        let ext = |i: usize| b.max[i] as f64 - b.min[i] as f64;
        let pre = if (0..3).any(|i| ext(i) > f32::MAX as f64) { 0.5f32 } else { 1.0 };
        let lo = b.min * pre;
        let cells = (1u64 << AXIS_BITS) as f64;
        let scale = Vec3::from_array(std::array::from_fn(|i| {
            let e = (b.max[i] * pre) as f64 - lo[i] as f64;
            if e > 0.0 { (cells / e).min(f32::MAX as f64) as f32 } else { 0.0 }
        }));
        Quantizer { pre, lo, hi: b.max * pre, scale }
    }

    pub fn quantise(&self, c: Vec3) -> [u32; 3] {
        let max = ((1u32 << AXIS_BITS) - 1) as f32;
        let d = (c * self.pre - self.lo) * self.scale;
        d.to_array().map(|x| x.clamp(0.0, max) as u32)
    }

    /// The 63-bit code: bit b of x goes to 3b+2, of y to 3b+1, of z to 3b.
    pub fn code(&self, c: Vec3) -> u64 {
        let [x, y, z] = self.quantise(c);
        (spread(x) << 2) | (spread(y) << 1) | spread(z)
    }

    /// Whether `t` is large (module doc): its box, each corner clamped to
    /// the bounds and flushed as [`centroid`] flushes, spans at least
    /// [`LARGE_CELLS`] cells of the grid on some axis.
    pub fn is_large(&self, t: &Triangle) -> bool {
        let (a, b, c) = (t.vertex(0), t.vertex(1), t.vertex(2));
        let cell = |v: Vec3| {
            let m = (v * self.pre).clamp(self.lo, self.hi);
            let m = Vec3::select(m.abs().cmplt(Vec3::splat(f32::MIN_POSITIVE)), Vec3::ZERO, m);
            let max = ((1u32 << AXIS_BITS) - 1) as f32;
            ((m - self.lo) * self.scale).to_array().map(|x| x.clamp(0.0, max) as u32)
        };
        let (lo, hi) = (cell(a.min(b).min(c)), cell(a.max(b).max(c)));
        (0..3).any(|i| hi[i] - lo[i] >= LARGE_CELLS)
    }

    /// The sort key of `t`: its centroid's code, with [`LARGE_BIT`] set
    /// when it is large.
    ///
    /// ```
    /// use mlbvh::builder::morton::{LARGE_BIT, Quantizer};
    /// use mlbvh::{Triangle, bvh::Aabb}; use glam::Vec3;
    /// let q = Quantizer::new(&Aabb { min: Vec3::ZERO, max: Vec3::splat(10.0) });
    /// let small = Triangle { v: [[1.0, 1.0, 1.0], [1.5, 1.0, 1.0], [1.0, 1.5, 1.0]] };
    /// let long = Triangle { v: [[1.0, 1.0, 1.0], [9.0, 1.0, 1.0], [1.0, 1.5, 1.0]] };
    /// assert_eq!(q.key(&small) & LARGE_BIT, 0);
    /// assert_eq!(q.key(&long) & LARGE_BIT, LARGE_BIT);
    /// ```
    pub fn key(&self, t: &Triangle) -> u64 {
        self.code(centroid(t)) | if self.is_large(t) { LARGE_BIT } else { 0 }
    }
}

/// Spreads the low 21 bits of `v` to every third bit.
fn spread(v: u32) -> u64 {
    let mut x = (v as u64) & 0x1f_ffff;
    x = (x | x << 32) & 0x1f_0000_0000_ffff;
    x = (x | x << 16) & 0x1f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// CPU twin: (key, id) pairs of every triangle ([`Quantizer::key`]), in
/// input order.
pub fn cpu(source: &dyn TriangleSource, q: &Quantizer) -> Result<(Vec<u64>, Vec<u32>)> {
    let mut keys = Vec::with_capacity(source.len() as usize);
    let mut ids = Vec::with_capacity(source.len() as usize);
    source.for_each_chunk(&mut |chunk| {
        use rayon::prelude::*;
        keys.par_extend(chunk.triangles.par_iter().map(|t| q.key(t)));
        ids.extend_from_slice(chunk.ids);
        Ok(())
    })?;
    Ok((keys, ids))
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) count: u32,
    pub(crate) dst_offset: u32,
    pub(crate) pre: f32,
    pub(crate) _pad: u32,
    pub(crate) lo: [f32; 4],
    pub(crate) scale: [f32; 4],
    pub(crate) hi: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<Params>() == 64);

/// Triangles uploaded for [`record`]: `count` of them and their ids.
pub(crate) struct Uploaded<'a> {
    pub(crate) tris: &'a GpuBuffer,
    pub(crate) ids: &'a GpuBuffer,
    pub(crate) count: u64,
}

/// Records codes for the `src` triangles into `dst`'s keys and values
/// from element `dst.filled` on (`dst.room` must hold them).
pub(crate) fn record(
    ctx: &GpuContext,
    enc: &mut wgpu::CommandEncoder,
    q: &Quantizer,
    src: &Uploaded<'_>,
    dst: &OpenSegment<'_>,
    keep: &mut Vec<GpuBuffer>,
) -> Result<()> {
    let k = ctx.kernel(shaders::MORTON)?;
    let params = ctx.uniform(
        "morton",
        &Params {
            count: src.count as u32,
            dst_offset: dst.filled as u32,
            pre: q.pre,
            _pad: 0,
            lo: q.lo.extend(0.0).to_array(),
            scale: q.scale.extend(0.0).to_array(),
            hi: q.hi.extend(0.0).to_array(),
        },
    )?;
    let b = [&params, src.tris, src.ids, dst.keys, dst.vals];
    ctx.dispatch(enc, &k, morton::MAIN, &b, GpuContext::groups(src.count, 256))?;
    keep.push(params);
    Ok(())
}

/// GPU stage in the pipeline: codes for every triangle of `source`,
/// uploaded `plan.upload` triangles at a time and written straight into
/// the sort's open segment. Returns the seconds it took.
pub(crate) fn gpu_into(
    ctx: &GpuContext,
    source: &dyn TriangleSource,
    q: &Quantizer,
    plan: &GpuPlan,
    segments: &mut Segments<'_>,
    progress: &dyn Progress,
) -> Result<f64> {
    let total = source.len();
    let mut seconds = 0.0;
    let mut done = 0u64;
    progress.update("morton", 0, total);
    source.for_each_chunk(&mut |chunk| {
        let mut off = 0usize;
        while off < chunk.triangles.len() {
            let dst = segments.open()?;
            let take = (chunk.triangles.len() - off).min(dst.room as usize).min(plan.upload as usize);
            let t = Instant::now();
            let tb = ctx.upload("morton", bytemuck::cast_slice(&chunk.triangles[off..off + take]))?;
            let ib = ctx.upload("morton", bytemuck::cast_slice(&chunk.ids[off..off + take]))?;
            let mut keep = Vec::new();
            let mut enc = ctx.encoder();
            record(ctx, &mut enc, q, &Uploaded { tris: &tb, ids: &ib, count: take as u64 }, &dst, &mut keep)?;
            ctx.run("morton", enc)?;
            seconds += t.elapsed().as_secs_f64();
            off += take;
            done += take as u64;
            progress.update("morton", done, total);
            // A full segment is sorted here, while this piece's uploads
            // are still held: the plan counts them.
            segments.wrote(take as u64)?;
        }
        Ok(())
    })?;
    Ok(seconds)
}

/// GPU stage on host triangles (tests and tools): codes for every
/// triangle in input order, uploaded in chunks of at most one binding.
pub fn gpu(ctx: &GpuContext, source: &dyn TriangleSource, q: &Quantizer) -> Result<(Vec<u64>, Vec<u32>)> {
    let per = (ctx.max_binding_bytes() / size_of::<Triangle>() as u64).max(1) as usize;
    let mut keys = Vec::with_capacity(source.len() as usize);
    let mut ids = Vec::with_capacity(source.len() as usize);
    source.for_each_chunk(&mut |chunk| {
        for (t, i) in chunk.triangles.chunks(per).zip(chunk.ids.chunks(per)) {
            let n = t.len() as u64;
            let tb = ctx.upload("morton", bytemuck::cast_slice(t))?;
            let ib = ctx.upload("morton", bytemuck::cast_slice(i))?;
            let kb = ctx.buffer_for::<u64>("morton", n)?;
            let vb = ctx.buffer_for::<u32>("morton", n)?;
            let mut keep = Vec::new();
            let mut enc = ctx.encoder();
            // A segment of its own, filled from its start.
            let dst = OpenSegment { keys: &kb, vals: &vb, filled: 0, room: n };
            record(ctx, &mut enc, q, &Uploaded { tris: &tb, ids: &ib, count: n }, &dst, &mut keep)?;
            ctx.run("morton", enc)?;
            keys.extend(ctx.read_pod::<u64>("morton", &kb, t.len())?);
            ids.extend(ctx.read_pod::<u32>("morton", &vb, t.len())?);
        }
        Ok(())
    })?;
    Ok((keys, ids))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_matches_bit_by_bit_interleave() {
        let mut x = 0x1234_5678_9abc_def0u64;
        for _ in 0..10_000 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let v = (x >> 20) as u32 & 0x1f_ffff;
            let naive = (0..21).fold(0u64, |a, b| a | (((v >> b) & 1) as u64) << (3 * b));
            assert_eq!(spread(v), naive);
        }
    }

    #[test]
    fn codes_cover_the_grid_corners() {
        let b = Aabb { min: Vec3::ZERO, max: Vec3::ONE };
        let q = Quantizer::new(&b);
        assert_eq!(q.code(Vec3::ZERO), 0);
        assert_eq!(q.code(Vec3::ONE), (1u64 << CODE_BITS) - 1);
        assert_eq!(q.code(Vec3::new(1.0, 0.0, 0.0)), 0x4924_9249_2492_4924);
    }

    #[test]
    fn large_means_a_quarter_of_the_grid_on_some_axis() {
        let q = Quantizer::new(&Aabb { min: Vec3::ZERO, max: Vec3::new(1.0, 4.0, 1.0) });
        let tri = |a: [f32; 3], b: [f32; 3], c: [f32; 3]| Triangle { v: [a, b, c] };
        // A quarter of x, of y (4 long), a bit less; far outside, clamped.
        assert!(q.is_large(&tri([0.0; 3], [0.25, 0.0, 0.0], [0.0; 3])));
        assert!(q.is_large(&tri([0.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0; 3])));
        assert!(!q.is_large(&tri([0.0; 3], [0.2499, 0.0, 0.0], [0.0, 0.9, 0.2499])));
        assert!(!q.is_large(&tri([-1e30, 0.0, 0.0], [-0.1, 0.0, 0.0], [-1.0, 0.0, 0.0])));
        assert!(q.is_large(&tri([f32::MAX, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.1, 0.0])));
        let t = tri([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        assert_eq!(q.key(&t), q.code(centroid(&t)) | LARGE_BIT);
        assert_eq!(LARGE_BIT, 1 << 63);
        // The shader's copy of the threshold.
        let wgsl = include_str!("../../shaders/morton.wgsl");
        assert!(wgsl.contains(&format!("const LARGE_CELLS: u32 = {LARGE_CELLS}u;")));
    }

    #[test]
    fn overflowing_extent_uses_half_scale() {
        let b = Aabb { min: Vec3::splat(-3e38), max: Vec3::splat(3e38) };
        let q = Quantizer::new(&b);
        assert_eq!(q.pre, 0.5);
        assert!(q.scale.is_finite());
        assert_eq!(q.quantise(Vec3::splat(3e38)), [(1 << 21) - 1; 3]);
        assert_eq!(q.quantise(Vec3::ZERO), [1 << 20; 3]);
    }

    #[test]
    fn flat_and_empty_bounds_give_zero_scale() {
        let q = Quantizer::new(&Aabb { min: Vec3::ONE, max: Vec3::new(1.0, 2.0, 1.0) });
        assert_eq!(q.scale.x, 0.0);
        assert!(q.scale.y > 0.0);
        assert_eq!(Quantizer::new(&crate::builder::bounds::EMPTY).scale, Vec3::ZERO);
        assert_eq!(Quantizer::new(&Aabb::EMPTY).scale, Vec3::ZERO);
    }
}
