//! Stage 1 (paper §2.1): bounds of the triangle centroids, which the Morton
//! codes are quantised in. GPU: `shaders/bounds.wgsl`; CPU twin below.
//! Min and max are exact and order-independent, so both agree bit for bit.

use crate::error::Result;
use crate::gpu::{GpuBuffer, GpuContext};
use crate::scene::{Triangle, TriangleSource};
use glam::Vec3;

/// An axis-aligned box. The empty box has `min = +MAX`, `max = -MAX`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: Vec3,
    pub max: Vec3,
}

impl Bounds {
    pub const EMPTY: Bounds = Bounds { min: Vec3::splat(f32::MAX), max: Vec3::splat(-f32::MAX) };
    pub fn is_empty(&self) -> bool {
        self.min.cmpgt(self.max).any()
    }
    pub fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }
    pub fn union(&self, o: &Bounds) -> Bounds {
        Bounds { min: self.min.min(o.min), max: self.max.max(o.max) }
    }
    /// The six floats as bits, for exact comparison.
    pub fn to_bits(&self) -> [u32; 6] {
        let (a, b) = (self.min.to_array(), self.max.to_array());
        [a[0], a[1], a[2], b[0], b[1], b[2]].map(f32::to_bits)
    }
}

/// The centroid mlbvh uses for a triangle: its AABB centre, clamped to
/// finite, with magnitudes below `f32::MIN_POSITIVE` flushed to +0 (a GPU
/// may flush denormals; this keeps both backends equal). Same arithmetic as
/// `centroid()` in `shaders/centroid.wgsl`.
pub fn centroid(t: &Triangle) -> Vec3 {
    let (a, b, c) = (t.vertex(0), t.vertex(1), t.vertex(2));
    let lo = a.min(b).min(c);
    let hi = a.max(b).max(c);
    let m = ((lo + hi) * 0.5).clamp(Vec3::splat(-f32::MAX), Vec3::splat(f32::MAX));
    Vec3::select(m.abs().cmplt(Vec3::splat(f32::MIN_POSITIVE)), Vec3::ZERO, m)
}

/// CPU twin: centroid bounds of every triangle of `source`.
pub fn cpu(source: &dyn TriangleSource) -> Result<Bounds> {
    let mut b = Bounds::EMPTY;
    source.for_each_chunk(&mut |chunk| {
        for t in chunk.triangles {
            b.grow(centroid(t));
        }
        Ok(())
    })?;
    Ok(b)
}

/// Workgroups of the `partial` pass per chunk; each grid-strides.
pub(crate) const GROUPS: u32 = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub(crate) count: u32,
    pub(crate) groups: u32,
    pub(crate) _pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<Params>() == 16);

/// GPU accumulator: the result buffer carries over between chunks.
pub(crate) struct GpuBounds {
    partials: GpuBuffer,
    result: GpuBuffer,
}

impl GpuBounds {
    pub(crate) const BYTES: u64 = GROUPS as u64 * 32 + 32;

    pub(crate) fn new(ctx: &GpuContext) -> Result<Self> {
        let partials = ctx.buffer("bounds", GROUPS as u64 * 32)?;
        let e = Bounds::EMPTY;
        let init: [f32; 8] = [e.min.x, e.min.y, e.min.z, 0.0, e.max.x, e.max.y, e.max.z, 0.0];
        let result = ctx.buffer("bounds", 32)?;
        ctx.write("bounds", &result, 0, bytemuck::cast_slice(&init))?;
        Ok(GpuBounds { partials, result })
    }

    /// Folds `count` triangles in `tris` into the running bounds.
    pub(crate) fn add(&self, ctx: &GpuContext, tris: &GpuBuffer, count: u64) -> Result<()> {
        if count == 0 {
            return Ok(());
        }
        let k = ctx.kernel("bounds")?;
        let params = ctx.uniform("bounds", &Params { count: count as u32, groups: GROUPS, _pad: [0; 2] })?;
        let mut enc = ctx.encoder();
        let bufs = [&params, tris, &self.partials, &self.result];
        ctx.dispatch(&mut enc, &k, "partial", &bufs, GROUPS)?;
        ctx.dispatch(&mut enc, &k, "finish", &bufs, 1)?;
        ctx.run("bounds", enc)
    }

    pub(crate) fn finish(self, ctx: &GpuContext) -> Result<Bounds> {
        let r: Vec<f32> = ctx.read_pod("bounds", &self.result, 8)?;
        Ok(Bounds { min: Vec3::new(r[0], r[1], r[2]), max: Vec3::new(r[4], r[5], r[6]) })
    }
}

/// GPU stage on host triangles (tests and tools): uploads in chunks of at
/// most one binding.
pub fn gpu(ctx: &GpuContext, source: &dyn TriangleSource) -> Result<Bounds> {
    let acc = GpuBounds::new(ctx)?;
    let per = (ctx.max_binding_bytes() / 36).max(1) as usize;
    source.for_each_chunk(&mut |chunk| {
        for part in chunk.triangles.chunks(per) {
            let buf = ctx.upload("bounds", bytemuck::cast_slice(part))?;
            acc.add(ctx, &buf, part.len() as u64)?;
        }
        Ok(())
    })?;
    acc.finish(ctx)
}
