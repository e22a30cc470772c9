//! Tracing rays through a `.mlbvh` file (paper §3): the two-phase
//! traversal, with a [`Tracer`] on the GPU ([`gpu`], WGSL) or the CPU
//! ([`cpu`], the same phases and the oracle).
//!
//! 1. **Top-level pass:** every ray traverses the top-level tree and emits a
//!    [`Record`] `(ray, block, t_entry)` for each block box it enters.
//! 2. **Clustering:** records sorted by block (then ray), the paper's
//!    "beams": each block is loaded once per batch.
//! 3. **Block pass:** block by block (from a RAM cache with its own budget,
//!    every read checksum-verified), each record's ray traverses the
//!    block's tree. Blocks already on the GPU go first; the next block to
//!    read comes off the disk on an I/O thread while the current one is
//!    traced. Closest hit keeps the nearest t, triangle id and
//!    barycentrics; a record whose `t_entry` is beyond the ray's current
//!    hit is skipped and counted. Any hit stops a ray at its first hit and
//!    skips its remaining records.
//!
//! **Intersection:** the watertight test of Woop, Benthin and Wald (JCGT
//! 2013) in f32, without its f64 fallback on exact edge hits (a GPU may
//! lack f64): watertight up to those exact zeros, and identical on every
//! backend that rounds f32 the same way. It decides hit or miss and gives
//! the barycentrics; the distance comes from the triangle's plane, which
//! stays precise where the test's own sum cancels. Its products are taken
//! on values scaled by a power of two (exact), so tiny and huge scenes
//! stay watertight.
//!
//! **Traversal** is conservative: slab tests pad their far distance by
//! [`SLAB_PAD`] and a ray lying in a face's plane is inside it, so a box
//! that the exact ray touches always passes; from inside a closed mesh
//! every ray hits (`docs/TRACING.md`).

pub mod cpu;
pub mod gpu;
mod paging;
mod tracer;

pub use tracer::{TraceOptions, Tracer};

use glam::Vec3;

/// A ray: 32 bytes, `ox oy oz tmin dx dy dz tmax` as f32 (the ray file
/// layout). The direction need not be normalised; t is in its units.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Ray {
    pub origin: [f32; 3],
    pub tmin: f32,
    pub dir: [f32; 3],
    pub tmax: f32,
}
const _: () = assert!(std::mem::size_of::<Ray>() == 32);

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3, tmin: f32, tmax: f32) -> Ray {
        Ray { origin: origin.to_array(), tmin, dir: dir.to_array(), tmax }
    }
    pub fn origin(&self) -> Vec3 {
        Vec3::from_array(self.origin)
    }
    pub fn dir(&self) -> Vec3 {
        Vec3::from_array(self.dir)
    }
    /// A ray that can be traced: finite components, `0 <= tmin <= tmax`
    /// (tmax may be +inf), and a direction that is non-zero once subnormal
    /// components are read as 0 ([`Ray::traced_dir`]) with no component
    /// larger than [`MAX_DIR`] in magnitude. Other rays are misses, counted
    /// as invalid.
    pub fn is_valid(&self) -> bool {
        let d = self.traced_dir();
        self.origin.iter().chain(&self.dir).all(|c| c.is_finite())
            && d != Vec3::ZERO
            && d.abs().max_element() <= MAX_DIR
            && self.tmin >= 0.0
            && self.tmin <= self.tmax
            && !self.tmax.is_nan()
    }

    /// The direction as both backends trace it: subnormal components read
    /// as 0. GPUs may flush subnormals to zero; doing it explicitly keeps
    /// the backends identical, and a component that small moves the ray
    /// less than f32 can resolve anyway (its reciprocal would overflow).
    pub fn traced_dir(&self) -> Vec3 {
        Vec3::from_array(self.dir.map(|c| if c.is_subnormal() { 0.0 } else { c }))
    }
}

