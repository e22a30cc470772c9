//! Intersection, shared by both passes of both backends: the conservative
//! ray/box slab test, the padded entry comparison [`within`], and the
//! watertight ray/triangle test (see [`super`]).

use super::Ray;
use glam::Vec3;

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

/// Where a ray hits a triangle: the distance along it and the barycentrics
/// of the second and third vertex (as in [`super::Hit`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriHit {
    pub t: f32,
    pub u: f32,
    pub v: f32,
}

/// Watertight ray/triangle test (Woop et al. 2013, f32): hit or miss and
/// the barycentrics from it, the distance from the triangle's plane.
/// Returns the hit with `tmin <= t <= tmax` and `t` finite; a ray in the
/// triangle's plane (edge-on) misses.
pub fn ray_triangle(ray: &Ray, v: [Vec3; 3]) -> Option<TriHit> {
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

    /// The hit on the triangle `v` within `[tmin, tmax]`, if any.
    #[inline]
    pub fn hit(&self, v: [Vec3; 3]) -> Option<TriHit> {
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
        Some(TriHit { t, u: vv * inv, v: w * inv })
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
