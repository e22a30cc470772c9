//! Stage 1 (paper §2.1): bounds of the triangle centroids, which the Morton
//! codes are quantised in. GPU: `shaders/bounds.wgsl`; CPU twin below.
//! Min and max are exact and order-independent, so both agree bit for bit.
//!
//! The box is a [`bvh::Aabb`](crate::bvh::Aabb), the crate's one box type.
//! The reductions start from [`EMPTY`] rather than `Aabb::EMPTY`: WGSL has
//! no infinity literal, so `bounds.wgsl` starts from `±F32_MAX`, and the
//! CPU twin does the same so that even an empty scene gives equal bits.

use super::GpuPlan;
use crate::bvh::Aabb;
use crate::error::Result;
use crate::gpu::shaders::{self, bounds};
use crate::gpu::{GpuBuffer, GpuContext, bytes_of};
use crate::progress::Progress;
use crate::scene::{Triangle, TriangleSource};
use glam::Vec3;

/// The empty box the centroid reductions start from: `min = +f32::MAX`,
/// `max = -f32::MAX` (see the module doc). Empty by [`Aabb::is_empty`].
pub const EMPTY: Aabb = Aabb { min: Vec3::splat(f32::MAX), max: Vec3::splat(-f32::MAX) };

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
pub fn cpu(source: &dyn TriangleSource) -> Result<Aabb> {
    let mut b = EMPTY;
    source.for_each_chunk(&mut |chunk| {
        use rayon::prelude::*;
        // Min and max are exact in any order: the fold may be split.
        b = chunk
            .triangles
            .par_iter()
            .fold(|| EMPTY, |b, t| b.grow(centroid(t)))
            .reduce(|| b, |x, y| x.union(y));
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

/// A box as `bounds.wgsl` and `top.wgsl` store one (`GpuBox` in
/// `shaders/layout.wgsl`): the corners in xyz, w unused (0).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GpuBox {
    pub(crate) min: [f32; 4],
    pub(crate) max: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<GpuBox>() == 32);

impl From<&Aabb> for GpuBox {
    fn from(b: &Aabb) -> GpuBox {
        GpuBox { min: b.min.extend(0.0).to_array(), max: b.max.extend(0.0).to_array() }
    }
}

impl From<GpuBox> for Aabb {
    fn from(b: GpuBox) -> Aabb {
        Aabb { min: Vec3::from_slice(&b.min[..3]), max: Vec3::from_slice(&b.max[..3]) }
    }
}

/// GPU bytes the stage holds beside its uploads: the accumulator's, a box
/// a workgroup and the running result.
pub(crate) const GPU_BYTES: u64 = bytes_of::<GpuBox>(GROUPS as u64 + 1);

/// GPU accumulator: the result buffer carries over between chunks.
struct GpuBounds {
    partials: GpuBuffer,
    result: GpuBuffer,
}

impl GpuBounds {
    fn new(ctx: &GpuContext) -> Result<Self> {
        // A box a workgroup, and the running result.
        let partials = ctx.buffer_for::<GpuBox>("bounds", GROUPS as u64)?;
        let result = ctx.buffer_for::<GpuBox>("bounds", 1)?;
        ctx.write("bounds", &result, 0, bytemuck::bytes_of(&GpuBox::from(&EMPTY)))?;
        Ok(GpuBounds { partials, result })
    }

    /// Folds `count` triangles in `tris` into the running bounds.
    fn add(&self, ctx: &GpuContext, tris: &GpuBuffer, count: u64) -> Result<()> {
        if count == 0 {
            return Ok(());
        }
        let k = ctx.kernel(shaders::BOUNDS)?;
        let params = ctx.uniform("bounds", &Params { count: count as u32, groups: GROUPS, _pad: [0; 2] })?;
        let mut enc = ctx.encoder();
        let bufs = [&params, tris, &self.partials, &self.result];
        ctx.dispatch(&mut enc, &k, bounds::PARTIAL, &bufs, GROUPS)?;
        ctx.dispatch(&mut enc, &k, bounds::FINISH, &bufs, 1)?;
        ctx.run("bounds", enc)
    }

    fn finish(self, ctx: &GpuContext) -> Result<Aabb> {
        Ok(ctx.read_value::<GpuBox>("bounds", &self.result, 0)?.into())
    }
}

/// GPU stage: centroid bounds of every triangle of `source`, uploaded
/// `plan.upload` triangles at a time.
pub fn gpu(
    ctx: &GpuContext,
    source: &dyn TriangleSource,
    plan: &GpuPlan,
    progress: &dyn Progress,
) -> Result<Aabb> {
    let acc = GpuBounds::new(ctx)?;
    let total = source.len();
    let mut done = 0u64;
    source.for_each_chunk(&mut |chunk| {
        for part in chunk.triangles.chunks(plan.upload as usize) {
            let buf = ctx.upload("bounds", bytemuck::cast_slice(part))?;
            acc.add(ctx, &buf, part.len() as u64)?;
            done += part.len() as u64;
            progress.update("bounds", done, total);
        }
        Ok(())
    })?;
    acc.finish(ctx)
}