/// The largest direction component a valid ray may have, 2^100: up to it
/// the reciprocal direction of the slab test stays a normal f32 with room
/// to spare (it would be subnormal past 2^126). Directions need not be
/// normalised, only within f32's range.
pub const MAX_DIR: f32 = 1_267_650_600_228_229_401_496_703_205_376.0; // 2^100
const _: () = assert!(MAX_DIR.to_bits() == (227 << 23));

/// The slab test's far distance is multiplied by this before it is
/// compared with the near one (Ize 2013, *Robust BVH Ray Traversal*):
/// each slab distance `(plane - origin) · (1/d)` carries three roundings
/// (subtraction, reciprocal, product), at most 7 units of 2^-24 with a
/// GPU's 2.5-ulp division; a box the exact ray touches, even only at an
/// edge, a corner or as a flat face, then always passes. 1 + 2^-19 (32
/// units) covers the 14 of both sides, the pad's own rounding and a margin;
/// it costs a box visited in a few million that an exact test would skip.
pub const SLAB_PAD: f32 = 1.000_001_9; // 1 + 2^-19
const _: () = assert!(SLAB_PAD.to_bits() == 0x3f80_0010);

/// A hit: 16 bytes, `t` (+inf on a miss), `tri` (original triangle id,
/// `u32::MAX` on a miss), `u`, `v` (barycentrics: the hit point is
/// `(1-u-v)·v0 + u·v1 + v·v2`; 0 on a miss) — the hit file layout.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Hit {
    pub t: f32,
    pub tri: u32,
    pub u: f32,
    pub v: f32,
}
const _: () = assert!(std::mem::size_of::<Hit>() == 16);

impl Hit {
    pub const MISS: Hit = Hit { t: f32::INFINITY, tri: u32::MAX, u: 0.0, v: 0.0 };
    pub fn is_hit(&self) -> bool {
        self.tri != u32::MAX
    }
}

impl Default for Hit {
    fn default() -> Self {
        Hit::MISS
    }
}

/// Closest hit or any hit (occlusion).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Query {
    Closest,
    Any,
}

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

/// Records one batch may hold in host RAM: as many as the tracer's RAM
/// budget holds at 16 bytes a record (at least 16 MiB of them). The CPU
/// tracer and the GPU's host-clustered batches cut a batch where its
/// top-level pass passes this (by at most one round of rays).
pub(crate) fn record_cap(ram_budget: u64) -> usize {
    usize::try_from(ram_budget.max(16 << 20) / 16).unwrap_or(usize::MAX)
}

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

/// `records` (in ray order) stably grouped by block, so in (block, ray)
/// order: a counting sort, the clustering of the CPU tracer and of the GPU
/// tracer's host-clustered batches.
pub(crate) fn group_by_block(records: Vec<Record>, blocks: usize) -> Vec<Record> {
    let mut counts = vec![0u32; blocks];
    for r in &records {
        counts[r.block as usize] += 1;
    }
    let mut at = beam_starts(&counts);
    let mut out = vec![Record { ray: 0, block: 0, t_entry: 0.0, _pad: 0 }; records.len()];
    for r in records {
        let k = &mut at[r.block as usize];
        out[*k] = r;
        *k += 1;
    }
    out
}

/// A beam's entry distance as the beam order compares it: the bits of a
/// non-negative f32 (which order as the values do), with -0 as +0. The
/// GPU's twin is in trace_top.wgsl.
pub(crate) fn entry_key(t: f32) -> u32 {
    if t == 0.0 { 0 } else { t.to_bits() }
}

/// What a trace did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct TraceStats {
    pub rays: u64,
    pub hits: u64,
    /// Rays refused as invalid (reported as misses).
    pub invalid_rays: u64,
    pub records: u64,
    /// Records skipped: the ray's hit was already nearer than the block.
    pub records_skipped: u64,
    /// Blocks read from disk (a block evicted and needed again counts again).
    pub block_reads: u64,
    pub bytes_read: u64,
    /// Block uploads to the GPU.
    pub block_uploads: u64,
    /// Blocks freed from GPU memory to make room (paging on the GPU).
    pub gpu_evictions: u64,
    pub bytes_uploaded: u64,
    /// Ray batches traced (each runs all three phases).
    pub batches: u64,
    /// GPU batches redone smaller because they did not fit.
    pub batch_retries: u64,
    /// Beams traced (a block with records in a batch is one beam).
    pub beams: u64,
    /// Beams whose block was already on the GPU (no upload).
    pub resident_beams: u64,
    /// Most bytes of blocks held in RAM at once (cache and read-ahead).
    pub peak_ram_bytes: u64,
    /// Most GPU bytes held at once (0 on the CPU).
    pub peak_gpu_bytes: u64,
    pub seconds_top: f64,
    pub seconds_cluster: f64,
    /// Block pass, without the time spent waiting for block reads.
    pub seconds_blocks: f64,
    /// Time the block pass waited for a block to come off the disk.
    pub seconds_io_wait: f64,
    /// Time spent reading blocks, most of it on the read-ahead thread while
    /// the block pass ran (`seconds_read - seconds_io_wait` was hidden).
    pub seconds_read: f64,
}

impl TraceStats {
    /// Adds a block pass that took `secs` in all, of which `io.0` waiting
    /// for reads; `io.1` seconds were spent reading.
    pub(crate) fn add_block_pass(&mut self, secs: f64, io: (f64, f64)) {
        self.seconds_blocks += secs - io.0;
        self.seconds_io_wait += io.0;
        self.seconds_read += io.1;
    }

    /// Adds the counts and times of `o` (peaks take the larger).
    pub fn add(&mut self, o: &TraceStats) {
        self.rays += o.rays;
        self.hits += o.hits;
        self.invalid_rays += o.invalid_rays;
        self.records += o.records;
        self.records_skipped += o.records_skipped;
        self.block_reads += o.block_reads;
        self.bytes_read += o.bytes_read;
        self.block_uploads += o.block_uploads;
        self.gpu_evictions += o.gpu_evictions;
        self.bytes_uploaded += o.bytes_uploaded;
        self.batches += o.batches;
        self.batch_retries += o.batch_retries;
        self.beams += o.beams;
        self.resident_beams += o.resident_beams;
        self.peak_ram_bytes = self.peak_ram_bytes.max(o.peak_ram_bytes);
        self.peak_gpu_bytes = self.peak_gpu_bytes.max(o.peak_gpu_bytes);
        self.seconds_top += o.seconds_top;
        self.seconds_cluster += o.seconds_cluster;
        self.seconds_blocks += o.seconds_blocks;
        self.seconds_io_wait += o.seconds_io_wait;
        self.seconds_read += o.seconds_read;
    }
}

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

/// Ray / box slab test: the entry distance, if the ray's `[tmin, tmax]`
/// meets the box, conservatively ([`SLAB_PAD`]): a box the exact ray
/// touches always passes. `inv_dir` is `1 / d` of the traced direction.
pub fn ray_box(origin: Vec3, inv_dir: Vec3, tmin: f32, tmax: f32, lo: Vec3, hi: Vec3) -> Option<f32> {
    let t0 = (lo - origin) * inv_dir;
    let t1 = (hi - origin) * inv_dir;
    // NaN is 0 × ∞: the ray is parallel to that face and lies in its
    // plane, so the plane does not bound it (the ray is on the box's
    // boundary, which counts as inside): -∞ for the near side, +∞ for the
    // far one. Spelled out per component, as trace_common.wgsl does.
    let lo_n = |t: f32| if t.is_nan() { f32::NEG_INFINITY } else { t };
    let hi_n = |t: f32| if t.is_nan() { f32::INFINITY } else { t };
    let near = |a: usize| lo_n(t0[a]).min(lo_n(t1[a]));
    let far = |a: usize| hi_n(t0[a]).max(hi_n(t1[a]));
    let n = near(0).max(near(1)).max(near(2)).max(tmin);
    let f = far(0).min(far(1)).min(far(2)).min(tmax) * SLAB_PAD;
    (n <= f).then_some(n)
}

/// [`ray_box`] for one ray against many boxes, with the ray's reciprocal
/// direction computed once. Where every component of it is finite no slab
/// product can be NaN, so SIMD min/max give [`ray_box`]'s results exactly;
/// other rays (an axis-parallel direction) take [`ray_box`] itself.
#[derive(Clone, Copy, Debug)]
pub struct RaySlabs {
    origin: glam::Vec3A,
    inv: glam::Vec3A,
    tmin: f32,
    finite: bool,
}

impl RaySlabs {
    pub fn new(r: &Ray) -> Self {
        let inv = r.traced_dir().recip();
        RaySlabs { origin: r.origin().into(), inv: inv.into(), tmin: r.tmin, finite: inv.is_finite() }
    }
    /// The entry distance into `[lo, hi]` within `[tmin, tmax]`, if any.
    #[inline]
    pub fn enter(&self, lo: &[f32; 3], hi: &[f32; 3], tmax: f32) -> Option<f32> {
        if !self.finite {
            return ray_box(
                self.origin.into(),
                self.inv.into(),
                self.tmin,
                tmax,
                Vec3::from_array(*lo),
                Vec3::from_array(*hi),
            );
        }
        let t0 = (glam::Vec3A::from_array(*lo) - self.origin) * self.inv;
        let t1 = (glam::Vec3A::from_array(*hi) - self.origin) * self.inv;
        let near = t0.min(t1).max_element().max(self.tmin);
        let far = t0.max(t1).min_element().min(tmax) * SLAB_PAD;
        (near <= far).then_some(near)
    }
}

/// Whether a node or block entered at `t_entry` can still hold a hit for
/// a ray whose search ends at `limit` (its tmax, or its hit so far): the
/// same padded comparison as the slab test, so a record or a waiting node
/// is never dropped that the box test would have kept.
#[inline]
pub fn within(t_entry: f32, limit: f32) -> bool {
    t_entry <= limit * SLAB_PAD
}

/// Watertight ray/triangle test (Woop et al. 2013, f32): hit or miss and
/// the barycentrics from it, the distance from the triangle's plane.
/// Returns `(t, u, v)` with `tmin <= t <= tmax` and `t` finite; a ray in
/// the triangle's plane (edge-on) misses.
pub fn ray_triangle(ray: &Ray, v: [Vec3; 3]) -> Option<(f32, f32, f32)> {
    RayTriangles::new(ray).hit(v)
}

/// [`ray_triangle`] for one ray against many triangles: the test's
/// per-ray setup (the dominant axis and the shear) done once.
#[derive(Clone, Copy, Debug)]
pub struct RayTriangles {
    o: Vec3,
    d: Vec3,
    k: [usize; 3],
    s: [f32; 3],
    tmin: f32,
    tmax: f32,
}

impl RayTriangles {
    pub fn new(ray: &Ray) -> Self {
        let d = ray.traced_dir();
        let kz = d.abs().max_position();
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if d[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        let s = [d[kx] / d[kz], d[ky] / d[kz], 1.0 / d[kz]];
        RayTriangles { o: ray.origin(), d, k: [kx, ky, kz], s, tmin: ray.tmin, tmax: ray.tmax }
    }

    /// `(t, u, v)` of a hit on the triangle `v` within `[tmin, tmax]`.
    #[inline]
    pub fn hit(&self, v: [Vec3; 3]) -> Option<(f32, f32, f32)> {
        let ([kx, ky, kz], [sx, sy, sz]) = (self.k, self.s);
        let (a, b, c) = (v[0] - self.o, v[1] - self.o, v[2] - self.o);
        let (aa, ba, ca) = (a.to_array(), b.to_array(), c.to_array());
        let (ax, ay) = (aa[kx] - sx * aa[kz], aa[ky] - sy * aa[kz]);
        let (bx, by) = (ba[kx] - sx * ba[kz], ba[ky] - sy * ba[kz]);
        let (cx, cy) = (ca[kx] - sx * ca[kz], ca[ky] - sy * ca[kz]);
        // Scaled by a power of two so the largest is about 1: exact, so the
        // same signs and barycentrics wherever the unscaled products stay in
        // range, and no edge product underflows in a tiny scene (or to a GPU's
        // flushed subnormals) or overflows in a huge one.
        let k = crate::bvh::pow2_recip(
            ax.abs().max(ay.abs()).max(bx.abs()).max(by.abs()).max(cx.abs()).max(cy.abs()),
        );
        let (ax, ay, bx, by, cx, cy) = (ax * k, ay * k, bx * k, by * k, cx * k, cy * k);
        // Subnormal edge values read as 0 (a GPU may flush them): both
        // triangles of an edge see the same 0, so it stays watertight, and
        // the backends stay identical.
        let flush = |x: f32| if x.is_subnormal() { 0.0 } else { x };
        let u = flush(cx * by - cy * bx);
        let vv = flush(ax * cy - ay * cx);
        let w = flush(bx * ay - by * ax);
        if (u < 0.0 || vv < 0.0 || w < 0.0) && (u > 0.0 || vv > 0.0 || w > 0.0) {
            return None;
        }
        // Edge-on (the ray in the triangle's plane): a miss. A subnormal
        // determinant would give infinite barycentrics.
        let det = u + vv + w;
        if det == 0.0 || det.is_subnormal() {
            return None;
        }
        let inv = 1.0 / det;
        let t = plane_distance(a, v[1] - v[0], v[2] - v[0], self.d)
            .unwrap_or_else(|| (u * (sz * aa[kz]) + vv * (sz * ba[kz]) + w * (sz * ca[kz])) * inv);
        // A finite t: a hit past f32's range is no hit (t = +inf is a miss).
        if !(t >= self.tmin && t <= self.tmax && t < f32::INFINITY) {
            return None;
        }
        Some((t, vv * inv, w * inv))
    }
}

/// The distance along `d` to the plane of a triangle with edges `e1`, `e2`
/// whose first vertex is at `a` from the ray origin: `(a·n)/(d·n)` with
/// `n = e1×e2`, spelled out so that trace_common.wgsl computes the same
/// bits. The hit itself is decided by the watertight test; this distance
/// keeps its precision where the test's sheared sum cancels (a hit close to
/// the origin on an axis-aligned triangle far from it: 1e-8 relative there
/// instead of 1e-4). `None` where it is not finite (edge-on).
fn plane_distance(a: Vec3, e1: Vec3, e2: Vec3, d: Vec3) -> Option<f32> {
    let n = Vec3::new(e1.y * e2.z - e2.y * e1.z, e1.z * e2.x - e2.z * e1.x, e1.x * e2.y - e2.x * e1.y);
    // The normal scaled by a power of two to about unit length: exact, so
    // the same t wherever the unscaled products stay in range, and a·n
    // (the cube of the scene's scale) neither overflows past 1e12 nor
    // underflows below 1e-12.
    let n = n * crate::bvh::pow2_recip(n.abs().max_element());
    let t = (a.x * n.x + a.y * n.y + a.z * n.z) / (d.x * n.x + d.y * n.y + d.z * n.z);
    t.is_finite().then_some(t)
}

/// The paper's random rays: origin uniform in the box `[lo, hi]`,
/// direction uniform on the sphere; deterministic for a seed. The first
/// `n` rays of [`RandomRays`].
pub fn random_rays(n: usize, lo: Vec3, hi: Vec3, seed: u64) -> Vec<Ray> {
    RandomRays::new(lo, hi, seed).take(n).collect()
}

/// [`random_rays`] as an endless iterator: taking them in batches gives
/// the same sequence as taking them at once, so a caller can trace any
/// number of them in bounded memory.
#[derive(Clone, Debug)]
pub struct RandomRays {
    x: u64,
    lo: Vec3,
    hi: Vec3,
}

impl RandomRays {
    pub fn new(lo: Vec3, hi: Vec3, seed: u64) -> Self {
        RandomRays { x: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1, lo, hi }
    }
    fn f(&mut self) -> f32 {
        self.x ^= self.x << 13;
        self.x ^= self.x >> 7;
        self.x ^= self.x << 17;
        (self.x >> 40) as f32 / (1u64 << 24) as f32
    }
}

impl Iterator for RandomRays {
    type Item = Ray;
    fn next(&mut self) -> Option<Ray> {
        let o = self.lo + Vec3::new(self.f(), self.f(), self.f()) * (self.hi - self.lo);
        let z = 2.0 * self.f() - 1.0;
        let phi = std::f32::consts::TAU * self.f();
        let s = (1.0 - z * z).max(0.0).sqrt();
        Some(Ray::new(o, Vec3::new(s * phi.cos(), s * phi.sin(), z), 0.0, f32::INFINITY))
    }
}

/// Primary rays of a pinhole camera at `eye` looking at `at` with a
/// vertical field of view of `fov_deg`, `width × height` pixels in row
/// order from the top left, one ray through each pixel centre.
pub fn pinhole_rays(width: usize, height: usize, eye: Vec3, at: Vec3, fov_deg: f32) -> Vec<Ray> {
    let CameraBasis { forward: fw, right, up } = CameraBasis::look_at(eye, at);
    let tan = (fov_deg.to_radians() * 0.5).tan();
    let aspect = width as f32 / height.max(1) as f32;
    let mut rays = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let px = (2.0 * (x as f32 + 0.5) / width as f32 - 1.0) * tan * aspect;
            let py = (1.0 - 2.0 * (y as f32 + 0.5) / height as f32) * tan;
            rays.push(Ray::new(eye, (fw + right * px + up * py).normalize(), 0.0, f32::INFINITY));
        }
    }
    rays
}

/// The orthonormal frame of [`pinhole_rays`]' camera at `eye` looking at
/// `at`: `up` is as near +Y as `forward` allows (+Z when looking along Y).
/// Shading that must agree with the rays' screen axes uses this.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraBasis {
    /// Unit view direction (-Z where `at` is `eye`).
    pub forward: Vec3,
    /// Unit screen x, to the right.
    pub right: Vec3,
    /// Unit screen y, up.
    pub up: Vec3,
}

impl CameraBasis {
    pub fn look_at(eye: Vec3, at: Vec3) -> CameraBasis {
        let forward = (at - eye).normalize_or(Vec3::NEG_Z);
        let up0 = if forward.cross(Vec3::Y).length() < 1e-3 { Vec3::Z } else { Vec3::Y };
        let right = forward.cross(up0).normalize();
        CameraBasis { forward, right, up: right.cross(forward) }
    }
}

/// A camera position framing the box `[lo, hi]`: looking at its centre
/// from a little above and to the side, far enough for a 45° view.
pub fn framing_eye(lo: Vec3, hi: Vec3) -> Vec3 {
    let c = (lo + hi) * 0.5;
    let r = ((hi - lo).length() * 0.5).max(1e-6);
    c + Vec3::new(0.35, 0.25, 1.0).normalize() * r * 2.4
}

/// Fraction of rays on which `mine` agrees with reference closest hits
/// `(t, triangle id)` (`u32::MAX` for a miss): the same hit or miss, and
/// hits within 1e-4 relative in t. Ids are not compared: on a shared edge
/// two triangles are hit at the same t.
pub fn agreement(mine: &[Hit], reference: &[(f32, u32)]) -> f64 {
    let ok = mine
        .iter()
        .zip(reference)
        .filter(|&(m, &(t, id))| match (m.is_hit(), id != u32::MAX) {
            (false, false) => true,
            (true, true) => (m.t - t).abs() <= 1e-4 * t.abs().max(1e-20),
            _ => false,
        })
        .count();
    ok as f64 / mine.len().max(1) as f64
}

/// Reads a ray file (32 bytes a ray, see [`Ray`]) whole; [`RayReader`]
/// reads one in batches.
pub fn read_rays(path: &std::path::Path) -> crate::Result<Vec<Ray>> {
    let mut r = RayReader::open(path)?;
    let mut rays = Vec::new();
    while r.read(usize::MAX, &mut rays)? > 0 {}
    Ok(rays)
}

/// A ray file read in batches, so that a file larger than RAM can be
/// traced. A regular file that is not a whole number of rays is refused on
/// open; a pipe, when its end is reached.
pub struct RayReader {
    path: std::path::PathBuf,
    file: std::io::BufReader<std::fs::File>,
    /// Rays in the file, where its length is known.
    len: Option<u64>,
    /// Bytes read so far.
    bytes: u64,
}

impl RayReader {
    pub fn open(path: &std::path::Path) -> crate::Result<RayReader> {
        let io = |e| crate::Error::io(path, e);
        let file = std::fs::File::open(path).map_err(io)?;
        let m = file.metadata().map_err(io)?;
        // A device such as /dev/zero never ends: endless work from a
        // short command line. Files and pipes are read.
        #[cfg(unix)]
        let device = {
            use std::os::unix::fs::FileTypeExt;
            m.file_type().is_char_device() || m.file_type().is_block_device()
        };
        #[cfg(not(unix))]
        let device = false;
        if m.is_dir() || device {
            let kind = crate::format::file_kind(&m);
            return Err(io(std::io::Error::other(format!(
                "is {kind}, not a ray file (give a file, or a pipe)"
            ))));
        }
        let len = if m.is_file() {
            if m.len() % 32 != 0 {
                return Err(Self::not_whole(path, m.len()));
            }
            Some(m.len() / 32)
        } else {
            None
        };
        Ok(RayReader {
            path: path.to_path_buf(),
            file: std::io::BufReader::with_capacity(1 << 20, file),
            len,
            bytes: 0,
        })
    }

    fn not_whole(path: &std::path::Path, bytes: u64) -> crate::Error {
        crate::Error::Mesh {
            path: path.to_path_buf(),
            what: format!(
                "ray file is {bytes} bytes, not a multiple of 32 (ox oy oz tmin dx dy dz tmax as f32)"
            ),
        }
    }

    /// Rays in the file, where known (a regular file).
    pub fn rays(&self) -> Option<u64> {
        self.len
    }

    /// Appends up to `max` rays to `out`; returns how many (0 at the end).
    pub fn read(&mut self, max: usize, out: &mut Vec<Ray>) -> crate::Result<usize> {
        use std::io::Read;
        const PIECE: usize = 2048;
        let mut buf = vec![0u8; 32 * PIECE];
        let mut n = 0;
        while n < max {
            let want = 32 * (max - n).min(PIECE);
            let mut have = 0;
            while have < want {
                match self.file.read(&mut buf[have..want]) {
                    Ok(0) => break,
                    Ok(got) => have += got,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(crate::Error::io(&self.path, e)),
                }
            }
            self.bytes += have as u64;
            if have % 32 != 0 {
                // Only a pipe gets here: a file's length was checked.
                return Err(Self::not_whole(&self.path, self.bytes));
            }
            out.extend(buf[..have].chunks_exact(32).map(bytemuck::pod_read_unaligned::<Ray>));
            n += have / 32;
            if have < want {
                break;
            }
        }
        Ok(n)
    }
}

/// Writes a hit file (16 bytes a ray, see [`Hit`]) atomically (see
/// [`crate::format::AtomicFile`]).
pub fn write_hits(path: &std::path::Path, hits: &[Hit]) -> crate::Result<()> {
    use std::io::Write;
    let mut f = crate::format::AtomicFile::create(path)?;
    f.write_all(bytemuck::cast_slice::<Hit, u8>(hits)).map_err(|e| crate::Error::io(path, e))?;
    f.commit()
}
